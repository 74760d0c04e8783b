"""
Per-frame features of a traverse and the windows a descriptor method reads.

:mod:`.frames` runs the backbone and binner over frames and caches the results;
:mod:`.windows` groups consecutive frames into windows (live and offline alike).
"""

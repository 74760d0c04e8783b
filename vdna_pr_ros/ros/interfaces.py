"""
The one import of the ``vdna_pr_msgs`` message classes (the node's typed interfaces).

They exist once ``scripts/setup.sh`` (or colcon in a ROS workspace) has built the package and
``source scripts/env.sh`` (``install/setup.bash``) has put it on PYTHONPATH and
LD_LIBRARY_PATH; otherwise importing this module fails with one line that says so.
"""

from __future__ import annotations

from vdna_pr_ros.errors import VdnaPrError


class InterfacesMissing(VdnaPrError, ImportError):
    """``vdna_pr_msgs`` is not built, or its install is not sourced."""


try:
    from vdna_pr_msgs.msg import (  # noqa: F401 (re-exported)
        Acceptance, LoopClosure, MatchingSummary, PlaceCandidate, PlaceCandidates, Verification,
        VerificationSettings)
except ImportError as err:  # a namespace package (the source folder) also lands here
    raise InterfacesMissing(
        f'cannot import the vdna_pr_msgs messages ({err}): build them with `bash '
        'scripts/setup.sh` and `source scripts/env.sh` (in a ROS workspace: colcon build '
        '--base-paths src src/vdna_pr_ros/vdna_pr_msgs, then source install/setup.bash)'
    ) from err

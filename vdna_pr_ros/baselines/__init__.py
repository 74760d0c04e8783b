"""
Baseline descriptors and matchers; importing this package registers them as methods.

``seqvlad-calib`` and ``seqvlad-frozen`` (:mod:`.vlad`), ``seqslam`` (:mod:`.seqslam`).
"""

from vdna_pr_ros.baselines.seqslam import SeqSlam
from vdna_pr_ros.baselines.vlad import SeqVladCalib, SeqVladFrozen
from vdna_pr_ros.methods import register

register(SeqVladCalib.name, SeqVladCalib)
register(SeqVladFrozen.name, SeqVladFrozen)
register(SeqSlam.name, SeqSlam)

__all__ = ['SeqSlam', 'SeqVladCalib', 'SeqVladFrozen']

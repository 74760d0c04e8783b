"""After the descriptor: domain normalisation, sequence matching and trusted acceptance."""

from vdna_pr_ros.matching.acceptance import Acceptor, Decision, ratio_test
from vdna_pr_ros.matching.normalisation import QueryNormaliser, RunningStats
from vdna_pr_ros.matching.sequence import SequenceMatcher, SequenceResult, speed_ratios
from vdna_pr_ros.matching.stream import (check_matching, match_traverse, MatchingStream,
                                         StreamMatch, TraverseMatch)

__all__ = [
    'Acceptor', 'check_matching', 'Decision', 'match_traverse',
    'MatchingStream', 'QueryNormaliser', 'ratio_test', 'RunningStats',
    'SequenceMatcher', 'SequenceResult', 'speed_ratios', 'StreamMatch', 'TraverseMatch',
]

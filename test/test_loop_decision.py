"""The one loop-closure decision and the one precision at the operating point."""

from __future__ import annotations

import numpy as np
import pytest

from vdna_pr_ros.evaluation.operating import operating_precision
from vdna_pr_ros.evaluation.precision import precision_summary
from vdna_pr_ros.matching.decision import accept_best, decide, loop_closure, LoopDecision


@pytest.mark.parametrize('sequence, distance, origin, gate, verified, expected', [
    # no candidate at all
    (None, None, None, 0.5, None, LoopDecision(False, False, 'none')),
    # the sequence decision alone (gate off), then verification on top
    (True, 0.9, 'map', 0.0, None, LoopDecision(True, True, 'sequence')),
    (True, 0.9, 'map', 0.0, False, LoopDecision(True, False, 'verification')),
    (True, 0.9, 'map', 0.0, True, LoopDecision(True, True, 'verification')),
    (False, 0.1, 'map', 0.5, True, LoopDecision(False, False, 'sequence')),
    # the distance gate: a candidate outside the single-window shortlist never passes it
    (True, 0.4, 'map', 0.5, None, LoopDecision(True, True, 'distance')),
    (True, 0.6, 'map', 0.5, None, LoopDecision(False, False, 'distance')),
    (True, None, 'map', 0.5, None, LoopDecision(False, False, 'distance')),
    # store candidates (no sequence evidence): accepted only by a gate that is on and holds
    (None, 0.1, 'store', 0.0, None, LoopDecision(False, False, 'distance')),
    (None, 0.1, 'store', 0.5, None, LoopDecision(True, True, 'distance')),
    (None, 0.1, 'store', 0.5, False, LoopDecision(True, False, 'verification')),
    (None, 0.9, 'store', 0.5, None, LoopDecision(False, False, 'distance')),
])
def test_decide_weighs_sequence_distance_and_verification_in_order(
        sequence, distance, origin, gate, verified, expected):
    assert decide(sequence, distance, origin, gate, verified) == expected


def test_loop_closure_is_accepted_and_verified_for_flags_and_arrays():
    assert loop_closure(True, None) and not loop_closure(True, False)
    np.testing.assert_array_equal(loop_closure(np.array([True, True, False]),
                                               np.array([True, False, True])),
                                  [True, False, False])
    # plain rankings: every best candidate passes the absent sequence stage; only the gate
    np.testing.assert_array_equal(accept_best([0.2, 0.7, np.inf], 0.5), [True, False, False])
    np.testing.assert_array_equal(accept_best([0.2, 0.7, np.inf], 0.0), [True, True, False])


def test_operating_precision_scores_accepted_windows_and_loop_closures():
    # five queries, four with a positive: 0-2 accepted (2 wrongly), 3 rejected, 4 no positive
    score = np.array([0.1, 0.2, 0.15, 0.9, 0.5])
    accepted = np.array([True, True, True, False, False])
    correct = np.array([True, True, False, True, False])
    has_positive = np.array([True, True, True, True, False])
    verified = np.array([True, False, False, True, False])
    scored = operating_precision(score, accepted, correct, has_positive, verified, 'ratio')
    plain, closures = scored.accepted.point, scored.loop_closures.point
    assert (plain.retrieved, plain.correct, plain.with_positive) == (3, 2, 4)
    assert plain.precision == 2 / 3 and plain.recall == 2 / 4 and plain.fraction == 3 / 5
    assert (closures.retrieved, closures.correct) == (1, 1) and closures.precision == 1.0
    # sweeping the ratio: the wrong query 2 (0.15) stops 100 % precision after query 0
    assert scored.accepted.at(1.0).recall == 1 / 4
    assert scored.accepted.at(1.0).threshold == 0.1
    # loop closures: unverified queries never count, so queries 0 and 3 reach 100 %
    assert scored.loop_closures.at(1.0).recall == 2 / 4
    assert operating_precision(score, accepted, correct, has_positive).loop_closures is None
    # nothing accepted: no precision (the results JSON writes 1.0, as before)
    none = operating_precision(score, np.zeros(5, bool), correct, has_positive)
    assert none.accepted.point.precision is None
    block = precision_summary(score, np.zeros(5, bool), correct, has_positive, 'ratio')
    assert block['operating_point'] == {'accepted': 0, 'accepted_correct': 0,
                                        'accepted_fraction': 0.0, 'precision': 1.0,
                                        'recall': 0.0}
    assert set(block) == {'score', 'operating_point', 'recall_at_100_precision',
                          'threshold_at_100_precision', 'recall_at_99_precision',
                          'threshold_at_99_precision'}

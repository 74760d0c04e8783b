"""The one loop-closure decision and the one precision at the operating point."""

from __future__ import annotations

import numpy as np
import pytest

from vdna_pr_ros.errors import ConfigError
from vdna_pr_ros.evaluation.operating import closure_calibration, operating_precision
from vdna_pr_ros.evaluation.precision import precision_summary
from vdna_pr_ros.maps.map_db import MapDatabase
from vdna_pr_ros.maps.map_record import DEFAULT_CONFIDENCE, DEFAULT_FALLBACK_RATIO
from vdna_pr_ros.matching.confidence import Confidence, fit_confidence
from vdna_pr_ros.matching.decision import accept_best, ClosureCalibration, decide, loop_closure


@pytest.mark.parametrize('sequence, distance, origin, gate, status, expected', [
    # no candidate at all
    (None, None, None, 0.5, None, (False, False, 'none')),
    # the sequence decision alone (gate off), then verification on top
    (True, 0.9, 'map', 0.0, None, (True, True, 'sequence')),
    (True, 0.9, 'map', 0.0, 'rejected', (True, False, 'verification')),
    (True, 0.9, 'map', 0.0, 'skipped', (True, False, 'verification')),
    (True, 0.9, 'map', 0.0, 'verified', (True, True, 'verification')),
    (False, 0.1, 'map', 0.5, 'verified', (False, False, 'sequence')),
    # the distance gate: a candidate outside the single-window shortlist never passes it
    (True, 0.4, 'map', 0.5, None, (True, True, 'distance')),
    (True, 0.6, 'map', 0.5, None, (False, False, 'distance')),
    (True, None, 'map', 0.5, None, (False, False, 'distance')),
    # store candidates (no sequence evidence): accepted only by a gate that is on and holds
    (None, 0.1, 'store', 0.0, None, (False, False, 'distance')),
    (None, 0.1, 'store', 0.5, None, (True, True, 'distance')),
    (None, 0.1, 'store', 0.5, 'rejected', (True, False, 'verification')),
    (None, 0.9, 'store', 0.5, None, (False, False, 'distance')),
    # verification cannot run: without a calibration there is no fallback threshold
    (True, 0.9, 'map', 0.0, 'not_verifiable', (True, False, 'sequence_fallback')),
])
def test_decide_weighs_sequence_distance_and_verification_in_order(
        sequence, distance, origin, gate, status, expected):
    made = decide(sequence, distance, origin, gate, status)
    assert (made.accepted, made.loop_closure, made.decided_by) == expected
    assert np.isnan(made.confidence) and made.verifier == ''


@pytest.mark.parametrize('status, ratio, expected', [
    ('not_verifiable', 0.80, (True, 'sequence_fallback', '')),
    ('not_available', 0.80, (True, 'sequence_fallback', '')),
    ('not_verifiable', 0.95, (False, 'sequence_fallback', '')),  # within accept, not fallback
    ('rejected', 0.50, (False, 'verification', 'orb')),  # a rejection is never overridden
    ('verified', 0.95, (True, 'verification', 'orb')),
])
def test_unverifiable_windows_fall_back_to_the_stricter_sequence_threshold(status, ratio,
                                                                           expected):
    calibration = ClosureCalibration(0.9, Confidence(0.0, -20.0))
    made = decide(True, 0.1, 'map', 0.0, status, ratio, calibration, 'orb')
    assert (made.loop_closure, made.decided_by, made.verifier) == expected
    assert made.accepted
    assert made.confidence == pytest.approx(1 / (1 + np.exp(20 * np.log(ratio))))


def test_confidence_fit_round_trip_orders_and_calibrates():
    # windows whose ratio says how likely they are right: P(correct) = sigmoid(-3 - 30 log r)
    rng = np.random.default_rng(4)
    ratio = rng.uniform(0.6, 1.0, 4000)
    truth = Confidence(-3.0, -30.0)
    correct = rng.random(ratio.size) < truth(ratio)
    never = np.full(50, 2.0)  # k-of-m agreement failed: no ratio, left out of the fit
    fitted = fit_confidence(np.concatenate([ratio, never]),
                            np.concatenate([correct, np.zeros(50, bool)]))
    assert fitted.intercept == pytest.approx(-3.0, abs=0.4)
    assert fitted.slope == pytest.approx(-30.0, rel=0.15)
    # calibrated: in each band of predicted confidence the observed share of right windows
    conf = fitted(ratio)
    for lo, hi in ((0.0, 0.4), (0.4, 0.7), (0.7, 1.0)):
        band = (conf >= lo) & (conf < hi)
        assert abs(correct[band].mean() - conf[band].mean()) < 0.05
    again = Confidence.from_dict(fitted.to_dict())  # what a map stores, read back
    assert again == fitted
    with pytest.raises(ConfigError, match='logistic'):
        Confidence.from_dict({'model': 'isotonic'})
    with pytest.raises(ConfigError, match='at least 10'):
        fit_confidence([0.5, 2.0], [True, False])


def test_closure_calibration_is_stored_in_the_map_and_read_back(tmp_path):
    ratio = np.array([0.5, 0.6, 0.7, 0.8, 0.85, 0.9, 0.95, 0.97, 0.98, 0.99, 1.0, 2.0])
    right = np.array([1, 1, 1, 1, 1, 1, 0, 1, 0, 0, 0, 0], bool)
    fallback, confidence = closure_calibration(ratio, right, np.ones(ratio.size, bool))
    assert fallback == 0.9  # the last ratio before the first wrong window
    db = MapDatabase(4, 3, {'method': 'test'})
    assert ClosureCalibration.of_map(db).fallback_ratio == DEFAULT_FALLBACK_RATIO
    db.acceptance = {'score': 'ratio', 'threshold': 0.95, 'fallback_threshold': fallback,
                     'confidence': confidence.to_dict()}
    db.save(tmp_path / 'map.pt')
    stored = ClosureCalibration.of_map(MapDatabase.load(tmp_path / 'map.pt'))
    assert stored == ClosureCalibration(0.9, confidence)
    assert ClosureCalibration.of_map(None).confidence(0.9) == pytest.approx(
        Confidence.from_dict(DEFAULT_CONFIDENCE)(0.9))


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

"""
The results' ``precision`` block: the accepted best matches at the operating point, swept.

A loop-closure consumer acts on accepted candidates only, so what matters is the precision of
what is accepted and how much is accepted (scored by :mod:`.operating`). ``recall_at_N_precision``
is the highest recall whose precision reaches the target over the acceptance score (lower =
more confident), with the threshold that gives it (what ``vdna-pr-eval --target-precision``
writes into a map).
"""

from __future__ import annotations

import numpy as np

from vdna_pr_ros.evaluation.operating import (DecisionScore, operating_precision,
                                              OperatingPoint, TARGETS)


def point_block(point: OperatingPoint) -> dict:
    """Return the results' ``operating_point`` object of one decision."""
    precision, recall = point.precision, point.recall
    return {'accepted': point.retrieved, 'accepted_correct': point.correct,
            'accepted_fraction': point.fraction,
            'precision': 1.0 if precision is None else precision,
            'recall': 0.0 if recall is None else recall}


def sweep_fields(scored: DecisionScore) -> dict:
    """Return ``recall_at_N_precision`` and ``threshold_at_N_precision`` per swept target."""
    out = {}
    for sweep in scored.sweeps:
        key = f'{round(100 * sweep.target):d}'
        out[f'recall_at_{key}_precision'] = sweep.recall
        out[f'threshold_at_{key}_precision'] = sweep.threshold
    return out


def precision_summary(scores: np.ndarray, accepted: np.ndarray, best_correct: np.ndarray,
                      has_positive: np.ndarray, score_name: str,
                      targets: tuple[float, ...] = TARGETS) -> dict:
    """Return the results-JSON ``precision`` block: operating point, recall at targets."""
    scored = operating_precision(scores, accepted, best_correct, has_positive,
                                 score_name=score_name, targets=targets).accepted
    return {'score': score_name, 'operating_point': point_block(scored.point),
            **sweep_fields(scored)}

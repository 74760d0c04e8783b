"""
Precision at the operating point: of the accepted windows, and of the loop closures.

The one scoring of the node's decision (:mod:`vdna_pr_ros.matching.decision`) for the offline
evaluation (results' ``precision`` block, ``vdna-pr-eval --verify``), the benchmark and live
runs (``vdna-pr-demo``). Conventions as in :mod:`.recall`: a query is *retrieved* when its
best candidate is accepted (or, for loop closures, accepted and verified); precision = correct
retrieved / retrieved, recall = correct retrieved / queries with a positive. Recall at a
target precision sweeps an acceptance score (lower = surer, :func:`recall_at_precision`);
for loop closures the unverified queries get an infinite score and count as wrong, so they are
never retrieved below the loosest threshold. The records hold counts; the faces (results JSON,
tables, the demo's report) turn them into numbers and text.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vdna_pr_ros.evaluation.recall import precision_recall
from vdna_pr_ros.matching.confidence import Confidence, fit_confidence
from vdna_pr_ros.matching.decision import loop_closure

#: Target precisions swept by default (recall at 100 % and at 99 % precision).
TARGETS = (1.0, 0.99)


@dataclass(frozen=True)
class OperatingPoint:
    """How many queries were retrieved at the node's operating point, and how many rightly."""

    queries: int
    with_positive: int
    retrieved: int
    correct: int

    @property
    def precision(self) -> float | None:
        """Correct / retrieved (None when nothing is retrieved)."""
        return self.correct / self.retrieved if self.retrieved else None

    @property
    def recall(self) -> float | None:
        """Correct / queries with a positive (None when no query has one)."""
        return self.correct / self.with_positive if self.with_positive else None

    @property
    def fraction(self) -> float:
        """Return retrieved / queries."""
        return self.retrieved / max(self.queries, 1)


@dataclass(frozen=True)
class Sweep:
    """The best recall whose precision reaches ``target``, and the score threshold giving it."""

    target: float
    recall: float
    #: None when no threshold reaches the target.
    threshold: float | None


@dataclass(frozen=True)
class DecisionScore:
    """One decision (accepted, or loop closure) at the operating point and swept."""

    point: OperatingPoint
    sweeps: tuple[Sweep, ...]

    def at(self, target: float) -> Sweep:
        """Return the sweep at ``target`` precision."""
        return next(s for s in self.sweeps if s.target == target)


@dataclass(frozen=True)
class OperatingPrecision:
    """Accepted windows and (with verification on) loop closures, scored."""

    #: Name of the swept acceptance score (e.g. ``ratio``, ``distance``).
    score: str
    accepted: DecisionScore
    #: None when verification is off.
    loop_closures: DecisionScore | None


def operating_point(retrieved: np.ndarray, correct: np.ndarray,
                    has_positive: np.ndarray) -> OperatingPoint:
    """Count the retrieved queries and those of them whose best candidate is correct."""
    retrieved = np.asarray(retrieved, bool)
    return OperatingPoint(int(retrieved.size), int(np.count_nonzero(has_positive)),
                          int(np.count_nonzero(retrieved)),
                          int(np.count_nonzero(retrieved & np.asarray(correct, bool))))


def recall_at_precision(scores: np.ndarray, best_correct: np.ndarray,
                        has_positive: np.ndarray, target: float) -> tuple[float, float | None]:
    """Return ``(recall, threshold)``: the best recall with precision >= ``target``."""
    curve = precision_recall(scores, best_correct, has_positive)
    ok = curve.precision >= target - 1e-12
    if not ok.any():
        return 0.0, None
    best = int(np.flatnonzero(ok)[np.argmax(curve.recall[ok])])
    return float(curve.recall[best]), float(curve.thresholds[best])


def closure_calibration(ratio, best_ok, has_positive) -> tuple[float, Confidence]:
    """
    Return the loop-closure decision's calibration on a pair: fallback threshold, confidence.

    The fallback threshold is the ratio threshold at 100 % precision without verification (0
    when none reaches it); the confidence is fitted on the windows with a ratio (<= 1).
    """
    _, fallback = recall_at_precision(ratio, best_ok, has_positive, 1.0)
    return (0.0 if fallback is None else float(fallback)), fit_confidence(ratio, best_ok)


def _score(score: np.ndarray, retrieved: np.ndarray, correct: np.ndarray,
           has_positive: np.ndarray, targets: tuple[float, ...]) -> DecisionScore:
    sweeps = tuple(Sweep(t, *recall_at_precision(score, correct, has_positive, t))
                   for t in targets)
    return DecisionScore(operating_point(retrieved, correct, has_positive), sweeps)


def operating_precision(score: np.ndarray, accepted: np.ndarray, best_correct: np.ndarray,
                        has_positive: np.ndarray, verified: np.ndarray | None = None,
                        score_name: str = 'score',
                        targets: tuple[float, ...] = TARGETS,
                        alone: np.ndarray | None = None) -> OperatingPrecision:
    """
    Score the node's decision on every query's best candidate.

    Per query (stream order): ``score`` the acceptance score (lower = surer), ``accepted`` the
    decision, ``best_correct`` whether the best candidate is a positive, ``has_positive``
    whether any entry is, ``verified`` whether the best candidate is verified (None:
    verification off, no loop-closure score), ``alone`` whether it closes the loop whatever
    the acceptance (:func:`~vdna_pr_ros.matching.decision.loop_closure`; its score then
    counts as below every threshold).
    """
    score = np.asarray(score, np.float64)
    accepted = np.asarray(accepted, bool)
    best_correct = np.asarray(best_correct, bool)
    plain = _score(score, accepted, best_correct, has_positive, targets)
    if verified is None:
        return OperatingPrecision(score_name, plain, None)
    verified = np.asarray(verified, bool)
    alone = np.zeros(len(score), bool) if alone is None else np.asarray(alone, bool)
    floor = (np.min(score[np.isfinite(score)]) - 1.0) if np.isfinite(score).any() else 0.0
    closures = _score(np.where(alone, floor, np.where(verified, score, np.inf)),
                      loop_closure(accepted, verified, alone),
                      best_correct & (verified | alone), has_positive, targets)
    return OperatingPrecision(score_name, plain, closures)

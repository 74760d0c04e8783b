"""
Recall@N and precision-recall curves of a place-recognition ranking.

Recall@N: a query is a success at N when one of its N best-ranked map entries is a
positive. It is reported over two denominators: all queries (``recall_all_queries``) and
only the queries with at least one positive (``recall_with_positive``, the usual
benchmark figure).

Precision-recall (usual VPR convention): each query keeps only its best match. At a
distance threshold ``t`` a query is *retrieved* when its best distance is ``<= t``; a
retrieved query is a true positive when that best match is a positive, otherwise a false
positive. Precision = TP / retrieved, recall = TP / (queries with at least one positive),
so at the loosest threshold recall equals ``recall_with_positive[1]``. The AUC is the
average precision: ``sum_i (R_i - R_{i-1}) * P_i`` over the thresholds (step-wise, no
interpolation, R_0 = 0), as scikit-learn's ``average_precision_score``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable

import numpy as np

from vdna_pr_ros.errors import ConfigError, DatasetError
from vdna_pr_ros.evaluation.ground_truth import GroundTruth

#: The N of Recall@N reported by default.
RECALL_VALUES = (1, 5, 10, 20)


@dataclass(frozen=True)
class RecallResult:
    """Recall@N over both denominators, with per-query ranks of the first positive."""

    ns: tuple[int, ...]
    #: Fraction of all queries with a positive in their top N.
    recall_all_queries: dict[int, float]
    #: Fraction of the queries that have >= 1 positive with a positive in their top N.
    recall_with_positive: dict[int, float]
    num_queries: int
    num_with_positive: int
    num_without_positive: int
    #: Per query, the 0-based rank of the first positive in the ranking, -1 if none.
    first_correct_rank: np.ndarray

    def to_dict(self) -> dict:
        """Return the JSON-ready summary (N keys become strings)."""
        return {
            'ns': list(self.ns),
            'all_queries': {str(n): float(v) for n, v in self.recall_all_queries.items()},
            'with_positive': {str(n): float(v) for n, v in self.recall_with_positive.items()},
            'num_queries': self.num_queries,
            'num_with_positive': self.num_with_positive,
            'num_without_positive': self.num_without_positive,
        }


@dataclass(frozen=True)
class PrCurve:
    """Precision and recall at each distinct best-match distance threshold (ascending)."""

    thresholds: np.ndarray
    precision: np.ndarray
    recall: np.ndarray
    #: Average precision (step-wise area under the PR curve, see the module docstring).
    auc: float
    #: Highest recall reached at precision 1 (0 when the nearest match is already wrong).
    recall_at_full_precision: float
    num_with_positive: int

    def to_dict(self, include_curve: bool = True) -> dict:
        """Return the JSON-ready summary, optionally with the curve points."""
        out = {'auc': float(self.auc), 'auc_kind': 'average_precision',
               'recall_at_100_precision': float(self.recall_at_full_precision),
               'num_with_positive': self.num_with_positive}
        if include_curve:
            out.update(thresholds=self.thresholds.tolist(), precision=self.precision.tolist(),
                       recall=self.recall.tolist())
        return out


def _check_ns(ns: Iterable[int]) -> tuple[int, ...]:
    """Return the sorted unique N values or raise :class:`ConfigError`."""
    values = tuple(sorted({int(n) for n in ns}))
    if not values or values[0] < 1:
        raise ConfigError(f'Recall@N values {tuple(ns)!r} must be integers >= 1')
    return values


def is_correct(ranked_indices: np.ndarray, gt: GroundTruth) -> np.ndarray:
    """Return a (queries, k) bool array: whether each ranked map index is a positive."""
    ranked = np.asarray(ranked_indices)
    if ranked.ndim != 2 or not np.issubdtype(ranked.dtype, np.integer):
        raise DatasetError(f'ranked indices must be a 2-D integer array (queries, k), got '
                           f'shape {ranked.shape!r} dtype {str(ranked.dtype)!r}')
    if ranked.shape[0] != gt.num_queries:
        raise DatasetError(f'{ranked.shape[0]} ranked queries but the ground truth '
                           f'({gt.source}) has {gt.num_queries} query rows')
    rows = np.arange(ranked.shape[0], dtype=np.int64)[:, None]
    return gt.contains(rows, ranked)


def recall_at_n(ranked_indices: np.ndarray, gt: GroundTruth,
                ns: Iterable[int] = RECALL_VALUES) -> RecallResult:
    """
    Compute Recall@N for each N from a (queries, k) ranking, best match first.

    Negative indices (padding of a search that found fewer than k entries) never count.
    ``k`` must be at least ``min(max(ns), map size)``.
    """
    ns = _check_ns(ns)
    correct = is_correct(ranked_indices, gt)
    k = correct.shape[1]
    needed = min(ns[-1], gt.num_map)
    if k < needed:
        raise ConfigError(f'the ranking keeps k={k} matches per query but Recall@{ns[-1]} '
                          f'needs {needed}; search with top_k >= {needed}')
    if gt.num_with_positive == 0:
        raise DatasetError(f'no query has a positive in the ground truth ({gt.source}); '
                           'recall is undefined')
    hit_any = correct.any(axis=1)
    first = np.where(hit_any, np.argmax(correct, axis=1), -1)
    n_q, n_pos = gt.num_queries, gt.num_with_positive
    hits = {n: int(np.count_nonzero(hit_any & (first < n))) for n in ns}
    return RecallResult(
        ns=ns,
        recall_all_queries={n: hits[n] / n_q for n in ns},
        recall_with_positive={n: hits[n] / n_pos for n in ns},
        num_queries=n_q, num_with_positive=n_pos, num_without_positive=n_q - n_pos,
        first_correct_rank=first.astype(np.int64))


def precision_recall(best_distances: np.ndarray, best_is_correct: np.ndarray,
                     has_positive: np.ndarray) -> PrCurve:
    """Sweep a threshold over the best-match distances; see the module docstring."""
    d = np.asarray(best_distances, dtype=np.float64).reshape(-1)
    ok = np.asarray(best_is_correct, dtype=bool).reshape(-1)
    pos = np.asarray(has_positive, dtype=bool).reshape(-1)
    if not d.size == ok.size == pos.size:
        raise DatasetError(f'precision_recall: {d.size} distances, {ok.size} correctness '
                           f'flags and {pos.size} has_positive flags; need one per query')
    if d.size == 0:
        raise DatasetError('precision_recall: no queries')
    if np.any(np.isnan(d)):
        first_nan = int(np.flatnonzero(np.isnan(d))[0])
        raise DatasetError(f'best distances hold NaN (first at query {first_nan})')
    if np.any(ok & ~pos):
        raise DatasetError('a best match is marked correct for a query without any positive '
                           f'(query {int(np.flatnonzero(ok & ~pos)[0])}); the flags disagree')
    n_pos = int(np.count_nonzero(pos))
    if n_pos == 0:
        raise DatasetError('precision_recall: no query has a positive; recall is undefined')
    order = np.argsort(d, kind='stable')
    ds, tp = d[order], np.cumsum(ok[order])
    # The last index of each group of equal distances: a threshold retrieves ties together.
    last = np.flatnonzero(np.r_[ds[1:] != ds[:-1], True])
    precision = tp[last] / (last + 1.0)
    recall = tp[last] / n_pos
    auc = float(np.sum(np.diff(np.r_[0.0, recall]) * precision))
    full = recall[precision >= 1.0]
    return PrCurve(thresholds=ds[last], precision=precision, recall=recall, auc=auc,
                   recall_at_full_precision=float(full.max()) if full.size else 0.0,
                   num_with_positive=n_pos)


def evaluate_ranking(ranked_indices: np.ndarray, ranked_distances: np.ndarray,
                     gt: GroundTruth, ns: Iterable[int] = RECALL_VALUES
                     ) -> tuple[RecallResult, PrCurve]:
    """Compute Recall@N and the PR curve of a ranking whose first column is the best."""
    recall = recall_at_n(ranked_indices, gt, ns)
    dist = np.asarray(ranked_distances, dtype=np.float64)
    if dist.shape != np.shape(ranked_indices):
        raise DatasetError(f'ranked distances have shape {dist.shape!r} but the ranked '
                           f'indices {np.shape(ranked_indices)!r}')
    best_ok = recall.first_correct_rank == 0
    return recall, precision_recall(dist[:, 0], best_ok, gt.has_positive)

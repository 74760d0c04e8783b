"""
Positives and negatives between windows of different traverses.

A window's positives are the windows of *other* traverses within ``pos`` (frames or metres) of
its place; its negatives are the windows of other traverses farther than ``neg``; windows in
between are neither. Queries without any positive are reported and excluded.
"""

from __future__ import annotations

from dataclasses import dataclass
import logging

import numpy as np

from vdna_pr_ros.errors import DatasetError
from vdna_pr_ros.evaluation.ground_truth import (
    GroundTruth, gt_from_frame_tolerance, gt_from_positions)
from vdna_pr_ros.training.windows import WindowSet

LOG = logging.getLogger(__name__)


@dataclass
class TripletLabels:
    """Who is a positive / not a negative of whom, over the global window ids."""

    positives: GroundTruth      # query window -> windows within pos
    non_negatives: GroundTruth  # query window -> windows within neg (never negatives)
    traverse: np.ndarray        # (W,) traverse of each window
    queries: np.ndarray         # window ids with >= 1 positive
    excluded: np.ndarray        # window ids without a positive (reported, not used)
    pos: float
    neg: float
    unit: str

    def negative_mask(self, queries: np.ndarray, candidates: np.ndarray) -> np.ndarray:
        """(len(queries), len(candidates)) bool: whether each candidate is a valid negative."""
        q = np.asarray(queries)[:, None]
        c = np.asarray(candidates)[None, :]
        same = self.traverse[q] == self.traverse[c]
        return ~same & ~self.non_negatives.contains(q, c)

    def summary(self) -> str:
        """One line for logs and checkpoints."""
        return (f'{self.queries.size} queries with a positive (within {self.pos:g} '
                f'{self.unit}), {self.excluded.size} without one excluded; negatives beyond '
                f'{self.neg:g} {self.unit}')


def _cross_traverse(windows: WindowSet, radius: float) -> GroundTruth:
    rows, cols = [], []
    for t in np.unique(windows.traverse):
        q = np.flatnonzero(windows.traverse == t)
        m = np.flatnonzero(windows.traverse != t)
        if windows.metric:
            gt = gt_from_positions(windows.place[q], windows.place[m], float(radius))
        else:
            gt = gt_from_frame_tolerance(windows.place[q].astype(np.int64),
                                         windows.place[m].astype(np.int64), int(radius))
        r, c = gt.pairs()
        rows.append(q[r])
        cols.append(m[c])
    n = len(windows)
    return GroundTruth.from_pairs(np.concatenate(rows), np.concatenate(cols), n, n,
                                  f'cross-traverse within {radius:g}')


def make_labels(windows: WindowSet, pos: float, neg: float) -> TripletLabels:
    """Label every window against the other traverses; fail when no triplet can be formed."""
    unit = 'm' if windows.metric else 'frames'
    if not 0 <= pos <= neg:
        raise DatasetError(f'positives within {pos!r} {unit} and negatives beyond {neg!r} '
                           f'{unit}: expected 0 <= pos <= neg')
    if len(windows) == 0:
        raise DatasetError('the training set has no windows')
    try:
        positives = _cross_traverse(windows, pos)
        non_negatives = _cross_traverse(windows, neg)
    except DatasetError as err:
        # a ground truth without any positive is raised by the evaluation builders
        raise DatasetError(f'no window has a positive within {pos:g} {unit} in another '
                           f'traverse ({err}); are the traverses of the same route?') from err
    has = positives.has_positive
    labels = TripletLabels(positives, non_negatives, windows.traverse, np.flatnonzero(has),
                           np.flatnonzero(~has), float(pos), float(neg), unit)
    if labels.excluded.size:
        LOG.warning('%d of %d windows have no positive and are excluded as queries',
                    labels.excluded.size, len(windows))
    if labels.queries.size == 0:
        raise DatasetError(f'no window has a positive within {pos:g} {unit}; check the '
                           'ground truth')
    n_neg = len(windows) - non_negatives.counts - np.bincount(
        windows.traverse, minlength=windows.traverse.max() + 1)[windows.traverse]
    if not (n_neg[labels.queries] > 0).any():
        raise DatasetError(f'the training set covers a single place: no window is farther than '
                           f'{neg:g} {unit} from any query; add more of the route')
    return labels

"""
PNG plots of evaluation results: Recall@N curves, PR curves, match thumbnail strips.

Figures are drawn on matplotlib's Agg canvas directly (no pyplot state, no display), and
written atomically.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Mapping, Sequence, Union

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
import matplotlib.image
import numpy as np

from vdna_pr_ros.artefacts import atomic_path
from vdna_pr_ros.errors import DatasetError, DecodeError
from vdna_pr_ros.evaluation.ground_truth import GroundTruth
from vdna_pr_ros.evaluation.recall import PrCurve, recall_at_n, RecallResult

#: Thumbnails: a callable index -> HxWx3 RGB array, or a sequence of arrays or image paths.
Thumbnails = Union[Callable[[int], np.ndarray], Sequence[Union[np.ndarray, str, Path]]]


def _save(fig: Figure, path: str | Path) -> Path:
    """Render ``fig`` to a PNG at ``path`` atomically."""
    path = Path(path)
    FigureCanvasAgg(fig)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format='png', dpi=100)
    return path


def _recall_points(curve: RecallResult | dict, denominator: str) -> tuple[list, list]:
    """Return (N values, recall values) from a RecallResult or a results/recall dict."""
    if isinstance(curve, RecallResult):
        values = (curve.recall_with_positive if denominator == 'with_positive'
                  else curve.recall_all_queries)
        return list(curve.ns), [values[n] for n in curve.ns]
    rec = curve.get('recall', curve)
    return [int(n) for n in rec['ns']], [rec[denominator][str(n)] for n in rec['ns']]


def plot_recall_curves(path: str | Path, curves: Mapping[str, RecallResult | dict],
                       title: str = 'Recall@N', denominator: str = 'with_positive') -> Path:
    """Plot Recall@N of several methods on one axis (``curves``: label -> result)."""
    if denominator not in ('with_positive', 'all_queries'):
        raise DatasetError(f"denominator {denominator!r}: use 'with_positive' or "
                           "'all_queries'")
    if not curves:
        raise DatasetError('plot_recall_curves: no curves to plot')
    fig = Figure(figsize=(6, 4.2))
    ax = fig.add_subplot()
    ns_all: set[int] = set()
    for label, curve in curves.items():
        ns, values = _recall_points(curve, denominator)
        ns_all.update(ns)
        ax.plot(ns, [100 * v for v in values], marker='o', label=label)
    ax.set_xscale('log')
    ax.set_xticks(sorted(ns_all), [str(n) for n in sorted(ns_all)])
    ax.minorticks_off()
    ax.set_ylim(0, 100)
    ax.set_xlabel('N (top-N retrieved map entries)')
    who = 'queries with >= 1 positive' if denominator == 'with_positive' else 'all queries'
    ax.set_ylabel(f'Recall@N (% of {who})')
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(loc='lower right', fontsize='small')
    fig.tight_layout()
    return _save(fig, path)


def plot_pr_curves(path: str | Path, curves: Mapping[str, PrCurve | dict],
                   title: str = 'Precision-recall') -> Path:
    """Plot the precision-recall curves of several methods (label -> PrCurve or pr dict)."""
    if not curves:
        raise DatasetError('plot_pr_curves: no curves to plot')
    fig = Figure(figsize=(6, 4.2))
    ax = fig.add_subplot()
    for label, curve in curves.items():
        if isinstance(curve, PrCurve):
            rec, prec, auc = curve.recall, curve.precision, curve.auc
        else:
            pr = curve.get('pr', curve)
            rec, prec, auc = pr['recall'], pr['precision'], pr['auc']
        ax.step(rec, prec, where='post', label=f'{label} (AP {auc:.3f})')
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.set_xlabel('recall (of queries with >= 1 positive)')
    ax.set_ylabel('precision')
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(loc='lower left', fontsize='small')
    fig.tight_layout()
    return _save(fig, path)


def _thumb(source: Thumbnails, index: int, what: str) -> np.ndarray:
    """Return thumbnail ``index`` of ``source`` as an image array."""
    try:
        item = source(index) if callable(source) else source[index]
        if isinstance(item, (str, Path)):
            item = matplotlib.image.imread(item)
    except (OSError, ValueError, IndexError) as err:
        raise DecodeError(f'cannot load the {what} thumbnail {index} ({err})') from err
    arr = np.asarray(item)
    if arr.ndim not in (2, 3):
        raise DecodeError(f'{what} thumbnail {index} has shape {arr.shape!r}, expected HxWx3')
    return arr


def _pick(candidates: np.ndarray, count: int) -> np.ndarray:
    """Pick ``count`` evenly spaced entries of ``candidates``."""
    if count <= 0 or candidates.size == 0:
        return candidates[:0]
    if candidates.size <= count:
        return candidates
    return candidates[np.linspace(0, candidates.size - 1, count).round().astype(int)]


def _shown_positive(ranking: np.ndarray, positives: np.ndarray, first: int) -> int:
    """Pick the positive to show: the first ranked one, else another than the best match."""
    if first > 0:
        return int(ranking[first])
    others = positives[positives != ranking[0]]
    pool = others if others.size else positives
    return int(pool[pool.size // 2])


def plot_match_strip(path: str | Path, ranked_indices: np.ndarray, gt: GroundTruth,
                     query_thumbs: Thumbnails, map_thumbs: Thumbnails,
                     num_success: int = 3, num_failure: int = 3,
                     title: str = '') -> Path:
    """
    Draw rows of query | best match | a true positive for some successes and failures.

    Rows are picked evenly along the query order. The true positive shown is, for a
    failure, the best-ranked positive in the top k (else the middle positive); for a
    success, another positive than the best match when there is one.
    """
    ranked = np.asarray(ranked_indices)
    if ranked.ndim != 2 or ranked.shape[1] == 0:
        raise DatasetError(f'plot_match_strip: ranked indices of shape {ranked.shape!r}, '
                           'expected (queries, k >= 1)')
    first = recall_at_n(ranked, gt, ns=(1,)).first_correct_rank
    success = _pick(np.flatnonzero(first == 0), num_success)
    failure = _pick(np.flatnonzero(gt.has_positive & (first != 0)), num_failure)
    chosen = [(int(q), True) for q in success] + [(int(q), False) for q in failure]
    if not chosen:
        raise DatasetError('plot_match_strip: no success or failure to show')
    fig = Figure(figsize=(8.4, 2.0 * len(chosen) + 0.4))
    axes = fig.subplots(len(chosen), 3, squeeze=False)
    for row, (q, ok) in zip(axes, chosen):
        best = int(ranked[q, 0])
        pos = _shown_positive(ranked[q], gt[q], int(first[q]))
        at = np.flatnonzero(ranked[q] == pos)
        where = f'rank {int(at[0]) + 1}' if at.size else 'not in top k'
        panels = [(_thumb(query_thumbs, q, 'query'), f'query {q}', 'black'),
                  (_thumb(map_thumbs, best, 'map'), f'best: map {best} '
                   f'({"correct" if ok else "wrong"})', 'green' if ok else 'red'),
                  (_thumb(map_thumbs, pos, 'map'), f'positive: map {pos} ({where})',
                   'black')]
        for ax, (img, label, colour) in zip(row, panels):
            ax.imshow(img)
            ax.set_title(label, fontsize=9, color=colour)
            ax.set_xticks([])
            ax.set_yticks([])
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)

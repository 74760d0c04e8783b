"""
The one evaluation path: map and query windows -> ranking -> ground truth -> Recall@N, PR.

``vdna-pr-eval``, the benchmark and the tests all score through :func:`evaluate_method`
(``vdna-pr-eval --map`` scores a map file with its pieces); the results follow the one schema of
:mod:`vdna_pr_ros.evaluation.report` with :data:`~vdna_pr_ros.evaluation.RECALL_VALUES`.
A traverse arrives either as streamed :class:`~vdna_pr_ros.features.windows.TraverseWindows`
(descriptor methods) or as cached per-frame
:class:`~vdna_pr_ros.features.frames.TraverseFeatures` (matchers such as exact EMD and
SeqSLAM, which rank whole traverses). :func:`rank_windows` is the single place where the map
and the query descriptors meet, in stream order, before the exact search of
:mod:`vdna_pr_ros.maps.search`.

Query window ``i`` holds query frames ``i .. i + Lq - 1`` and map window ``j`` map frames
``j .. j + Lm - 1``; a map window is a positive of a query window when any of its frames is a
frame-level positive of any frame of the query window (``window_rule`` 'any', as SeqVLAD), or,
with ``window_rule`` 'last', when their newest frames are. Map and query lengths can differ.
"""

from __future__ import annotations

from dataclasses import dataclass
import logging
from pathlib import Path
import time
from typing import Union

import numpy as np

from vdna_pr_ros.config import Config, MatchingConfig
from vdna_pr_ros.errors import ConfigError, DatasetError
from vdna_pr_ros.evaluation import (consecutive_windows, evaluate_ranking, GroundTruth,
                                    gt_from_csv,
                                    gt_from_frame_tolerance, gt_from_positions,
                                    gt_from_vprbench_npy, make_results, plot_match_strip,
                                    plot_pr_curves, plot_recall_curves, RECALL_VALUES,
                                    window_ground_truth)
from vdna_pr_ros.features.frames import TraverseFeatures
from vdna_pr_ros.features.windows import TraverseWindows, window_frame_ids
from vdna_pr_ros.maps.search import exact_knn
from vdna_pr_ros.methods import Method

logger = logging.getLogger(__name__)
#: One traverse as the evaluation sees it.
Side = Union[TraverseWindows, TraverseFeatures]


@dataclass
class GroundTruthSpec:
    """One way of saying which map frames show the place of a query frame."""

    tolerance_frames: int | None = None
    radius_m: float | None = None
    npy: str | None = None
    csv: str | None = None
    #: How frame-level ground truth applies to windows (ground_truth.WINDOW_RULES).
    window_rule: str = 'any'

    def describe(self) -> str:
        """Human-readable GT definition recorded in results."""
        if self.npy:
            frames = f'VPR-Bench npy {self.npy}'
        elif self.csv:
            frames = f'CSV pairs {self.csv}'
        elif self.radius_m is not None:
            frames = f'positions within {self.radius_m} m'
        else:
            frames = f'frame tolerance +-{self.tolerance_frames}'
        return f'{frames}, {self.window_rule} frame of the windows'

    def window_gt(self, map_side: Side, query_side: Side, map_windows: np.ndarray,
                  query_windows: np.ndarray) -> GroundTruth:
        """Ground truth between windows given as (W, L) frame positions (or (W,) last frames)."""
        return window_ground_truth(self.frame_gt(map_side, query_side),
                                   _as_windows(query_windows), _as_windows(map_windows),
                                   self.window_rule)

    def frame_gt(self, map_side: Side, query_side: Side) -> GroundTruth:
        """Frame-level ground truth between the two traverses."""
        if self.radius_m is not None:
            if map_side.poses is None or query_side.poses is None:
                raise DatasetError('--radius-m needs poses for both traverses (pose topics in '
                                   'the bags, or --map-poses/--query-poses CSV files)')
            return gt_from_positions(query_side.poses[:, :2], map_side.poses[:, :2],
                                     self.radius_m, report=False)
        return self.frame_gt_counts(len(map_side), len(query_side))

    def frame_gt_counts(self, nm: int, nq: int) -> GroundTruth:
        """Frame-level ground truth that needs only the frame counts (not poses)."""
        if self.radius_m is not None:
            raise ConfigError('--radius-m is not supported with a saved --map yet; evaluate '
                              "with --map-source so that both traverses' poses are read")
        if self.npy:
            return gt_from_vprbench_npy(self.npy, num_queries=nq, num_map=nm, report=False)
        if self.csv:
            return gt_from_csv(self.csv, num_queries=nq, num_map=nm, report=False)
        if self.tolerance_frames is None:
            raise ConfigError('no ground truth given: pass --tolerance-frames, --radius-m, '
                              '--gt-npy or --gt-csv')
        return gt_from_frame_tolerance(np.arange(nq), np.arange(nm), self.tolerance_frames,
                                       report=False)


def window_gt(frame_gt: GroundTruth, n_map: int, n_query: int, map_len: int,
              query_len: int, rule: str = 'any') -> GroundTruth:
    """Window-level GT of sliding windows (any frame pair by default; see ground_truth)."""
    return window_ground_truth(frame_gt, consecutive_windows(n_query, query_len),
                               consecutive_windows(n_map, map_len), rule)


def _as_windows(windows: np.ndarray) -> np.ndarray:
    windows = np.asarray(windows, np.int64)
    return windows[:, None] if windows.ndim == 1 else windows


def window_ids(side: Side, seq_len: int) -> np.ndarray:
    """Last frame of each window of a traverse, in window order."""
    if isinstance(side, TraverseWindows):
        return side.window_ids
    return window_frame_ids(len(side), seq_len)


def window_frames(side: Side, seq_len: int) -> np.ndarray:
    """(windows, L) frame positions of each window of a traverse, oldest first."""
    if isinstance(side, TraverseWindows):
        return side.window_frames
    return consecutive_windows(len(side), seq_len)


def rank_windows(method: Method, map_side: Side, query_side: Side, map_len: int,
                 query_len: int, k: int, matching: MatchingConfig | None = None,
                 overwrite_map: bool = False):
    """
    Return (distances, indices, matching outcome) of the k best map windows of every query.

    Descriptor methods meet here, both sides' windows in stream order; with ``matching`` the
    queries go through normalisation, sequence matching and acceptance (the node's stages),
    and the outcome feeds the precision block. Matchers rank whole traverses themselves.
    ``overwrite_map`` lets the matching normalise the map's descriptors in place.
    """
    if isinstance(map_side, TraverseWindows):
        db, queries = map_side.descriptors, query_side.descriptors
        if matching is not None:
            from vdna_pr_ros.evaluation.matched import matched_ranking
            return matched_ranking(db, queries, matching, k, overwrite_map=overwrite_map)
        return (*exact_knn(db, queries, k), None)
    return (*method.rank(map_side, query_side, map_len, query_len, k), None)


def score_ranking(method_name: str, ranked: np.ndarray, distances: np.ndarray,
                  gt: GroundTruth, num_map: int, **fields) -> dict:
    """Recall@N (N in RECALL_VALUES up to the ranking's depth) and PR, as results."""
    ns = [n for n in RECALL_VALUES if n <= min(num_map, max(ranked.shape[1], 1))]
    recall, pr = evaluate_ranking(ranked, distances, gt, ns)
    return make_results(method=method_name, recall=recall, pr=pr, ranked_indices=ranked,
                        ranked_distances=distances, num_map=num_map, **fields)


def evaluate_method(method: Method, map_side: Side, query_side: Side,
                    gt_spec: GroundTruthSpec, map_len: int, query_len: int,
                    dataset: str = '', descriptor: dict | None = None,
                    extra: dict | None = None, k: int = max(RECALL_VALUES),
                    matching: MatchingConfig | None = None,
                    overwrite_map: bool = False) -> tuple[dict, GroundTruth]:
    """
    Rank the ``k`` best and score; return the results (evaluation.report) and window GT.

    With ``matching`` (and a method with descriptors) the queries go through normalisation,
    sequence matching and acceptance in stream order, and the results gain ``precision``.
    ``overwrite_map``: the map side's descriptors are not used afterwards (normalised in place,
    so the traverse is held once).
    """
    from vdna_pr_ros.evaluation.matched import describe_matching, precision_block
    map_ids = window_ids(map_side, map_len)
    t0 = time.perf_counter()
    distances, ranked, found = rank_windows(method, map_side, query_side, map_len, query_len,
                                            min(k, len(map_ids)), matching, overwrite_map)
    elapsed = time.perf_counter() - t0
    if found is not None:
        descriptor = {**(descriptor or {}), 'matching': describe_matching(matching)}
    gt = gt_spec.window_gt(map_side, query_side, window_frames(map_side, map_len),
                           window_frames(query_side, query_len))
    results = score_ranking(
        method.name, ranked, distances, gt, len(map_ids), dataset=dataset,
        map_source=map_side.meta.get('source', ''),
        query_source=query_side.meta.get('source', ''), ground_truth=gt_spec.describe(),
        descriptor={**method.describe(), 'map_seq_len': map_len, 'query_seq_len': query_len,
                    **(descriptor or {})},
        timing={'rank_s': elapsed, 'per_query_ms': 1000 * elapsed / max(len(ranked), 1)},
        extra=extra,
        precision=None if found is None else precision_block(found, gt, matching.agree_k))
    return results, gt


def write_plots(results: dict, gt: GroundTruth, map_side: Side, query_side: Side,
                out_dir: str | Path) -> list[Path]:
    """Recall@N curve, PR curve and a strip of successes/failures as PNGs (needs thumbs)."""
    out_dir = Path(out_dir)
    label = results['method']
    desc = results['descriptor']
    ranked = np.asarray(results['per_query']['top_k_indices'])
    q_ids = window_ids(query_side, desc['query_seq_len'])
    m_ids = window_ids(map_side, desc['map_seq_len'])
    paths = [plot_recall_curves(out_dir / 'recall_at_n.png', {label: results},
                                f'Recall@N ({results["dataset"]})'),
             plot_pr_curves(out_dir / 'pr_curve.png', {label: results['pr']},
                            f'Precision-recall ({results["dataset"]})')]
    if query_side.thumbs is not None and map_side.thumbs is not None:
        paths.append(plot_match_strip(out_dir / 'matches.png', ranked, gt,
                                      lambda i: query_side.thumbs[q_ids[i]],
                                      lambda j: map_side.thumbs[m_ids[j]],
                                      title=f'{label}: successes (top) and failures'))
    return paths


def check_descriptor_config(cfg: Config) -> None:
    """Reject sequence lengths below 1 before any work is done."""
    if cfg.vdna.seq_len < 1:
        raise ConfigError(f'vdna.seq_len must be >= 1, got {cfg.vdna.seq_len}')

"""
Scores with and without geometric verification, from one ranking, by the node's rule.

The node's decision is on its best candidate (rank 1 after sequence matching): a loop closure
is trusted when that candidate is accepted and, with verification on, verified, or, when
verification cannot run on it (not verifiable, not available), its ratio is within the
stricter fallback threshold (:mod:`vdna_pr_ros.matching.decision`). Without verification a
query is retrieved when accepted; with verification when it closes a loop so, both scored by
:func:`vdna_pr_ros.evaluation.operating.operating_precision`. Recall at 100 % precision sweeps
the acceptance score (results' ``precision`` block; without one, the best distance, and
acceptance is ``distance <= accept_distance`` when that is set): with verification, queries
that cannot close a loop get an infinite score and count as wrong, so they are never
retrieved below the loosest threshold and never at 100 % precision. Recall's denominator is
always the queries with a positive.
"""

from __future__ import annotations

from typing import Callable, Iterable

import numpy as np
from tqdm import tqdm

from vdna_pr_ros.evaluation.ground_truth import GroundTruth
from vdna_pr_ros.evaluation.operating import DecisionScore, operating_precision
from vdna_pr_ros.matching.decision import (accept_best, ClosureCalibration, DENSE,
                                           verification_closes)
from vdna_pr_ros.verification import (
    claim_order, FeatureExtractor, Intrinsics, map_claim_frames, MapPairs, query_claim_frames,
    QueryFrames, status_counts, Verifier)
from vdna_pr_ros.verification.dense_describer import DenseDescriber
from vdna_pr_ros.verification.offline import frames_features


#: ``pairs_of(entry, n, speed, depth)``: a candidate's claimed map frames (verification.window).
ClaimedPairs = Callable[[int, int, float, int], MapPairs]


def verify_ranking(verifier: Verifier, ranked: np.ndarray,
                   query_of: Callable[[int], QueryFrames], pairs_of: ClaimedPairs,
                   k_query: Intrinsics | None = None, k_map: Intrinsics | None = None,
                   progress: bool = True, speeds: np.ndarray | None = None,
                   depth: np.ndarray | None = None, seq_len: int = 1) -> dict:
    """
    Verify every query's first ``top_k`` candidates (no time budget: repeatable).

    ``speeds`` (Q, k) and ``depth`` (Q,) are the sequence matching's paths (default: speed 1,
    depth 1, the window's own pairs); queries are verified in stream order, as the node does,
    each candidate's pairs in the node's order (``verify.centre_first``; ``seq_len``: the
    query windows' length).
    """
    top = min(verifier.cfg.top_k, ranked.shape[1])
    speeds = np.ones(ranked.shape) if speeds is None else np.asarray(speeds, np.float64)
    depth = np.ones(len(ranked), np.int64) if depth is None else np.asarray(depth, np.int64)
    inliers = np.zeros((len(ranked), top), np.int64)
    matches = np.zeros((len(ranked), top), np.int64)
    verified = np.zeros((len(ranked), top), bool)
    offsets = np.full((len(ranked), top), -1, np.int64)
    rank_status = np.full((len(ranked), top), 'off', dtype=object)
    rank_verifier = np.full((len(ranked), top), '', dtype=object)
    times = np.zeros(len(ranked))
    counts: dict[str, int] = {}
    for q in tqdm(range(len(ranked)), desc='verifying', disable=not progress, leave=False):
        speed_of = dict(zip(ranked[q, :top].tolist(), speeds[q, :top].tolist()))

        def claimed(entry: int, n: int, q: int = q, speed_of: dict = speed_of) -> MapPairs:
            return pairs_of(entry, n, speed_of.get(entry, 1.0), int(depth[q]))

        def order(rank: int, n: int, q: int = q) -> list[int]:
            return claim_order(n, seq_len, float(speeds[q, rank]))
        results = verifier.verify(query_of(q), ranked[q, :top], claimed, k_query, k_map,
                                  budget_ms=0,
                                  order_of=order if verifier.cfg.centre_first else None)
        inliers[q] = [r.inliers for r in results]
        matches[q] = [r.matches for r in results]
        verified[q] = [r.verified for r in results]
        offsets[q] = [r.frame_offset if r.verified else -1 for r in results]
        rank_status[q, :len(results)] = [r.status for r in results]
        rank_verifier[q, :len(results)] = [r.verifier for r in results]
        times[q] = sum(r.time_ms for r in results)
        for status, n in status_counts(results).items():
            counts[status] = counts.get(status, 0) + n
    return {'inliers': inliers, 'matches': matches, 'verified': verified, 'frame_offset': offsets,
            'status': rank_status, 'verifier': rank_verifier, 'time_ms': times,
            'statuses': counts}


def sequence_paths(results: dict) -> tuple[np.ndarray, np.ndarray]:
    """
    Return the results' per-candidate path speeds (Q, k) and depths (Q,).

    Results without a matching stage have none: speed 1 and depth 1 (the window's own pairs).
    """
    per = (results.get('precision') or {}).get('per_query') or {}
    if 'speeds' in per and 'depth' in per:
        return np.asarray(per['speeds'], np.float64), np.asarray(per['depth'], np.int64)
    shape = np.shape(results['per_query']['top_k_indices'])
    return np.ones(shape), np.ones(shape[0], np.int64)


def _acceptance(distances: np.ndarray, precision: dict | None,
                accept_distance: float) -> tuple[np.ndarray, np.ndarray, str]:
    """Per query: acceptance score (lower = surer), accepted flag, the score's name."""
    if precision is not None and 'per_query' in precision:
        # the matching stage decided (its results carry sequence scores, not the
        # single-window distances the node's gate reads: the gate is not applied offline)
        per = precision['per_query']
        return (np.asarray(per['score'], np.float64), np.asarray(per['accepted'], bool),
                str(precision.get('score', 'score')))
    best = distances[:, 0]
    return best, accept_best(best, accept_distance), 'distance'


def _face(scored: DecisionScore, **settings) -> dict:
    """One way's ``operating_point`` and ``recall_at_100_precision`` (results JSON)."""
    point = scored.point
    precision, recall = point.precision, point.recall
    return {'operating_point': {**settings, 'precision': 1.0 if precision is None else precision,
                                'recall': 0.0 if recall is None else recall,
                                'retrieved': point.retrieved, 'true_positives': point.correct},
            'recall_at_100_precision': scored.at(1.0).recall}


def closable(verification: dict, ratio: np.ndarray,
             calibration: ClosureCalibration | None) -> tuple[np.ndarray, np.ndarray]:
    """
    Per query: whether its rank 1's verification lets it close a loop, and whether by fallback.

    Verified closes; not verifiable / not available closes when the ratio is within the
    calibration's fallback threshold (:func:`vdna_pr_ros.matching.decision.decide`; None:
    the defaults, those of a map with no calibration of its own).
    """
    calibration = calibration or ClosureCalibration.of_map(None)
    status = np.asarray(verification['status'])[:, 0]
    verifier = np.asarray(verification.get('verifier', np.full((len(status), 1), '')))[:, 0]
    return verification_closes(status, ratio, calibration.fallback_ratio, verifier)


def verified_scores(ranked: np.ndarray, distances: np.ndarray, gt: GroundTruth,
                    verification: dict, accept_distance: float, min_inliers: int,
                    precision: dict | None = None,
                    calibration: ClosureCalibration | None = None,
                    verified_alone: bool = False) -> dict:
    """
    Precision/recall at the operating point and recall at 100 % precision, both ways.

    ``verified_alone``: ``verify.close_unaccepted`` (a verified rank 1 closes whatever the
    acceptance; offline the distance gate is not applied, as for the acceptance).
    """
    rows = np.arange(len(ranked))
    score, accepted, score_name = _acceptance(distances, precision, accept_distance)
    first_verified = verification['verified'][:, 0]
    ratio = score if score_name == 'ratio' else np.ones(len(score))
    closes, by_fallback = closable(verification, ratio, calibration)
    correct = gt.contains(rows, ranked[:, 0])
    rank1_verifier = np.asarray(verification.get('verifier', np.full(ranked.shape, '')))[:, 0]
    # local features close unaccepted windows; the dense stage only corroborates the fallback
    alone = (first_verified & ~accepted & (rank1_verifier != DENSE)) if verified_alone \
        else None
    scored = operating_precision(score, accepted, correct,
                                 gt.has_positive, closes, score_name, (1.0, 0.99), alone)
    offsets = verification['frame_offset'][:, 0]
    times = verification['time_ms']
    gate = {'accept_distance': float(accept_distance)}
    return {
        'rule': 'rank 1 accepted (and verified)', 'score': score_name,
        'without_verification': _face(scored.accepted, **gate),
        'with_verification': _face(scored.loop_closures, min_inliers=int(min_inliers), **gate),
        'loop_closure_recall_at_99_precision': scored.loop_closures.at(0.99).recall,
        'fallback_ratio': (calibration or ClosureCalibration.of_map(None)).fallback_ratio,
        'closures_by_fallback': int(np.count_nonzero(by_fallback & accepted)),
        'closures_unaccepted': int(np.count_nonzero(alone)) if alone is not None else 0,
        'queries': len(ranked), 'queries_with_positive': scored.accepted.point.with_positive,
        'verified_queries': int(np.count_nonzero(first_verified)),
        'verified_in_top_k': int(np.count_nonzero(verification['verified'].any(axis=1))),
        'verified_by_frame_offset': {str(k): int(np.count_nonzero(offsets == k))
                                     for k in range(int(offsets.max()) + 1)},
        'statuses': dict(verification['statuses']),
        'verify_ms_per_query': {'mean': float(times.mean()), 'p50': float(np.median(times)),
                                'p95': float(np.percentile(times, 95))},
        # per query, the evidence of its rank 1 (why a window did or did not close)
        'rank1_status': [str(s) for s in np.asarray(verification['status'])[:, 0]],
        'rank1_verifier': [str(s) for s in rank1_verifier],
        'rank1_inliers': verification['inliers'][:, 0].tolist(),
        'rank1_matches': verification['matches'][:, 0].tolist(),
        'rank1_correct': np.asarray(correct, bool).tolist(),
        'accepted': np.asarray(accepted, bool).tolist(),
        'acceptance_score': np.asarray(score, np.float64).tolist(),
        'rank1_frame_offset': offsets.tolist(),
    }


def format_verified(scores: dict) -> str:
    """Two lines: without and with verification."""
    lines = []
    for key, label in (('without_verification', 'without verification'),
                       ('with_verification', 'with verification   ')):
        part = scores[key]
        op = part['operating_point']
        lines.append(f'{label}: R@100%P {100 * part["recall_at_100_precision"]:5.1f}  '
                     f'operating point P {100 * op["precision"]:5.1f} R {100 * op["recall"]:5.1f}'
                     f' ({op["retrieved"]} retrieved)')
    lines.append(f'loop closures (the decision: verified, or not verifiable / dense-verified '
                 f'and ratio <= {scores["fallback_ratio"]:.3f}): R@99%P '
                 f'{100 * scores["loop_closure_recall_at_99_precision"]:.1f}, '
                 f'{scores["closures_by_fallback"]} accepted windows closed by the fallback, '
                 f'{scores.get("closures_unaccepted", 0)} verified ones the sequence test '
                 f'had not accepted')
    t = scores['verify_ms_per_query']
    lines.append(f'rank 1 verified for {scores["verified_queries"]}/{scores["queries"]} queries '
                 f'(by frame pair offset {scores["verified_by_frame_offset"]}); '
                 f'statuses {scores["statuses"]}; verification {t["mean"]:.1f} ms/query mean, '
                 f'p95 {t["p95"]:.1f}')
    return '\n'.join(lines)


def evaluate_verification(verifier: Verifier, results: dict, gt: GroundTruth,
                          query_of: Callable[[int], QueryFrames], pairs_of: ClaimedPairs,
                          accept_distance: float, progress: bool = True,
                          calibration: ClosureCalibration | None = None,
                          seq_len: int = 1) -> dict:
    """Verify the ranking of an evaluation's ``results`` and score it both ways."""
    per_query = results['per_query']
    ranked = np.asarray(per_query['top_k_indices'], np.int64)
    distances = np.asarray(per_query['top_k_distances'], np.float64)
    distances = np.where(np.isfinite(distances), distances, np.inf)
    speeds, depth = sequence_paths(results)
    verification = verify_ranking(verifier, ranked, query_of, pairs_of,
                                  verifier.intrinsics, None, progress, speeds, depth, seq_len)
    scores = verified_scores(ranked, distances, gt, verification, accept_distance,
                             verifier.cfg.min_inliers, results.get('precision'), calibration,
                             verifier.cfg.close_unaccepted)
    scores['config'] = {k: getattr(verifier.cfg, k) for k in (
        'features', 'max_features', 'max_side', 'ratio', 'mutual', 'ransac_px', 'min_inliers',
        'top_k', 'window_pairs', 'close_unaccepted', 'dense', 'dense_layer', 'dense_dims',
        'dense_min_pairs', 'dense_pairs', 'dense_min_inliers_coarse')}
    return scores


def source_pairs(frames: Iterable, verify_cfg, map_windows: np.ndarray, results: dict,
                 query_len: int | None = None,
                 dense: DenseDescriber | None = None) -> ClaimedPairs:
    """
    ``pairs_of(window, n, speed, depth)`` over a map source (a frame iterable).

    Only the frames some candidate claims (the first ``verify.top_k`` of every query, along
    their paths) are read and described; ``map_windows`` (N, L) holds each map window's frame
    numbers, one window per frame (the map a source gives); ``query_len``: the query windows'
    length (default the map's); ``dense``: the dense stage's describer (verify.dense).
    """
    top = np.asarray(results['per_query']['top_k_indices'])[:, :verify_cfg.top_k]
    speeds, depth = sequence_paths(results)
    limit = verify_cfg.window_pairs or None
    wanted = set()
    for q, row in enumerate(top):
        for entry, speed in zip(row, speeds[q]):
            if entry >= 0:
                wanted.update(map_claim_frames(map_windows, int(entry), float(speed),
                                               int(depth[q]), limit, query_len))
    wanted.discard(-1)
    feats = frames_features(frames, FeatureExtractor.from_config(verify_cfg),
                            np.array(sorted(wanted), np.int64), dense=dense)
    # the window whose newest frame a frame is (one window per frame: the map's entries)
    holder = {int(f): w for w, f in enumerate(map_windows[:, -1])}

    def pairs_of(window: int, n: int, speed: float = 1.0, depth: int = 1) -> MapPairs:
        claimed = map_claim_frames(map_windows, window, speed, depth, n, query_len)
        return [(holder.get(f), feats.get(f)) for f in claimed]
    return pairs_of


def verify_results(verify_cfg, accept_distance: float, results: dict, gt: GroundTruth,
                   query_frames: Iterable, query_windows: np.ndarray,
                   pairs_of: ClaimedPairs, progress: bool = True,
                   calibration: ClosureCalibration | None = None,
                   dense: DenseDescriber | None = None) -> dict:
    """
    Verify an evaluation's ranking with the queries' claimed frames; return the scores.

    ``calibration``: the map's (or the default) fallback threshold for the loop-closure
    decision where verification cannot run.

    ``query_frames``: the query source's frames (only the claimed ones are described);
    ``query_windows`` (Q, L): each query window's frame numbers, in stream order;
    ``dense``: the dense stage's describer (verify.dense).
    """
    verifier = Verifier(verify_cfg)
    _, depth = sequence_paths(results)
    limit = verify_cfg.window_pairs or None
    claims = [query_claim_frames(query_windows, q, int(depth[q]), limit)
              for q in range(len(query_windows))]
    wanted = np.array(sorted({f for frames in claims for f in frames if f >= 0}), np.int64)
    feats = frames_features(query_frames, verifier.extractor, wanted, progress, dense)

    def query_of(q: int) -> QueryFrames:
        return QueryFrames.from_features([(f, feats.get(f)) for f in claims[q]])
    return evaluate_verification(verifier, results, gt, query_of, pairs_of, accept_distance,
                                 progress, calibration, query_windows.shape[1])

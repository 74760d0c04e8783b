"""
The offline hook of the matching stage: map and query descriptors in, ranking and precision out.

:func:`matched_ranking` is what ``vdna-pr-eval`` (and the benchmark rows with normalisation and
sequence matching) call: the query windows go through
:func:`vdna_pr_ros.matching.stream.match_traverse` in stream order, the very objects the node
uses, then the accept flags are scored against the ground truth.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from vdna_pr_ros.config import MatchingConfig
from vdna_pr_ros.evaluation.ground_truth import GroundTruth
from vdna_pr_ros.evaluation.precision import precision_summary
from vdna_pr_ros.evaluation.recall import is_correct
from vdna_pr_ros.maps.domain_stats import DomainStats
from vdna_pr_ros.maps.map_record import CALIBRATED_SCORE
from vdna_pr_ros.matching.stream import match_traverse, TraverseMatch


def matched_ranking(map_desc: np.ndarray, query_desc: np.ndarray, cfg: MatchingConfig, k: int,
                    stored_stats: DomainStats | None = None,
                    calibrated_ratio: float | None = None, overwrite_map: bool = False,
                    ) -> tuple[np.ndarray, np.ndarray, TraverseMatch]:
    """Return ``(scores, indices, match)``: (Q, k) best sequence score first."""
    found = match_traverse(map_desc, query_desc, cfg, k, stored_stats, calibrated_ratio,
                           overwrite_map=overwrite_map)
    return found.scores, found.indices, found


def acceptance_score(found: TraverseMatch, agree_k: int) -> np.ndarray:
    """Return the swept score: the ratio where k-of-m agreement holds, else 2 (never)."""
    return np.where(found.consistency >= agree_k, found.ratio, 2.0)


def precision_block(found: TraverseMatch, gt: GroundTruth, agree_k: int = 1) -> dict:
    """Return the results' ``precision`` block (accept flags, ratio score)."""
    best_ok = is_correct(found.indices[:, :1], gt)[:, 0]
    score = acceptance_score(found, agree_k)
    block = precision_summary(score, found.accepted, best_ok, gt.has_positive,
                              CALIBRATED_SCORE)
    block['per_query'] = {'score': score.tolist(), 'ratio': found.ratio.tolist(),
                          'accepted': found.accepted.tolist(),
                          'sequence_score': found.best_score.tolist(),
                          'consistency': found.consistency.tolist(),
                          'speeds': found.speeds.tolist(), 'depth': found.depth.tolist()}
    return block


def describe_matching(cfg: MatchingConfig, calibrated_ratio: float | None = None) -> dict:
    """Return the matching settings recorded in results (and the ratio in force)."""
    from vdna_pr_ros.matching.stream import effective_ratio
    return {**dataclasses.asdict(cfg), 'ratio_in_force': effective_ratio(cfg, calibrated_ratio)}

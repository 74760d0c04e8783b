"""
The matching stage after any descriptor method: normalise, search, sequence-score, accept.

:class:`MatchingStream` is the one object the node (``pipeline/live.py``) and the offline
tools (:func:`match_traverse`, behind ``vdna-pr-eval``) feed query windows to, in stream order,
so live and offline compute the same numbers: the query descriptor is normalised with the
causal running statistics, searched (the caller's search over the normalised map), rescored
over the recent windows' shortlists, and the best candidate is accepted or not.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from vdna_pr_ros.config import MatchingConfig
from vdna_pr_ros.errors import ConfigError
from vdna_pr_ros.maps.domain_stats import DomainStats, parse_normalisation
from vdna_pr_ros.maps.map_record import DEFAULT_RATIO
from vdna_pr_ros.matching.acceptance import Acceptor, Decision
from vdna_pr_ros.matching.normalisation import QueryNormaliser
from vdna_pr_ros.matching.sequence import SequenceMatcher, SequenceResult, speed_ratios

#: ``search(normalised query (1, k), n) -> (distances (1, n), entries (1, n))``.
Search = Callable[[np.ndarray, int], tuple[np.ndarray, np.ndarray]]
QUERY_STATS = ('causal', 'batch')


def check_matching(cfg: MatchingConfig) -> None:
    """Raise ConfigError naming the first invalid matching setting."""
    parse_normalisation(cfg.normalisation)
    if cfg.query_stats not in QUERY_STATS:
        raise ConfigError(f'matching.query_stats {cfg.query_stats!r}: expected one of '
                          f'{list(QUERY_STATS)}')
    speed_ratios(cfg.speed_min, cfg.speed_max, cfg.speed_steps)
    for name in ('warmup', 'memory', 'neighbourhood'):
        if getattr(cfg, name) < 0:
            raise ConfigError(f'matching.{name} must be >= 0, got {getattr(cfg, name)}')
    for name in ('sequence_length', 'shortlist', 'agree_k', 'agree_m', 'min_steps',
                 'min_depth'):
        if getattr(cfg, name) < 1:
            raise ConfigError(f'matching.{name} must be >= 1, got {getattr(cfg, name)}')
    if cfg.agree_k > cfg.agree_m:
        raise ConfigError(f'matching.agree_k {cfg.agree_k} exceeds matching.agree_m '
                          f'{cfg.agree_m}')
    if cfg.accept_ratio != -1.0 and not 0 <= cfg.accept_ratio <= 1:
        raise ConfigError("matching.accept_ratio must be in [0, 1] or -1 (the map's "
                          f'calibrated threshold), got {cfg.accept_ratio}')


def map_statistics(cfg: MatchingConfig, map_desc: np.ndarray,
                   stored: DomainStats | None = None) -> DomainStats:
    """Return the stored map statistics when they serve ``cfg.normalisation``, else compute."""
    if stored is not None and stored.name == cfg.normalisation:
        return stored
    return DomainStats.from_descriptors(map_desc, cfg.normalisation)


def effective_ratio(cfg: MatchingConfig, calibrated: float | None) -> float:
    """Return ``matching.accept_ratio``; -1 means the map's calibrated value (or default)."""
    if cfg.accept_ratio != -1.0:
        return float(cfg.accept_ratio)
    return float(calibrated) if calibrated is not None else DEFAULT_RATIO


@dataclass
class StreamMatch:
    """One query window's ranked candidates and the acceptance of the best."""

    #: Best sequence score first: entries, sequence scores, single-window distances, speeds.
    sequence: SequenceResult
    decision: Decision


class MatchingStream:
    """Per-stream state: running query statistics, sequence history, recent detections."""

    def __init__(self, cfg: MatchingConfig, map_stats: DomainStats,
                 calibrated_ratio: float | None = None,
                 batch_stats: DomainStats | None = None) -> None:
        """Normalise against ``map_stats``; ``batch_stats`` only for whole-traverse studies."""
        check_matching(cfg)
        self.cfg = cfg
        self.map_stats = map_stats
        self.ratio = effective_ratio(cfg, calibrated_ratio)
        self.normaliser = QueryNormaliser(map_stats, cfg.warmup, cfg.memory, batch_stats)
        speeds = speed_ratios(cfg.speed_min, cfg.speed_max, cfg.speed_steps)
        self.sequence = SequenceMatcher(cfg.sequence_length, speeds, min_steps=cfg.min_steps,
                                        min_depth=cfg.min_depth)
        self.acceptor = Acceptor(cfg.accept_score, self.ratio, cfg.neighbourhood, cfg.agree_k,
                                 cfg.agree_m, float(speeds.min()), float(speeds.max()))

    def normalise_map(self, desc: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Return the map entries in the normalised space the search runs in (into ``out``)."""
        return self.map_stats.apply(desc, out=out)

    def reset(self) -> None:
        """Restart sequence and agreement after a window reset; statistics are kept."""
        self.sequence.reset()
        self.acceptor.reset()

    def normalise(self, descriptor: np.ndarray) -> np.ndarray:
        """Normalise one query window (updates the running statistics); (1, k) float32."""
        return self.normaliser(descriptor)

    def match(self, normalised: np.ndarray, search: Search, limit: int) -> StreamMatch:
        """
        Search a normalised query window, rescore over the sequence, decide.

        ``limit``: entries ``< limit`` are searchable (the map, or what online loop closure
        lets the query see).
        """
        dist, idx = search(normalised, self.cfg.shortlist)
        result = self.sequence.step(np.asarray(idx).reshape(-1), np.asarray(dist).reshape(-1),
                                    limit)
        return StreamMatch(result, self.acceptor.step(result, limit))

    def step(self, descriptor: np.ndarray, search: Search, limit: int) -> StreamMatch:
        """Normalise, then :meth:`match`."""
        return self.match(self.normalise(descriptor), search, limit)


@dataclass
class TraverseMatch:
    """Every query window of a traverse, matched in stream order."""

    #: (Q, k) entries, best sequence score first (-1 = none).
    indices: np.ndarray
    #: (Q, k) sequence scores (inf = none).
    scores: np.ndarray
    #: (Q, k) single-window distances in the normalised space (inf = none).
    distances: np.ndarray
    #: (Q, k) speed ratio of each candidate's best path (1 = none).
    speeds: np.ndarray
    #: (Q,) query windows the sequence scores aggregate (D, fewer after a start or reset).
    depth: np.ndarray
    #: (Q,) acceptance, best score, ratio and agreement of the best candidate.
    accepted: np.ndarray
    best_score: np.ndarray
    ratio: np.ndarray
    consistency: np.ndarray


def match_traverse(map_desc: np.ndarray, query_desc: np.ndarray, cfg: MatchingConfig, k: int,
                   stored_stats: DomainStats | None = None,
                   calibrated_ratio: float | None = None,
                   resets: np.ndarray | None = None,
                   overwrite_map: bool = False) -> TraverseMatch:
    """
    Match query windows (in stream order) against map windows exactly as the node does.

    ``resets`` (Q,) bool marks windows that start a new sequence (after a gap).
    ``overwrite_map`` normalises ``map_desc`` in place (a float32 array the caller no longer
    needs), so a whole traverse is held once; the search scans it without an index copy.
    """
    from vdna_pr_ros.maps.search import ArrayKnn
    map_desc = np.asarray(map_desc, np.float32)
    stats = map_statistics(cfg, map_desc, stored_stats)
    batch = None
    if cfg.query_stats == 'batch':
        batch = DomainStats.from_descriptors(query_desc, cfg.normalisation) \
            if stats.projection is None else _batch_with_projection(stats, query_desc)
    stream = MatchingStream(cfg, stats, calibrated_ratio, batch)
    in_place = overwrite_map and map_desc.flags.writeable and map_desc.flags.c_contiguous \
        and stats.projection is None
    normalised_map = stream.normalise_map(map_desc, out=map_desc if in_place else None)
    index = ArrayKnn(normalised_map)
    n_map = normalised_map.shape[0]

    def search(query: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
        return index.search(query, min(n, n_map))

    n = len(query_desc)
    out = TraverseMatch(np.full((n, k), -1, np.int64), np.full((n, k), np.inf),
                        np.full((n, k), np.inf), np.ones((n, k)), np.ones(n, np.int64),
                        np.zeros(n, bool), np.ones(n), np.ones(n), np.zeros(n, np.int64))
    for i in range(n):  # stream order: the running statistics and the sequence are causal
        if resets is not None and resets[i]:
            stream.reset()
        found = stream.step(query_desc[i], search, n_map)
        seq, m = found.sequence, min(k, found.sequence.entries.size)
        out.indices[i, :m] = seq.entries[:m]
        out.scores[i, :m] = seq.scores[:m]
        out.distances[i, :m] = seq.distances[:m]
        out.speeds[i, :m], out.depth[i] = seq.speeds[:m], seq.depth
        d = found.decision
        out.accepted[i], out.best_score[i] = d.accepted, d.score
        out.ratio[i], out.consistency[i] = d.ratio, d.consistency
    return out


def _batch_with_projection(stats: DomainStats, query_desc: np.ndarray) -> DomainStats:
    """Whole-traverse query statistics in the map's whitening directions."""
    y = stats.project(query_desc)
    return DomainStats(stats.name, y.mean(axis=0), (y * y).mean(axis=0), len(y),
                       stats.projection)

"""
Domain normalisation of descriptors: ``none | center | standardise | whiten:<d>``.

Each traverse is expressed relative to its own statistics, so that a change of conditions that
shifts or rescales every descriptor of a traverse (night, winter, another camera) cancels out:

``center``
    subtract the traverse's mean descriptor;
``standardise``
    also divide each dimension by its standard deviation (regularised, see :data:`SHRINK`);
``whiten:<d>``
    project onto the map's ``d`` principal directions, then standardise those ``d`` values.

The map side uses statistics of the map's entries (:meth:`DomainStats.from_descriptors`,
stored in map files). The query side is estimated causally from the stream
(:class:`RunningStats`): a running mean and second moment warm-started from the map's
statistics with a pseudo-count of ``warmup`` windows, so the first queries are normalised like
the map and the estimate moves to the query domain as windows arrive. A whole-traverse estimate
(``query_stats='batch'``) exists only for studies.
"""

from __future__ import annotations

from dataclasses import dataclass
import re

import numpy as np

from vdna_pr_ros.errors import ConfigError
from vdna_pr_ros.matching import kernels
from vdna_pr_ros.pipeline.spill import row_chunks

KINDS = ('none', 'center', 'standardise', 'whiten')
#: Variance floor, as a fraction of the median variance: near-constant dimensions (dead
#: neurons, saturated quantiles) would otherwise be amplified into pure noise.
SHRINK = 0.01


def parse_normalisation(name: str) -> tuple[str, int]:
    """Return ``(kind, dim)`` of a normalisation name (dim 0 unless ``whiten:<d>``)."""
    match = re.fullmatch(r'(none|center|standardise|whiten)(?::(\d+))?', str(name).strip())
    if not match or (match.group(1) == 'whiten') != bool(match.group(2)):
        raise ConfigError(f'normalisation {name!r}: expected none, center, standardise or '
                          'whiten:<d> (d = principal directions kept, e.g. whiten:128)')
    dim = int(match.group(2) or 0)
    if match.group(1) == 'whiten' and dim < 1:
        raise ConfigError(f'normalisation {name!r}: whiten needs d >= 1')
    return match.group(1), dim


@dataclass
class DomainStats:
    """First and second moments of (projected) descriptors of one traverse."""

    #: Normalisation name these statistics serve (``center``, ``whiten:128``, ...).
    name: str
    #: (k,) float64 mean of the projected descriptors.
    mean: np.ndarray
    #: (k,) float64 mean of their squares.
    sq_mean: np.ndarray
    #: Windows the moments were computed from.
    count: int
    #: (k, dim) float32 projection (whiten), or None (identity).
    projection: np.ndarray | None = None

    @classmethod
    def from_descriptors(cls, desc: np.ndarray, name: str) -> 'DomainStats':
        """Return the batch statistics of ``desc`` (n, dim) for normalisation ``name``."""
        kind, dim = parse_normalisation(name)
        x = np.asarray(desc)
        if x.ndim != 2 or x.shape[0] < 1:
            raise ConfigError(f'normalisation statistics need a (n, dim) array of at least one '
                              f'descriptor, got shape {x.shape}')
        projection = _principal_directions(np.asarray(x, np.float64), dim) \
            if kind == 'whiten' else None
        stats = cls(name, np.zeros(0), np.zeros(0), int(x.shape[0]), projection)
        # float64 moments in chunks: a 100k-entry map never needs a float64 copy
        total = sq = 0.0
        step = max(1, (32 << 20) // (8 * x.shape[1]))  # 32 MB of float64 per chunk
        for _, rows in row_chunks(x, rows=step):  # spilled map rows are dropped once read
            y = stats.project(rows)
            total, sq = total + y.sum(axis=0), sq + (y * y).sum(axis=0)
        stats.mean, stats.sq_mean = total / x.shape[0], sq / x.shape[0]
        return stats

    @property
    def kind(self) -> str:
        """Return which normalisation: ``none``, ``center``, ``standardise`` or ``whiten``."""
        return parse_normalisation(self.name)[0]

    def project(self, x: np.ndarray) -> np.ndarray:
        """Return ``x`` (n, dim) in the statistics' coordinates (float64)."""
        x = np.asarray(x, np.float64)
        return x if self.projection is None else x @ self.projection.T.astype(np.float64)

    def variance(self) -> np.ndarray:
        """Return the variance per coordinate."""
        return np.maximum(self.sq_mean - self.mean * self.mean, 0.0)

    def floor(self) -> float:
        """Return the variance added before dividing (:data:`SHRINK`); the map's serves both."""
        return SHRINK * float(np.median(self.variance())) + 1e-12

    def apply(self, x: np.ndarray, floor: float | None = None,
              out: np.ndarray | None = None) -> np.ndarray:
        """
        Normalise ``x`` (n, dim) with these statistics; float32 (n, k).

        ``out`` (float32 (n, k), may be ``x`` itself) receives the result in place of a new
        array: an evaluation normalises a whole traverse's windows without a second copy.
        """
        if self.kind == 'none':
            if out is None:
                return np.ascontiguousarray(x, np.float32)
            out[...] = x
            return out
        floor = self.floor() if floor is None else floor
        x = np.asarray(x)
        step = max(1, (32 << 20) // (8 * max(x.shape[-1], 1)))
        if out is None and x.shape[0] <= step:
            return self.apply_projected(self.project(x), floor)
        if out is None:
            out = np.empty((x.shape[0], self.mean.shape[0]), np.float32)
        # bounded float64 temporaries for large maps; rows are read before they are written
        for i in range(0, x.shape[0], step):
            out[i:i + step] = self.apply_projected(self.project(x[i:i + step]), floor)
        return out

    def apply_projected(self, y: np.ndarray, floor: float) -> np.ndarray:
        """Normalise already projected values ``y`` (n, k)."""
        y = y - self.mean
        if self.kind in ('standardise', 'whiten'):
            y = y / np.sqrt(self.variance() + floor)
        return np.ascontiguousarray(y, np.float32)

    def to_record(self) -> tuple[dict, dict]:
        """Return ``(meta, arrays)`` for a map file (see :meth:`from_record`)."""
        arrays = {'mean': self.mean, 'sq_mean': self.sq_mean}
        if self.projection is not None:
            arrays['projection'] = self.projection
        return {'name': self.name, 'count': self.count}, arrays

    @classmethod
    def from_record(cls, meta: dict, arrays: dict) -> 'DomainStats':
        """Rebuild statistics written by :meth:`to_record`."""
        parse_normalisation(meta['name'])
        mean = np.asarray(arrays['mean'], np.float64)
        sq = np.asarray(arrays['sq_mean'], np.float64)
        proj = arrays.get('projection')
        if mean.shape != sq.shape or mean.ndim != 1 or (
                proj is not None and np.shape(proj)[0] != mean.shape[0]):
            raise ValueError(f'normalisation statistics of inconsistent shapes {mean.shape}, '
                             f'{sq.shape}, {None if proj is None else np.shape(proj)}')
        return cls(str(meta['name']), mean, sq, int(meta['count']),
                   None if proj is None else np.asarray(proj, np.float32))


def _principal_directions(x: np.ndarray, dim: int) -> np.ndarray:
    """Top ``dim`` principal directions (dim, D) of the rows of ``x`` (fewer if rank-limited)."""
    centred = x - x.mean(axis=0)
    # the (n, n) Gram matrix: maps have far fewer entries than descriptor dimensions
    gram = centred @ centred.T
    evals, evecs = np.linalg.eigh(gram)
    order = np.argsort(evals)[::-1]
    keep = order[evals[order] > max(float(evals.max(initial=0.0)), 0.0) * 1e-10][:dim]
    if keep.size == 0:
        raise ConfigError('whiten: the map descriptors have no variance to whiten')
    dirs = (centred.T @ evecs[:, keep]) / np.sqrt(evals[keep])
    return np.ascontiguousarray(dirs.T, np.float32)


class RunningStats:
    """
    Causal query-side statistics: running moments warm-started from the map's.

    After ``t`` windows the mean is ``(warmup * map_mean + sum of the t windows) /
    (warmup + t)`` (likewise the second moment); with ``memory > 0`` the weight of the newest
    window never falls below ``1 / memory`` (an exponential forgetting that follows slow
    changes of conditions). With ``warmup = 0`` and no memory it is exactly the batch estimate
    of the windows seen so far.
    """

    def __init__(self, prior: DomainStats, warmup: int = 20, memory: int = 0) -> None:
        """Start from ``prior`` (the map's statistics) with a pseudo-count of ``warmup``."""
        if warmup < 0 or memory < 0:
            raise ConfigError(f'warmup and memory must be >= 0, got {warmup} and {memory}')
        self.prior, self.warmup, self.memory = prior, int(warmup), int(memory)
        self.reset()

    def reset(self) -> None:
        """Forget the stream: back to the map's statistics."""
        self.seen = 0
        self.mean = self.prior.mean.copy()
        self.sq_mean = self.prior.sq_mean.copy()

    def update(self, x: np.ndarray) -> None:
        """Fold one window's descriptor (dim,) into the estimate."""
        self.update_projected(self.prior.project(np.asarray(x).reshape(1, -1))[0])

    def _weight(self) -> int:
        self.seen += 1
        weight = self.warmup + self.seen
        return min(weight, self.memory) if self.memory else weight

    def update_projected(self, y: np.ndarray) -> None:
        """Fold one window's projected descriptor (k,) into the estimate."""
        weight = self._weight()
        self.mean += (y - self.mean) / weight
        self.sq_mean += (y * y - self.sq_mean) / weight

    def step(self, y: np.ndarray, floor: float) -> np.ndarray:
        """
        :meth:`update_projected`, then the float32 (k,) normalised ``y`` (unprojected kinds).

        One compiled pass (:mod:`.kernels`), bit-identical to the numpy operations.
        """
        out = np.empty(y.shape[0], np.float32)
        kernels.normalise_step(np.ascontiguousarray(y, np.float64), self.mean, self.sq_mean,
                               float(self._weight()), float(floor),
                               self.prior.kind == 'standardise', out)
        return out

    def current(self) -> DomainStats:
        """Return the estimate as :class:`DomainStats` (shares the map's projection)."""
        return DomainStats(self.prior.name, self.mean, self.sq_mean,
                           self.prior.count + self.seen, self.prior.projection)


class QueryNormaliser:
    """Normalise query windows in stream order: update the running estimate, then apply it."""

    def __init__(self, prior: DomainStats, warmup: int = 20, memory: int = 0,
                 batch: DomainStats | None = None) -> None:
        """Causal from ``prior``; with ``batch`` (studies) always use those statistics."""
        self.running = RunningStats(prior, warmup, memory)
        self.batch = batch
        self.floor = prior.floor()

    def __call__(self, x: np.ndarray) -> np.ndarray:
        """Return the normalised (1, k) float32 form of one window's descriptor."""
        x = np.asarray(x).reshape(1, -1)
        if self.batch is not None:
            return self.batch.apply(x, self.floor)
        if self.running.prior.kind == 'none':
            return np.ascontiguousarray(x, np.float32)
        y = self.running.prior.project(x)
        if self.running.prior.projection is None and kernels.normalise_step is not None:
            return self.running.step(y[0], self.floor)[None]
        self.running.update_projected(y[0])
        return self.running.current().apply_projected(y, self.floor)

    def reset(self) -> None:
        """Forget the stream (statistics back to the map's)."""
        self.running.reset()

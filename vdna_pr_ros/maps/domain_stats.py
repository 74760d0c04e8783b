"""
Statistics of a map's descriptors for domain normalisation, as the map file keeps them.

:class:`DomainStats` holds the first and second moments (and for ``whiten:<d>`` the principal
directions) of one traverse's descriptors; :func:`parse_normalisation` reads a normalisation
name (``none | center | standardise | whiten:<d>``). The query side's causal estimate and the
normaliser live in :mod:`vdna_pr_ros.matching.normalisation`.
"""

from __future__ import annotations

from dataclasses import dataclass
import re

import numpy as np

from vdna_pr_ros.errors import ConfigError
from vdna_pr_ros.memory.spill import row_chunks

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

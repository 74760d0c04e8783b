"""
Domain normalisation of descriptors: ``none | center | standardise | whiten:<d>``.

Each traverse is expressed relative to its own statistics, so that a change of conditions that
shifts or rescales every descriptor of a traverse (night, winter, another camera) cancels out:

``center``
    subtract the traverse's mean descriptor;
``standardise``
    also divide each dimension by its standard deviation (regularised, see
    :data:`vdna_pr_ros.maps.domain_stats.SHRINK`);
``whiten:<d>``
    project onto the map's ``d`` principal directions, then standardise those ``d`` values.

The map side uses statistics of the map's entries
(:meth:`~vdna_pr_ros.maps.domain_stats.DomainStats.from_descriptors`, stored in map files).
The query side is estimated causally from the stream (:class:`RunningStats`): a running mean
and second moment warm-started from the map's statistics with a pseudo-count of ``warmup``
windows, so the first queries are normalised like the map and the estimate moves to the query
domain as windows arrive. A whole-traverse estimate
(``query_stats='batch'``) exists only for studies.
"""

from __future__ import annotations

import numpy as np

from vdna_pr_ros.errors import ConfigError
from vdna_pr_ros.maps.domain_stats import DomainStats
from vdna_pr_ros.matching import kernels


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

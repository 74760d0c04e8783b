"""
Hard-negative mining with the paper's cache schedule (all sizes configurable).

Each refresh samples ``cache_queries`` query windows and ``cache_negatives`` candidate windows,
describes them with the current model and forms one triplet per query: its nearest positive and
its ``negatives_per_triplet`` nearest valid negatives among the candidates. The
``keep_hardest`` triplets of the previous cache with the highest last-measured loss are carried
over. The cache is trained on for ``refresh_every`` triplets (or until each of its triplets has
been used once, when it is smaller) and then refreshed. ``negatives_from_top`` > 0 draws the
negatives at random among that many hardest instead (a softer mining, not the paper's).
"""

from __future__ import annotations

from dataclasses import dataclass
import logging
from typing import Callable, Iterator

import numpy as np
import torch

from vdna_pr_ros.config import TrainConfig
from vdna_pr_ros.errors import TrainingError
from vdna_pr_ros.training.labels import TripletLabels

LOG = logging.getLogger(__name__)

#: describe(window ids) -> (len(ids), D) descriptors under the current model.
Describe = Callable[[np.ndarray], torch.Tensor]


@dataclass
class Triplets:
    """Query, positive and negative window ids, with each triplet's last measured loss."""

    query: np.ndarray       # (T,)
    positive: np.ndarray    # (T,)
    negatives: np.ndarray   # (T, n_neg)
    loss: np.ndarray        # (T,) float64
    kept: np.ndarray        # (T,) bool: carried over from the previous cache

    def __len__(self) -> int:
        return int(self.query.size)

    def take(self, index: np.ndarray) -> 'Triplets':
        """Return the triplets at ``index``."""
        return Triplets(self.query[index], self.positive[index], self.negatives[index],
                        self.loss[index], self.kept[index])

    @staticmethod
    def concat(parts: list['Triplets']) -> 'Triplets':
        """Join triplet sets."""
        return Triplets(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                          ('query', 'positive', 'negatives', 'loss', 'kept')))


def _empty(n_neg: int) -> Triplets:
    z = np.zeros(0, dtype=np.int64)
    return Triplets(z, z, np.zeros((0, n_neg), dtype=np.int64), np.zeros(0), z.astype(bool))


class MiningCache:
    """The triplet cache and its refresh schedule."""

    def __init__(self, labels: TripletLabels, cfg: TrainConfig,
                 rng: np.random.Generator) -> None:
        for name in ('cache_queries', 'cache_negatives', 'refresh_every',
                     'negatives_per_triplet', 'positives_per_triplet'):
            if getattr(cfg, name) < 1:
                raise TrainingError(f'train.{name} must be >= 1, got {getattr(cfg, name)!r}')
        if cfg.positives_per_triplet != 1:
            raise TrainingError(f'train.positives_per_triplet {cfg.positives_per_triplet!r}: '
                                'only 1 positive per triplet is supported (paper: 1)')
        if cfg.keep_hardest < 0:
            raise TrainingError(f'train.keep_hardest must be >= 0, got {cfg.keep_hardest!r}')
        self.labels = labels
        self.cfg = cfg
        self.rng = rng
        self.triplets = _empty(cfg.negatives_per_triplet)
        self.refreshes = 0
        self._order = np.zeros(0, dtype=np.int64)
        self._used = 0

    @property
    def due(self) -> bool:
        """Whether the cache must be refreshed before the next batch."""
        return self._used >= min(self.cfg.refresh_every, len(self.triplets))

    def refresh(self, describe: Describe) -> Triplets:
        """Mine a new cache with the current model; keep the previous cache's hardest."""
        cfg, labels = self.cfg, self.labels
        queries = self.rng.choice(labels.queries, min(cfg.cache_queries, labels.queries.size),
                                  replace=False)
        n_windows = labels.traverse.size
        pool = self.rng.choice(n_windows, min(cfg.cache_negatives, n_windows), replace=False)
        pos_lists = [labels.positives[int(q)] for q in queries]
        needed = np.unique(np.concatenate([queries, pool, *pos_lists]))
        desc = describe(needed)
        lookup = np.full(n_windows, -1, dtype=np.int64)
        lookup[needed] = np.arange(needed.size)
        fresh = self._mine(queries, pool, pos_lists, desc, lookup)
        keep = self.hardest(self.triplets, cfg.keep_hardest)
        self.triplets = Triplets.concat([fresh, keep])
        self._order = self.rng.permutation(len(self.triplets))
        self._used = 0
        self.refreshes += 1
        if len(self.triplets) == 0:
            raise TrainingError('mining found no triplet: no query has both a positive and a '
                                'negative in the cache; enlarge train.cache_negatives')
        LOG.debug('cache %d: %d new triplets + %d kept', self.refreshes, len(fresh), len(keep))
        return self.triplets

    @staticmethod
    def hardest(triplets: Triplets, count: int) -> Triplets:
        """Return the ``count`` triplets with the highest last-measured loss, marked kept."""
        if count == 0 or len(triplets) == 0:
            return _empty(triplets.negatives.shape[1])
        order = np.argsort(-triplets.loss, kind='stable')[:count]
        kept = triplets.take(order)
        kept.kept = np.ones(len(kept), dtype=bool)
        return kept

    def _mine(self, queries, pool, pos_lists, desc, lookup) -> Triplets:
        cfg = self.cfg
        n_neg = cfg.negatives_per_triplet
        dq = desc[torch.from_numpy(lookup[queries])]
        dist = torch.cdist(dq, desc[torch.from_numpy(lookup[pool])]).numpy()
        valid = self.labels.negative_mask(queries, pool)
        dist = np.where(valid, dist, np.inf)
        n_valid = valid.sum(axis=1)
        order = np.argsort(dist, axis=1, kind='stable')
        rows, positives, negatives, losses = [], [], [], []
        for i, q in enumerate(queries):
            if n_valid[i] == 0:
                continue
            pos = pos_lists[i]
            d_pos = torch.linalg.vector_norm(desc[torch.from_numpy(lookup[pos])] - dq[i],
                                             dim=1).numpy()
            best = int(np.argmin(d_pos))
            top = max(n_neg, cfg.negatives_from_top)
            picks = order[i, :min(top, n_valid[i])]
            if picks.size > n_neg:
                picks = np.sort(self.rng.choice(picks, n_neg, replace=False))
            if picks.size < n_neg:  # too few valid negatives: repeat the hardest ones
                picks = np.resize(picks, n_neg)
            rows.append(i)
            positives.append(pos[best])
            negatives.append(pool[picks])
            losses.append(np.maximum(d_pos[best] - dist[i, picks] + cfg.margin, 0).mean())
        if not rows:
            return _empty(n_neg)
        return Triplets(queries[rows], np.asarray(positives, np.int64),
                        np.stack(negatives).astype(np.int64), np.asarray(losses, np.float64),
                        np.zeros(len(rows), dtype=bool))

    def batches(self, batch_size: int) -> Iterator[np.ndarray]:
        """Yield indices into :attr:`triplets` until a refresh is due."""
        while not self.due:
            stop = min(self._used + batch_size, self.cfg.refresh_every, len(self.triplets))
            idx = self._order[self._used:stop]
            self._used = stop
            yield idx

    def record(self, index: np.ndarray, losses: np.ndarray) -> None:
        """Store the losses just measured for triplets ``index`` (their hardness)."""
        self.triplets.loss[index] = losses

"""
The frames of a place hypothesis: a query window against a map entry's window.

A candidate says that the query's window of L frames shows the place of the entry's window,
frame for frame: the query frame ``k`` frames before its newest shows what the map frame ``k``
frames before the entry's newest shows. Verification tests those aligned pairs (newest first)
and calls the candidate verified when one of them is, so one frame blurred, occluded or seen
from the far side of the path does not reject a place that the rest of the window shows.

:class:`QueryFrames` holds the query window's frames newest first and extracts each frame's
local features once, on first use (:class:`FeatureCache` keeps them across windows, which
share L - 1 frames). :class:`MapFrames` finds, for an entry, the entries whose newest frames
are its window's frames (in a map built with a window per frame they are the entries just
before it) and their stored features.
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Any, Sequence

import numpy as np

from vdna_pr_ros.verification.features import FeatureExtractor, LocalFeatures

#: (map entry or None, its stored features or None), newest frame first.
MapPairs = Sequence[tuple[int | None, LocalFeatures | None]]


class FeatureCache:
    """Local features by frame key (a stamp), the ``size`` most recently stored."""

    def __init__(self, size: int = 16) -> None:
        """Keep at most ``size`` frames."""
        self.size = max(1, int(size))
        self._items: OrderedDict[int, LocalFeatures] = OrderedDict()

    def get(self, key: int) -> LocalFeatures | None:
        """Return the features stored for ``key``, or None."""
        return self._items.get(int(key))

    def put(self, key: int, features: LocalFeatures) -> None:
        """Store ``features`` for ``key``, dropping the oldest beyond ``size``."""
        self._items[int(key)] = features
        self._items.move_to_end(int(key))
        while len(self._items) > self.size:
            self._items.popitem(last=False)


class QueryFrames:
    """A query window's frames newest first: ``(key, RGB image or LocalFeatures)`` each."""

    def __init__(self, extractor: FeatureExtractor, frames: Sequence[tuple[int, Any]],
                 cache: FeatureCache | None = None) -> None:
        """Wrap ``frames``; images are described by ``extractor`` when first needed."""
        self.extractor = extractor
        self.frames = list(frames)
        self.cache = cache if cache is not None else FeatureCache(max(1, len(self.frames)))

    @classmethod
    def from_features(cls, frames: Sequence[tuple[int, LocalFeatures]]) -> 'QueryFrames':
        """Frames whose features are known already, newest first."""
        return cls(None, frames)  # type: ignore[arg-type]

    @classmethod
    def single(cls, features: LocalFeatures, key: int = 0) -> 'QueryFrames':
        """One frame whose features are known (newest-frame-only verification)."""
        return cls.from_features([(key, features)])

    def __len__(self) -> int:
        """Return the number of frames."""
        return len(self.frames)

    def features(self, k: int) -> LocalFeatures:
        """Return the features of the frame ``k`` before the newest (extracted once)."""
        key, item = self.frames[k]
        if isinstance(item, LocalFeatures):
            return item
        found = self.cache.get(key)
        if found is None:
            found = self.extractor.extract(item)
            self.cache.put(key, found)
        return found


class MapFrames:
    """For a map entry, the entries holding its window's frames and their stored features."""

    def __init__(self, db) -> None:
        """Read the map's window stamps and sources (a MapDatabase with local features)."""
        self.db = db
        self._sorted_n = -1
        self._order = self._newest = np.zeros(0, np.int64)

    def window_entries(self, entry: int, pairs: int) -> list[int | None]:
        """Entries whose newest frame is frame ``k`` before ``entry``'s newest, k < pairs."""
        stamps = self.db.stamps_ns
        sources = self.db.source_ids
        window = stamps[entry]
        out: list[int | None] = []
        for k in range(min(pairs, len(window))):
            wanted = int(window[-1 - k])
            guess = entry - k  # one entry per frame: the entry k before holds it
            if guess >= 0 and stamps[guess, -1] == wanted and sources[guess] == sources[entry]:
                out.append(guess)
            else:
                out.append(self._lookup(wanted, int(sources[entry])))
        return out

    def pairs(self, entry: int, pairs: int) -> MapPairs:
        """``(entry holding the frame, its features)`` for the window's frames, newest first."""
        store = self.db.local_features
        out = []
        for held in self.window_entries(entry, pairs):
            feats = store.get(held) if store is not None and held is not None \
                and held < len(store) else None
            out.append((held, feats))
        return out

    def _lookup(self, stamp: int, source: int) -> int | None:
        if self._sorted_n != len(self.db):  # the map grew (entries added online)
            self._newest = np.asarray(self.db.stamps_ns[:, -1])
            self._order = np.argsort(self._newest, kind='stable')
            self._sorted_n = len(self.db)
        ordered = self._newest[self._order]
        lo = int(np.searchsorted(ordered, stamp, 'left'))
        hi = int(np.searchsorted(ordered, stamp, 'right'))
        for pos in range(lo, hi):  # stamps repeat only across sources
            held = int(self._order[pos])
            if self.db.source_ids[held] == source:
                return held
        return None

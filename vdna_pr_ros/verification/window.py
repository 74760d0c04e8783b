"""
The frames of a place hypothesis: a query window, and the sequence behind it, against the map.

A candidate claims more than one frame pair. Its window says that the query's L frames show
the entry's L frames, frame for frame; with sequence matching (depth D) it also says that each
of the last D query windows showed the map window on its matched path, ``round(entry - speed
* s)`` for the window ``s`` windows back. Together these pair every query frame since the
sequence began (up to D + L - 1 of them) with one map frame: the query frame ``k`` frames
before the newest is in the query windows ``s = max(0, k - L + 1) .. min(k, D - 1)``, and the
most recent of them, ``s = max(0, k - L + 1)``, pairs it with frame ``j = k - s`` before the
newest of path window ``round(entry - speed * s)`` (:func:`claimed_frames`,
:func:`path_frames`). Verification tests those pairs, newest first, and calls the candidate
verified when one of them is: a frame blurred, occluded or seen from the far side of the path
does not reject a place that the rest of the matched sequence shows. With D = 1 the pairs are
the window's own.

:class:`QueryFrames` holds the claimed query frames newest first and extracts each frame's
local features once, on first use (:class:`FeatureCache` keeps them across windows, which
share frames). :class:`MapFrames` finds, for a candidate, the entries whose newest frames are
the claimed map frames (in a map built with a window per frame, the entry ``j`` before a window
holds its frame ``j``) and their stored features.
"""

from __future__ import annotations

from collections import OrderedDict
from concurrent.futures import Future
import dataclasses
import threading
from typing import Any, Mapping, Sequence

import numpy as np

from vdna_pr_ros.maps.local_features import GridDescriptors, LocalFeatures
from vdna_pr_ros.verification.features import FeatureExtractor

#: (map entry or None, its stored features or None), newest frame first.
MapPairs = Sequence[tuple[int | None, LocalFeatures | None]]


def claimed_frames(seq_len: int, depth: int, n: int | None = None) -> list[tuple[int, int]]:
    """
    ``(s, j)`` for the claimed query frames ``k = 0, 1, ...`` (newest first), at most ``n``.

    Frame ``k`` is frame ``j`` before the newest of the query window ``s`` windows back: the
    most recent window holding it. A sequence of ``depth`` windows of ``seq_len`` frames
    claims ``depth + seq_len - 1`` frames (the window's own ``seq_len`` when ``depth`` <= 1).
    """
    span = max(1, int(depth)) + int(seq_len) - 1
    span = span if n is None else min(span, int(n))
    return [(max(0, k - seq_len + 1), k - max(0, k - seq_len + 1)) for k in range(span)]


def path_frames(entry: int, speed: float, seq_len: int, depth: int,
                n: int | None = None) -> list[tuple[int, int]]:
    """
    ``(map window, j)`` paired with the claimed query frames ``k = 0, 1, ...`` of a candidate.

    ``seq_len`` is the query's window length (the claims are the query frames'). The query
    window ``s`` back was matched to map window ``round(entry - speed * s)`` (the sequence's
    straight path, rounded as the matcher rounds it); its frame ``j`` pairs with that
    window's frame ``j``, which a shorter map window does not have (the caller reports it
    missing, keeping the positions). Windows before the map's first are left out (the list
    stops: a prefix of the claims).
    """
    out = []
    for s, j in claimed_frames(seq_len, depth, n):
        window = int(np.rint(entry - speed * s))
        if window < 0:
            break
        out.append((window, j))
    return out


def claim_order(n: int, seq_len: int, speed: float) -> list[int]:
    """
    Positions ``k`` of ``n`` claimed pairs in the order to try them: the surest claim first.

    A path at speed 1 pairs frames one for one along its whole depth: newest first. A path
    at another speed is a line fitted over its windows at a speed of the search's grid, and
    the true speed lies between grid speeds, so its claims drift with the distance from the
    line's centre, where the fit crosses the true trajectory: the windows nearest the
    centre of the claimed ones first (ties newest first). On the Corridor (``ref`` vs
    ``query``, off-speed rank-1 paths) the claim 12 windows back is within +-2 frames for
    38 of 38, the newest for 46 of 49 (mean error 0.66 vs 1.22 frames).
    """
    if n <= 1 or abs(float(speed) - 1.0) < 1e-6:
        return list(range(n))
    back = [max(0, k - int(seq_len) + 1) for k in range(n)]  # claim k's window, s back
    centre = back[-1] / 2.0
    return sorted(range(n), key=lambda k: (abs(back[k] - centre), k))


def query_claim_frames(windows: np.ndarray, q: int, depth: int,
                       n: int | None = None) -> list[int]:
    """
    Frame numbers of query window ``q``'s claimed frames, newest first (-1: unknown).

    ``windows`` (Q, L): each window's frame numbers oldest first, consecutive windows of one
    stream (offline evaluation), so the window ``s`` back is row ``q - s``.
    """
    out = []
    for s, j in claimed_frames(windows.shape[1], min(depth, q + 1), n):
        out.append(int(windows[q - s, -1 - j]))
    return out


def map_claim_frames(windows: np.ndarray, entry: int, speed: float, depth: int,
                     n: int | None = None, query_len: int | None = None) -> list[int]:
    """
    Frame numbers of a candidate's claimed map frames, position by position (-1: none).

    ``windows`` (N, L): the map windows' frame numbers; ``query_len``: the query's window
    length (default: the map's).
    """
    rows, length = windows.shape
    claimed = path_frames(entry, speed, query_len or length, depth, n)
    return [int(windows[w, -1 - j]) if w < rows and j < length else -1 for w, j in claimed]


class FeatureCache:
    """
    Local features by frame key (a stamp), the ``size`` most recently stored.

    An entry may be a future (:meth:`put_pending`: the node extracts a frame's features
    while its window is searched), which :meth:`get` waits for. Thread-safe: the node's
    verifier thread fills it while its worker may clear it.
    """

    def __init__(self, size: int = 16) -> None:
        """Keep at most ``size`` frames."""
        self.size = max(1, int(size))
        self._items: OrderedDict[int, LocalFeatures | Future] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: int) -> LocalFeatures | None:
        """Return the features stored for ``key`` (waiting for pending ones), or None."""
        with self._lock:
            found = self._items.get(int(key))
        if not isinstance(found, Future):
            return found
        try:
            return found.result()
        except Exception:  # the caller extracts it again, and reports what fails
            with self._lock:
                if self._items.get(int(key)) is found:
                    del self._items[int(key)]
            return None

    def put_pending(self, key: int, features: Future) -> None:
        """Store the future of ``key``'s features (a failed one is dropped when asked for)."""
        self.put(key, features)  # type: ignore[arg-type]

    def clear(self) -> None:
        """Forget every frame (frame keys were reused, e.g. stamps went backwards)."""
        with self._lock:
            self._items.clear()

    def put(self, key: int, features: LocalFeatures) -> None:
        """Store ``features`` for ``key``, dropping the oldest beyond ``size``."""
        with self._lock:
            self._items[int(key)] = features
            self._items.move_to_end(int(key))
            while len(self._items) > self.size:
                self._items.popitem(last=False)


class QueryFrames:
    """Claimed query frames newest first: ``(key, RGB image, LocalFeatures or None)`` each."""

    def __init__(self, extractor: FeatureExtractor, frames: Sequence[tuple[int, Any]],
                 cache: FeatureCache | None = None,
                 dense: Mapping[int, GridDescriptors | None] | None = None) -> None:
        """
        Wrap ``frames``; images are described by ``extractor`` when first needed.

        ``dense``: the dense grids of frames too small for local features, by key (the
        node takes them out of the backbone pass); they join those frames' features.
        """
        self.extractor = extractor
        self.frames = list(frames)
        self.cache = cache if cache is not None else FeatureCache(max(1, len(self.frames)))
        self.dense = dense if dense is not None else {}

    @classmethod
    def from_features(cls, frames: Sequence[tuple[int, LocalFeatures]]) -> 'QueryFrames':
        """Frames whose features are known already, newest first."""
        return cls(None, frames)  # type: ignore[arg-type]

    @classmethod
    def single(cls, features: LocalFeatures, key: int | None = None) -> 'QueryFrames':
        """
        Wrap one frame whose features are known (newest-frame-only verification).

        Without a ``key`` its pairs are not remembered (:class:`~.verifier.PairMemo`).
        """
        return cls.from_features([(key, features)])

    def __len__(self) -> int:
        """Return the number of frames."""
        return len(self.frames)

    def key(self, k: int) -> int | None:
        """Return the stamp or frame number of frame ``k`` before the newest (None: unknown)."""
        key = self.frames[k][0]
        return None if key is None else int(key)

    def features(self, k: int) -> LocalFeatures | None:
        """
        Return the features of the frame ``k`` before the newest (extracted once).

        None when the frame is not at hand (its pairs are then ``not_available``).
        """
        key, item = self.frames[k]
        if isinstance(item, LocalFeatures):
            return item
        found = self.cache.get(key) if key is not None else None
        if found is None and item is not None:
            found = self.extractor.extract(item)
            if key is not None:
                self.cache.put(key, found)
        grid = self.dense.get(key) if key is not None and found is not None else None
        if grid is not None and found.dense is None:
            found = dataclasses.replace(found, dense=grid)
            self.cache.put(key, found)
        return found


class MapFrames:
    """For a map entry, the entries holding its window's frames and their stored features."""

    #: Entries whose features are kept (a few windows' claims over the top candidates).
    KEPT = 512

    def __init__(self, db) -> None:
        """Read the map's window stamps and sources (a MapDatabase with local features)."""
        self.db = db
        self._features: OrderedDict[int, LocalFeatures] = OrderedDict()
        self._store = None
        self._sorted_n = -1
        self._order = self._newest = np.zeros(0, np.int64)

    def frame_entry(self, window: int, j: int) -> int | None:
        """Return the entry whose newest frame is frame ``j`` before ``window``'s, or None."""
        stamps = self.db.stamps_ns
        if not 0 <= window < len(stamps) or j >= stamps.shape[1]:
            return None
        sources = self.db.source_ids
        wanted = int(stamps[window, -1 - j])
        guess = window - j  # one entry per frame: the entry j before holds it
        if guess >= 0 and stamps[guess, -1] == wanted and sources[guess] == sources[window]:
            return guess
        return self._lookup(wanted, int(sources[window]))

    def window_entries(self, entry: int, pairs: int) -> list[int | None]:
        """Entries whose newest frame is frame ``k`` before ``entry``'s newest, k < pairs."""
        return [self.frame_entry(entry, k)
                for k in range(min(pairs, self.db.stamps_ns.shape[1]))]

    def pairs(self, entry: int, pairs: int, speed: float = 1.0, depth: int = 1,
              query_len: int | None = None) -> MapPairs:
        """
        ``(entry holding the frame, its features)`` for a candidate's claimed map frames.

        At most ``pairs``, newest first, along the candidate's path (:func:`path_frames`;
        ``query_len``: the query's window length, default the map's); with ``depth`` 1 they
        are the entry's own window frames.
        """
        out = []
        for window, j in path_frames(entry, speed, query_len or self.db.seq_len, depth, pairs):
            held = self.frame_entry(window, j)
            out.append((held, self.features(held)))
        return out

    def features(self, entry: int | None) -> LocalFeatures | None:
        """
        Return the stored features of an entry (None: none stored, yet).

        Consecutive windows claim mostly the same entries, so the last ones read are kept.
        Only features found are: an online entry gets its features after it is added.
        """
        store = self.db.local_features
        if store is None or entry is None or not 0 <= entry < len(store):
            return None
        found = self._features.get(entry)
        if found is not None and self._store is store:
            self._features.move_to_end(entry)
            return found
        if self._store is not store:
            self._features.clear()
            self._store = store
        found = store.get(entry)
        if found is not None:
            self._features[entry] = found
            while len(self._features) > self.KEPT:
                self._features.popitem(last=False)
        return found

    def neighbours(self, entry: int, radius: int, limit: int | None = None) -> MapPairs:
        """
        ``(entry, its stored features)`` within ``radius`` places of ``entry``, nearest first.

        Only entries of ``entry``'s own source (its traverse) below ``limit`` (default: all;
        the node: the entries its search could return) and with stored features.
        """
        store, sources = self.db.local_features, self.db.source_ids
        if store is None or not 0 <= entry < len(self.db):
            return []
        end = min(len(self.db), len(store), len(self.db) if limit is None else int(limit))
        out = []
        for step in range(1, int(radius) + 1):
            for held in (entry + step, entry - step):
                if 0 <= held < end and sources[held] == sources[entry]:
                    out.append((held, self.features(held)))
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

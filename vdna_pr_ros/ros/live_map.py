"""The node's searchable map: a prebuilt map from ``vdna-pr-map`` plus entries added online.

Entries are numbered in insertion order, prebuilt ones first, so "entries older than a gap"
is a prefix of the index and the search restricts itself with ``max_entry`` inside FAISS.
Persistence goes through :class:`vdna_pr_ros.maps.map_db.MapDatabase`, so a map saved by the
node loads in the offline tools and the other way round.
"""

from __future__ import annotations

import logging
from pathlib import Path
import uuid

import numpy as np

from vdna_pr_ros.artefacts import require_match
from vdna_pr_ros.maps.search import SearchIndex
from vdna_pr_ros.vdna.calibration import Calibration

LOG = logging.getLogger(__name__)
#: Keys of a descriptor config that must agree between the map and the node.
COMPAT_HINT = ('rebuild the map with vdna-pr-map using the node\'s backbone, calibration and '
               'descriptor parameters, or set those parameters to the map\'s')


def _grow(array: np.ndarray, rows: np.ndarray) -> np.ndarray:
    return np.concatenate([array, rows.astype(array.dtype, copy=False)])


class LiveMap:
    """Descriptors, per-entry stamps / poses / origin, and an incremental search index."""

    def __init__(self, descriptor_config: dict, calibration: Calibration | None,
                 db: object | None = None) -> None:
        """Create an empty map, or wrap a loaded MapDatabase ``db``."""
        self.descriptor_config = dict(descriptor_config)
        self.calibration = calibration
        self.db = db
        self.index: SearchIndex | None = None
        self.stamps = np.zeros(0, np.int64)
        self.window_stamps: list[list[int]] = []
        self.poses = np.zeros((0, 7), np.float64)
        self.n_prebuilt = 0
        self._online_cummax = np.zeros(0, np.int64)
        self.revision = 0
        self.map_id = uuid.uuid4().hex[:16]
        self.thumbs: np.ndarray | None = None

    def __len__(self) -> int:
        """Return the number of entries."""
        return int(self.stamps.size)

    # -- construction -----------------------------------------------------------------------
    @classmethod
    def empty(cls, descriptor_config: dict, calibration: Calibration) -> 'LiveMap':
        """A map with no entries (online loop closure from scratch)."""
        return cls(descriptor_config, calibration)

    @classmethod
    def read(cls, path: str | Path) -> 'LiveMap':
        """Load a map file (raises ArtefactFormatError when missing, corrupt or foreign)."""
        from vdna_pr_ros.maps import map_db
        db = map_db.MapDatabase.load(path)
        live = cls(db.descriptor_config, map_db.stored_calibration(db), db)
        live._take(db)
        return live

    def _take(self, db: object) -> None:
        from vdna_pr_ros.maps import map_db
        desc, stamps, window_stamps, poses, thumbs, map_id = map_db.live_view(db)
        self.index = db.index()
        self.stamps = np.asarray(stamps, np.int64)
        self.window_stamps = [list(map(int, w)) for w in window_stamps]
        self.poses = np.asarray(poses, np.float64)
        self.thumbs = thumbs
        self.n_prebuilt = len(self.stamps)
        self.map_id = map_id
        self.dim = desc.shape[1]

    def check(self, expected: dict) -> None:
        """Fail unless the map was built with the node's descriptor config."""
        for key, value in expected.items():
            require_match(f'map {key}', value, self.descriptor_config.get(key), COMPAT_HINT)

    # -- search -----------------------------------------------------------------------------
    def searchable(self, query_stamp_ns: int, exclude_ns: int, exclude_entries: int) -> int:
        """Entries a query may match: every prebuilt one plus online ones old enough.

        An online entry is searchable when its stamp is at least ``exclude_ns`` before the query
        and it is not among the newest ``exclude_entries`` online entries. A running maximum of
        the stamps keeps this a prefix even if stamps jumped back.
        """
        n_online = self._online_cummax.size
        old_enough = int(np.searchsorted(self._online_cummax, query_stamp_ns - exclude_ns,
                                         side='right'))
        return self.n_prebuilt + max(0, min(old_enough, n_online - exclude_entries))

    def search(self, query: np.ndarray, k: int, max_entry: int) -> list[dict]:
        """Best-first candidates among entries ``< max_entry``."""
        if self.index is None or max_entry <= 0:
            return []
        dist, idx = self.index.search(query, min(k, max_entry), max_entry=max_entry)
        out = []
        for d, i in zip(dist[0], idx[0]):
            if i < 0:
                continue
            pose = self.poses[i]
            out.append({'entry': int(i), 'stamp_ns': int(self.stamps[i]), 'distance': float(d),
                        'origin': 'map' if i < self.n_prebuilt else 'online',
                        'pose': pose if np.isfinite(pose[:3]).all() else None})
        return out

    # -- online -----------------------------------------------------------------------------
    def add(self, descriptor: np.ndarray, window_stamps: list[int],
            pose: np.ndarray | None) -> int:
        """Append one online entry (stamped by its newest frame); return its index."""
        descriptor = np.asarray(descriptor, np.float32).reshape(1, -1)
        if self.index is None:
            self.index = SearchIndex(descriptor.shape[1], kind='auto')
        self.index.add(descriptor)
        stamp = int(window_stamps[-1])
        self.stamps = _grow(self.stamps, np.array([stamp]))
        self.window_stamps.append([int(s) for s in window_stamps])
        row = np.full((1, 7), np.nan)
        if pose is not None:
            row[0, :len(pose)] = np.asarray(pose, np.float64)[:7]
        self.poses = _grow(self.poses, row)
        last = self._online_cummax[-1] if self._online_cummax.size else stamp
        self._online_cummax = _grow(self._online_cummax, np.array([max(last, stamp)]))
        self.revision += 1
        return len(self) - 1

    def info(self, searched: int, frame_id: str) -> dict:
        """The ``map`` block of a candidates document."""
        return {'id': self.map_id, 'version': self.revision, 'size': len(self),
                'searched': int(searched), 'frame_id': frame_id}

    def thumbnail(self, entry: int) -> np.ndarray | None:
        """RGB thumbnail stored with a prebuilt entry, if the map has them."""
        if self.thumbs is None or entry >= self.n_prebuilt:
            return None
        return np.asarray(self.thumbs[entry])

    def save(self, path: str | Path) -> None:
        """Write every entry (prebuilt and online) as a map file, atomically."""
        from vdna_pr_ros.maps import map_db
        map_db.save_live(self, path)

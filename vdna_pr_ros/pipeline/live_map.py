"""
The node's searchable map: a prebuilt map from ``vdna-pr-map`` plus entries added online.

Entries are numbered in insertion order, prebuilt ones first, so "entries older than a gap"
is a prefix of the entry numbers and the search restricts itself with ``max_entry`` inside
FAISS. Storage is a :class:`~vdna_pr_ros.maps.map_db.MapDatabase`, so a map saved by the node
loads in the offline tools and the other way round.
"""

from __future__ import annotations

import logging
from pathlib import Path
import tempfile
import time
from typing import Callable
import uuid

import numpy as np

from vdna_pr_ros.errors import ArtefactFormatError, ConfigError, OutputError
from vdna_pr_ros.maps.entries import EntryMeta
from vdna_pr_ros.maps.map_db import MapDatabase
from vdna_pr_ros.maps.map_file import stored_map_id
from vdna_pr_ros.maps.search import SearchIndex

LOG = logging.getLogger(__name__)
#: ``source`` recorded for entries the node adds.
ONLINE_SOURCE = 'vpr_node (online)'


class LiveMap:
    """A MapDatabase (created by the first online entry if none was loaded) plus bookkeeping."""

    def __init__(self, db: MapDatabase | None, descriptor_config: dict, path: str = '') -> None:
        """Wrap a loaded map, or start an empty one (``db`` None)."""
        self.db = db
        self.path = path
        self.descriptor_config = dict(descriptor_config)
        self.n_prebuilt = len(db) if db is not None else 0
        self.map_id = db.map_id if db is not None else str(uuid.uuid4())
        #: Ids of every version of this map (loaded, saved): files holding one may be replaced.
        self.lineage = {self.map_id}
        self.revision = 0
        self.topic = ''
        self.index_kind, self.approx_above = 'auto', 5000
        # Domain normalisation: the index then holds normalised vectors (its own index).
        self.transform: Callable[[np.ndarray], np.ndarray] | None = None
        self._normalised_index: SearchIndex | None = None
        # Running maximum of the online entries' stamps: keeps "old enough" a prefix.
        self._cummax = np.zeros(64, np.int64)
        self._n_online = 0

    def __len__(self) -> int:
        """Return the number of entries."""
        return len(self.db) if self.db is not None else 0

    @classmethod
    def read(cls, path: str | Path) -> 'LiveMap':
        """Load a map file (ArtefactFormatError when missing, corrupt or of another kind)."""
        db = MapDatabase.load(path)
        return cls(db, db.descriptor_config, str(path))

    def check(self, expected: dict) -> None:
        """Fail unless the map was built with the node's descriptor settings."""
        if self.db is not None:
            self.db.check_compatible(expected, f'map file {self.path!r}')

    # -- search -----------------------------------------------------------------------------
    def configure_index(self, kind: str, approx_above: int,
                        transform: Callable[[np.ndarray], np.ndarray] | None = None) -> None:
        """
        Choose the search index; build it now (an approximate one trains here, once).

        With ``transform`` (the map side of a domain normalisation) the index holds the
        transformed entries, and online entries are added in the normalised form they were
        searched with (see :meth:`add`).
        """
        self.index_kind, self.approx_above = kind, int(approx_above)
        self.transform, self._normalised_index = transform, None
        if self.db is not None and len(self.db):
            self._index()

    def _index(self):
        if self.transform is None:
            # MapDatabase keeps one index in sync with appends; same settings, same index.
            return self.db.index(kind=self.index_kind, auto_threshold=self.approx_above)
        if self._normalised_index is None:
            vectors = self.transform(self.db.descriptors)
            index = SearchIndex(vectors.shape[1], kind=self.index_kind,
                                auto_threshold=self.approx_above)
            index.add(vectors)
            self._normalised_index = index
        return self._normalised_index

    def search_arrays(self, query: np.ndarray, k: int,
                      max_entry: int) -> tuple[np.ndarray, np.ndarray]:
        """``(distances (1, k), entries (1, k))`` among entries ``< max_entry``."""
        if self.db is None or max_entry <= 0:
            return np.full((1, 0), np.inf), np.full((1, 0), -1, np.int64)
        return self._index().search(query, min(k, max_entry), max_entry=max_entry)

    def describe(self, entries: np.ndarray, distances: np.ndarray,
                 extra: dict[str, np.ndarray] | None = None) -> list[dict]:
        """Candidate dicts (entry, stamp_ns, distance, origin, pose, + ``extra`` columns)."""
        entries = np.asarray(entries, np.int64)
        stamps = self.db.stamps_ns[entries, -1]
        poses = self.db.poses[entries]
        out = []
        for row, (i, s, d, p) in enumerate(zip(entries, stamps, distances, poses)):
            cand = {'entry': int(i), 'stamp_ns': int(s),
                    'distance': float(d) if np.isfinite(d) else None,
                    'origin': 'map' if i < self.n_prebuilt else 'online',
                    'pose': p if np.isfinite(p[:3]).all() else None}
            for key, values in (extra or {}).items():
                cand[key] = float(values[row])
            out.append(cand)
        return out

    def searchable(self, query_stamp_ns: int, exclude_ns: int, exclude_entries: int) -> int:
        """
        Entries a query may match: every prebuilt one plus the online ones old enough.

        An online entry qualifies when its newest frame is at least ``exclude_ns`` older than
        the query and it is not among the newest ``exclude_entries`` online entries.
        """
        n_online = self._n_online
        old = int(np.searchsorted(self._cummax[:n_online], query_stamp_ns - exclude_ns,
                                  side='right'))
        return self.n_prebuilt + max(0, min(old, n_online - exclude_entries))

    def search(self, query: np.ndarray, k: int, max_entry: int) -> list[dict]:
        """Best-first candidates among entries ``< max_entry``."""
        if self.db is None or max_entry <= 0:
            return []
        query = self.db.project(query, 'query descriptor')  # compact maps: same projection
        dist, idx = self._index().search(query, min(k, max_entry), max_entry=max_entry)
        keep = idx[0] >= 0
        idx, dist = idx[0][keep], dist[0][keep]
        stamps = self.db.stamps_ns[idx, -1]
        poses = self.db.poses[idx]
        return [{'entry': int(i), 'stamp_ns': int(s), 'distance': float(d),
                 'origin': 'map' if i < self.n_prebuilt else 'online',
                 'pose': p if np.isfinite(p[:3]).all() else None}
                for i, s, d, p in zip(idx, stamps, dist, poses)]

    # -- online -----------------------------------------------------------------------------
    def add(self, descriptor: np.ndarray, window_stamps: list[int],
            pose: np.ndarray | None, normalised: np.ndarray | None = None) -> int:
        """
        Append one window (stamped by its newest frame); return its entry number.

        ``normalised``: the window as it was searched (query-side normalisation); the
        normalised index stores that, the map file the raw descriptor.
        """
        descriptor = np.asarray(descriptor, np.float32).reshape(-1)
        if self.transform is not None and self.db is not None and len(self.db):
            index = self._index()
            index.add(normalised if normalised is not None else self.transform(descriptor[None]))
        if self.db is None:
            self.db = MapDatabase(descriptor.size, len(window_stamps), self.descriptor_config,
                                  notes='built online by vpr_node', map_id=self.map_id)
        position = orientation = None
        if pose is not None and np.isfinite(pose[:3]).all():
            position = [float(v) for v in pose[:3]]
            if len(pose) >= 7 and np.isfinite(pose[3:7]).all():
                orientation = [float(v) for v in pose[3:7]]
        entry = self.db.append(descriptor, EntryMeta(
            stamps_ns=[int(s) for s in window_stamps], source=ONLINE_SOURCE, topic=self.topic,
            position=position, orientation=orientation))
        stamp = int(window_stamps[-1])
        n = self._n_online
        if n == self._cummax.size:
            self._cummax = np.concatenate([self._cummax, np.zeros_like(self._cummax)])
        self._cummax[n] = max(int(self._cummax[n - 1]), stamp) if n else stamp
        self._n_online = n + 1
        self.revision += 1
        return entry

    def info(self, searched: int, frame_id: str) -> dict:
        """Return the ``map`` block of a candidates document."""
        return {'id': self.map_id, 'version': self.revision, 'size': len(self),
                'searched': int(searched), 'frame_id': frame_id}

    def foreign_map(self, path: str | Path) -> str | None:
        """Describe what ``path`` holds when it is not a version of this map (else None)."""
        try:
            found = stored_map_id(path)
        except ArtefactFormatError as err:
            return f'a file that is not a readable map ({err})'
        if found is None or found in self.lineage:
            return None
        return f'another map (id {found})'

    def save(self, path: str | Path, overwrite: bool = False) -> None:
        """
        Write every entry (prebuilt and online) as a map file, atomically, under a new id.

        Refuses (MapOverwriteError) a path holding another map or another file unless
        ``overwrite``; any failure leaves the file there and the map in memory unchanged.
        """
        if self.db is None:
            raise ConfigError(f'the map is empty: nothing to save to {str(path)!r} yet')
        foreign = None if overwrite else self.foreign_map(path)
        if foreign:
            raise MapOverwriteError(
                f'{str(path)!r} holds {foreign}, not a version of this map ({self.map_id}); '
                'not overwritten: set node.overwrite_map:=true to replace it, or save elsewhere')
        self.db.save(path)
        self.map_id = self.db.map_id
        self.lineage.add(self.map_id)


class MapOverwriteError(OutputError):
    """The save path holds another map (or another file) and overwriting was not allowed."""


def rescue_path(map_id: str, now: float | None = None) -> Path:
    """Where a map goes when its own path cannot be written at shutdown (temporary folder)."""
    stamp = time.strftime('%Y%m%dT%H%M%SZ', time.gmtime(now))
    return Path(tempfile.gettempdir()) / f'vpr_node-rescue-{stamp}-{map_id[:8]}.pt'


def backup_path(path: str | Path, now: float | None = None) -> Path:
    """``<stem>.<UTC time>.pt`` beside ``path``: where a refused shutdown save goes instead."""
    path = Path(path)
    stamp = time.strftime('%Y%m%dT%H%M%SZ', time.gmtime(now))
    return path.with_name(f'{path.stem}.{stamp}{path.suffix or ".pt"}')

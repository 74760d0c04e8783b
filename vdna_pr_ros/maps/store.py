"""
Map stores: where a map's entries live, for one robot or a fleet, behind one interface.

Two backends, chosen by URI (:func:`open_store`):

``file:PATH`` or a plain ``PATH`` (``.pt``)
    :class:`FileStore`: today's map file (:class:`~vdna_pr_ros.maps.map_db.MapDatabase`, FAISS
    search in process); :meth:`MapStore.flush` writes it atomically. One process owns it.
``milvus:PATH.db`` / ``milvus:http://HOST:PORT`` (``#collection`` optional)
    ``MilvusStore`` (:mod:`vdna_pr_ros.maps.milvus_store`): a Milvus collection through
    pymilvus. A ``.db`` path is the embedded engine (milvus-lite, in process; one process at a
    time); an ``http`` URI is a server: ``milvus-lite server`` on one machine (what the
    two-robot test runs on localhost), or a Milvus standalone/cluster for a fleet, with the
    same code. Several processes may write to a server at once. Either is reopened by later
    sessions (its entries stay searchable).

Every entry carries the robot and session that recorded it, the stamps of its window and its
pose; :class:`StoreFilter` restricts a search by them (e.g. only other robots, or not this
robot's own recent past). The store's first writer records the descriptor settings (dim, L, the
``descriptor_config`` compatibility keys, the compact projection's id); later clients with other
settings fail at open with the differing keys.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from vdna_pr_ros.errors import ConfigError
from vdna_pr_ros.maps.compact import CompactProjection
from vdna_pr_ros.maps.map_db import MapDatabase
from vdna_pr_ros.maps.milvus_store import MilvusStore
from vdna_pr_ros.maps.store_base import (  # noqa: F401 (the store interface, re-exported)
    check_record, Hit, MapStore, store_record, StoreFilter)

LOG = logging.getLogger(__name__)

SCHEMES = ('file', 'milvus')
DEFAULT_COLLECTION = 'vdna_pr_map'


def _pose_or_none(row: np.ndarray) -> tuple[float, ...] | None:
    return tuple(float(v) for v in row) if np.isfinite(row[:3]).all() else None


class FileStore(MapStore):
    """A map file (MapDatabase) with FAISS search; written by :meth:`flush`."""

    def __init__(self, path: str | Path, db: MapDatabase) -> None:
        """Wrap ``db``, saved to ``path``."""
        super().__init__(db.dim, db.seq_len, db.projection)
        self.path, self.db = Path(path), db

    def add(self, descriptors, stamps_ns, *, robot, session, poses=None, source=''):
        """Append to the map (see MapStore.add)."""
        x = self.prepare(descriptors, 'store descriptors')
        return list(self.db.extend(x, self._stamps(stamps_ns, len(x)), source=source,
                                   poses=poses, robot=robot, session=session))

    def allowed(self, where: StoreFilter | None) -> np.ndarray | None:
        """Bool mask of admissible entries (vectorised over the metadata arrays)."""
        if where is None or where == StoreFilter():
            return None
        db = self.db
        mask = np.ones(len(db), bool)
        if where.only_robots:
            mask &= db.label_mask('robot', where.only_robots)
        if where.exclude_robots:
            mask &= ~db.label_mask('robot', where.exclude_robots)
        if where.only_sessions:
            mask &= db.label_mask('session', where.only_sessions)
        if where.recent_robot and where.newest_ns is not None:
            mask &= ~(db.label_mask('robot', [where.recent_robot])
                      & (db.stamps_ns[:, -1] > where.newest_ns))
        return mask

    def search(self, queries, k, where=None):
        """Search with FAISS, filtered by a bitmap (see MapStore.search)."""
        q = self.prepare(queries, 'queries')
        if len(self.db) == 0:
            return [[] for _ in range(len(q))]
        dist, idx = self.db.index().search(q, k, allowed=self.allowed(where))
        robots, sessions = self.db.label_ids('robot'), self.db.label_ids('session')
        names = self.db.label_names('robot'), self.db.label_names('session')
        out = []
        for drow, irow in zip(dist, idx):
            out.append([Hit(int(i), float(d), names[0][robots[i]], names[1][sessions[i]],
                            int(self.db.stamps_ns[i, -1]), _pose_or_none(self.db.poses[i]))
                        for d, i in zip(drow, irow) if i >= 0])
        return out

    def __len__(self) -> int:
        """Return the number of entries."""
        return len(self.db)

    def flush(self) -> None:
        """Write the map file atomically."""
        self.db.save(self.path)


def parse_uri(uri: str) -> tuple[str, str, str]:
    """``(scheme, location, collection)`` of a store URI; plain paths are files."""
    scheme, sep, rest = uri.partition(':')
    if not sep or scheme not in SCHEMES:
        if sep and '/' not in scheme and len(scheme) > 1 and scheme not in SCHEMES:
            raise ConfigError(f'map store {uri!r}: unknown scheme {scheme!r}; expected one of '
                              f'{SCHEMES} (file:map.pt, milvus:fleet.db, '
                              'milvus:http://127.0.0.1:19530)')
        return 'file', uri, ''
    location, _, collection = rest.partition('#')
    if not location:
        raise ConfigError(f'map store {uri!r}: nothing after {scheme + ":"!r}')
    return scheme, location, collection or DEFAULT_COLLECTION


def open_store(uri: str, *, dim: int, seq_len: int, descriptor_config: dict,
               compat: dict, projection: CompactProjection | None = None) -> MapStore:
    """
    Open (or create) the store at ``uri`` for descriptors of these settings.

    ``compat`` are the descriptor_config keys that must agree (``maps.build.compat_subset``);
    ``descriptor_config`` is the full record kept by a new map file.
    """
    scheme, location, collection = parse_uri(uri)
    record = store_record(dim, seq_len, compat, projection)
    if scheme == 'file':
        path = Path(location)
        if path.exists():
            db = MapDatabase.load(path)
            found = store_record(db.dim, db.seq_len, db.descriptor_config, db.projection)
            check_record(found, record, f'map file {str(path)!r}')
        else:
            db = MapDatabase(dim, seq_len, descriptor_config, projection=projection,
                             notes='map store')
        return FileStore(path, db)
    return MilvusStore(location, collection, record, projection)

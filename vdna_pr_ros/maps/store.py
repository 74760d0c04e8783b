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

from abc import ABC, abstractmethod
from dataclasses import dataclass
import json
import logging
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from vdna_pr_ros.errors import ConfigError, IncompatibleArtefactError
from vdna_pr_ros.maps.compact import CompactProjection
from vdna_pr_ros.maps.map_db import MapDatabase
from vdna_pr_ros.maps.search import as_descriptor_matrix

LOG = logging.getLogger(__name__)

SCHEMES = ('file', 'milvus')
DEFAULT_COLLECTION = 'vdna_pr_map'


@dataclass(frozen=True)
class StoreFilter:
    """Which entries a query may match (all empty: every entry)."""

    #: Only entries of these robots.
    only_robots: tuple[str, ...] = ()
    #: No entries of these robots.
    exclude_robots: tuple[str, ...] = ()
    #: Only entries of these sessions.
    only_sessions: tuple[str, ...] = ()
    #: Hide the entries of ``recent_robot`` whose newest frame is after ``newest_ns``.
    recent_robot: str = ''
    newest_ns: int | None = None


@dataclass(frozen=True)
class Hit:
    """One search result."""

    entry: int
    distance: float
    robot: str
    session: str
    stamp_ns: int
    #: ``(x, y, z, qx, qy, qz, qw)`` or None when unknown.
    pose: tuple[float, ...] | None


def store_record(dim: int, seq_len: int, compat: dict,
                 projection: CompactProjection | None) -> dict:
    """Return what must agree between the clients of one store."""
    return {'dim': int(dim), 'seq_len': int(seq_len), 'compat': dict(compat),
            'projection_id': projection.projection_id if projection is not None else ''}


def check_record(found: dict, expected: dict, where: str) -> None:
    """Raise IncompatibleArtefactError listing every setting that differs."""
    diffs = [f'{k}: store has {found.get(k)!r}, this client {v!r}'
             for k, v in expected.items() if k != 'compat' and found.get(k) != v]
    have = found.get('compat', {})
    diffs += [f'{k}: store has {have.get(k)!r}, this client {v!r}'
              for k, v in expected['compat'].items() if have.get(k, v) != v]
    if diffs:
        raise IncompatibleArtefactError(
            f'{where} holds descriptors made with other settings: ' + '; '.join(diffs)
            + '. Use a store (or collection) of its own for these settings.')


class MapStore(ABC):
    """Entries with robot/session/stamps/pose; filtered L2 search."""

    def __init__(self, dim: int, seq_len: int, projection: CompactProjection | None) -> None:
        """Remember the descriptor space (map-space ``dim``; full ones are projected)."""
        self.dim, self.seq_len, self.projection = int(dim), int(seq_len), projection

    def prepare(self, descriptors: Any, what: str) -> np.ndarray:
        """Map-space float32 ``(n, dim)``: full descriptors go through the projection."""
        proj = self.projection
        if proj is not None and np.shape(descriptors)[-1:] == (proj.in_dim,):
            return proj.apply(descriptors)
        return as_descriptor_matrix(descriptors, self.dim, what)

    def _stamps(self, stamps_ns: Any, n: int) -> np.ndarray:
        arr = np.asarray(stamps_ns, np.int64).reshape(n, -1)
        if arr.shape != (n, self.seq_len):
            raise IncompatibleArtefactError(f'stamps: expected ({n}, {self.seq_len}) (entries, '
                                            f'frames per window), got {arr.shape}')
        return arr

    @abstractmethod
    def add(self, descriptors: Any, stamps_ns: Any, *, robot: str, session: str,
            poses: Any = None, source: str = '') -> list[int]:
        """Append n windows; ``poses`` (n, 7) with NaN rows where unknown; return entry ids."""

    @abstractmethod
    def search(self, queries: Any, k: int,
               where: StoreFilter | None = None) -> list[list[Hit]]:
        """Best-first hits of each query among the entries ``where`` admits."""

    @abstractmethod
    def __len__(self) -> int:
        """Return the number of entries."""

    def begin_session(self, robot: str, session: str, map_id: str = '') -> list[dict]:
        """Record this session in the store; return the robot's earlier session records."""
        return []

    def flush(self) -> None:
        """Make written entries durable (and visible to other clients)."""

    def close(self) -> None:
        """Flush and release the backend."""
        self.flush()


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


def _string_list(values: Sequence[str]) -> str:
    return '[' + ', '.join(json.dumps(str(v)) for v in values) + ']'


def milvus_filter(where: StoreFilter | None) -> str:
    """Return the Milvus boolean expression of a filter ('' = everything)."""
    if where is None:
        return ''
    terms = []
    if where.only_robots:
        terms.append(f'robot in {_string_list(where.only_robots)}')
    if where.exclude_robots:
        terms.append(f'robot not in {_string_list(where.exclude_robots)}')
    if where.only_sessions:
        terms.append(f'session in {_string_list(where.only_sessions)}')
    if where.recent_robot and where.newest_ns is not None:
        terms.append(f'not (robot == {json.dumps(where.recent_robot)} and '
                     f'stamp_ns > {int(where.newest_ns)})')
    return ' and '.join(f'({t})' for t in terms)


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
    from vdna_pr_ros.maps.milvus_store import MilvusStore  # pymilvus only when asked for

    return MilvusStore(location, collection, record, projection)

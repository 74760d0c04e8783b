"""The interface of map stores (:mod:`vdna_pr_ros.maps.store`): filters, hits, the record."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

import numpy as np

from vdna_pr_ros.errors import IncompatibleArtefactError
from vdna_pr_ros.maps.compact import CompactProjection
from vdna_pr_ros.maps.search import as_descriptor_matrix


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

"""
The node's link to a shared map store (``node.map_store``): one robot among several.

Online windows go to the store tagged with this robot and session; a query searches the store
for other robots' entries and this robot's own entries older than ``node.exclude_recent_s``
(or only other robots', ``node.store_other_robots_only``). Candidates come back as the same
dicts as the node's own map gives (origin ``store``, plus ``robot`` and ``session``), so the
node merges both by distance.
"""

from __future__ import annotations

import datetime
import logging
import time

import numpy as np

from vdna_pr_ros.maps.compact import CompactProjection
from vdna_pr_ros.maps.store import MapStore, open_store, StoreFilter

LOG = logging.getLogger(__name__)
#: Seconds between refreshes of the store's entry count (a query on a server).
SIZE_REFRESH_S = 1.0


class StoreLink:
    """A MapStore plus this node's robot/session and its filters."""

    def __init__(self, uri: str, *, dim: int, seq_len: int, record: dict, compat: dict,
                 projection: CompactProjection | None, robot: str, session: str = '',
                 map_id: str = '') -> None:
        """Open (or create) the store and record this session; fails on other settings."""
        self.uri, self.robot = uri, robot or 'robot'
        now = datetime.datetime.now(datetime.timezone.utc).strftime('%Y%m%dT%H%M%SZ')
        self.session = session or f'{self.robot}@{now}'
        self.store: MapStore = open_store(uri, dim=dim, seq_len=seq_len,
                                          descriptor_config=record, compat=compat,
                                          projection=projection)
        earlier = self.store.begin_session(self.robot, self.session, map_id)
        if earlier:
            maps = sorted({s.get('map_id', '') for s in earlier} - {''})
            LOG.info('map store %s: robot %r resumes after %d earlier session(s) (last %r, '
                     'map id(s) %s); their entries stay searchable', uri, self.robot,
                     len(earlier), earlier[-1].get('session'), maps or 'none')
        self.added = 0
        self._size, self._size_at = len(self.store), time.monotonic()
        LOG.info('map store %s: %d entries; this node writes as robot %r, session %r', uri,
                 self._size, self.robot, self.session)

    def search(self, query: np.ndarray, k: int, stamp_ns: int, exclude_ns: int,
               other_robots_only: bool) -> list[dict]:
        """Candidates among other robots' entries and this robot's old enough ones."""
        where = StoreFilter(exclude_robots=(self.robot,) if other_robots_only else (),
                            recent_robot=self.robot, newest_ns=int(stamp_ns) - int(exclude_ns))
        hits = self.store.search(query, k, where)[0]
        return [{'entry': h.entry, 'stamp_ns': h.stamp_ns, 'distance': h.distance,
                 'origin': 'store', 'pose': None if h.pose is None else np.asarray(h.pose),
                 'robot': h.robot, 'session': h.session} for h in hits]

    def add(self, descriptor: np.ndarray, window_stamps: list[int],
            pose: np.ndarray | None) -> int:
        """Store one window of this robot; return its entry id."""
        row = np.full((1, 7), np.nan)
        if pose is not None and np.isfinite(pose[:3]).all():
            row[0, :3] = pose[:3]
            row[0, 3:] = pose[3:7] if len(pose) >= 7 and np.isfinite(pose[3:7]).all() \
                else (0.0, 0.0, 0.0, 1.0)
        entry = self.store.add(np.asarray(descriptor, np.float32).reshape(1, -1),
                               [list(window_stamps)], robot=self.robot, session=self.session,
                               poses=row, source='vpr_node (online)')[0]
        self.added += 1
        self._size += 1
        return entry

    def size(self) -> int:
        """Entries in the store (other robots' included), refreshed at most once a second."""
        if time.monotonic() - self._size_at > SIZE_REFRESH_S:
            self._size, self._size_at = len(self.store), time.monotonic()
        return self._size

    def close(self) -> None:
        """Flush (a file store is written) and disconnect."""
        self.store.close()

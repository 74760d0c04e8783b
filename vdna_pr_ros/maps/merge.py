"""
Multi-session and multi-robot maps: merge map files, or copy them into a map store.

Maps merge only when their descriptors are comparable: same dimension and L, the same
``descriptor_config`` compatibility keys (:data:`vdna_pr_ros.maps.build.COMPAT_KEYS`:
backbone, calibration, method, ...), and, for compact maps, the same projection (a
projection fitted on another traverse spans other directions). Every entry keeps its robot
and session labels; entries without one take the label given for their map (by default the
map's id for the session), so filters can tell the sessions apart after the merge.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from vdna_pr_ros.errors import ConfigError, IncompatibleArtefactError
from vdna_pr_ros.maps.build import compat_subset
from vdna_pr_ros.maps.entries import LABELS
from vdna_pr_ros.maps.map_db import MapDatabase
from vdna_pr_ros.maps.store import MapStore

#: Entries copied into a store per request.
STORE_BATCH = 1024


def check_mergeable(base: MapDatabase, other: MapDatabase, where: str) -> None:
    """Raise IncompatibleArtefactError unless ``other``'s entries can join ``base``."""
    ids = [None if m.projection is None else m.projection.projection_id for m in (base, other)]
    if ids[0] != ids[1]:
        raise IncompatibleArtefactError(
            f"{where}: compact projection {ids[1]} differs from the first map's {ids[0]}; "
            'merge the full maps, then make the merged map compact')
    if (other.dim, other.seq_len) != (base.dim, base.seq_len):
        raise IncompatibleArtefactError(
            f'{where}: descriptors of dim {other.dim}, L={other.seq_len}; the first map has '
            f'dim {base.dim}, L={base.seq_len}')
    base.check_compatible(compat_subset(other.descriptor_config), where)


def entry_labels(db: MapDatabase, which: str, fallback: str) -> list[str]:
    """Per-entry robot/session names, ``fallback`` where unknown."""
    names = np.asarray(db.label_names(which) or [''], object)
    values = names[db.label_ids(which)] if len(db) else np.zeros(0, object)
    return [str(v) or fallback for v in values]


def _per_entry_names(names: Sequence[str], ids: np.ndarray) -> list[str]:
    return [str(v) for v in np.asarray(list(names) or [''], object)[ids]]


def merge_maps(maps: Sequence[MapDatabase], robots: Sequence[str] = (),
               sessions: Sequence[str] = (), notes: str = '') -> MapDatabase:
    """Concatenate compatible maps (in order); see the module docstring for labels."""
    if not maps:
        raise ConfigError('nothing to merge: give at least one map')
    for what, values in (('robots', robots), ('sessions', sessions)):
        if values and len(values) != len(maps):
            raise ConfigError(f'{len(values)} {what} for {len(maps)} maps; give one per map')
    first = maps[0]
    out = MapDatabase(first.dim, first.seq_len, first.descriptor_config,
                      projection=first.projection, notes=notes or f'merged from {len(maps)} maps')
    for i, db in enumerate(maps):
        check_mergeable(first, db, f'map {i + 1} ({db.map_id})')
        fallback = {'robot': robots[i] if robots else '',
                    'session': sessions[i] if sessions else db.map_id}
        labels = {k: entry_labels(db, k, fallback[k]) for k in LABELS}
        out.extend(db.descriptors, db.stamps_ns,
                   source=_per_entry_names(db.source_names, db.source_ids),
                   topic=_per_entry_names(db.topic_names, db.topic_ids),
                   frame_names=db.frame_names, frame_indices=db.frame_indices, poses=db.poses,
                   **labels)
        if db.local_features is not None:  # geometric verification's features come along
            start, feats = len(out) - len(db), db.local_features
            out.attach_local_features(feats.info, {start + j: feats.get(j)
                                                   for j in range(len(db))})
    return out


def copy_to_store(db: MapDatabase, store: MapStore, robot: str = '',
                  session: str = '') -> int:
    """Append every entry of ``db`` to ``store`` (batched); return the number copied."""
    if db.projection is not None and (store.projection is None or
                                      store.projection.projection_id
                                      != db.projection.projection_id):
        raise IncompatibleArtefactError(
            f'map {db.map_id} is compact (projection {db.projection.projection_id}); the store '
            f'was opened without the same projection')
    robots = entry_labels(db, 'robot', robot)
    sessions = entry_labels(db, 'session', session or db.map_id)
    sources = _per_entry_names(db.source_names, db.source_ids)
    keys = np.array([f'{r}\0{s}\0{src}' for r, s, src in zip(robots, sessions, sources)])
    for start in range(0, len(db), STORE_BATCH):
        stop = min(start + STORE_BATCH, len(db))
        # one request per run of entries with the same robot, session and source
        bounds = np.flatnonzero(keys[start + 1:stop] != keys[start:stop - 1]) + start + 1
        for a, b in zip([start, *bounds], [*bounds, stop]):
            store.add(db.descriptors[a:b], db.stamps_ns[a:b], robot=robots[a],
                      session=sessions[a], poses=db.poses[a:b], source=sources[a])
    store.flush()
    return len(db)

"""
Map database: one descriptor per window of frames, its metadata, and a lazily built index.

Entry ``i`` is row ``i`` of every per-entry array (descriptors, stamps, frame names and
indices, poses, source / topic / robot / session ids); entries keep their insertion order.
Full descriptors given to a compact map (:mod:`vdna_pr_ros.maps.compact`) are projected on the
way in. The file format, saving and loading are in :mod:`vdna_pr_ros.maps.map_file`; the
per-entry records in :mod:`vdna_pr_ros.maps.entries`; local features per entry in
:mod:`vdna_pr_ros.maps.local_features`.
"""

from __future__ import annotations

import datetime
from typing import Any, Sequence
import uuid

import numpy as np
import torch

from vdna_pr_ros.errors import ConfigError, IncompatibleArtefactError
from vdna_pr_ros.maps.compact import CompactProjection, index_options
from vdna_pr_ros.maps.entries import (
    EntryMeta, GrowingRows, LABELS, MapEntry, name_codes, per_entry, plain_config, pose_array,
    readonly, window_array)
from vdna_pr_ros.maps.local_features import LocalFeatureStore
from vdna_pr_ros.maps.map_file import MapFile
from vdna_pr_ros.maps.search import as_descriptor_matrix, SearchIndex


class MapDatabase(MapFile):
    """Descriptors of a map traverse with per-entry metadata (see the module docstring)."""

    def __init__(self, dim: int, seq_len: int, descriptor_config: dict | None = None, *,
                 notes: str = '', map_id: str | None = None, created: str | None = None,
                 projection: CompactProjection | None = None) -> None:
        """Create an empty map for ``dim``-sized descriptors of ``seq_len``-frame windows."""
        for name, value in (('dim', dim), ('seq_len', seq_len)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise ConfigError(f'map {name} must be an integer >= 1, got {value!r}')
        if not isinstance(notes, str):
            raise ConfigError(f'map notes must be a string, got {notes!r}')
        self._dim, self._seq_len = int(dim), int(seq_len)
        if projection is not None and projection.out_dim != self._dim:
            raise ConfigError(f"map dim {dim} differs from its projection's output "
                              f'dimension {projection.out_dim}')
        #: Compact maps: the projection applied to full descriptors (None: full map).
        self.projection = projection
        self._config = plain_config(dict(descriptor_config or {}))
        self.notes = notes
        self.map_id = map_id or str(uuid.uuid4())
        #: Id the map had before its last save ('' for a map never saved or loaded).
        self.parent_id = ''
        self.created = created or datetime.datetime.now(datetime.timezone.utc).isoformat()
        self._desc = GrowingRows(np.zeros((0, self._dim), np.float32))
        self._stamps = GrowingRows(np.zeros((0, self._seq_len), np.int64))
        self._frame_idx = GrowingRows(np.zeros((0, self._seq_len), np.int64))
        self._names = GrowingRows(np.zeros((0, self._seq_len), object))
        self._poses = GrowingRows(np.zeros((0, 7), np.float64))
        self._source_ids = GrowingRows(np.zeros(0, np.int32))
        self._topic_ids = GrowingRows(np.zeros(0, np.int32))
        self._source_names: list[str] = []
        self._topic_names: list[str] = []
        # per-entry labels: robot and session ids into their name lists
        self._label_ids = {k: GrowingRows(np.zeros(0, np.int32)) for k in LABELS}
        self._label_names: dict[str, list[str]] = {k: [] for k in LABELS}
        self._index: SearchIndex | None = None
        self._index_key: tuple | None = None
        #: Domain statistics of the entries as ``(meta, arrays)`` (DomainStats.to_record).
        self.normalisation: tuple[dict, dict] | None = None
        #: Calibrated acceptance thresholds (plain values), empty when never calibrated.
        self.acceptance: dict = {}
        #: Local features per entry (None: the map has none; see attach_local_features).
        self.local_features: LocalFeatureStore | None = None

    # -- read access ------------------------------------------------------------------------
    def __len__(self) -> int:
        """Return the number of entries."""
        return self._desc.view.shape[0]

    def __repr__(self) -> str:
        """Summarise the map."""
        return (f'MapDatabase(id={self.map_id!r}, entries={len(self)}, dim={self._dim}, '
                f'seq_len={self._seq_len}, has_poses={self.has_poses})')

    @property
    def dim(self) -> int:
        """Descriptor dimension."""
        return self._dim

    @property
    def seq_len(self) -> int:
        """Frames per window (L)."""
        return self._seq_len

    @property
    def descriptor_config(self) -> dict:
        """Return a copy of the descriptor configuration the map was built with."""
        return plain_config(self._config)

    @property
    def descriptors(self) -> np.ndarray:
        """Descriptors, float32 (n, dim), as a read-only view."""
        return readonly(self._desc.view)

    @property
    def stamps_ns(self) -> np.ndarray:
        """Int64 (n, seq_len) frame stamps in nanoseconds."""
        return readonly(self._stamps.view)

    @property
    def frame_indices(self) -> np.ndarray:
        """Int64 (n, seq_len) frame indices within each source (-1: unknown)."""
        return readonly(self._frame_idx.view)

    @property
    def frame_names(self) -> np.ndarray:
        """Object (n, seq_len) array of frame names ('' when unknown)."""
        return readonly(self._names.view)

    @property
    def poses(self) -> np.ndarray:
        """Float64 (n, 7) ``x y z qx qy qz qw``; rows of NaN where unknown."""
        return readonly(self._poses.view)

    @property
    def pose_known(self) -> np.ndarray:
        """Bool (n,): whether each entry has a pose."""
        return ~np.isnan(self._poses.view[:, 0])

    @property
    def has_poses(self) -> bool:
        """Whether the map is non-empty and every entry has a pose."""
        return len(self) > 0 and bool(self.pose_known.all())

    @property
    def source_ids(self) -> np.ndarray:
        """Int32 (n,) index of each entry's source into :attr:`source_names`."""
        return readonly(self._source_ids.view)

    @property
    def source_names(self) -> tuple[str, ...]:
        """Distinct sources, in order of first appearance."""
        return tuple(self._source_names)

    @property
    def topic_ids(self) -> np.ndarray:
        """Int32 (n,) index of each entry's topic into :attr:`topic_names`."""
        return readonly(self._topic_ids.view)

    @property
    def topic_names(self) -> tuple[str, ...]:
        """Distinct topics, in order of first appearance."""
        return tuple(self._topic_names)

    def label_ids(self, which: str) -> np.ndarray:
        """Int32 (n,) ``'robot'`` or ``'session'`` id of each entry into label_names(which)."""
        return readonly(self._label_ids[which].view)

    def label_names(self, which: str) -> tuple[str, ...]:
        """Distinct robot (or session) names, in order of first appearance."""
        return tuple(self._label_names[which])

    def label_mask(self, which: str, names: Sequence[str]) -> np.ndarray:
        """Bool (n,): entries whose robot (or session) is one of ``names`` (vectorised)."""
        known = self._label_names[which]
        codes = np.array([known.index(n) for n in names if n in known], np.int32)
        return np.isin(self._label_ids[which].view, codes)

    def entry(self, i: int) -> MapEntry:
        """Return the metadata of entry ``i``."""
        n = len(self)
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)) or not 0 <= i < n:
            raise ConfigError(f'map entry {i!r} does not exist; the map has {n} entries')
        pose = self._poses.view[i]
        known = not np.isnan(pose[0])
        return MapEntry(
            index=int(i), stamps_ns=tuple(int(s) for s in self._stamps.view[i]),
            source=self._source_names[self._source_ids.view[i]],
            topic=self._topic_names[self._topic_ids.view[i]],
            frame_names=tuple(self._names.view[i]),
            frame_indices=tuple(int(s) for s in self._frame_idx.view[i]),
            position=tuple(float(v) for v in pose[:3]) if known else None,
            orientation=tuple(float(v) for v in pose[3:]) if known else None,
            **{k: self._label_names[k][self._label_ids[k].view[i]] for k in LABELS})

    def project(self, descriptors: Any, what: str = 'descriptors') -> np.ndarray:
        """
        Return descriptors in the map's space: full ones projected on a compact map.

        A compact map also accepts already projected (``dim``-sized) descriptors.
        """
        proj = self.projection
        if proj is not None and np.shape(descriptors)[-1:] == (proj.in_dim,):
            return proj.apply(descriptors)
        return as_descriptor_matrix(descriptors, self._dim, what)

    def with_projection(self, projection: CompactProjection) -> 'MapDatabase':
        """Return a compact copy of this (full) map: same entries, projected descriptors."""
        if self.projection is not None:
            raise ConfigError(f'map {self.map_id} is already compact ({self._dim} dims); '
                              f'project the full map instead')
        meta, tensors = self._payload()
        meta['dim'] = projection.out_dim
        tensors['descriptors'] = torch.from_numpy(projection.apply(self._desc.view))
        db = MapDatabase._from_payload(meta, tensors)
        db.projection = projection
        return db

    # -- adding -----------------------------------------------------------------------------
    def append(self, descriptor: Any, meta: EntryMeta) -> int:
        """Add one window's descriptor (dim,) and metadata; return its entry index."""
        pose = None
        if meta.position is not None:
            orient = (0.0, 0.0, 0.0, 1.0) if meta.orientation is None else meta.orientation
            pose = [[*meta.position, *orient]]
        self.extend(
            descriptor, [list(meta.stamps_ns)],
            source=meta.source, topic=meta.topic,
            frame_names=[list(meta.frame_names)] if len(meta.frame_names) else None,
            frame_indices=[list(meta.frame_indices)] if len(meta.frame_indices) else None,
            poses=pose, robot=meta.robot, session=meta.session)
        return len(self) - 1

    def extend(self, descriptors: Any, stamps_ns: Any, source: str | Sequence[str] = '',
               topic: str | Sequence[str] = '', frame_names: Any = None,
               frame_indices: Any = None, poses: Any = None, robot: str | Sequence[str] = '',
               session: str | Sequence[str] = '', adopt: bool = False) -> range:
        """
        Add n entries at once; arrays are (n, dim), (n, seq_len) and (n, 7); return indices.

        ``source``/``topic``/``robot``/``session``: one string for all entries or one per
        entry. Full descriptors are projected on a compact map. ``frame_names``,
        ``frame_indices`` and ``poses`` may be None (unknown); pose rows may be NaN.
        ``adopt``: an empty map keeps ``descriptors`` (float32, C-contiguous) as its storage
        instead of a copy; the caller must not change the array afterwards (map building:
        a whole traverse's windows are held once).
        """
        desc = self.project(descriptors, 'map descriptors')
        n = desc.shape[0]
        stamps = window_array(stamps_ns, n, self._seq_len, np.int64, 'stamps_ns')
        idx = (np.full((n, self._seq_len), -1, np.int64) if frame_indices is None
               else window_array(frame_indices, n, self._seq_len, np.int64,
                                 'frame_indices'))
        names = (np.full((n, self._seq_len), '', object) if frame_names is None
                 else window_array(frame_names, n, self._seq_len, object, 'frame_names'))
        pose_arr = pose_array(poses, n)
        src = name_codes(per_entry(source, n, 'source'), self._source_names)
        top = name_codes(per_entry(topic, n, 'topic'), self._topic_names)
        labels = {k: name_codes(per_entry(v, n, k), self._label_names[k])
                  for k, v in (('robot', robot), ('session', session))}
        start = len(self)
        if self._index is not None:
            self._index.add(desc)  # first: a failing add must leave the map unchanged
        for rows, new in ((self._desc, desc), (self._stamps, stamps), (self._frame_idx, idx),
                          (self._names, names.astype(str).astype(object)),
                          (self._poses, pose_arr), (self._source_ids, src),
                          (self._topic_ids, top),
                          *((self._label_ids[k], labels[k]) for k in LABELS)):
            rows.extend(new, adopt and rows is self._desc)
        if self.local_features is not None:
            self.local_features.pad_to(len(self))
        return range(start, start + n)

    def attach_local_features(self, info: dict, features: dict | None = None) -> None:
        """
        Store local features: ``info`` describes the extractor, ``features`` maps entry -> them.

        Creates the store on first use (entries without features then report "not
        available"); later calls must describe the same extractor.
        """
        if self.local_features is None:
            self.local_features = LocalFeatureStore(info)
        elif {k: v for k, v in self.local_features.info.items() if k != 'intrinsics'} != {
                k: v for k, v in info.items() if k != 'intrinsics'}:
            raise IncompatibleArtefactError(
                f'map {self.map_id} holds local features {self.local_features.info}; '
                f'cannot add features made with {info}')
        self.local_features.pad_to(len(self))
        for entry, feats in (features or {}).items():
            self.local_features.put(int(entry), feats)

    # -- search -----------------------------------------------------------------------------
    def index(self, kind: str = 'auto', auto_threshold: int = 20000, rerank: int = 100,
              **options: Any) -> SearchIndex:
        """
        Return the :class:`SearchIndex` over the map, built on first use, kept in sync.

        Calling again with other settings rebuilds it. ``options`` go to SearchIndex; the
        index keeps its own copy of the vectors, so for very large maps pass
        ``storage='float16'`` (half the memory, exact re-ranking on float16-rounded values).
        A compact map defaults to :func:`~vdna_pr_ros.maps.compact.index_options` (IVF-PQ
        codes, float16 re-ranking store).
        """
        if self.projection is not None:
            options = {**index_options(self._dim), **options}
        key = (kind, auto_threshold, rerank, tuple(sorted(options.items())))
        if self._index is None or key != self._index_key:
            index = SearchIndex(self._dim, kind=kind, auto_threshold=auto_threshold,
                                rerank=rerank, **options)
            if len(self):
                index.add(self._desc.view)
            self._index, self._index_key = index, key
        return self._index

    def search(self, queries: Any, k: int, max_entry: int | None = None,
               ) -> tuple[np.ndarray, np.ndarray]:
        """Return the k nearest entries (SearchIndex.search); build the default index if needed."""
        index = self._index if self._index is not None else self.index()
        return index.search(self.project(queries, 'queries'), k, max_entry=max_entry)

"""
Map database: one descriptor per window of frames, its metadata, and a lazily built index.

File format (one file, written atomically by :func:`vdna_pr_ros.artefacts.save_artefact`, i.e.
``torch.save`` of ``{'meta': ..., 'tensors': ...}``; read back with ``weights_only=True``):

``meta``
    ``kind='map'``, ``format_version=2``, ``map_id`` (uuid4 string, new at every save),
    ``parent_id`` (the id the map had before this save, '' for a new map), ``checksum``
    (sha256 of every tensor in the file, :func:`vdna_pr_ros.artefacts.tensors_checksum`,
    verified at load), ``created`` (ISO 8601,
    UTC), ``notes`` (str, e.g. ``'domain calibration on the map traverse'``), ``dim`` and
    ``seq_len`` (ints), ``size`` (number of entries n), ``descriptor_config`` (the caller's
    dict: backbone id, calibration id/hash, method, checkpoint id, L, neuron selection, bins,
    ...; plain str/int/float/bool/None/list/dict values only), ``source_names`` and
    ``topic_names`` (lists of distinct strings, indexed by ``source_ids`` / ``topic_ids``),
    ``frame_names`` (flat list of n * seq_len strings, row-major; ``''`` when unknown).
``tensors``
    ``descriptors.00000``, ``descriptors.00001``, ... float32 (rows, dim): the descriptors in
    consecutive row chunks of at most 64 MB (``meta['descriptor_chunks']`` of them), so a map
    larger than memory is written and read a chunk at a time (version 2 files hold one
    ``descriptors`` tensor (n, dim) instead, and still load); ``stamps_ns`` int64
    (n, seq_len), the window's frame stamps in nanoseconds; ``frame_indices`` int64
    (n, seq_len), each frame's index within its source (-1 when unknown); ``poses`` float64
    (n, 7), ``x y z qx qy qz qw`` (metres in the map frame, quaternion in ROS order), a row of
    NaN when the pose is unknown; ``source_ids`` and ``topic_ids`` int32 (n,).

Optional, additive (older files have none, and load as before):

``meta['robot_names' | 'session_names']`` with ``tensors['robot_ids' | 'session_ids']`` int32 (n,)
    Which robot and which mapping session each entry came from (``''`` when unknown), for
    multi-robot / multi-session maps and for search filters (see :mod:`vdna_pr_ros.maps.store`).

``meta['projection']`` with ``tensors['projection_mean' | 'projection_components' |
'projection_scale']``
    A compact map (:mod:`vdna_pr_ros.maps.compact`): ``descriptors`` are the projected,
    ``dim``-sized vectors; full descriptors given to :meth:`MapDatabase.extend`,
    :meth:`MapDatabase.search` or :meth:`MapDatabase.project` are projected on the way in,
    so the node and the tools share one code path.

``meta['local_features']`` with the ``lf_*`` tensors
    Local features per entry for geometric verification (see
    :mod:`vdna_pr_ros.verification.store`); without them verification reports "not
    available". Readers that predate them ignore them, so the format version stays 1.

Entry ``i`` is row ``i`` of every array; entries keep their insertion order. Version 1 files
(no ``parent_id``, no ``checksum``) still load, with a log line saying nothing was verified;
descriptors must be finite and pose rows all finite or all NaN in every version.

Optional (maps without them load unchanged): ``meta['normalisation']`` (``name``, ``count``)
with tensors ``normalisation.mean`` / ``normalisation.sq_mean`` float64 (k,) and
``normalisation.projection`` float32 (k, dim) for ``whiten``: the domain statistics of the map's
entries (:class:`vdna_pr_ros.matching.normalisation.DomainStats`); ``meta['acceptance']``
(plain dict): acceptance thresholds calibrated for a target precision, with where they came
from (``vdna-pr-eval --target-precision``).
"""

from __future__ import annotations

from dataclasses import dataclass
import datetime
import logging
from pathlib import Path
from typing import Any, Sequence
import uuid
import warnings

import numpy as np
import torch

from vdna_pr_ros.artefacts import load_artefact, save_artefact, tensors_checksum
from vdna_pr_ros.errors import (
    ArtefactFormatError, ConfigError, IncompatibleArtefactError)
from vdna_pr_ros.maps.compact import CompactProjection, index_options
from vdna_pr_ros.maps.search import as_descriptor_matrix, SearchIndex
from vdna_pr_ros.pipeline.spill import chunked_rows, MappedPages
from vdna_pr_ros.verification.store import LocalFeatureStore, TENSORS as LF_TENSORS

LOG = logging.getLogger(__name__)

MAP_KIND = 'map'
MAP_FORMAT_VERSION = 3
#: Older format versions that still load (1: no checksum, no parent_id; 2: one descriptors
#: tensor).
MAP_OLDER_VERSIONS = (1, 2)
#: Optional per-entry labels (robot and session), stored like sources and topics.
LABELS = ('robot', 'session')
_MISSING = object()


@dataclass(frozen=True)
class EntryMeta:
    """Metadata of one window given to :meth:`MapDatabase.append`."""

    #: Stamps of the window's ``seq_len`` frames, nanoseconds.
    stamps_ns: Sequence[int]
    #: Bag path, image folder, or any name of where the frames came from.
    source: str = ''
    #: Image topic ('' for image folders).
    topic: str = ''
    #: Per-frame names (file names, or e.g. ``frame_id``); empty: unknown.
    frame_names: Sequence[str] = ()
    #: Per-frame index within the source; empty: unknown (-1).
    frame_indices: Sequence[int] = ()
    #: ``(x, y, z)`` in metres, map frame; ``None``: unknown.
    position: Sequence[float] | None = None
    #: Quaternion ``(x, y, z, w)``; ``None`` with a position means identity.
    orientation: Sequence[float] | None = None
    #: Robot that recorded the window ('' = unknown).
    robot: str = ''
    #: Mapping session (e.g. a drive or a bag) the window belongs to ('' = unknown).
    session: str = ''


@dataclass(frozen=True)
class MapEntry:
    """One stored entry, as returned by :meth:`MapDatabase.entry`."""

    index: int
    stamps_ns: tuple[int, ...]
    source: str
    topic: str
    frame_names: tuple[str, ...]
    frame_indices: tuple[int, ...]
    #: ``(x, y, z)`` or ``None`` when unknown.
    position: tuple[float, float, float] | None
    #: ``(qx, qy, qz, qw)`` or ``None`` when unknown.
    orientation: tuple[float, float, float, float] | None
    robot: str = ''
    session: str = ''


def plain_config(value: Any, where: str = 'descriptor_config') -> Any:
    """Return ``value`` made of str/int/float/bool/None/list/dict only (tuples become lists)."""
    if value is None or isinstance(value, (str, bool, int, float)):
        return value
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, (list, tuple)):
        return [plain_config(v, f'{where}[{i}]') for i, v in enumerate(value)]
    if isinstance(value, dict):
        bad = [k for k in value if not isinstance(k, str)]
        if bad:
            raise ConfigError(f'{where}: keys must be strings, got {bad!r}')
        return {k: plain_config(v, f'{where}.{k}') for k, v in value.items()}
    raise ConfigError(
        f'{where}: {value!r} ({type(value).__name__}) cannot be stored in a map file; use '
        f'str, int, float, bool, None, lists or dicts (e.g. str(path), a hash string)')


class _Rows:
    """A growable array of rows with amortised O(1) appends (capacity grows 1.5x)."""

    def __init__(self, initial: np.ndarray) -> None:
        self._buf = initial
        self._n = initial.shape[0]

    def extend(self, rows: np.ndarray, adopt: bool = False) -> None:
        if adopt and self._n == 0:  # take the caller's array as the buffer: no copy
            self._buf, self._n = rows, rows.shape[0]
            return
        need = self._n + rows.shape[0]
        if need > self._buf.shape[0]:
            cap = max(need, int(self._buf.shape[0] * 1.5) + 16)
            grown = np.empty((cap,) + self._buf.shape[1:], self._buf.dtype)
            grown[:self._n] = self._buf[:self._n]
            self._buf = grown
        self._buf[self._n:need] = rows
        self._n = need

    @property
    def view(self) -> np.ndarray:
        return self._buf[:self._n]


def _per_entry(value: str | Sequence[str], n: int, what: str) -> list[str]:
    if isinstance(value, str):
        return [value] * n
    values = [str(v) for v in value]
    if len(values) != n:
        raise IncompatibleArtefactError(f'{what}: got {len(values)} values for {n} entries')
    return values


class MapDatabase:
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
        self._desc = _Rows(np.zeros((0, self._dim), np.float32))
        self._stamps = _Rows(np.zeros((0, self._seq_len), np.int64))
        self._frame_idx = _Rows(np.zeros((0, self._seq_len), np.int64))
        self._names = _Rows(np.zeros((0, self._seq_len), object))
        self._poses = _Rows(np.zeros((0, 7), np.float64))
        self._source_ids = _Rows(np.zeros(0, np.int32))
        self._topic_ids = _Rows(np.zeros(0, np.int32))
        self._source_names: list[str] = []
        self._topic_names: list[str] = []
        # per-entry labels: robot and session ids into their name lists
        self._label_ids = {k: _Rows(np.zeros(0, np.int32)) for k in LABELS}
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
        return self._readonly(self._desc.view)

    @property
    def stamps_ns(self) -> np.ndarray:
        """Int64 (n, seq_len) frame stamps in nanoseconds."""
        return self._readonly(self._stamps.view)

    @property
    def frame_indices(self) -> np.ndarray:
        """Int64 (n, seq_len) frame indices within each source (-1: unknown)."""
        return self._readonly(self._frame_idx.view)

    @property
    def frame_names(self) -> np.ndarray:
        """Object (n, seq_len) array of frame names ('' when unknown)."""
        return self._readonly(self._names.view)

    @property
    def poses(self) -> np.ndarray:
        """Float64 (n, 7) ``x y z qx qy qz qw``; rows of NaN where unknown."""
        return self._readonly(self._poses.view)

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
        return self._readonly(self._source_ids.view)

    @property
    def source_names(self) -> tuple[str, ...]:
        """Distinct sources, in order of first appearance."""
        return tuple(self._source_names)

    @property
    def topic_ids(self) -> np.ndarray:
        """Int32 (n,) index of each entry's topic into :attr:`topic_names`."""
        return self._readonly(self._topic_ids.view)

    @property
    def topic_names(self) -> tuple[str, ...]:
        """Distinct topics, in order of first appearance."""
        return tuple(self._topic_names)

    def label_ids(self, which: str) -> np.ndarray:
        """Int32 (n,) ``'robot'`` or ``'session'`` id of each entry into label_names(which)."""
        return self._readonly(self._label_ids[which].view)

    def label_names(self, which: str) -> tuple[str, ...]:
        """Distinct robot (or session) names, in order of first appearance."""
        return tuple(self._label_names[which])

    def label_mask(self, which: str, names: Sequence[str]) -> np.ndarray:
        """Bool (n,): entries whose robot (or session) is one of ``names`` (vectorised)."""
        known = self._label_names[which]
        codes = np.array([known.index(n) for n in names if n in known], np.int32)
        return np.isin(self._label_ids[which].view, codes)

    @staticmethod
    def _readonly(arr: np.ndarray) -> np.ndarray:
        view = arr.view()
        view.flags.writeable = False
        return view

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
        stamps = self._window_array(stamps_ns, n, np.int64, 'stamps_ns')
        idx = (np.full((n, self._seq_len), -1, np.int64) if frame_indices is None
               else self._window_array(frame_indices, n, np.int64, 'frame_indices'))
        names = (np.full((n, self._seq_len), '', object) if frame_names is None
                 else self._window_array(frame_names, n, object, 'frame_names'))
        pose_arr = self._pose_array(poses, n)
        src = self._codes(_per_entry(source, n, 'source'), self._source_names)
        top = self._codes(_per_entry(topic, n, 'topic'), self._topic_names)
        labels = {k: self._codes(_per_entry(v, n, k), self._label_names[k])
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

    def _window_array(self, value: Any, n: int, dtype: Any, what: str) -> np.ndarray:
        try:
            arr = np.asarray(value, dtype=dtype)
        except (TypeError, ValueError) as err:
            raise IncompatibleArtefactError(f'map {what}: cannot read {value!r} ({err})') from err
        if arr.shape != (n, self._seq_len):
            raise IncompatibleArtefactError(
                f'map {what}: expected shape ({n}, {self._seq_len}) (entries, frames per '
                f'window), got {arr.shape!r}')
        return arr

    @staticmethod
    def _pose_array(poses: Any, n: int) -> np.ndarray:
        if poses is None:
            return np.full((n, 7), np.nan)
        arr = np.asarray(poses, dtype=np.float64)
        if arr.shape != (n, 7):
            raise IncompatibleArtefactError(
                f'map poses: expected shape ({n}, 7) (x y z qx qy qz qw), got {arr.shape!r}')
        nan = np.isnan(arr)
        if np.any(nan.any(axis=1) != nan.all(axis=1)) or np.isinf(arr).any():
            raise IncompatibleArtefactError(
                'map poses: each row must be all finite (known pose) or all NaN (unknown)')
        return arr

    @staticmethod
    def _codes(values: list[str], names: list[str]) -> np.ndarray:
        """Map strings to indices into ``names``, appending unseen ones."""
        uniq, inverse = np.unique(np.asarray(values, dtype=object).astype(str),
                                  return_inverse=True)
        lookup = {name: i for i, name in enumerate(names)}
        for name in uniq:
            if name not in lookup:
                lookup[name] = len(names)
                names.append(str(name))
        table = np.array([lookup[name] for name in uniq], np.int32)
        return table[inverse.reshape(-1)] if len(values) else np.zeros(0, np.int32)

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

    # -- compatibility, saving, loading -----------------------------------------------------
    def check_compatible(self, expected: dict, where: str = '') -> None:
        """
        Raise IncompatibleArtefactError listing every key of ``expected`` the map differs in.

        Only keys present in ``expected`` are compared; keys only the map has are ignored.
        """
        expected = plain_config(dict(expected), 'expected descriptor_config')
        diffs = []
        for key in sorted(expected):
            found = self._config.get(key, _MISSING)
            if found != expected[key]:
                shown = 'nothing (key absent)' if found is _MISSING else repr(found)
                diffs.append(f'{key}: map has {shown}, expected {expected[key]!r}')
        if diffs:
            name = where or f'map {self.map_id}'
            raise IncompatibleArtefactError(
                f'{name} was built with another descriptor configuration: ' + '; '.join(diffs)
                + '. Rebuild the map with the current settings, or run with the settings '
                'the map was built with.')

    def _payload(self) -> tuple[dict, dict]:
        """Return the ``(meta, tensors)`` written by :meth:`save`."""
        meta = {
            'map_id': self.map_id, 'parent_id': self.parent_id, 'created': self.created,
            'notes': str(self.notes),
            'dim': self._dim, 'seq_len': self._seq_len, 'size': len(self),
            'descriptor_config': self._config, 'source_names': list(self._source_names),
            'topic_names': list(self._topic_names),
            'frame_names': [str(v) for v in self._names.view.ravel()],
            **{f'{k}_names': list(self._label_names[k]) for k in LABELS}}
        arrays = {'descriptors': self._desc.view, 'stamps_ns': self._stamps.view,
                  'frame_indices': self._frame_idx.view, 'poses': self._poses.view,
                  'source_ids': self._source_ids.view, 'topic_ids': self._topic_ids.view,
                  **{f'{k}_ids': self._label_ids[k].view for k in LABELS}}
        if self.projection is not None:
            meta['projection'] = self.projection.describe()
            arrays.update({f'projection_{k}': v for k, v in self.projection.arrays().items()})
        if self.normalisation is not None:
            norm_meta, norm_arrays = self.normalisation
            meta['normalisation'] = plain_config(dict(norm_meta), 'normalisation')
            arrays.update({f'normalisation.{k}': v for k, v in norm_arrays.items()})
        if self.acceptance:
            meta['acceptance'] = plain_config(dict(self.acceptance), 'acceptance')
        tensors = {k: _tensor(v) for k, v in arrays.items()}
        if self.local_features is not None:
            self.local_features.pad_to(len(self))
            meta['local_features'] = self.local_features.meta()
            tensors.update(self.local_features.tensors())
        return meta, tensors

    def save(self, path: str | Path) -> None:
        """
        Write the map to ``path`` atomically under a new map id (the old one is the parent).

        A failed write (full disk, unwritable folder) raises OutputError and leaves both the
        previous file and this object, its id included, unchanged.
        """
        previous = (self.map_id, self.parent_id)
        self.map_id, self.parent_id = str(uuid.uuid4()), self.map_id
        try:
            meta, tensors = self._payload()
            desc = self._desc.view
            chunks = chunked_rows(desc)
            del tensors['descriptors']
            tensors.update({f'descriptors.{i:05d}': _tensor(c) for i, c in enumerate(chunks)})
            meta['descriptor_chunks'] = len(chunks)
            pages = MappedPages([desc])  # spilled descriptors: one chunk resident at a time
            meta['checksum'] = tensors_checksum(tensors, pages)
            save_artefact(path, MAP_KIND, MAP_FORMAT_VERSION, meta, tensors, pages)
        except BaseException:
            self.map_id, self.parent_id = previous
            raise
        LOG.info('saved map %s (%d entries) to %s', self.map_id, len(self), path)

    @classmethod
    def load(cls, path: str | Path, expected_descriptor_config: dict | None = None,
             ) -> 'MapDatabase':
        """Read a map file; with ``expected_descriptor_config``, check it (check_compatible)."""
        meta, tensors = load_artefact(path, MAP_KIND, MAP_FORMAT_VERSION,
                                      MAP_OLDER_VERSIONS)
        _verify_checksum(path, meta, tensors)
        try:
            db = cls._from_payload(meta, tensors)
        except (KeyError, TypeError, ValueError, AttributeError, ConfigError,
                IncompatibleArtefactError, ArtefactFormatError) as err:
            raise ArtefactFormatError(
                f'map file {str(path)!r} is inconsistent or damaged ({type(err).__name__}: '
                f'{err}); rebuild it') from err
        if expected_descriptor_config is not None:
            db.check_compatible(expected_descriptor_config, f'map file {str(path)!r}')
        return db

    @classmethod
    def _from_payload(cls, meta: dict, tensors: dict) -> 'MapDatabase':
        db = cls(meta['dim'], meta['seq_len'], meta['descriptor_config'], notes=meta['notes'],
                 map_id=meta['map_id'], created=meta['created'])
        db.parent_id = str(meta.get('parent_id', ''))
        n, length = int(meta['size']), db.seq_len
        expected = {'descriptors': ((n, db.dim), np.float32), 'stamps_ns': ((n, length), np.int64),
                    'frame_indices': ((n, length), np.int64), 'poses': ((n, 7), np.float64),
                    'source_ids': ((n,), np.int32), 'topic_ids': ((n,), np.int32)}
        arr = {k: tensors[k].numpy() for k in expected if k != 'descriptors'}
        arr['descriptors'] = _descriptor_rows(meta, tensors, n, db.dim)
        bad = {k: (a.shape, str(a.dtype)) for k, a in arr.items()
               if a.shape != expected[k][0] or a.dtype != expected[k][1]}
        sources, topics = list(meta['source_names']), list(meta['topic_names'])
        if bad or _out_of_range(arr['source_ids'], sources) or _out_of_range(
                arr['topic_ids'], topics) or len(meta['frame_names']) != n * length:
            raise ValueError(f'arrays {bad or "ok"} for {n} entries, or ids / frame names '
                             f'do not match the entries')
        _check_finite(arr['descriptors'], arr['poses'])
        names = np.empty(n * length, object)
        names[:] = meta['frame_names']
        db._source_names, db._topic_names = sources, topics
        db._desc, db._stamps = _Rows(arr['descriptors']), _Rows(arr['stamps_ns'])
        db._frame_idx, db._poses = _Rows(arr['frame_indices']), _Rows(arr['poses'])
        db._source_ids, db._topic_ids = _Rows(arr['source_ids']), _Rows(arr['topic_ids'])
        db._names = _Rows(names.reshape(n, length))
        for k in LABELS:  # optional: files without robot/session labels load as unknown ('')
            ids = (tensors[f'{k}_ids'].numpy() if f'{k}_ids' in tensors
                   else np.zeros(n, np.int32))
            label_names = list(meta.get(f'{k}_names', [''] if n else []))
            if ids.shape != (n,) or ids.dtype != np.int32 or _out_of_range(ids, label_names):
                raise ValueError(f'{k} ids do not match the entries')
            db._label_ids[k], db._label_names[k] = _Rows(ids), label_names
        if 'projection' in meta:
            arrays = {k: tensors[f'projection_{k}'].numpy()
                      for k in ('mean', 'components', 'scale')}
            db.projection = CompactProjection.from_stored(meta['projection'], arrays)
            if db.projection.out_dim != db.dim:
                raise ValueError(f'projection output {db.projection.out_dim} != map dim {db.dim}')
        if 'normalisation' in meta:
            prefix = 'normalisation.'
            db.normalisation = (dict(meta['normalisation']),
                                {k[len(prefix):]: v.numpy() for k, v in tensors.items()
                                 if k.startswith(prefix)})
        db.acceptance = dict(meta.get('acceptance') or {})
        if meta.get('local_features') is not None:
            db.local_features = LocalFeatureStore.from_payload(
                meta['local_features'], {k: tensors[k] for k in LF_TENSORS}, n)
        return db


def stored_map_id(path: str | Path) -> str | None:
    """
    Return the id of the map in ``path``, or None when there is no file there.

    Raises ArtefactFormatError when the file is not a readable map (callers protecting a path
    treat that as "holds something else").
    """
    if not Path(path).exists():
        return None
    meta, _ = load_artefact(path, MAP_KIND, MAP_FORMAT_VERSION, MAP_OLDER_VERSIONS)
    return str(meta.get('map_id', ''))


def _verify_checksum(path: str | Path, meta: dict, tensors: dict) -> None:
    """Refuse a file whose arrays changed since they were written (bit rot, bad copies)."""
    stored = meta.get('checksum')
    if stored is None:
        LOG.info('map file %s (format version %s) carries no checksum: its arrays are not '
                 'verified; saving it again adds one', path, meta.get('format_version'))
        return
    try:
        found = tensors_checksum(tensors)
    except (AttributeError, TypeError, ValueError) as err:
        raise ArtefactFormatError(f'map file {str(path)!r} is damaged: its arrays cannot be '
                                  f'read ({err}); rebuild it or restore a copy') from err
    if found != stored:
        raise ArtefactFormatError(
            f'map file {str(path)!r} is damaged: its arrays do not match the checksum written '
            f'with them (sha256 {found[:12]}..., expected {str(stored)[:12]}...); rebuild it or '
            'restore a copy')


def _tensor(arr: np.ndarray) -> torch.Tensor:
    """Return a tensor sharing ``arr``'s memory (read-only spilled descriptors included)."""
    with warnings.catch_warnings():
        # torch warns that writing through a read-only array is undefined; nothing writes
        warnings.filterwarnings('ignore', 'The given NumPy array is not writable')
        return torch.from_numpy(np.ascontiguousarray(arr))


def _descriptor_rows(meta: dict, tensors: dict, n: int, dim: int) -> np.ndarray:
    """Return the (n, dim) descriptors of a payload: one tensor (version <= 2) or row chunks."""
    chunks = meta.get('descriptor_chunks')
    if chunks is None:
        return tensors['descriptors'].numpy()
    out = np.empty((n, dim), np.float32)
    at = 0
    for i in range(int(chunks)):
        # popped: each chunk is freed once copied, so loading holds the map about once
        part = tensors.pop(f'descriptors.{i:05d}').numpy()
        if part.ndim != 2 or part.shape[1] != dim or at + part.shape[0] > n:
            raise ValueError(f'descriptor chunk {i} has shape {part.shape} for {n} x {dim}')
        out[at:at + part.shape[0]] = part
        at += part.shape[0]
    if at != n:
        raise ValueError(f'descriptor chunks hold {at} rows for {n} entries')
    return out


def _check_finite(descriptors: np.ndarray, poses: np.ndarray) -> None:
    bad = ~np.isfinite(descriptors).all(axis=1)
    if bad.any():
        raise ValueError(f'{int(bad.sum())} descriptor(s) hold NaN or inf (first: entry '
                         f'{int(np.flatnonzero(bad)[0])})')
    nan = np.isnan(poses)
    if np.any(nan.any(axis=1) != nan.all(axis=1)) or np.isinf(poses).any():
        raise ValueError('pose rows must be all finite (known pose) or all NaN (unknown)')


def _out_of_range(ids: np.ndarray, names: list) -> bool:
    return bool(ids.size) and (int(ids.min()) < 0 or int(ids.max()) >= len(names))

"""
The map file: how a :class:`~vdna_pr_ros.maps.map_db.MapDatabase` is saved and loaded.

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
    :mod:`vdna_pr_ros.maps.local_features`); without them verification reports "not
    available". Readers that predate them ignore them, so the format version stays 1.

Entry ``i`` is row ``i`` of every array; entries keep their insertion order. Version 1 files
(no ``parent_id``, no ``checksum``) still load, with a log line saying nothing was verified;
descriptors must be finite and pose rows all finite or all NaN in every version.

Optional (maps without them load unchanged): ``meta['normalisation']`` (``name``, ``count``)
with tensors ``normalisation.mean`` / ``normalisation.sq_mean`` float64 (k,) and
``normalisation.projection`` float32 (k, dim) for ``whiten``: the domain statistics of the map's
entries (:class:`vdna_pr_ros.maps.domain_stats.DomainStats`); ``meta['acceptance']``
(plain dict): acceptance thresholds calibrated for a target precision, with where they came
from (``vdna-pr-eval --target-precision``).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any
import uuid
import warnings

import numpy as np
import torch

from vdna_pr_ros.artefacts import load_artefact, save_artefact, tensors_checksum
from vdna_pr_ros.errors import ArtefactFormatError, ConfigError, IncompatibleArtefactError
from vdna_pr_ros.maps.compact import CompactProjection
from vdna_pr_ros.maps.entries import GrowingRows, LABELS, plain_config
from vdna_pr_ros.maps.local_features import (
    DENSE_TENSORS, LocalFeatureStore, TENSORS as LF_TENSORS)
from vdna_pr_ros.memory.spill import chunked_rows, MappedPages

LOG = logging.getLogger(__name__)

MAP_KIND = 'map'
MAP_FORMAT_VERSION = 3
#: Older format versions that still load (1: no checksum, no parent_id; 2: one descriptors
#: tensor).
MAP_OLDER_VERSIONS = (1, 2)
#: Marks a descriptor_config key the map does not have (None is a valid value).
_MISSING = object()


class MapFile:
    """
    Saving, loading and the compatibility check of a map (base of :class:`MapDatabase`).

    Reads and writes the per-entry arrays and records that
    :class:`~vdna_pr_ros.maps.map_db.MapDatabase` keeps; a map loaded for a descriptor
    configuration is checked against it (:meth:`check_compatible`).
    """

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
             ) -> Any:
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
    def _from_payload(cls, meta: dict, tensors: dict) -> Any:
        """Rebuild a map from what :meth:`_payload` returned (checked, else ValueError)."""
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
        db._desc, db._stamps = GrowingRows(arr['descriptors']), GrowingRows(arr['stamps_ns'])
        db._frame_idx, db._poses = GrowingRows(arr['frame_indices']), GrowingRows(arr['poses'])
        db._source_ids = GrowingRows(arr['source_ids'])
        db._topic_ids = GrowingRows(arr['topic_ids'])
        db._names = GrowingRows(names.reshape(n, length))
        for k in LABELS:  # optional: files without robot/session labels load as unknown ('')
            ids = (tensors[f'{k}_ids'].numpy() if f'{k}_ids' in tensors
                   else np.zeros(n, np.int32))
            label_names = list(meta.get(f'{k}_names', [''] if n else []))
            if ids.shape != (n,) or ids.dtype != np.int32 or _out_of_range(ids, label_names):
                raise ValueError(f'{k} ids do not match the entries')
            db._label_ids[k], db._label_names[k] = GrowingRows(ids), label_names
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
                meta['local_features'],
                {k: tensors[k] for k in (*LF_TENSORS, *DENSE_TENSORS) if k in tensors}, n)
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

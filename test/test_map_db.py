"""MapDatabase: round trip, compatibility errors, damaged files, atomic saves, online appends."""

from __future__ import annotations

from pathlib import Path
import threading

import numpy as np
import pytest

from vdna_pr_ros.artefacts import atomic_path, save_artefact
from vdna_pr_ros.errors import (
    ArtefactFormatError, ConfigError, DatasetError, IncompatibleArtefactError, OutputError)
from vdna_pr_ros.maps import EntryMeta, MapDatabase

DIM, L = 64, 5
CONFIG = {'backbone_id': 'mobilenet_v2_1.0_224:ca4f336d', 'calibration_hash': 'abc123',
          'method': 'vdna-quantile', 'checkpoint_id': '', 'seq_len': L,
          'selection': 'all', 'bins': 500, 'layers': ('Conv_1', 'expanded_conv_16/expand')}


def make_map(n: int = 30, seed: int = 0) -> MapDatabase:
    """Build a map from two sources, with poses on all but the first three entries."""
    rng = np.random.default_rng(seed)
    db = MapDatabase(DIM, L, CONFIG, notes='domain calibration on the map traverse')
    stamps = 1_600_000_000 * 10**9 + np.arange(n * L, dtype=np.int64).reshape(n, L) * 250_000_000
    poses = np.concatenate([rng.normal(size=(n, 3)), np.tile([0, 0, 0, 1.0], (n, 1))], 1)
    poses[:3] = np.nan
    half = n // 2
    db.extend(rng.normal(size=(half, DIM)).astype(np.float32), stamps[:half],
              source='bags/day_right', topic='/camera/image_raw',
              frame_names=[[f'Image{i * L + j:03d}.jpg' for j in range(L)] for i in range(half)],
              frame_indices=np.arange(half * L).reshape(half, L), poses=poses[:half])
    db.extend(rng.normal(size=(n - half, DIM)).astype(np.float32), stamps[half:],
              source=['images/day_left'] * (n - half), poses=poses[half:])
    return db


def assert_same_map(a: MapDatabase, b: MapDatabase) -> None:
    """Check that two maps hold the same arrays and metadata."""
    assert (a.map_id, a.created, a.notes, a.dim, a.seq_len, len(a)) == (
        b.map_id, b.created, b.notes, b.dim, b.seq_len, len(b))
    assert a.descriptor_config == b.descriptor_config
    for name in ('descriptors', 'stamps_ns', 'frame_indices', 'source_ids', 'topic_ids'):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
        assert getattr(a, name).dtype == getattr(b, name).dtype
    np.testing.assert_array_equal(a.poses, b.poses)  # NaN rows compare equal
    np.testing.assert_array_equal(a.frame_names, b.frame_names)
    assert a.source_names == b.source_names and a.topic_names == b.topic_names
    assert [a.entry(i) for i in range(len(a))] == [b.entry(i) for i in range(len(b))]


def test_round_trip_keeps_arrays_and_metadata(tmp_path: Path):
    """Save then load gives equal arrays, metadata and entries."""
    db = make_map()
    db.append(np.ones(DIM, np.float32), EntryMeta(
        stamps_ns=range(L), source='bags/day_right', topic='/camera/image_raw',
        frame_names=[f'f{j}' for j in range(L)], position=(1.0, 2.0, 3.0)))
    path = tmp_path / 'maps' / 'day_right.map'
    db.save(path)
    loaded = MapDatabase.load(path, expected_descriptor_config=CONFIG)
    assert_same_map(db, loaded)
    last = loaded.entry(30)
    assert last.index == 30 and last.position == (1.0, 2.0, 3.0)
    assert last.orientation == (0.0, 0.0, 0.0, 1.0) and last.frame_names[0] == 'f0'
    assert loaded.entry(0).position is None and loaded.entry(20).topic == ''
    assert loaded.entry(1).frame_names[1] == 'Image006.jpg'
    assert loaded.entry(20).frame_indices == (-1,) * L
    assert loaded.source_names == ('bags/day_right', 'images/day_left')
    assert loaded.descriptor_config['layers'] == ['Conv_1', 'expanded_conv_16/expand']
    assert not loaded.has_poses and loaded.pose_known.sum() == 28
    assert not loaded.descriptors.flags.writeable


def test_incompatible_config_lists_every_differing_key(tmp_path: Path):
    """The compatibility error names each differing key with both values."""
    path = tmp_path / 'm.map'
    make_map().save(path)
    expected = dict(CONFIG, calibration_hash='fff999', bins=100, new_key=1)
    with pytest.raises(IncompatibleArtefactError) as info:
        MapDatabase.load(path, expected_descriptor_config=expected)
    text = str(info.value)
    assert 'm.map' in text
    assert 'bins: map has 500, expected 100' in text
    assert "calibration_hash: map has 'abc123', expected 'fff999'" in text
    assert 'new_key: map has nothing (key absent), expected 1' in text
    assert 'backbone_id' not in text and 'method' not in text
    MapDatabase.load(path, expected_descriptor_config={'bins': 500})  # subset: compatible


def test_truncated_or_foreign_file_is_a_format_error(tmp_path: Path):
    """Truncated, foreign, missing and inconsistent files raise ArtefactFormatError."""
    path = tmp_path / 'm.map'
    make_map().save(path)
    data = path.read_bytes()
    path.write_bytes(data[:len(data) // 2])
    with pytest.raises(ArtefactFormatError, match='not a readable map file'):
        MapDatabase.load(path)
    other = tmp_path / 'calib.pt'
    save_artefact(other, 'calibration', 1, {}, {})
    with pytest.raises(ArtefactFormatError, match="holds a 'calibration', expected a 'map'"):
        MapDatabase.load(other)
    with pytest.raises(ArtefactFormatError, match='does not exist'):
        MapDatabase.load(tmp_path / 'missing.map')
    damaged = tmp_path / 'damaged.map'
    save_artefact(damaged, 'map', 1, {'dim': DIM}, {})
    with pytest.raises(ArtefactFormatError, match='inconsistent or damaged'):
        MapDatabase.load(damaged)


class _UnpicklableMap(MapDatabase):
    """A map whose payload fails to pickle half-way through torch.save."""

    def _payload(self) -> tuple[dict, dict]:
        meta, tensors = super()._payload()
        meta['zz_broken'] = threading.Lock()
        return meta, tensors


def test_failed_save_leaves_previous_file_intact(tmp_path: Path):
    """A save failing half-way keeps the old file and leaves no temporary file."""
    path = tmp_path / 'm.map'
    old = make_map(seed=1)
    old.save(path)
    before = path.read_bytes()
    broken = _UnpicklableMap(DIM, L, CONFIG)
    broken.extend(np.zeros((2, DIM), np.float32), np.zeros((2, L), np.int64))
    with pytest.raises(OutputError, match='pickle'):
        broken.save(path)
    with pytest.raises(OutputError, match='simulated crash'):
        with atomic_path(path) as tmp:
            tmp.write_bytes(before[:100])
            raise RuntimeError('simulated crash')
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ['m.map']  # no temporary files
    assert_same_map(old, MapDatabase.load(path))


def test_empty_map_loads_but_cannot_be_searched(tmp_path: Path):
    """An empty map round-trips; searching it raises a clear error."""
    path = tmp_path / 'empty.map'
    MapDatabase(DIM, L, CONFIG).save(path)
    db = MapDatabase.load(path)
    assert len(db) == 0 and db.descriptors.shape == (0, DIM) and not db.has_poses
    with pytest.raises(DatasetError, match='empty index'):
        db.search(np.zeros(DIM, np.float32), 1)


def test_appends_keep_the_index_in_sync():
    """Online appends reach the already built index; max_entry hides them."""
    db = make_map()
    index = db.index(kind='flat')
    assert index.ntotal == 30
    new = np.full(DIM, 7.0, np.float32)
    i = db.append(new, EntryMeta(stamps_ns=[1, 2, 3, 4, 5], source='live', topic='/cam'))
    assert i == 30 and index.ntotal == 31 and db.index(kind='flat') is index
    dist, idx = db.search(new, 2)
    assert idx[0, 0] == 30 and dist[0, 0] == 0.0
    _, idx = db.search(new, 2, max_entry=30)  # online: skip the newest entry
    assert 30 not in idx
    np.testing.assert_array_equal(index.search(db.descriptors[:5], 1)[1][:, 0], np.arange(5))


def test_bad_inputs_are_rejected_clearly():
    """Wrong shapes, partial poses and unstorable config values are rejected."""
    db = MapDatabase(DIM, L, CONFIG)
    with pytest.raises(IncompatibleArtefactError, match=r'expected shape \(1, 5\)'):
        db.append(np.zeros(DIM, np.float32), EntryMeta(stamps_ns=[1, 2, 3]))
    with pytest.raises(IncompatibleArtefactError, match='dimension 3 does not match'):
        db.append(np.zeros(3, np.float32), EntryMeta(stamps_ns=range(L)))
    with pytest.raises(IncompatibleArtefactError, match='all finite .* or all NaN'):
        db.extend(np.zeros((1, DIM)), np.zeros((1, L)), poses=[[0, 0, np.nan, 0, 0, 0, 1]])
    with pytest.raises(ConfigError, match='PosixPath.*cannot be stored'):
        MapDatabase(DIM, L, {'weights': Path('/x.onnx')})
    assert len(db) == 0
    with pytest.raises(ConfigError, match='entry 0 does not exist; the map has 0'):
        db.entry(0)


def test_an_empty_map_adopts_descriptors_without_a_copy_and_grows_after(tmp_path: Path):
    x = np.random.default_rng(3).normal(size=(6, 8)).astype(np.float32)
    db = MapDatabase(8, 2)
    db.extend(x, np.arange(12).reshape(6, 2), adopt=True)
    assert np.shares_memory(db.descriptors, x)  # map building holds a traverse once
    db.extend(x[:2] + 1, np.arange(4).reshape(2, 2) + 100, adopt=True)  # not empty: a copy
    assert len(db) == 8 and not np.shares_memory(db.descriptors, x)
    assert np.array_equal(db.descriptors[:6], x) and np.array_equal(db.descriptors[6:], x[:2] + 1)
    db.save(tmp_path / 'm.pt')
    assert np.array_equal(MapDatabase.load(tmp_path / 'm.pt').descriptors, db.descriptors)

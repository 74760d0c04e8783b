"""Local features in map files: round trip, old maps, online additions, mismatches."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from test_verification import texture
import torch

from vdna_pr_ros.artefacts import load_artefact, save_artefact, tensors_checksum
from vdna_pr_ros.config import VerifyConfig
from vdna_pr_ros.errors import ArtefactFormatError, IncompatibleArtefactError
from vdna_pr_ros.io.sources import Frame
from vdna_pr_ros.maps import EntryMeta, MapDatabase
from vdna_pr_ros.maps.map_file import MAP_FORMAT_VERSION, MAP_KIND
from vdna_pr_ros.maps.merge import merge_maps
from vdna_pr_ros.verification import FeatureExtractor, NOT_AVAILABLE, VERIFIED, Verifier
from vdna_pr_ros.verification.offline import attach_map_features

DIM, L = 8, 2


def frames(n: int) -> list[Frame]:
    """Frames shaped like a source's (index, rgb); the third one is too small for features."""
    out = []
    for i in range(n):
        rgb = texture(i, (40, 60) if i == 2 else (240, 320))
        out.append(Frame(i, i * 10, rgb, 'src', '', '', f'f{i}.png'))
    return out


def small_map(n: int = 5) -> MapDatabase:
    """Build a map whose entry j ends at frame j + 1."""
    db = MapDatabase(DIM, L, {'method': 'test'})
    idx = np.arange(n)[:, None] + np.arange(L)[None, :]
    db.extend(np.random.default_rng(0).normal(size=(n, DIM)).astype(np.float32), idx * 10,
              frame_indices=idx)
    return db


def test_round_trip_of_local_features(tmp_path: Path):
    db = small_map()
    extractor = FeatureExtractor()
    count = attach_map_features(db, frames(7), extractor, intrinsics=[300, 300, 160, 120,
                                                                      320, 240])
    assert count == 5
    path = tmp_path / 'map.pt'
    db.save(path)
    loaded = MapDatabase.load(path)
    store = loaded.local_features
    assert store is not None and len(store) == 5
    assert store.intrinsics == [300.0, 300.0, 160.0, 120.0, 320.0, 240.0]
    for j in range(5):
        a, b = db.local_features.get(j), store.get(j)
        np.testing.assert_array_equal(a.keypoints, b.keypoints)
        np.testing.assert_array_equal(a.descriptors, b.descriptors)
        assert a.descriptors.dtype == np.uint8 and b.keypoints.dtype == np.float32
        assert (a.scale, a.size) == (b.scale, b.size)
    assert len(store.get(1)) == 0 and store.get(1).size == (60, 40)  # frame 2: too small
    assert len(store.get(0)) > 100
    # a verification against the loaded map finds entry 3 for frame 4 (its newest frame)
    verifier = Verifier(VerifyConfig())
    query = extractor.extract(frames(5)[4].rgb)
    results = verifier.verify_newest(query, [3, 0], store.get, budget_ms=0)
    assert [r.status for r in results][0] == VERIFIED and not results[1].verified


def test_online_entries_pack_on_save_and_keep_alignment(tmp_path: Path):
    db = small_map(3)
    extractor = FeatureExtractor()
    attach_map_features(db, frames(4), extractor)
    entry = db.append(np.zeros(DIM, np.float32), EntryMeta(stamps_ns=[100, 110]))
    assert db.local_features.get(entry) is None  # added without features: not available
    db.append(np.zeros(DIM, np.float32), EntryMeta(stamps_ns=[120, 130]))
    db.attach_local_features(extractor.describe(), {4: extractor.extract(frames(6)[5].rgb)})
    db.save(tmp_path / 'm.pt')
    loaded = MapDatabase.load(tmp_path / 'm.pt')
    assert loaded.local_features.get(3) is None
    np.testing.assert_array_equal(loaded.local_features.get(4).descriptors,
                                  db.local_features.get(4).descriptors)
    results = Verifier(VerifyConfig()).verify_newest(
        db.local_features.get(4), [3], db.local_features.get, budget_ms=0)
    assert results[0].status == NOT_AVAILABLE


def test_maps_without_features_still_load_and_mismatches_fail(tmp_path: Path):
    db = small_map(3)
    db.save(tmp_path / 'plain.pt')
    assert MapDatabase.load(tmp_path / 'plain.pt').local_features is None
    attach_map_features(db, frames(4), FeatureExtractor())
    with pytest.raises(IncompatibleArtefactError, match='cannot add features made with'):
        db.attach_local_features(FeatureExtractor('sift').describe())
    db.save(tmp_path / 'lf.pt')
    meta, tensors = load_artefact(tmp_path / 'lf.pt', MAP_KIND, MAP_FORMAT_VERSION)
    tensors['lf_offsets'] = torch.tensor([0, 5], dtype=torch.int64)
    meta['checksum'] = tensors_checksum(tensors)  # a consistent file, inconsistent features
    save_artefact(tmp_path / 'bad.pt', MAP_KIND, MAP_FORMAT_VERSION, meta, tensors)
    with pytest.raises(ArtefactFormatError, match='local feature arrays do not describe 3'):
        MapDatabase.load(tmp_path / 'bad.pt')


def test_merged_maps_keep_each_entrys_features():
    first, second = small_map(3), small_map(2)
    attach_map_features(first, frames(4), FeatureExtractor())
    attach_map_features(second, frames(4), FeatureExtractor())
    merged = merge_maps([first, second, small_map(1)])
    assert len(merged.local_features) == 6
    np.testing.assert_array_equal(merged.local_features.get(3).descriptors,
                                  second.local_features.get(0).descriptors)
    assert len(merged.local_features.get(3)) > 100
    assert merged.local_features.get(5) is None  # the third map had none

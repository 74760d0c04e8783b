"""Normalisation statistics and calibrated thresholds in map files; the live index."""

import dataclasses

import numpy as np
import pytest

from vdna_pr_ros.artefacts import load_artefact
from vdna_pr_ros.config import MatchingConfig
from vdna_pr_ros.errors import ArtefactFormatError
from vdna_pr_ros.maps.map_db import MapDatabase
from vdna_pr_ros.maps.map_file import MAP_FORMAT_VERSION, MAP_KIND
from vdna_pr_ros.maps.map_record import (attach_statistics, calibrated_ratio,
                                         DEFAULT_RATIO, stored_statistics)
from vdna_pr_ros.matching.stream import map_statistics, MatchingStream
from vdna_pr_ros.pipeline.live_map import LiveMap


def _map(n=40, dim=24, seed=0) -> MapDatabase:
    rng = np.random.default_rng(seed)
    db = MapDatabase(dim, 2, {'method': 'test'})
    stamps = np.arange(2 * n).reshape(n, 2) * 10
    db.extend(rng.normal(0, 1, (n, dim)).astype(np.float32), stamps)
    return db


@pytest.mark.parametrize('name', ['center', 'standardise', 'whiten:6'])
def test_statistics_and_threshold_round_trip(tmp_path, name):
    db = _map()
    stats = attach_statistics(db, name)
    db.acceptance = {'score': 'ratio', 'threshold': 0.71, 'target_precision': 0.99}
    db.save(tmp_path / 'map.pt')
    back = MapDatabase.load(tmp_path / 'map.pt')
    loaded = stored_statistics(back)
    assert loaded.name == name and loaded.count == len(db)
    x = np.asarray(db.descriptors[:3])
    np.testing.assert_allclose(loaded.apply(x), stats.apply(x), rtol=1e-6, atol=1e-6)
    assert calibrated_ratio(back) == pytest.approx(0.71)
    assert back.acceptance['target_precision'] == 0.99


def test_maps_without_statistics_still_load_and_compute_them(tmp_path):
    db = _map()
    db.save(tmp_path / 'old.pt')
    meta, tensors = load_artefact(tmp_path / 'old.pt', MAP_KIND, MAP_FORMAT_VERSION)
    assert 'normalisation' not in meta and 'acceptance' not in meta
    back = MapDatabase.load(tmp_path / 'old.pt')
    assert stored_statistics(back) is None and calibrated_ratio(back) == DEFAULT_RATIO
    cfg = MatchingConfig(normalisation='standardise')
    computed = map_statistics(cfg, back.descriptors, None)
    assert computed.name == 'standardise' and computed.count == len(back)
    # stored statistics of another normalisation are not used for this one
    attach_statistics(back, 'center')
    assert map_statistics(cfg, back.descriptors, stored_statistics(back)).name == 'standardise'


def test_damaged_statistics_fail_with_one_clear_line(tmp_path):
    db = _map()
    attach_statistics(db, 'center')
    meta, arrays = db.normalisation
    db.normalisation = (meta, {**arrays, 'mean': arrays['mean'][:3]})  # inconsistent record
    db.save(tmp_path / 'bad.pt')
    with pytest.raises(ArtefactFormatError, match='normalisation statistics are damaged.*'
                       'rebuild the map'):
        stored_statistics(MapDatabase.load(tmp_path / 'bad.pt'))
    db.acceptance = {'score': 'ratio'}
    with pytest.raises(ArtefactFormatError, match='no usable threshold'):
        calibrated_ratio(db)


def test_live_map_searches_normalised_entries_and_grows_online(tmp_path):
    db = _map(n=30)
    db.save(tmp_path / 'map.pt')
    live = LiveMap.read(tmp_path / 'map.pt')
    cfg = dataclasses.replace(MatchingConfig(), normalisation='standardise')
    stream = MatchingStream(cfg, map_statistics(cfg, live.db.descriptors))
    live.configure_index('flat', 1000, stream.normalise_map)
    query = stream.normalise(np.asarray(db.descriptors[7]))
    dist, idx = live.search_arrays(query, 3, len(live))
    assert idx[0, 0] == 7
    # an online entry is indexed as it was searched (query-side normalisation)
    entry = live.add(np.asarray(db.descriptors[7]) + 5.0, [1000, 1010], None, query)
    dist, idx = live.search_arrays(query, 2, len(live))
    assert sorted(idx[0].tolist()) == [7, entry] and dist[0].min() < 1e-4
    live.save(tmp_path / 'grown.pt')
    assert len(MapDatabase.load(tmp_path / 'grown.pt')) == 31

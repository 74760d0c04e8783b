"""Compact descriptors, IVF-PQ search, filters, multi-session maps and their tools."""

from __future__ import annotations

from pathlib import Path

from conftest import copy_walk
import numpy as np
import pytest
import torch

from vdna_pr_ros.artefacts import load_artefact, save_artefact, tensors_checksum
from vdna_pr_ros.cli import eval as eval_cli
from vdna_pr_ros.cli import map as map_cli
from vdna_pr_ros.cli import merge as merge_cli
from vdna_pr_ros.errors import (
    ArtefactFormatError, ConfigError, DatasetError, IncompatibleArtefactError)
from vdna_pr_ros.maps import MapDatabase
from vdna_pr_ros.maps.compact import fit_projection
from vdna_pr_ros.maps.map_file import MAP_FORMAT_VERSION, MAP_KIND
from vdna_pr_ros.maps.merge import copy_to_store, merge_maps
from vdna_pr_ros.maps.search import SearchIndex
from vdna_pr_ros.maps.store import open_store

TINY = ['--backbone', 'tiny-random', '--bins', '16', '--batch-size', '4', '--seq-len', '3']


def clustered(n: int, dim: int, seed: int = 0) -> np.ndarray:
    """Descriptors around 50 places, anisotropic (a few strong directions)."""
    rng = np.random.default_rng(seed)
    scale = np.geomspace(3.0, 0.05, dim).astype(np.float32)
    centres = rng.standard_normal((50, dim)).astype(np.float32) * scale
    noise = 0.2 * rng.standard_normal((n, dim)).astype(np.float32) * scale
    return centres[rng.integers(0, 50, n)] + noise


def test_rank_caps_the_dimension_and_plain_pca_keeps_rankings():
    """Cap d at n - 1; plain PCA without normalisation, at full rank, keeps every ranking."""
    x = clustered(40, 300)
    proj = fit_projection(x, 256, whiten=0.0, normalise=False)
    assert proj.out_dim <= 39 and proj.requested_dim == 256 and proj.in_dim == 300
    q = clustered(10, 300, seed=1)
    full = np.argsort(np.linalg.norm(x[None] - q[:, None], axis=2), axis=1)
    comp = proj.apply(x), proj.apply(q)
    small = np.argsort(np.linalg.norm(comp[0][None] - comp[1][:, None], axis=2), axis=1)
    np.testing.assert_array_equal(full[:, :5], small[:, :5])
    # whitening + normalisation: unit rows, and a different geometry
    white = fit_projection(x, 16, whiten=1.0)
    np.testing.assert_allclose(np.linalg.norm(white.apply(q), axis=1), 1.0, rtol=1e-5)
    with pytest.raises(ConfigError, match=r'whitening exponent must be in \[0, 1\]'):
        fit_projection(x, 16, whiten=2.0)
    with pytest.raises(DatasetError, match='at least 2 descriptors'):
        fit_projection(x[:1], 16)


def test_compact_map_round_trip_and_damage(tmp_path: Path):
    """A compact map saves its projection; a tampered projection fails at load in one line."""
    x = clustered(60, 64)
    full = MapDatabase(64, 2, {'method': 'm'})
    full.extend(x, np.zeros((60, 2)), robot='r1', session='s1')
    proj = fit_projection(full.descriptors, 8, whiten=0.5)
    db = full.with_projection(proj)
    assert db.dim == 8 and db.label_names('robot') == ('r1',)
    db.save(tmp_path / 'c.pt')
    back = MapDatabase.load(tmp_path / 'c.pt')
    assert back.projection.projection_id == proj.projection_id
    np.testing.assert_array_equal(back.search(x[:4], 1)[1][:, 0], db.search(x[:4], 1)[1][:, 0])
    np.testing.assert_array_equal(back.search(proj.apply(x[:4]), 1)[1], db.search(x[:4], 1)[1])
    wide = clustered(3000, 128, seed=4)
    big = MapDatabase(64, 2, {'method': 'm'}, projection=fit_projection(wide, 64))
    big.extend(wide, np.zeros((3000, 2)))  # full descriptors, projected on the way in
    index = big.index(kind='approx')
    assert index.is_approximate and (index.codes, index.storage) == ('pq', 'float16')
    meta, tensors = load_artefact(tmp_path / 'c.pt', MAP_KIND, MAP_FORMAT_VERSION)
    tensors['projection_scale'] = tensors['projection_scale'] * 2
    save_artefact(tmp_path / 'bad.pt', MAP_KIND, MAP_FORMAT_VERSION, meta, tensors)
    with pytest.raises(ArtefactFormatError, match='do not match the checksum'):
        MapDatabase.load(tmp_path / 'bad.pt')
    meta['checksum'] = tensors_checksum(tensors)  # consistent file, inconsistent projection
    save_artefact(tmp_path / 'bad.pt', MAP_KIND, MAP_FORMAT_VERSION, meta, tensors)
    with pytest.raises(ArtefactFormatError, match='does not match its id'):
        MapDatabase.load(tmp_path / 'bad.pt')
    with pytest.raises(ConfigError, match='already compact'):
        db.with_projection(proj)


def test_maps_without_labels_or_projection_still_load(tmp_path: Path):
    """Files written before robot/session labels existed load with unknown labels."""
    db = MapDatabase(8, 2, {'method': 'm'})
    db.extend(np.eye(8, dtype=np.float32)[:3], np.zeros((3, 2)))
    db.save(tmp_path / 'm.pt')
    meta, tensors = load_artefact(tmp_path / 'm.pt', MAP_KIND, MAP_FORMAT_VERSION)
    for key in ('robot_names', 'session_names'):
        meta.pop(key)
    for key in ('robot_ids', 'session_ids'):
        tensors.pop(key)
    del meta['checksum'], meta['parent_id']  # as format-1 files, which predate both
    save_artefact(tmp_path / 'old.pt', MAP_KIND, 1, meta, tensors)
    old = MapDatabase.load(tmp_path / 'old.pt')
    assert old.projection is None and old.entry(2).robot == '' and old.entry(2).session == ''


def test_ivf_pq_agrees_with_exact_and_honours_filters():
    """IVF-PQ shortlist + exact re-ranking finds the exact top-1; bitmap filters hold."""
    x = clustered(12000, 64)
    index = SearchIndex(64, kind='approx', train_size=2, projection='none', codes='pq',
                        pq_bytes=8, storage='float16', nlist=64, nprobe=8, rerank=64)
    index.add(x)
    assert index.is_approximate and index.cells == 64
    q = x[:200] + 0.01 * np.random.default_rng(3).standard_normal((200, 64)).astype(np.float32)
    _, approx = index.search(q, 3)
    _, exact = index.search(q, 3, exact=True)
    assert np.mean(approx[:, 0] == exact[:, 0]) >= 0.95
    allowed = np.arange(len(x)) % 2 == 1
    _, idx = index.search(q, 5, allowed=allowed)
    assert (idx[idx >= 0] % 2 == 1).all() and (idx[:, 0] >= 0).all()
    _, idx = index.search(q, 5, allowed=allowed, max_entry=1000)
    assert ((idx % 2 == 1) & (idx < 1000)).all()
    with pytest.raises(ConfigError, match='pq_bytes=7 must divide'):
        bad = SearchIndex(64, kind='approx', train_size=2, projection='none', codes='pq',
                          pq_bytes=7)
        bad.add(x[:1000])
    with pytest.raises(ConfigError, match='one value per entry'):
        index.search(q, 1, allowed=allowed[:5])


def test_merge_checks_compatibility_and_keeps_sessions(tmp_path: Path):
    """Merged maps keep their labels; other settings or projections are refused by name."""
    a = MapDatabase(16, 2, {'method': 'vdna-quantile', 'bins': 16})
    a.extend(clustered(30, 16), np.zeros((30, 2)), source='bag_a')
    b = MapDatabase(16, 2, {'method': 'vdna-quantile', 'bins': 16})
    b.extend(clustered(20, 16, 1), np.ones((20, 2)), robot='r2', session='drive-2')
    merged = merge_maps([a, b], robots=['r1', 'ignored'], sessions=['drive-1', 'ignored'])
    assert len(merged) == 50
    assert merged.entry(0).robot == 'r1' and merged.entry(0).session == 'drive-1'
    assert merged.entry(0).source == 'bag_a'
    assert merged.entry(49).robot == 'r2' and merged.entry(49).session == 'drive-2'
    np.testing.assert_array_equal(merged.descriptors[30:], b.descriptors)
    other = MapDatabase(16, 2, {'method': 'vdna-quantile', 'bins': 32})
    with pytest.raises(IncompatibleArtefactError, match='bins: map has 16, expected 32'):
        merge_maps([a, other])
    compact = a.with_projection(fit_projection(a.descriptors, 4))
    with pytest.raises(IncompatibleArtefactError, match='compact projection'):
        merge_maps([compact, b.with_projection(fit_projection(b.descriptors, 4))])
    store = open_store(str(tmp_path / 'fleet.pt'), dim=16, seq_len=2,
                       descriptor_config=merged.descriptor_config, compat={})
    assert copy_to_store(merged, store) == 50
    hit = store.search(b.descriptors[:1], 1)[0][0]
    assert (hit.entry, hit.robot, hit.session) == (30, 'r2', 'drive-2')


def _walk(tmp_path: Path, walk: str, n: int) -> Path:
    return copy_walk(tmp_path, walk, range(n))


def test_map_cli_compact_append_and_merge(tmp_path: Path, capsys):
    """vdna-pr-map --compact-dim, --append as a new session, vdna-pr-merge, eval on the map."""
    right, left = _walk(tmp_path, 'day_right', 14), _walk(tmp_path, 'day_left', 10)
    out = tmp_path / 'compact.pt'
    assert map_cli.main(TINY + ['--map-source', str(right), '--out', str(out),
                                '--compact-dim', '64', '--whiten', '0', '--robot', 'r1']) == 0
    assert 'dims (asked 64; 12 entries span at most 11)' in capsys.readouterr().out
    db = MapDatabase.load(out)
    assert db.projection is not None and db.dim == db.projection.out_dim <= 11
    assert db.label_names('session') == (str(right),)
    both = tmp_path / 'both.pt'
    assert map_cli.main(TINY + ['--map-source', str(left), '--out', str(both), '--append',
                                str(out), '--robot', 'r2', '--session', 'left']) == 0
    merged = MapDatabase.load(both)
    # a new version of the same map: every save gets a new id, the base's is its parent
    assert len(merged) == 12 + 8 and merged.parent_id == db.map_id
    assert merged.label_names('robot') == ('r1', 'r2')
    assert merged.projection.projection_id == db.projection.projection_id
    # queries through the map's own pipeline: projected by the same code
    assert eval_cli.main(['--map', str(both), '--query-source', str(left),
                          '--tolerance-frames', '0']) == 0
    assert 'Recall@1 100.0' in capsys.readouterr().out  # the left walk is in the map
    full = tmp_path / 'full.pt'
    assert map_cli.main(TINY + ['--map-source', str(left), '--out', str(full)]) == 0
    assert merge_cli.main([str(out), str(full), '--out', str(tmp_path / 'm.pt')]) == 1
    assert 'compact projection' in capsys.readouterr().err
    assert merge_cli.main([str(both), '--store', 'file:' + str(tmp_path / 'fleet.pt')]) == 0
    assert 'copied 20 entries' in capsys.readouterr().out
    assert torch.load(tmp_path / 'fleet.pt', weights_only=True)['meta']['size'] == 20

"""The one evaluation path: streamed windows or cached frames, ranking, window GT, results."""

from __future__ import annotations

import numpy as np
import pytest

from vdna_pr_ros.config import DescriptorConfig
from vdna_pr_ros.errors import ConfigError, DatasetError
from vdna_pr_ros.evaluation.evaluate import (evaluate_method, GroundTruthSpec, rank_windows,
                                             window_ids)
from vdna_pr_ros.features.windows import TraverseWindows
from vdna_pr_ros.maps.search import SearchIndex
from vdna_pr_ros.methods import build_method

META = {'backbone_id': 'b', 'layer_names': ['a'], 'neurons_per_layer': [3], 'bins': 4,
        'calibration_id': 'c'}


def _windows(desc: np.ndarray, seq_len: int, source: str, poses=None) -> TraverseWindows:
    n = len(desc) + seq_len - 1
    frames = np.arange(len(desc))[:, None] + np.arange(seq_len)[None, :]
    return TraverseWindows(desc.astype(np.float32), frames, np.arange(n) * 10,
                           [str(i) for i in range(n)], None, poses, {'source': source})


def test_recall_of_streamed_windows_by_hand():
    # map windows 0..3 at places 0, 1, 2, 3 (one-hot); queries 0..2 there, query 3 far from 3
    places = np.eye(4)
    map_side = _windows(places, 2, 'map')
    queries = np.stack([places[0], places[1], places[2] * 0.7 + places[3] * 0.3, -places[3]])
    query_side = _windows(queries, 2, 'query')
    method = build_method(DescriptorConfig(method='gap'), META)
    spec = GroundTruthSpec(tolerance_frames=0)
    results, gt = evaluate_method(method, map_side, query_side, spec, 2, 2, dataset='hand')
    # query windows end at frames 1..4, map windows at 1..4: positives are the same index
    assert [r[0] for r in results['per_query']['top_k_indices'][:3]] == [0, 1, 2]
    assert results['recall']['all_queries']['1'] == pytest.approx(3 / 4)  # query 3 misses
    assert results['counts'] == {'map_entries': 4, 'queries': 4, 'queries_with_positive': 4,
                                 'queries_without_positive': 0}
    assert results['descriptor']['map_seq_len'] == 2 and results['map_source'] == 'map'
    assert gt.num_queries == 4


def test_window_ids_and_gt_kinds_agree():
    map_side, query_side = _windows(np.eye(5), 3, 'm'), _windows(np.eye(5), 3, 'q')
    assert window_ids(map_side, 3).tolist() == [2, 3, 4, 5, 6]
    spec = GroundTruthSpec(tolerance_frames=1)
    direct = spec.window_gt(map_side, query_side, np.array([2, 4, 6]), np.array([3, 6]))
    frame = spec.frame_gt_counts(7, 7).subset(queries=np.array([3, 6]),
                                              map_entries=np.array([2, 4, 6]))
    for q in range(2):
        assert sorted(direct[q]) == sorted(frame[q])
    with pytest.raises(DatasetError, match='--radius-m needs poses for both traverses'):
        GroundTruthSpec(radius_m=5.0).window_gt(map_side, query_side, np.arange(2),
                                                np.arange(2))
    with pytest.raises(ConfigError, match='no ground truth given'):
        GroundTruthSpec().window_gt(map_side, query_side, np.arange(2), np.arange(2))


def test_radius_gt_uses_the_windows_last_frame_poses():
    poses = np.zeros((6, 3))
    poses[:, 0] = np.arange(6) * 10.0
    map_side = _windows(np.eye(4), 3, 'm', poses)
    query_side = _windows(np.eye(4), 3, 'q', poses + [4.0, 0, 0])
    gt = GroundTruthSpec(radius_m=5.0).window_gt(map_side, query_side, map_side.window_ids,
                                                 query_side.window_ids)
    assert [gt[q].tolist() for q in range(4)] == [[0], [1], [2], [3]]


def test_rank_windows_is_exact_l2():
    rng = np.random.default_rng(0)
    db, q = rng.normal(size=(30, 8)), rng.normal(size=(5, 8))
    method = build_method(DescriptorConfig(method='gap'), META)
    dist, idx, found = rank_windows(method, _windows(db, 1, 'm'), _windows(q, 1, 'q'), 1, 1, 3)
    assert found is None  # no matching stage asked for
    brute = ((q[:, None] - db[None]) ** 2).sum(-1)
    assert np.array_equal(idx, np.argsort(brute, axis=1)[:, :3])
    assert np.allclose(dist, np.sqrt(np.sort(brute, axis=1)[:, :3]), rtol=1e-4)  # L2, not L2²
    index = SearchIndex(8, kind='flat')
    index.add(db.astype(np.float32))
    flat = index.search(q, 3)
    assert np.array_equal(flat[1], idx) and np.array_equal(flat[0], dist)  # the same scan

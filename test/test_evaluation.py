"""Tests of ground truth, Recall@N, precision-recall, results files and plots."""

from __future__ import annotations

import json

import numpy as np
import pytest

from vdna_pr_ros.errors import ArtefactFormatError, ConfigError, DatasetError
from vdna_pr_ros.evaluation import (
    evaluate_ranking, format_table, GroundTruth, gt_from_csv, gt_from_frame_tolerance,
    gt_from_positions, gt_from_vprbench_npy, load_results_json, make_results,
    plot_match_strip, plot_pr_curves, plot_recall_curves, precision_recall, recall_at_n,
    write_results_json)
from vdna_pr_ros.evaluation import ground_truth as gt_module

PNG_MAGIC = b'\x89PNG\r\n\x1a\n'


def _lists(gt: GroundTruth) -> list[list[int]]:
    """Return the ground truth as plain lists."""
    return [a.tolist() for a in gt.as_lists()]


def _hand_case() -> tuple[np.ndarray, GroundTruth]:
    """4 queries, 6 map entries; query 2 has no positive."""
    gt = GroundTruth.from_lists([[2], [0, 1], [], [5]], num_map=6)
    ranked = np.array([[2, 0, 1],    # first positive at rank 0
                       [3, 1, 4],    # first positive at rank 1
                       [0, 1, 2],    # no positive exists
                       [0, 1, 2]])   # positive 5 not retrieved
    return ranked, gt


# ---------------------------------------------------------------- ground truth


def test_ground_truth_csr_accessors():
    """CSR rows, counts, membership and subsetting agree with the pairs."""
    gt = GroundTruth.from_pairs(np.array([1, 0, 1, 1]), np.array([3, 2, 0, 3]), 3, 4)
    assert gt.indptr.tolist() == [0, 1, 3, 3]
    assert gt.indices.tolist() == [2, 0, 3]
    assert len(gt) == 3 and gt[1].tolist() == [0, 3] and gt[-1].tolist() == []
    assert gt.has_positive.tolist() == [True, True, False]
    assert gt.num_with_positive == 2 and gt.num_without_positive == 1
    assert gt.contains(np.array([0, 0, 1, 2, 0]), np.array([2, 3, 3, 0, -1])).tolist() == [
        True, False, True, False, False]
    sub = gt.subset(np.array([1, 0]), np.array([3, 2]))
    assert _lists(sub) == [[0], [1]] and sub.num_map == 2


def test_ground_truth_rejects_bad_indices():
    """Out-of-range indices and uncovered queries raise DatasetError."""
    with pytest.raises(DatasetError, match=r'map index 4, but the map has 4 entries'):
        GroundTruth.from_lists([[4]], num_map=4)
    with pytest.raises(DatasetError, match=r'query index 3, but there are 3 queries'):
        GroundTruth.from_pairs(np.array([3]), np.array([0]), 3, 4)
    gt = GroundTruth.from_lists([[0], [1]], num_map=2, source='x')
    with pytest.raises(DatasetError, match=r'has 2 query rows but the dataset has 3'):
        gt.require_covers(3, 2)
    with pytest.raises(DatasetError, match=r'map of 2 entries but the dataset map has 5'):
        gt.require_covers(2, 5)


def test_gt_from_frame_tolerance_unsorted_map():
    """Frame tolerance works on unsorted map ids."""
    gt = gt_from_frame_tolerance(np.array([0, 5, 10]), np.array([9, 0, 1, 4, 6]), 1)
    assert _lists(gt) == [[1, 2], [3, 4], [0]]
    assert gt.num_map == 5 and 'tolerance +-1' in gt.source


def test_gt_from_frame_tolerance_errors():
    """Bad tolerances, ids and empty ground truth are rejected."""
    with pytest.raises(DatasetError, match=r'tolerance -1 must be an integer >= 0'):
        gt_from_frame_tolerance(np.arange(3), np.arange(3), -1)
    with pytest.raises(DatasetError, match=r'no positive for any of its 2 queries'):
        gt_from_frame_tolerance(np.array([100, 200]), np.arange(3), 2)
    with pytest.raises(DatasetError, match=r'query_frame_ids must be a 1-D array of integers'):
        gt_from_frame_tolerance(np.array([0.5]), np.arange(3), 0)


def test_gt_from_positions_radius_and_groups():
    """The radius is inclusive and groups keep positives apart."""
    q = np.array([[0.0, 0.0], [100.0, 0.0], [1000.0, 1000.0]])
    m = np.array([[0.0, 10.0], [0.0, 30.0], [95.0, 0.0], [0.0, -24.0]])
    gt = gt_from_positions(q, m, 25.0)
    assert _lists(gt) == [[0, 3], [2], []]
    assert gt.num_without_positive == 1
    grouped = gt_from_positions(q, m, 25.0, np.array(['a', 'a', 'a']),
                                np.array(['a', 'b', 'a', 'b']))
    assert _lists(grouped) == [[0], [2], []]


def test_gt_from_positions_chunked_matches_brute_force(monkeypatch):
    """Grid search, its chunking and the brute-force fallback all match numpy."""
    rng = np.random.default_rng(0)
    q, m = rng.uniform(0, 200, (37, 2)), rng.uniform(0, 200, (53, 2))
    qg, mg = rng.integers(0, 2, 37), rng.integers(0, 2, 53)
    dist = np.linalg.norm(q[:, None] - m[None], axis=-1)
    same = qg[:, None] == mg[None, :]
    expected = [np.flatnonzero(row <= 30.0).tolist() for row in dist]
    expected_grouped = [np.flatnonzero((d <= 30.0) & s).tolist() for d, s in zip(dist, same)]
    assert _lists(gt_from_positions(q, m, 30.0)) == expected
    monkeypatch.setattr(gt_module, 'POSITION_CHUNK_ELEMENTS', 20)  # many small chunks
    assert _lists(gt_from_positions(q, m, 30.0)) == expected
    assert _lists(gt_from_positions(q, m, 30.0, qg, mg)) == expected_grouped
    # A tiny radius over a huge span overflows the grid keys: brute force takes over.
    far = np.array([[0.0, 0.0], [1e9, 1e9]])
    assert _lists(gt_from_positions(far, far, 1e-9)) == [[0], [1]]


def test_gt_from_positions_errors():
    """Bad shapes, NaN positions and radii are rejected."""
    with pytest.raises(DatasetError, match=r'must have shape \(n, 2\)'):
        gt_from_positions(np.zeros((3, 3)), np.zeros((2, 2)), 25.0)
    with pytest.raises(DatasetError, match=r'NaN or inf positions'):
        gt_from_positions(np.array([[0.0, np.nan]]), np.zeros((2, 2)), 25.0)
    with pytest.raises(DatasetError, match=r'radius -1.0 m must be a positive number'):
        gt_from_positions(np.zeros((1, 2)), np.zeros((2, 2)), -1.0)


def _save_vprbench(path, rows):
    """Save rows as a VPR-Bench object array."""
    data = np.empty((len(rows), 2), dtype=object)
    for i, row in enumerate(rows):
        data[i, 0], data[i, 1] = row
    np.save(path, data, allow_pickle=True)


def test_gt_from_vprbench_npy(tmp_path):
    """A VPR-Bench object array is read in query order."""
    path = tmp_path / 'ground_truth_new.npy'
    _save_vprbench(path, [[1, [0]], [0, np.array([1, 2])], [2, []]])
    gt = gt_from_vprbench_npy(path, num_queries=3, num_map=4)
    assert _lists(gt) == [[1, 2], [0], []] and gt.num_map == 4
    assert gt_from_vprbench_npy(path).num_map == 3


def test_gt_from_vprbench_npy_errors(tmp_path):
    """Short, out-of-range, duplicated or malformed rows are rejected."""
    path = tmp_path / 'gt.npy'
    _save_vprbench(path, [[0, [1]], [1, [0]]])
    with pytest.raises(DatasetError, match=r'has 2 rows but there are 3 queries'):
        gt_from_vprbench_npy(path, num_queries=3)
    with pytest.raises(DatasetError, match=r'map index 1, but the map has 1 entries'):
        gt_from_vprbench_npy(path, num_map=1)
    _save_vprbench(path, [[0, [1]], [5, [0]]])
    with pytest.raises(DatasetError, match=r'query index 5 is outside 0..1'):
        gt_from_vprbench_npy(path)
    _save_vprbench(path, [[0, [1]], [0, [0]]])
    with pytest.raises(DatasetError, match=r'query index 0 appears 2 times; expected each'):
        gt_from_vprbench_npy(path)
    _save_vprbench(path, [[0, ['a']], [1, [0]]])
    with pytest.raises(DatasetError, match=r'row 0: .* is not \[query_index, \[map indices\]\]'):
        gt_from_vprbench_npy(path)
    (tmp_path / 'text.npy').write_text('not numpy')
    with pytest.raises(DatasetError, match=r'is not a readable .npy ground truth file'):
        gt_from_vprbench_npy(tmp_path / 'text.npy')
    with pytest.raises(DatasetError, match=r'does not exist'):
        gt_from_vprbench_npy(tmp_path / 'missing.npy')


def test_gt_from_csv(tmp_path):
    """Pairs CSV with extra columns and queries without positives."""
    path = tmp_path / 'gt.csv'
    path.write_text('map_index,query_index,note\n3,0,a\n1,0,b\n0,2,c\n')
    gt = gt_from_csv(path, num_queries=4, num_map=5)
    assert _lists(gt) == [[1, 3], [], [0], []] and gt.num_without_positive == 2
    assert gt_from_csv(path).num_queries == 3
    with pytest.raises(DatasetError, match=r'query index 2, but there are 2 queries'):
        gt_from_csv(path, num_queries=2)
    path.write_text('0,1\n1,2\n')
    with pytest.raises(DatasetError, match=r"header row \['0', '1'\] must name the columns"):
        gt_from_csv(path)
    path.write_text('query_index,map_index\n')
    with pytest.raises(DatasetError, match=r'has a header but no positive pairs'):
        gt_from_csv(path)
    path.write_text('query_index,map_index\n0,x\n')
    with pytest.raises(DatasetError, match=r'rows must hold integer'):
        gt_from_csv(path)


# ---------------------------------------------------------------- recall and PR


def test_recall_at_n_hand_case():
    """Recall@N over both denominators on a hand-computed case."""
    ranked, gt = _hand_case()
    res = recall_at_n(ranked, gt, ns=(1, 2, 3))
    # Successes: @1 {q0}, @2 {q0, q1}, @3 {q0, q1}. 4 queries, 3 with a positive.
    assert res.recall_all_queries == {1: 0.25, 2: 0.5, 3: 0.5}
    assert res.recall_with_positive == pytest.approx({1: 1 / 3, 2: 2 / 3, 3: 2 / 3})
    assert (res.num_queries, res.num_with_positive, res.num_without_positive) == (4, 3, 1)
    assert res.first_correct_rank.tolist() == [0, 1, -1, -1]


def test_recall_at_n_default_ns_small_map_and_padding():
    """A map smaller than N needs only k = map size; -1 never counts."""
    gt = GroundTruth.from_lists([[2], [4]], num_map=5)
    ranked = np.array([[0, 1, 2, 3, 4], [0, -1, -1, -1, -1]])
    res = recall_at_n(ranked, gt)  # k=5 = map size, enough for R@10 and R@20
    assert res.recall_with_positive == {1: 0.0, 5: 0.5, 10: 0.5, 20: 0.5}


def test_recall_at_n_errors():
    """Too few columns, mismatched rows and bad N raise clear errors."""
    ranked, gt = _hand_case()
    with pytest.raises(ConfigError, match=r'k=3 matches .* Recall@5 needs 5; search with '
                                          r'top_k >= 5'):
        recall_at_n(ranked, gt, ns=(1, 5))
    with pytest.raises(DatasetError, match=r'3 ranked queries but the ground truth'):
        recall_at_n(ranked[:3], gt, ns=(1,))
    with pytest.raises(ConfigError, match=r'must be integers >= 1'):
        recall_at_n(ranked, gt, ns=(0,))


def test_precision_recall_hand_case():
    """Precision, recall and AP on a hand-computed case."""
    d = np.array([0.3, 0.1, 0.5, 0.2, 0.4])
    ok = np.array([True, True, False, False, False])
    pos = np.array([True, True, False, True, True])
    pr = precision_recall(d, ok, pos)
    # Sorted by distance: 0.1 T, 0.2 F, 0.3 T, 0.4 F, 0.5 F(no positive); 4 with a positive.
    assert pr.thresholds.tolist() == [0.1, 0.2, 0.3, 0.4, 0.5]
    assert pr.precision == pytest.approx([1.0, 0.5, 2 / 3, 0.5, 0.4])
    assert pr.recall == pytest.approx([0.25, 0.25, 0.5, 0.5, 0.5])
    assert pr.auc == pytest.approx(0.25 * 1.0 + 0.25 * 2 / 3)  # = 5/12
    assert pr.recall_at_full_precision == 0.25


def test_precision_recall_ties_and_errors():
    """Tied distances share a threshold; bad inputs raise."""
    pr = precision_recall(np.array([0.1, 0.1, 0.2]), np.array([True, False, True]),
                          np.ones(3, dtype=bool))
    assert pr.precision == pytest.approx([0.5, 2 / 3])
    assert pr.auc == pytest.approx(1 / 3 * 0.5 + 1 / 3 * 2 / 3)
    assert pr.recall_at_full_precision == 0.0
    with pytest.raises(DatasetError, match=r'marked correct for a query without any positive'):
        precision_recall(np.zeros(2), np.array([True, False]), np.array([False, True]))
    with pytest.raises(DatasetError, match=r'hold NaN \(first at query 1\)'):
        precision_recall(np.array([0.0, np.nan]), np.zeros(2), np.ones(2))
    with pytest.raises(DatasetError, match=r'2 distances, 1 correctness flags'):
        precision_recall(np.zeros(2), np.zeros(1), np.ones(2))


def test_evaluate_ranking_uses_first_column():
    """The PR curve uses the best match of each query."""
    ranked, gt = _hand_case()
    dist = np.array([[0.1, 0.5, 0.6], [0.2, 0.3, 0.4], [0.3, 0.4, 0.5], [0.4, 0.5, 0.6]])
    recall, pr = evaluate_ranking(ranked, dist, gt, ns=(1, 2))
    assert recall.recall_with_positive[1] == pytest.approx(1 / 3)
    assert pr.precision[0] == 1.0 and pr.recall[-1] == pytest.approx(1 / 3)


# ---------------------------------------------------------------- results files


def _results(method: str = 'vdna-quantile') -> dict:
    ranked, gt = _hand_case()
    dist = np.array([[0.1, 0.5, np.inf], [0.2, 0.3, 0.4], [0.3, 0.4, 0.5], [0.4, 0.5, 0.6]])
    recall, pr = evaluate_ranking(ranked, dist, gt, ns=(1, 2, 3))
    return make_results(method=method, dataset='hand', map_source='map/', query_source='q/',
                        recall=recall, pr=pr, ranked_indices=ranked, ranked_distances=dist,
                        num_map=6, ground_truth='explicit',
                        descriptor={'bins': np.int64(500), 'layers': ('a', 'b')},
                        timing={'query_s': np.float32(1.5)})


def test_results_json_round_trip(tmp_path):
    """Results written atomically read back identical."""
    results = _results()
    path = write_results_json(tmp_path / 'out' / 'results.json', results)
    loaded = load_results_json(path)
    assert loaded['schema_version'] == 1 and loaded['method'] == 'vdna-quantile'
    assert loaded['recall']['with_positive']['1'] == pytest.approx(1 / 3)
    assert loaded['recall']['all_queries'] == {'1': 0.25, '2': 0.5, '3': 0.5}
    assert loaded['counts'] == {'map_entries': 6, 'queries': 4, 'queries_with_positive': 3,
                                'queries_without_positive': 1}
    assert loaded['per_query']['top_k_distances'][0] == [0.1, 0.5, None]
    assert loaded['per_query']['first_correct_rank'] == [0, 1, -1, -1]
    assert loaded['descriptor'] == {'bins': 500, 'layers': ['a', 'b']}
    assert loaded['pr']['auc_kind'] == 'average_precision'
    assert json.loads(path.read_text()) == loaded
    assert [p.name for p in path.parent.iterdir()] == ['results.json']


def test_results_json_errors(tmp_path):
    """Wrong kind, version or broken JSON raise ArtefactFormatError."""
    with pytest.raises(ArtefactFormatError, match=r'build them with make_results'):
        write_results_json(tmp_path / 'r.json', {'method': 'x'})
    bad = tmp_path / 'bad.json'
    bad.write_text(json.dumps({'kind': 'something-else'}))
    with pytest.raises(ArtefactFormatError, match=r'is not a vdna_pr_ros results file'):
        load_results_json(bad)
    results = _results()
    results['schema_version'] = 99
    bad.write_text(json.dumps(results))
    with pytest.raises(ArtefactFormatError, match=r'schema version 99, .* reads version 1'):
        load_results_json(bad)
    bad.write_text('{not json')
    with pytest.raises(ArtefactFormatError, match=r'is not valid JSON'):
        load_results_json(bad)


def test_format_table():
    """The table has one row per method and the R@N columns."""
    table = format_table([_results('vdna-pr'), _results('vdna-quantile')])
    lines = table.splitlines()
    assert lines[0].split() == ['method', 'dataset', 'queries', 'R@1', 'R@2', 'R@3', 'R@1',
                                'all', 'AP']
    assert lines[2].split()[:6] == ['vdna-pr', 'hand', '3/4', '33.3', '66.7', '66.7']
    assert lines[3].startswith('vdna-quantile')
    assert 'queries with >= 1 positive' in lines[-1]


# ---------------------------------------------------------------- plots


def _is_png(path) -> bool:
    """Return whether ``path`` is a non-trivial PNG file."""
    return path.is_file() and path.stat().st_size > 100 and path.read_bytes()[:8] == PNG_MAGIC


def test_plots_write_pngs(tmp_path):
    """Each plot writes a valid, non-empty PNG."""
    ranked, gt = _hand_case()
    dist = np.tile(np.array([0.1, 0.2, 0.3]), (4, 1))
    recall, pr = evaluate_ranking(ranked, dist, gt, ns=(1, 2, 3))
    results = _results()
    assert _is_png(plot_recall_curves(tmp_path / 'recall.png',
                                      {'a': recall, 'b (from json)': results}))
    assert _is_png(plot_pr_curves(tmp_path / 'pr.png', {'a': pr, 'b': results}))
    colours = np.array([[200, 40, 40], [40, 200, 40], [40, 40, 200], [200, 200, 40],
                        [40, 200, 200], [200, 40, 200]], dtype=np.uint8)
    map_thumbs = [np.full((24, 32, 3), c, dtype=np.uint8) for c in colours]
    strip = plot_match_strip(tmp_path / 'strip.png', ranked, gt,
                             lambda i: np.full((24, 32, 3), 30 * i, dtype=np.uint8),
                             map_thumbs, title='hand case')
    assert _is_png(strip)
    with pytest.raises(DatasetError, match=r'no curves to plot'):
        plot_recall_curves(tmp_path / 'x.png', {})

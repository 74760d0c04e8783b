"""Window-level ground truth: any frame of a map window vs any frame of the query window."""

from __future__ import annotations

import logging

import numpy as np
import pytest

from vdna_pr_ros.errors import DatasetError
from vdna_pr_ros.evaluation import (consecutive_windows, GroundTruth, gt_from_frame_tolerance,
                                    window_ground_truth)
from vdna_pr_ros.evaluation.evaluate import window_gt
from vdna_pr_ros.evaluation.live import live_ground_truth


def test_consecutive_windows():
    np.testing.assert_array_equal(consecutive_windows(5, 3), [[0, 1, 2], [1, 2, 3], [2, 3, 4]])
    assert consecutive_windows(2, 3).shape == (0, 3)


def test_any_frame_rule_by_hand():
    # Query frame i shows map frame i (tolerance 0); 6 frames each, windows of 3.
    frames = gt_from_frame_tolerance(np.arange(6), np.arange(6), 0, report=False)
    gt = window_ground_truth(frames, consecutive_windows(6, 3), consecutive_windows(6, 3))
    # Query window q holds frames q..q+2, map window m frames m..m+2: overlap iff |q - m| <= 2.
    expected = [[m for m in range(4) if abs(q - m) <= 2] for q in range(4)]
    assert [list(p) for p in gt.as_lists()] == expected
    last = window_ground_truth(frames, consecutive_windows(6, 3), consecutive_windows(6, 3),
                               'last')
    assert [list(p) for p in last.as_lists()] == [[0], [1], [2], [3]]


def test_map_windows_of_other_length_and_saved_map_rows():
    frames = gt_from_frame_tolerance(np.arange(5), np.arange(8), 0, report=False)
    rows = np.array([[0, 1, 2, 3], [2, 3, 4, 5], [4, 5, 6, 7]])  # a saved map's frame_indices
    gt = window_ground_truth(frames, consecutive_windows(5, 2), rows)
    assert [list(p) for p in gt.as_lists()] == [[0], [0, 1], [0, 1], [0, 1, 2]]


def test_positives_on_the_first_map_frames_are_kept(caplog):
    # The queries show only map frames 0 and 1, which no 5-frame map window ends at.
    pairs = GroundTruth.from_pairs([0, 1, 2, 3, 4, 5, 6, 7], [0, 0, 1, 1, 0, 1, 0, 1], 8, 8)
    queries, maps = consecutive_windows(8, 1), consecutive_windows(8, 5)
    with pytest.raises(DatasetError, match='no positive for any of its 8 queries'):
        window_ground_truth(pairs, queries, maps, 'last')
    with caplog.at_level(logging.WARNING):
        gt = window_ground_truth(pairs, queries, maps)
    # Map frame 0 is in window 0 only, map frame 1 in windows 0 and 1.
    expected = [[0] if m == 0 else [0, 1] for m in [0, 0, 1, 1, 0, 1, 0, 1]]
    assert [list(p) for p in gt.as_lists()] == expected
    assert 'have no positive' not in caplog.text


def test_queries_without_positive_are_reported_in_window_terms(caplog):
    # Map frames 0..9; query frames 0..9 where frames 6..9 show a place not on the map.
    frames = GroundTruth.from_lists([[i] for i in range(6)] + [[]] * 4, 10)
    with caplog.at_level(logging.WARNING):
        gt = window_gt(frames, 10, 10, 3, 3)
    # Query windows 0..7; windows 4 and 5 still hold frames 4 and 5, 6 and 7 hold none.
    assert gt.num_queries == 8 and gt.num_without_positive == 2
    assert '2 of 8 queries have no positive' in caplog.text
    assert caplog.text.count('have no positive') == 1


def test_live_ground_truth_uses_every_frame_of_the_windows():
    frame_of = {1000 + i: i for i in range(8)}
    docs = [{'header': {'stamp_ns': 1000 + q + 2},
             'window': {'stamps_ns': [1000 + q + k for k in range(3)]}} for q in range(6)]
    map_rows = consecutive_windows(8, 3)
    kept, gt = live_ground_truth(docs, frame_of, map_rows, tolerance=0)
    offline = window_gt(gt_from_frame_tolerance(np.arange(8), np.arange(8), 0, report=False),
                        8, 8, 3, 3)
    assert len(kept) == 6
    assert [list(p) for p in gt.as_lists()] == [list(p) for p in offline.as_lists()]
    _, newest = live_ground_truth(docs, frame_of, map_rows[:, -1], tolerance=0)
    assert [list(p) for p in newest.as_lists()] == [[q] for q in range(6)]


def test_saved_map_keeps_positives_on_its_first_frames(tmp_path, capsys):
    """Queries showing map frames 0..3 of 5-frame map windows (the issue's saved-map case)."""
    import json

    import cv2

    from vdna_pr_ros.cli import eval as eval_cli
    from vdna_pr_ros.cli import map as map_cli
    rng = np.random.default_rng(3)
    strip = cv2.resize(rng.integers(0, 256, (4, 14, 3), dtype=np.uint8), (8 * 14, 32),
                       interpolation=cv2.INTER_CUBIC)
    for name, count in (('map', 8), ('query', 4)):
        (tmp_path / name).mkdir()
        for i in range(count):
            cv2.imwrite(str(tmp_path / name / f'{i:03d}.png'), strip[:, 8 * i:8 * i + 32])
    assert map_cli.main(['--backbone', 'tiny-random', '--bins', '16', '--seq-len', '5',
                         '--map-source', str(tmp_path / 'map'), '--out',
                         str(tmp_path / 'map.pt')]) == 0
    argv = ['--map', str(tmp_path / 'map.pt'), '--query-source', str(tmp_path / 'query'),
            '--query-seq-len', '1', '--tolerance-frames', '0', '--json', str(tmp_path / 'r.json')]
    capsys.readouterr()
    assert eval_cli.main(argv) == 0, capsys.readouterr().err
    counts = json.loads((tmp_path / 'r.json').read_text())['counts']
    assert counts['queries'] == 4 and counts['queries_with_positive'] == 4
    assert eval_cli.main(argv + ['--window-gt', 'last']) == 1
    assert 'no positive for any of its 4 queries' in capsys.readouterr().err

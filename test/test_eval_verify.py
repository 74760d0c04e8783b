"""
``vdna-pr-eval --verify`` on real frames: the node's rule, scored with the claimed pairs.

Sixty frames of the Gardens Point walks (frames 60-119: a stretch of foliage seen from the
other side of the path, 72-98, where few frame pairs verify) through the shared MobileNetV2,
every default (sequence matching on): the default verification tries every pair a candidate
claims (its window and its sequence's earlier windows) and verifies more queries than the
window's own pairs, never a wrong one.
"""

from __future__ import annotations

import json

from conftest import copy_walk
import pytest

from vdna_pr_ros.cli import eval as eval_cli

FRAMES = range(60, 120)


@pytest.fixture(scope='module')
def folders(tmp_path_factory):
    """Copy frames 60-119 of both walks (renumbered from 0) into two folders."""
    root = tmp_path_factory.mktemp('walks')
    for walk in ('day_right', 'day_left'):
        copy_walk(root, walk, FRAMES)
    return root / 'day_right', root / 'day_left'


def run(tmp_path, folders, mobilenet_path, *extra: str) -> dict:
    """Evaluate day_left against day_right with --verify; return the results JSON."""
    out = tmp_path / f'r{len(extra)}.json'
    assert eval_cli.main(['--backbone', f'onnx:{mobilenet_path}', '--map-source',
                          str(folders[0]), '--query-source', str(folders[1]), '--seq-len', '5',
                          '--tolerance-frames', '2', '--verify', '--json', str(out),
                          *extra]) == 0
    return json.loads(out.read_text())


def test_claimed_pairs_verify_more_queries_and_none_wrongly(tmp_path, folders, mobilenet_path):
    full = run(tmp_path, folders, mobilenet_path)
    per = full['precision']['per_query']
    n = len(full['per_query']['top_k_indices'])
    assert n == len(FRAMES) - 4 and len(per['depth']) == n
    # the sequence grows from one window to matching.sequence_length = 25
    assert per['depth'][0] == 1 and max(per['depth']) == 25
    assert all(0.8 <= s <= 1.25 for row in per['speeds'] for s in row)
    seq = full['extra']['verification']
    window = run(tmp_path, folders, mobilenet_path, '--window-pairs', '5')['extra']['verification']
    print(f"rank 1 verified: claimed pairs {seq['verified_queries']}, window pairs "
          f"{window['verified_queries']} of {n}; by offset {seq['verified_by_frame_offset']}")
    assert seq['config']['window_pairs'] == 0 and window['config']['window_pairs'] == 5
    assert seq['verified_queries'] > window['verified_queries']
    assert any(int(k) >= 5 and v for k, v in seq['verified_by_frame_offset'].items())
    assert all(int(k) < 5 for k, v in window['verified_by_frame_offset'].items() if v)
    for name, scores in (('claimed', seq), ('window', window)):
        print(name, {k: (v['operating_point'], v['recall_at_100_precision'])
                     for k, v in scores.items() if k.startswith('with')})
    # accepted windows and accepted-and-verified windows (the loop closures a back-end
    # takes) are all the right place: measured precision 1.0 both ways, every pair setting
    for scores in (seq, window):
        for way in ('without_verification', 'with_verification'):
            assert scores[way]['operating_point']['precision'] == 1.0, (way, scores[way])
    # measured with the claimed pairs: 54 of 56 queries accepted, all 54 also verified, rank 1
    # verified in 56 of 56, recall at 100 % precision 1.0 with verification; the floors leave
    # 2 queries of 56 (0.036)
    accepted = seq['with_verification']['operating_point']['retrieved']
    assert seq['without_verification']['operating_point']['retrieved'] >= 52
    assert accepted >= 52 and seq['verified_queries'] >= 54
    assert seq['with_verification']['recall_at_100_precision'] >= 54 / 56
    assert seq['with_verification']['recall_at_100_precision'] > \
        window['with_verification']['recall_at_100_precision']

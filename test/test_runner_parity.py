"""
One code path: the live node over DDS and the runner's in-order mode give the same windows.

On the shared bags with every default (sequence matching, verification): the node runs as a
separate process and gets the first frames of day_left in lockstep; the same frames go
through :func:`~vdna_pr_ros.pipeline.runner.run_in_order` in this process. Every window's
ranking, acceptance and (where the live verifier had time for it) verification agree.
"""

from __future__ import annotations

import logging
from pathlib import Path

from conftest import require_shared
from node_support import RunningNode

from vdna_pr_ros.cli import map as map_cli
from vdna_pr_ros.config import load_config
from vdna_pr_ros.pipeline.live import LivePipeline
from vdna_pr_ros.pipeline.run_records import Frame
from vdna_pr_ros.pipeline.runner import run_in_order
from vdna_pr_ros.ros import candidates, messages, params
from vdna_pr_ros.ros.replay import read_bag_images

FRAMES = 60


def test_live_node_and_in_order_runner_agree(tmp_path, monkeypatch):
    model = require_shared('models', 'mobilenet_v2_1.0_224.onnx')
    right = require_shared('data', 'bags', 'gardens_point_day_right')
    left = require_shared('data', 'bags', 'gardens_point_day_left')
    map_path = tmp_path / 'map.pt'
    assert map_cli.main(['--map-source', str(right), '--out', str(map_path), '--backbone',
                         f'onnx:{model}', '--method', 'vdna-quantile', '--seq-len', '5']) == 0
    queries = read_bag_images(left)
    msgs = queries.messages[:FRAMES]
    overrides = {'node.map_path': str(map_path), 'node.image_topic': queries.topic,
                 'node.image_transport': 'compressed', 'node.qos': 'reliable',
                 'node.top_k': 10}
    with RunningNode(tmp_path, monkeypatch, overrides, transport='compressed') as node:
        node.client.play(msgs, 4.0, lockstep_after=4, lockstep_timeout=30.0)
        node.client.wait_quiet(3.0, timeout=60)
        live = {d['header']['stamp_ns']: d for d in node.client.docs}
    cfg = params.config_from_values(overrides, load_config(node_yaml()))
    docs = []
    frames = (Frame(messages.image_to_rgb(m, 'test'), messages.time_to_ns(m.header.stamp),
                    m.header.frame_id) for m in msgs)
    status = run_in_order(LivePipeline(cfg), frames,
                          lambda out: docs.append(candidates.document_of(out)),
                          logging.getLogger('test'))
    assert status.windows == len(docs) == FRAMES - 4 and status.dropped_frames == 0
    assert len(live) >= FRAMES - 6, f'{len(live)} live windows of {FRAMES - 4}'
    compared = verified = 0
    for doc in docs:
        other = live.get(doc['header']['stamp_ns'])
        if other is None:
            continue
        compared += 1
        assert [c['entry'] for c in doc['candidates']] == \
            [c['entry'] for c in other['candidates']]
        assert doc['accepted'] == other['accepted']
        best, best_live = doc['candidates'][0], other['candidates'][0]
        assert abs(best['distance'] - best_live['distance']) < 1e-4
        if best_live['verification']['status'] != 'skipped':
            assert best['verification']['status'] == best_live['verification']['status']
            verified += 1
    assert compared >= FRAMES - 6 and verified >= 0.8 * compared
    # in order, nothing is skipped: every window's rank 1 was verified or rejected
    assert all(d['candidates'][0]['verification']['status'] != 'skipped' for d in docs)


def node_yaml() -> Path:
    """Return the node's parameter file of this checkout."""
    return Path(__file__).resolve().parents[1] / 'config' / 'vpr_node.yaml'

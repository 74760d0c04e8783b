"""Start-up: a prebuilt map is adopted and used; a missing, corrupt or incompatible map fails."""

from __future__ import annotations

import os
import subprocess

from node_support import (
    image_msgs, LOCAL_DDS, new_domain, REPO, route, RunningNode, T0)
import pytest

from vdna_pr_ros.cli import map as map_cli
from vdna_pr_ros.io.bag_writer import write_image_bag
from vdna_pr_ros.ros.launcher import node_command

N = 16


@pytest.fixture(scope='module')
def tiny_map(tmp_path_factory):
    """Build a map of a 16-frame traverse with vdna-pr-map and the tiny random backbone."""
    folder = tmp_path_factory.mktemp('map')
    frames = route(N, seed=11)
    bag = folder / 'traverse'
    write_image_bag(bag, ((T0 + i * 250_000_000, f) for i, f in enumerate(frames)))
    path = folder / 'map.pt'
    assert map_cli.main(['--map-source', str(bag), '--backbone', 'tiny-random', '--bins', '24',
                         '--seq-len', '3', '--out', str(path)]) == 0
    return path, frames


def test_localises_with_the_settings_the_map_records(tmp_path, monkeypatch, tiny_map):
    path, frames = tiny_map
    # No backbone, calibration or descriptor parameters: they come from the map. Without
    # normalisation a query identical to an entry is at distance 0 (the causal query
    # statistics would otherwise differ from the map's for the first windows).
    overrides = {'node.map_path': str(path), 'node.qos': 'reliable', 'node.top_k': 3,
                 'matching.normalisation': 'none'}
    with RunningNode(tmp_path, monkeypatch, overrides) as node:
        cli = node.client
        cli.play(image_msgs(frames), rate_hz=10, lockstep_after=2)
        assert cli.wait_for_docs(N - 2, timeout=30), node.log()
        for i, doc in enumerate(cli.docs[:N - 2]):
            best = doc['candidates'][0]
            assert best['entry'] == i and best['origin'] == 'map'
            assert best['distance'] < 1e-5 and best['stamp_ns'] == doc['header']['stamp_ns']
            assert doc['map']['size'] == N - 2 and doc['map']['searched'] == N - 2
        assert "using the map's settings" in node.log()


def test_bad_maps_fail_fast_with_a_clear_message(tmp_path, tiny_map):
    path, _ = tiny_map
    corrupt = tmp_path / 'corrupt.pt'
    corrupt.write_bytes(b'\x00garbage' * 100)
    truncated = tmp_path / 'truncated.pt'
    truncated.write_bytes(path.read_bytes()[:len(path.read_bytes()) // 2])
    cases = [
        ({'node.map_path': str(tmp_path / 'missing.pt')}, 'does not exist'),
        ({'node.map_path': str(corrupt)}, 'is not a readable map file'),
        ({'node.map_path': str(truncated)}, 'is not a readable map file'),
        ({'node.map_path': str(path), 'descriptor.method': 'gap'},
         "descriptor.method 'gap' (map: 'vdna-quantile')"),
        ({'node.map_path': str(path), 'backbone.kind': 'tiny-random', 'backbone.weights': '7'},
         "backbone.weights '7' (map: '')"),
    ]
    procs = []
    for overrides, _ in cases:  # started together: each fails within seconds
        env = dict(os.environ, **LOCAL_DDS, ROS_DOMAIN_ID=str(new_domain()))
        procs.append(subprocess.Popen(node_command(None, overrides), env=env, cwd=REPO,
                                      stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                      text=True))
    for proc, (_, message) in zip(procs, cases):
        out, _ = proc.communicate(timeout=180)
        assert proc.returncode == 2, out
        assert message in out and '[vpr_node] error:' in out, out
        assert 'Traceback' not in out, out

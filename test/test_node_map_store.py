"""Two robots, one map store: two vpr_node processes find each other's revisits via Milvus."""

from __future__ import annotations

import socket
import subprocess
import sys
import time

from node_support import (
    image_msgs, local_dds, new_domain, PERIOD, REPO, route, T0, tiny_calibration, tiny_params)
import pytest

from vdna_pr_ros.ros.launcher import node_command, start_node
from vdna_pr_ros.ros.replay import LiveClient

N = 16
LATER = 100 * 10**9  # robot 2 drives the route 100 s after robot 1


def free_port() -> int:
    """Return a TCP port on the loopback interface that nothing listens on now."""
    with socket.socket() as sock:
        sock.bind(('127.0.0.1', 0))
        return sock.getsockname()[1]


@pytest.fixture
def milvus_server(tmp_path):
    """``milvus-lite server`` on 127.0.0.1 (the engine a fleet would reach by URI)."""
    port = free_port()
    log = open(tmp_path / 'milvus.log', 'wb')
    proc = subprocess.Popen([sys.executable, '-m', 'milvus_lite', 'server', '--data-dir',
                             str(tmp_path / 'milvus'), '--host', '127.0.0.1', '--port',
                             str(port)], stdout=log, stderr=subprocess.STDOUT)
    log.close()
    deadline = time.monotonic() + 60
    while True:
        try:
            socket.create_connection(('127.0.0.1', port), timeout=1).close()
            break
        except OSError:
            if proc.poll() is not None or time.monotonic() > deadline:
                proc.kill()
                pytest.fail('milvus-lite server did not start: '
                            + (tmp_path / 'milvus.log').read_text(errors='replace'))
            time.sleep(0.2)
    yield f'milvus:http://127.0.0.1:{port}'
    proc.terminate()
    proc.wait(30)


class Robot:
    """One vpr_node in its own namespace plus the client feeding it."""

    def __init__(self, name: str, domain: int, tmp_path, overrides: dict) -> None:
        """Start the node under ``/name`` and wait until it subscribes."""
        self.log_path = tmp_path / f'{name}.log'
        cmd = node_command(None, {**overrides, 'node.image_topic': 'camera/image_raw'})
        self.proc = start_node(cmd + ['-r', f'__ns:=/{name}'], domain, self.log_path, cwd=REPO)
        self.client = LiveClient(f'/{name}/camera/image_raw', 'raw',
                                 node_name=f'/{name}/vpr_node', domain_id=domain,
                                 name=f'feeder_{name}')
        self.client.wait_for_node(self.proc, timeout=120)

    def drive(self, msgs: list, expect: int) -> list[dict]:
        """Play the frames in lockstep and return the candidate documents they produced."""
        before = len(self.client.docs)
        self.client.play(msgs, rate_hz=10, lockstep_after=2)
        assert self.client.wait_for_docs(before + expect, timeout=60), self.log()
        return self.client.docs[before:]

    def log(self) -> str:
        """Return what the node printed."""
        return self.log_path.read_text(errors='replace')

    def stop(self) -> int:
        """SIGINT the node; return its exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(2)
        return self.proc.wait(60)


def revisits_of(docs: list[dict], other: str, offset_ns: int) -> None:
    """Every full window's best candidate is the other robot's entry of the same place."""
    assert len(docs) == N - 2
    for doc in docs:
        i = (doc['header']['stamp_ns'] - T0 - offset_ns) // PERIOD
        best = doc['candidates'][0]
        assert best['origin'] == 'store' and best['robot'] == other, (i, best)
        assert best['stamp_ns'] == T0 + i * PERIOD, f'window {i} matched {best}'
        assert doc['accepted'] and best['distance'] < 1e-4


def test_two_robots_share_one_store_and_find_each_others_revisits(
        tmp_path, monkeypatch, milvus_server):
    walk = route(N, seed=5)
    calib = tiny_calibration(tmp_path / 'calib.pt', walk[:8])
    overrides = tiny_params(calib, online=True, map_store=milvus_server, accept_distance=1e-3,
                            top_k=3, store_other_robots_only=True, exclude_recent_s=0.0)
    domain = new_domain()
    local_dds(monkeypatch, domain)
    robots = {}
    try:
        for name in ('robot1', 'robot2'):
            robots[name] = Robot(name, domain, tmp_path, overrides)
        first = robots['robot1'].drive(image_msgs(walk), N - 2)
        # Nobody else has been here yet: robot 1 gets no candidates from the store.
        assert all(not doc['candidates'] for doc in first), first[0]
        second = robots['robot2'].drive(image_msgs(walk, T0 + LATER), N - 2)
        revisits_of(second, '/robot1/vpr_node', LATER)
        assert second[-1]['map']['size'] >= 2 * (N - 2) - 1
        # Robot 1 comes back later still: now it finds robot 2's entries of the same places.
        back = robots['robot1'].drive(image_msgs(walk, T0 + 2 * LATER), N - 2)
        for doc in back:
            best = doc['candidates'][0]
            assert best['robot'] == '/robot2/vpr_node' and best['distance'] < 1e-4, best
            i = (doc['header']['stamp_ns'] - T0 - 2 * LATER) // PERIOD
            assert best['stamp_ns'] == T0 + LATER + i * PERIOD
        for robot in robots.values():
            assert robot.stop() == 0, robot.log()
    finally:
        for robot in robots.values():
            if robot.proc.poll() is None:
                robot.proc.kill()
            robot.client.close()

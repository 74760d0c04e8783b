"""
Robots and one map store: vpr_node processes find each other's (and their own past) revisits.

Two nodes started at the same moment on a fresh milvus-lite server store; one node stopped and
started again on an embedded ``.db`` store; a node on an embedded store another process holds.
"""

from __future__ import annotations

import subprocess
import time

from milvus_support import MilvusServer, worker, worker_env
from node_support import (
    image_msgs, local_dds, new_domain, PERIOD, REPO, route, run_node_until_exit, T0,
    tiny_calibration, tiny_params)
import pytest

from vdna_pr_ros.ros.launcher import node_command, start_node
from vdna_pr_ros.ros.replay import LiveClient

N = 16
LATER = 100 * 10**9  # robot 2 drives the route 100 s after robot 1


@pytest.fixture
def milvus_server(tmp_path):
    """``milvus-lite server`` on 127.0.0.1 (the engine a fleet would reach by URI)."""
    server = MilvusServer(tmp_path / 'milvus', tmp_path / 'milvus.log')
    yield server.uri
    server.stop()


class Robot:
    """One vpr_node in its own namespace plus the client feeding it."""

    def __init__(self, name: str, domain: int, tmp_path, overrides: dict,
                 wait: bool = True) -> None:
        """Start the node under ``/name`` (and wait until it subscribes)."""
        self.log_path = tmp_path / f'{name}-{time.monotonic_ns()}.log'
        cmd = node_command(None, {**overrides, 'node.image_topic': 'camera/image_raw'})
        self.proc = start_node(cmd + ['-r', f'__ns:=/{name}'], domain, self.log_path, cwd=REPO)
        self.client = LiveClient(f'/{name}/camera/image_raw', 'raw',
                                 node_name=f'/{name}/vpr_node', domain_id=domain,
                                 name=f'feeder_{name}')
        if wait:
            self.wait()

    def wait(self) -> None:
        """Wait until the node subscribes (fails with its log if it exits first)."""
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
        # both start at the same moment: each creates the fresh store's collections or
        # waits for the other one doing it (the create race of issue 25)
        for name in ('robot1', 'robot2'):
            robots[name] = Robot(name, domain, tmp_path, overrides, wait=False)
        for robot in robots.values():
            robot.wait()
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
            assert 'Traceback' not in robot.log() and 'AllocTimestamp' not in robot.log()
    finally:
        for robot in robots.values():
            if robot.proc.poll() is None:
                robot.proc.kill()
            robot.client.close()


def test_node_restarted_on_an_embedded_store_finds_its_earlier_entries(tmp_path, monkeypatch):
    """Stop a node (exit 0), start it again on the same ``.db``: its old entries are searched."""
    walk = route(N, seed=6)
    calib = tiny_calibration(tmp_path / 'calib.pt', walk[:8])
    store = f'milvus:{tmp_path / "fleet.db"}'
    overrides = tiny_params(calib, online=True, map_store=store, accept_distance=1e-3,
                            top_k=3, exclude_recent_s=0.0)
    domain = new_domain()
    local_dds(monkeypatch, domain)
    robot = Robot('robot1', domain, tmp_path, overrides)
    try:
        robot.drive(image_msgs(walk), N - 2)
        assert robot.stop() == 0, robot.log()
        first_log = robot.log()
    finally:
        robot.proc.kill() if robot.proc.poll() is None else None
        robot.client.close()
    assert 'Traceback' not in first_log and 'AllocTimestamp' not in first_log, first_log
    again = Robot('robot1', domain, tmp_path, overrides)
    try:
        assert "robot '/robot1/vpr_node' resumes after 1 earlier session" in again.log()
        docs = again.drive(image_msgs(walk, T0 + LATER), N - 2)
        sessions = set()
        for doc in docs:
            best = doc['candidates'][0]
            i = (doc['header']['stamp_ns'] - T0 - LATER) // PERIOD
            assert best['origin'] == 'store' and best['robot'] == '/robot1/vpr_node', best
            assert best['stamp_ns'] == T0 + i * PERIOD and best['distance'] < 1e-4, best
            sessions.add(best['session'])
        assert len(sessions) == 1  # all from the first session
        assert docs[-1]['map']['size'] >= 2 * (N - 2) - 1
        assert again.stop() == 0, again.log()
    finally:
        again.proc.kill() if again.proc.poll() is None else None
        again.client.close()


def test_node_on_a_store_held_by_another_process_is_one_line_and_exit_2(tmp_path):
    """The lock another process holds on an embedded store is named, in one line, exit 2."""
    walk = route(8, seed=7)
    calib = tiny_calibration(tmp_path / 'calib.pt', walk)
    uri = f'milvus:{tmp_path / "fleet.db"}'
    holder = subprocess.Popen(worker('hold', uri), env=worker_env(), stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline() == 'holding\n'
        code, log = run_node_until_exit(tiny_params(calib, online=True, map_store=uri),
                                        new_domain(), tmp_path / 'node.log')
    finally:
        holder.stdin.close()
        holder.wait(60)
    errors = [line for line in log.splitlines() if 'error' in line.lower()]
    assert code == 2, log
    assert len(errors) == 1 and 'is open in another process' in errors[0], log
    assert 'Traceback' not in log and 'server running' not in log, log

"""The node loses nothing: full disks, restarts, signals, namesakes, unknown names, big frames."""

from __future__ import annotations

import itertools
import os
from pathlib import Path
import re
import signal
import subprocess
import sys
import time

from node_support import (
    image_msgs, new_domain, REPO, route, run_node_until_exit, RunningNode, tiny_calibration,
    tiny_params)
import pytest
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterType, ParameterValue
from rcl_interfaces.srv import SetParameters
from rclpy.qos import qos_profile_sensor_data
from sensor_msgs.msg import Image
from std_srvs.srv import Trigger
from test_save_safety import small_disk

from vdna_pr_ros.maps.map_db import MapDatabase
from vdna_pr_ros.pipeline.arrivals import ArrivalMonitor
from vdna_pr_ros.ros.launcher import dds_env, node_command
from vdna_pr_ros.signals import SignalGuard

EXE = REPO / 'install' / 'vdna_pr_ros' / 'lib' / 'vdna_pr_ros' / 'vpr_node'


def _fill(disk: Path) -> Path:
    """Fill the small disk up to the last byte."""
    filler = disk / 'filler'
    fd = os.open(filler, os.O_WRONLY | os.O_CREAT | os.O_APPEND)
    try:
        while True:
            os.write(fd, b'\0' * 4096)
    except OSError:
        pass
    finally:
        os.close(fd)
    return filler


def _save(node) -> object:
    return node.client.call(Trigger, '/vpr_node/save_map', Trigger.Request())


def test_full_disk_during_service_and_shutdown_save(tmp_path, monkeypatch):
    frames = route(14, seed=2)
    calib = tiny_calibration(tmp_path / 'calib.pt', frames[:6])
    msgs = image_msgs(frames)
    with small_disk(tmp_path / 'disk', size='512k') as disk:
        path = disk / 'session.pt'
        params = tiny_params(calib, online=True, exclude_recent_s=0.0,
                             save_map_on_shutdown=str(path))
        with RunningNode(tmp_path, monkeypatch, params) as node:
            cli = node.client
            cli.play(msgs[:5], rate_hz=10, lockstep_after=2)
            assert cli.wait_for_docs(3, timeout=30)
            first = _save(node)
            assert first.success, first.message
            before = path.read_bytes()
            filler = _fill(disk)
            cli.play(msgs[5:9], rate_hz=10, lockstep_after=0)
            assert cli.wait_for_docs(7, timeout=30)
            failed = _save(node)
            assert not failed.success
            assert failed.message.startswith(f'cannot save the map to {path}: cannot write')
            assert path.read_bytes() == before and node.proc.poll() is None
            cli.play(msgs[9:11], rate_hz=10, lockstep_after=0)
            assert cli.wait_for_docs(9, timeout=30), 'the node keeps working after a failure'
            filler.unlink()
            again = _save(node)
            assert again.success and 'saved 9 entries' in again.message, again.message
            before = path.read_bytes()
            _fill(disk)
            code = node.interrupt()
            log = node.log()
        assert code == 1, log
        assert f'cannot save the map to {path} at shutdown: cannot write' in log
        assert 'Traceback' not in log
        assert path.read_bytes() == before
        assert sorted(p.name for p in disk.iterdir()) == ['filler', 'session.pt']
    rescue = Path(re.search(r'saved a rescue copy of the map \(9 entries\) to (\S+)',
                            log).group(1))
    try:
        assert len(MapDatabase.load(rescue)) == 9, 'the session is not lost'
    finally:
        rescue.unlink()


def test_restart_does_not_overwrite_the_saved_map(tmp_path, monkeypatch):
    frames = route(12, seed=4)
    calib = tiny_calibration(tmp_path / 'calib.pt', frames[:6])
    msgs = image_msgs(frames)
    path = tmp_path / 'session.pt'
    params = tiny_params(calib, online=True, exclude_recent_s=0.0,
                         save_map_on_shutdown=str(path))
    with RunningNode(tmp_path, monkeypatch, params) as node:
        node.client.play(msgs[:8], rate_hz=10, lockstep_after=2)
        assert node.client.wait_for_docs(6, timeout=30)
        # two signals in a row: the second one must not break the shutdown save
        node.proc.send_signal(signal.SIGINT)
        time.sleep(0.05)
        node.proc.send_signal(signal.SIGINT)
        assert node.proc.wait(60) == 0, node.log()
        assert 'Traceback' not in node.log()
    first = MapDatabase.load(path)
    assert len(first) == 6
    before = path.read_bytes()
    with RunningNode(tmp_path, monkeypatch, params) as node:
        assert 'will not be overwritten' in node.log()
        node.client.play(msgs[:5], rate_hz=10, lockstep_after=2)
        assert node.client.wait_for_docs(3, timeout=30)
        refused = _save(node)
        assert not refused.success and 'holds another map' in refused.message
        assert node.interrupt() == 0
        log = node.log()
    assert path.read_bytes() == before, 'the first session must survive the second'
    backups = sorted(tmp_path.glob('session.*.pt'))
    assert len(backups) == 1 and str(backups[0]) in log
    assert len(MapDatabase.load(backups[0])) == 3


def test_signal_guard_defers_signals_during_a_save():
    said = []
    guard = SignalGuard(announce=said.append)
    previous = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM)}
    guard.install()
    try:
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(1)
        with guard.deferred():
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.2)
            finished = True  # reached: the signal did not interrupt the "save"
        assert finished and said == ['SIGINT received while saving: finishing the save first']
        assert guard.stop.is_set() and guard.received == [signal.SIGTERM, signal.SIGINT]
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _installed_env() -> dict:
    site = next((EXE.parents[1]).glob('python3*/site-packages'))
    env = dds_env(new_domain())
    env['PYTHONPATH'] = os.pathsep.join([str(site)] + [
        p for p in env.get('PYTHONPATH', '').split(os.pathsep) if p])
    # the installed launcher runs the interpreter that installed it, not python3 on PATH
    venv_bin = str(Path(sys.executable).parent)
    env['PATH'] = os.pathsep.join(
        p for p in env.get('PATH', '').split(os.pathsep) if p and p != venv_bin)
    return env


def _interrupt(cmd: list[str], sig: signal.Signals, delay: float) -> tuple[int, str]:
    """Signal the node ``delay`` s after its start; a second signal if the first was dropped."""
    proc = subprocess.Popen(cmd, env=_installed_env(), cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    time.sleep(delay)
    proc.send_signal(sig)
    try:
        out, _ = proc.communicate(timeout=20)
    except subprocess.TimeoutExpired:  # ignored while Python itself started: it ran on
        proc.send_signal(sig)
        out, _ = proc.communicate(timeout=60)
    return proc.returncode, out


# From the first millisecond: while Python itself starts the launcher has signals ignored
# (one there is dropped); from its first line of Python on, one line and exit 0; later the
# imports, model and map loading, and the first spin.
@pytest.mark.parametrize('sig, delays', [
    (signal.SIGINT, (0.0, 0.01, 0.03, 0.06, 0.1, 0.2, 0.4, 0.8, 1.5, 3.0, 6.0)),
    (signal.SIGTERM, (0.02, 0.8, 2.0, 4.5))])
def test_signals_at_any_moment_of_start_up(tmp_path, sig, delays):
    assert EXE.exists(), 'run scripts/setup.sh (colcon build) first'
    assert EXE.read_text().startswith('#!/bin/sh'), 'the node starts through bin/vdna-pr'
    calib = tiny_calibration(tmp_path / 'calib.pt', route(6, seed=1))
    cmd = node_command(None, tiny_params(calib, online=True), str(EXE))
    for delay in delays:
        rc, out = _interrupt(cmd, sig, delay)
        # -sig: the signal came before the launcher's first line (its trap)
        assert rc in (0, -sig), f'{sig.name} after {delay} s: exit {rc}\n{out}'
        assert 'Traceback' not in out and 'RCLError' not in out, out
        assert 'KeyboardInterrupt' not in out, out
        lines = [line for line in out.splitlines() if 'interrupted' in line]
        assert len(lines) <= 1, out


def _set_int(cli, name, value):
    request = SetParameters.Request(parameters=[ParameterMsg(name=name, value=ParameterValue(
        type=ParameterType.PARAMETER_INTEGER, integer_value=value))])
    return cli.call(SetParameters, '/vpr_node/set_parameters', request).results[0]


def test_namesake_refused_and_unknown_parameters_named(tmp_path, monkeypatch):
    calib = tiny_calibration(tmp_path / 'calib.pt', route(6, seed=1))
    params = tiny_params(calib, online=True)
    with RunningNode(tmp_path, monkeypatch, params) as node:
        code, log = run_node_until_exit(params, node.domain, tmp_path / 'second.log')
        assert code == 2, log
        assert 'another node named /vpr_node is already running' in log
        assert node.proc.poll() is None, 'the first node keeps running'
        blocker = tmp_path / 'a_file'
        blocker.write_text('x')
        code, log = run_node_until_exit(
            {**params, 'node.save_map_on_shutdown': str(blocker / 'map.pt')}, new_domain(),
            tmp_path / 'third.log')
        assert code == 2 and 'cannot write node.save_map_on_shutdown' in log, log
        bad = _set_int(node.client, 'node.topk', 3)
        assert not bad.successful
        assert "'node.topk' is not a parameter of this node; did you mean node.top_k" \
            in bad.reason
        assert _set_int(node.client, 'node.top_k', 3).successful


def test_arrival_monitor_counts_frames_lost_between_stamps():
    monitor = ArrivalMonitor()
    period = 250_000_000
    stamps = [i * period for i in range(10)] + [12 * period, 13 * period, 40 * period,
                                                41 * period]
    missing = [monitor.observe(s) for s in stamps]
    assert missing[10] == 2 and monitor.lost == 2, 'frames 10 and 11 never arrived'
    assert monitor.pauses == 1, 'a 27-period gap is a pause, not 26 losses'
    assert monitor.period_ns == period
    for stamp in (5 * period, 7 * period, 8 * period):  # a replay restarted: no estimate yet
        assert monitor.observe(stamp) == 0
    assert monitor.lost == 2 and monitor.period_ns is None


def test_large_raw_frames_arrive_with_the_project_transport(tmp_path, monkeypatch):
    """960x540 rgb8 (1.5 MB) at 4 Hz over shared-memory DDS, node.qos at its default."""
    calib = tiny_calibration(tmp_path / 'calib.pt', route(6, seed=1))
    params = tiny_params(calib, online=True, exclude_recent_s=0.0)
    del params['node.qos']
    frames = route(40, seed=3, width=960, height=540)
    with RunningNode(tmp_path, monkeypatch, params) as node:
        node.client.play(image_msgs(frames), rate_hz=4)
        deadline = time.monotonic() + 30
        received = 0
        while time.monotonic() < deadline:
            if node.client.diagnostics:
                received = int(node.client.diagnostics[-1]['received'])
                if received >= 40:
                    break
            time.sleep(0.5)
        diag = node.client.diagnostics[-1]
    assert received >= 0.99 * 40, f'{received} of 40 frames arrived'
    assert diag['lost_frames'] == '0'


def test_best_effort_cameras_still_reach_the_default_subscription(tmp_path, monkeypatch):
    calib = tiny_calibration(tmp_path / 'calib.pt', route(6, seed=1))
    params = tiny_params(calib, online=True, exclude_recent_s=0.0)
    del params['node.qos']
    with RunningNode(tmp_path, monkeypatch, params) as node:
        camera = node.client.node.create_publisher(Image, '/camera/image_raw',
                                                   qos_profile_sensor_data)
        received = 0
        deadline = time.monotonic() + 30
        for i, msg in enumerate(itertools.cycle(image_msgs(route(10, seed=2)))):
            msg.header.stamp.sec = 1_600_000_000 + i
            camera.publish(msg)
            time.sleep(0.2)
            if node.client.diagnostics:
                received = int(node.client.diagnostics[-1]['received'])
            if received >= 5 or time.monotonic() > deadline:
                break
        log = node.log()
    assert received >= 5, log
    assert 'subscribing best effort from now on' in log

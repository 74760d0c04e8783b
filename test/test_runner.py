"""The ROS-free live runner: in-order and threaded modes, counters, resets, shutdown save."""

from __future__ import annotations

import logging
from pathlib import Path
import subprocess
import sys
import time

import pytest
from synthetic import route, tiny_calibration

from vdna_pr_ros.config import config_from_dict
from vdna_pr_ros.maps.map_db import MapDatabase
from vdna_pr_ros.pipeline.live import LivePipeline
from vdna_pr_ros.pipeline.run_records import Frame
from vdna_pr_ros.pipeline.runner import LiveRunner

REPO = Path(__file__).resolve().parents[1]
T0 = 1_600_000_000 * 1_000_000_000
PERIOD = 250_000_000
N = 24
L = 3


def online_config(calibration, **node):
    """Tiny-backbone online loop closure: single windows, nothing recent searchable."""
    return config_from_dict({
        'backbone': {'kind': 'tiny-random'},
        'vdna': {'calibration': str(calibration), 'bins': 24, 'seq_len': L},
        # a 24-frame walk: a neighbourhood of 2 entries leaves the ratio test competitors
        'matching': {'sequence_length': 1, 'agree_k': 1, 'agree_m': 1, 'neighbourhood': 2},
        'verify': {'enabled': False},
        'node': {'online': True, 'exclude_recent_s': 3.0, 'accept_distance': 1e-4,
                 'top_k': 5, **node}})


@pytest.fixture
def walk_twice(tmp_path):
    """One walk, then the same walk again later (its stamps continue)."""
    walk = route(N, seed=21)
    return walk + walk, tiny_calibration(tmp_path / 'calib.pt', walk[:8])


def run(cfg, frames, threaded=False, stamps=None):
    """Feed ``frames`` through a runner; return its outputs and final status."""
    outputs = []
    runner = LiveRunner(LivePipeline(cfg), outputs.append, logging.getLogger('test'),
                        threaded=threaded)
    runner.start()
    for i, rgb in enumerate(frames):
        stamp = T0 + i * PERIOD if stamps is None else stamps[i]
        if not runner.admit(stamp):
            continue
        runner.submit(Frame(rgb, stamp, 'camera'))
        if threaded:  # one frame at a time: nothing dropped, the same order as in-order mode
            deadline = time.monotonic() + 30
            while runner.status().processed < i + 1 and time.monotonic() < deadline:
                time.sleep(0.01)
    status = runner.status()
    assert runner.close() == 0
    return outputs, status


def test_in_order_runner_closes_the_loop_without_ros(walk_twice):
    frames, calib = walk_twice
    outputs, status = run(online_config(calib), frames)
    assert len(outputs) == 2 * N - L + 1  # one output per full window, none dropped
    assert [o.result.stamp_ns for o in outputs] == sorted(o.result.stamp_ns for o in outputs)
    assert (status.received, status.processed, status.windows) == (2 * N, 2 * N, len(outputs))
    assert status.dropped_frames == 0 and status.level == 'ok'
    revisits = [o for o in outputs if o.result.stamp_ns >= T0 + (N + L - 1) * PERIOD]
    assert len(revisits) == N - L + 1
    for out in revisits:
        i = (out.result.stamp_ns - T0) // PERIOD - N
        best = out.result.candidates[0]
        assert out.result.accepted and best['stamp_ns'] == T0 + i * PERIOD, (i, best)
    first = [o for o in outputs if o.result.stamp_ns < T0 + N * PERIOD]
    assert not any(o.result.accepted for o in first)
    assert outputs[-1].acceptance.accept_distance == 1e-4
    assert outputs[-1].matching.sequence_length == 1
    assert not outputs[-1].verification.enabled


def test_the_runner_imports_no_ros():
    code = ('import sys, vdna_pr_ros.pipeline.runner, vdna_pr_ros.pipeline.assembly; '
            "sys.exit('rclpy' in sys.modules)")
    assert subprocess.run([sys.executable, '-c', code], cwd=REPO).returncode == 0


@pytest.mark.parametrize('threads', [2, 1])
def test_threaded_runner_gives_the_in_order_results(walk_twice, threads):
    frames, calib = walk_twice
    offline, _ = run(online_config(calib), frames)
    cfg = online_config(calib, pipeline_threads=threads)
    live, status = run(cfg, frames, threaded=True)
    assert status.dropped_frames == 0
    assert [o.result.stamp_ns for o in live] == [o.result.stamp_ns for o in offline]
    for a, b in zip(live, offline):
        assert [c['entry'] for c in a.result.candidates] == \
            [c['entry'] for c in b.result.candidates]
        assert a.result.accepted == b.result.accepted
    assert {'latency_total_p95_ms', 'latency_publish_p50_ms'} <= set(status.latency_ms)


def test_throttle_resets_and_rejects_are_counted(walk_twice):
    frames, calib = walk_twice
    stamps = [T0 + i * PERIOD for i in range(12)]
    stamps[6] = stamps[5] + PERIOD // 10  # too close to the previous frame: throttled
    stamps[9:] = [stamps[8] - PERIOD * k for k in (3, 2, 1)]  # back once, then on again
    outputs, status = run(online_config(calib, min_stamp_gap=0.1), frames[:12], stamps=stamps)
    assert status.throttled_frames == 1 and status.processed == 11
    assert status.window_resets['backwards'] == 1
    runner = LiveRunner(LivePipeline(online_config(calib)), [].append,
                        logging.getLogger('test'), threaded=False)
    runner.reject('decode', 'rejected image (decode): test')
    status = runner.status()
    assert status.rejected == {'decode': 1} and status.level == 'warn'
    assert status.values()['rejected_decode'] == 1
    assert runner.close() == 0


def test_close_saves_the_online_map(walk_twice, tmp_path):
    frames, calib = walk_twice
    path = tmp_path / 'online.pt'
    outputs, _ = run(online_config(calib, save_map_on_shutdown=str(path)), frames[:N])
    db = MapDatabase.load(path)
    assert len(db) == len(outputs) == N - L + 1


@pytest.mark.parametrize('side, dense, status, decided_by, verifier', [
    ((160, 120), 'not_verifiable', 'verified', 'verification', 'orb'),  # ORB decides
    # too small for ORB: the stricter ratio decides, corroborated by the dense stage ...
    ((64, 32), 'not_verifiable', 'verified', 'sequence_fallback', 'dense'),
    ((64, 32), 'off', 'not_verifiable', 'sequence_fallback', ''),  # ... or alone
])
def test_every_window_gets_one_decision_with_its_evidence(side, dense, status, decided_by,
                                                          verifier, tmp_path):
    walk = route(N, seed=21, width=side[0], height=side[1])
    calib = tiny_calibration(tmp_path / 'calib.pt', walk[:8])
    cfg = online_config(calib)
    cfg.verify.enabled, cfg.verify.min_inliers, cfg.verify.dense = True, 8, dense
    outputs, _ = run(cfg, walk + walk)
    revisits = [o for o in outputs if o.result.stamp_ns >= T0 + (N + L - 1) * PERIOD]
    for out in outputs:
        made = out.result.closure
        assert made is not None
        if out.result.candidates:  # a confidence whenever there is a best candidate
            assert 0.0 <= made.confidence <= 1.0
        # accepted, or verified by ORB alone (verify.close_unaccepted)
        assert made.loop_closure == (made.decided_by in (
            'verification', 'sequence_fallback') and (
                out.verified or made.decided_by == 'sequence_fallback') and (
                made.accepted or (out.verified and made.decided_by == 'verification')))
    closed = [o for o in revisits if o.result.closure.loop_closure]
    assert len(closed) >= len(revisits) // 2, [o.result.closure for o in revisits]
    for out in closed:
        best = out.result.candidates[0]
        assert best['verification']['status'] == status
        assert out.result.closure.decided_by == decided_by
        assert out.result.closure.verifier == verifier
        assert best['stamp_ns'] == out.result.stamp_ns - N * PERIOD  # the same place

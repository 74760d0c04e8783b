"""Helpers of the node tests: local-only DDS, per-test domains, a running node, synthetic data."""

from __future__ import annotations

import itertools
import os
from pathlib import Path
import signal
import subprocess

import numpy as np
from synthetic import route, tiny_calibration  # noqa: F401 (re-exported for node tests)

from vdna_pr_ros.ros import messages
from vdna_pr_ros.ros.launcher import LOCAL_DDS, node_command, start_node
from vdna_pr_ros.ros.replay import LiveClient

REPO = Path(__file__).resolve().parents[1]
_DOMAINS = itertools.count()
#: Stamp of the first synthetic frame (ns), as in the shared bags.
T0 = 1_600_000_000 * 1_000_000_000
PERIOD = 250_000_000


def new_domain() -> int:
    """Return a ROS_DOMAIN_ID that no other test of this run is likely to use."""
    return 1 + (os.getpid() * 7 + next(_DOMAINS)) % 100


def local_dds(monkeypatch, domain: int) -> None:
    """Point this test process's rclpy at ``domain`` with shared-memory, localhost DDS."""
    for key, value in LOCAL_DDS.items():
        monkeypatch.setenv(key, value)
    monkeypatch.setenv('ROS_DOMAIN_ID', str(domain))


def tiny_params(calibration: Path, **node: object) -> dict:
    """Parameter overrides for a fast node on the tiny random backbone."""
    params = {'backbone.kind': 'tiny-random', 'vdna.calibration': str(calibration),
              'vdna.bins': 24, 'vdna.seq_len': 3, 'node.qos': 'reliable'}
    params.update({f'node.{k}': v for k, v in node.items()})
    return params


def image_msgs(frames: list[np.ndarray], start_ns: int = T0, period_ns: int = PERIOD) -> list:
    """``sensor_msgs/Image`` rgb8 messages of ``frames`` stamped ``start + i * period``."""
    return [messages.rgb_to_image(f, start_ns + i * period_ns, 'camera')
            for i, f in enumerate(frames)]


class RunningNode:
    """The node as a child process plus a client in this process (context manager)."""

    def __init__(self, tmp_path: Path, monkeypatch, overrides: dict, transport: str = 'raw',
                 params_file: Path | None = None, executable: str | None = None) -> None:
        """Start the node on a fresh domain and wait until it subscribes."""
        self.domain = new_domain()
        local_dds(monkeypatch, self.domain)
        self.log_path = tmp_path / f'node-{self.domain}.log'
        cmd = node_command(params_file, overrides, executable)
        self.proc = start_node(cmd, self.domain, self.log_path, cwd=REPO)
        self.client = LiveClient('/camera/image_raw' if transport == 'raw'
                                 else overrides.get('node.image_topic', '/camera/image_raw'),
                                 transport, domain_id=self.domain)
        try:
            self.client.wait_for_node(self.proc, timeout=120)
        except BaseException:
            self.stop()
            raise

    def log(self) -> str:
        """Return what the node printed so far."""
        return self.log_path.read_text(errors='replace')

    def interrupt(self, timeout: float = 60.0) -> int:
        """Send SIGINT (Ctrl-C) and return the exit code."""
        self.proc.send_signal(signal.SIGINT)
        return self.proc.wait(timeout)

    def stop(self) -> None:
        """Stop the node (SIGINT, then SIGKILL) and the client."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self.client.close()

    def __enter__(self) -> 'RunningNode':
        """Return self."""
        return self

    def __exit__(self, *exc: object) -> None:
        """Stop everything."""
        self.stop()


def run_node_until_exit(overrides: dict, domain: int, log_path: Path,
                        timeout: float = 120.0) -> tuple[int, str]:
    """Start the node expecting it to exit by itself (start-up failure); return (rc, log)."""
    cmd = node_command(None, overrides)
    env = dict(os.environ, **LOCAL_DDS, ROS_DOMAIN_ID=str(domain))
    try:
        done = subprocess.run(cmd, env=env, cwd=REPO, capture_output=True, text=True,
                              timeout=timeout)
    except subprocess.TimeoutExpired as err:  # say what it printed before it hung
        text = ''.join(part.decode(errors='replace') if isinstance(part, bytes) else part
                       for part in (err.stdout or '', err.stderr or ''))
        log_path.write_text(text)
        return -1, f'still running after {timeout} s; it printed:\n{text}'
    log_path.write_text(done.stdout + done.stderr)
    return done.returncode, done.stdout + done.stderr

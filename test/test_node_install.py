"""
``colcon build``, then what ``ros2 run vdna_pr_ros vpr_node`` relies on (no ros2cli on PyPI).

``ros2 run`` asks ament_index for the package prefix and executes
``<prefix>/lib/vdna_pr_ros/vpr_node``; sourcing the install's setup script sets
``AMENT_PREFIX_PATH`` and ``PYTHONPATH``, which this test sets the same way.
"""

from __future__ import annotations

import os
from pathlib import Path
import subprocess
import sys

from node_support import REPO, route, RunningNode, tiny_calibration, tiny_params


def _colcon_build(tmp_path: Path) -> Path:
    colcon = Path(sys.executable).with_name('colcon')
    cmd = [str(colcon), '--log-base', str(tmp_path / 'log'), 'build', '--base-paths',
           str(REPO), '--build-base', str(tmp_path / 'build'), '--install-base',
           str(tmp_path / 'install'), '--event-handlers', 'console_direct-']
    done = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stdout + done.stderr
    return tmp_path / 'install'


def test_colcon_install_runs_like_ros2_run(tmp_path, monkeypatch):
    install = _colcon_build(tmp_path)
    prefix = install / 'vdna_pr_ros'
    site = next(prefix.glob('lib/python3*/site-packages'))
    monkeypatch.setenv('AMENT_PREFIX_PATH', str(prefix))
    monkeypatch.setenv('PYTHONPATH', os.pathsep.join(
        [str(site)] + [p for p in os.environ.get('PYTHONPATH', '').split(os.pathsep) if p]))
    probe = subprocess.run(
        [sys.executable, '-c', 'from ament_index_python.packages import get_package_prefix, '
         'get_package_share_directory as share; print(get_package_prefix("vdna_pr_ros")); '
         'print(share("vdna_pr_ros"))'],
        capture_output=True, text=True, cwd=tmp_path, timeout=60)
    assert probe.returncode == 0, probe.stderr
    found_prefix, found_share = probe.stdout.split()
    assert Path(found_prefix) == prefix
    params_file = Path(found_share) / 'config' / 'vpr_node.yaml'
    assert params_file.is_file()
    exe = prefix / 'lib' / 'vdna_pr_ros' / 'vpr_node'
    assert exe.is_file() and os.access(exe, os.X_OK)
    assert (site / 'vdna_pr_ros' / 'ros' / 'vpr_node.py').is_file()

    calib = tiny_calibration(tmp_path / 'calib.pt', route(6, seed=2))
    overrides = tiny_params(calib, online=True)
    with RunningNode(tmp_path, monkeypatch, overrides, params_file=params_file,
                     executable=str(exe)) as node:
        assert node.proc.poll() is None
        assert node.client.publisher.get_subscription_count() == 1
        rc = node.interrupt()
    assert rc == 0
    assert 'ready:' in node.log() and 'Traceback' not in node.log()

"""bin/: one launcher for every tool, started by the tool's name or as ``vdna-pr TOOL``."""

from __future__ import annotations

import importlib
import os
from pathlib import Path
import subprocess
import sys

from conftest import REPO

BIN = REPO / 'bin'
TOOLS = sorted(p.name[len('vdna-pr-'):] for p in BIN.glob('vdna-pr-*'))


def _run(cmd: list[str], env: dict[str, str], cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, env=env, cwd=cwd, capture_output=True, text=True, timeout=120)


def _with_package() -> dict[str, str]:
    """Return this test's environment: its python3 first on PATH, the checkout importable."""
    env = dict(os.environ)
    env['PATH'] = os.pathsep.join([str(Path(sys.executable).parent), env.get('PATH', '')])
    env['PYTHONPATH'] = os.pathsep.join([str(REPO), env.get('PYTHONPATH', '')])
    return env


def test_every_tool_links_to_the_one_launcher():
    assert len(TOOLS) >= 9
    for tool in TOOLS:
        link = BIN / f'vdna-pr-{tool}'
        assert link.is_symlink() and os.readlink(link) == 'vdna-pr', link
        assert callable(importlib.import_module(f'vdna_pr_ros.cli.{tool}').main), tool
    assert os.access(BIN / 'vdna-pr', os.X_OK)


def test_launcher_runs_the_tool_of_its_name(tmp_path):
    env = _with_package()
    by_name = _run([str(BIN / 'vdna-pr-map'), '--help'], env, tmp_path)
    assert by_name.returncode == 0 and by_name.stdout.startswith('usage: vdna-pr-map')
    # the tool's own options after its name reach it unchanged
    listed = _run([str(BIN / 'vdna-pr'), 'eval', '--list-methods'], env, tmp_path)
    assert listed.returncode == 0 and 'vdna-quantile' in listed.stdout.split()
    unknown = _run([str(BIN / 'vdna-pr'), 'nosuch'], env, tmp_path)
    assert unknown.returncode == 2 and 'one of: ' + ' '.join(TOOLS) in unknown.stderr


def test_outside_its_environment_one_line_says_what_to_source(tmp_path):
    env = {'PATH': '/usr/bin:/bin', 'HOME': str(tmp_path)}
    done = _run([str(BIN / 'vdna-pr-vdna'), '--help'], env, tmp_path)
    assert done.returncode == 1, done.stdout + done.stderr
    (line,) = done.stderr.splitlines()
    assert line.startswith('vdna-pr-vdna: cannot import') and 'source scripts/env.sh' in line

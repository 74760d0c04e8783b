"""
Starting the node as a child process with local-only DDS.

Used by the demo, the node benchmarks and the cross-process tests; the process then talks to
this one over DDS only (:mod:`vdna_pr_ros.ros.replay`).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
import subprocess
import sys
from typing import Sequence

#: Environment that keeps DDS traffic on this machine (shared memory, localhost discovery).
LOCAL_DDS = {'FASTDDS_BUILTIN_TRANSPORTS': 'SHM', 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'LOCALHOST'}


def dds_env(domain_id: int, base: dict | None = None) -> dict:
    """Environment for a child process on ``domain_id`` with local-only DDS."""
    env = dict(os.environ if base is None else base)
    env.update(LOCAL_DDS)
    env['ROS_DOMAIN_ID'] = str(int(domain_id))
    return env


def node_command(params_file: str | Path | None = None, overrides: dict | None = None,
                 executable: str | None = None) -> list[str]:
    """Command line that starts the node (``python -m`` unless an executable is given)."""
    cmd = [executable] if executable else [sys.executable, '-m', 'vdna_pr_ros.ros.vpr_node']
    cmd.append('--ros-args')
    if params_file:
        cmd += ['--params-file', str(params_file)]
    for key, value in (overrides or {}).items():
        if isinstance(value, bool):
            value = 'true' if value else 'false'
        elif isinstance(value, str):
            value = json.dumps(value)  # a YAML string even when it looks like a number
        cmd += ['-p', f'{key}:={value}']
    return cmd


def start_node(cmd: Sequence[str], domain_id: int, log_path: str | Path,
               cwd: str | Path | None = None) -> subprocess.Popen:
    """Start the node as a child process logging to ``log_path``."""
    log = open(log_path, 'wb')
    env = dds_env(domain_id)
    env.setdefault('PYTHONUNBUFFERED', '1')
    try:
        return subprocess.Popen(list(cmd), stdout=log, stderr=subprocess.STDOUT, env=env,
                                cwd=cwd)
    finally:
        log.close()

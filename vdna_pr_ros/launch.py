"""
The node's console-script entry point: SIGINT / SIGTERM handling before any heavy import.

Importing the node pulls in torch, OpenCV and rclpy (seconds); a Ctrl-C or SIGTERM in that
time ends the process with one line and exit code 0 instead of a traceback. The tools' shell
launchers (``bin/``) do the same with exit code 130.
"""

from __future__ import annotations

import importlib

from vdna_pr_ros.signals import guard


def _launch(module: str, prog: str, interrupted_code: int) -> int:
    guard().starting(interrupted_code, f'{prog}: interrupted while starting')
    main = importlib.import_module(module).main
    return main()


def vpr_node() -> int:
    """``vpr_node``."""
    return _launch('vdna_pr_ros.ros.vpr_node', 'vpr_node', 0)

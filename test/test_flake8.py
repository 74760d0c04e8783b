"""ament_flake8 over the package, as the ROS 2 examples run it (config: max line length 99)."""

from __future__ import annotations

import os
from pathlib import Path

from ament_flake8.main import main_with_errors

REPO = Path(__file__).resolve().parents[1]


def test_flake8():
    cwd = os.getcwd()
    os.chdir(REPO)  # ament_flake8 reports paths relative to the package, like colcon test
    try:
        rc, errors = main_with_errors(argv=['vdna_pr_ros', 'test', 'bench', 'setup.py'])
    finally:
        os.chdir(cwd)
    assert rc == 0, f'Found {len(errors)} code style errors / warnings:\n' + '\n'.join(errors)

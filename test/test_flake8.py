"""ament_flake8 over the package, as the ROS 2 examples run it (max line length 99)."""

from __future__ import annotations

import os
from pathlib import Path

from ament_flake8.main import main_with_errors

REPO = Path(__file__).resolve().parents[1]
#: ament_flake8's defaults plus application-import-names = vdna_pr_ros.
CONFIG = Path(__file__).with_name('ament_flake8.ini')


def test_flake8():
    cwd = os.getcwd()
    os.chdir(REPO)  # ament_flake8 reports paths relative to the package, like colcon test
    try:
        rc, errors = main_with_errors(
            argv=['--config', str(CONFIG), 'vdna_pr_ros', 'test', 'bench', 'setup.py'])
    finally:
        os.chdir(cwd)
    assert rc == 0, f'Found {len(errors)} code style errors / warnings:\n' + '\n'.join(errors)

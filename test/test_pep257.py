"""ament_pep257 (docstring conventions) over the package, as the ROS 2 examples run it."""

from __future__ import annotations

from pathlib import Path

from ament_pep257.main import main

REPO = Path(__file__).resolve().parents[1]


def test_pep257():
    rc = main(argv=[str(REPO / name) for name in ('vdna_pr_ros', 'test', 'bench')])
    assert rc == 0, 'Found code style errors / warnings'

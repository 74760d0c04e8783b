"""ament_pep257 (docstring conventions) over the package, as the ROS 2 examples run it."""

from __future__ import annotations

from pathlib import Path

from ament_pep257.main import main

REPO = Path(__file__).resolve().parents[1]
#: The ament convention's ignore list, with D212 swapped for D213: this package starts the
#: summary of a multi-line docstring on its first line (PEP 257's own layout).
IGNORE = ['D100', 'D101', 'D102', 'D103', 'D104', 'D105', 'D106', 'D107', 'D203', 'D213',
          'D404']


def test_pep257():
    paths = [str(REPO / name) for name in ('vdna_pr_ros', 'test', 'bench')]
    rc = main(argv=['--ignore', *IGNORE, '--', *paths])
    assert rc == 0, 'Found code style errors / warnings'

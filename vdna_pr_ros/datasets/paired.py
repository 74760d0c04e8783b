"""
Paired-traversal datasets: frame ``i`` of one traversal shows the place of frame ``i``.

Gardens Point Walking (``day_left`` / ``day_right``, ``Image000.jpg``..: same index = same
place) and Nordland (one folder per season, same file name = same place). Ground truth
is a frame tolerance on the sorted order.
"""

from __future__ import annotations

import logging
from pathlib import Path
import re

import numpy as np

from vdna_pr_ros.datasets.base import list_images, PlaceDataset
from vdna_pr_ros.errors import DatasetError
from vdna_pr_ros.evaluation.ground_truth import gt_from_frame_tolerance

LOG = logging.getLogger(__name__)

#: Gardens Point: the usual +-2 frame tolerance (seed paper's table).
GARDENS_POINT_TOLERANCE = 2
#: Nordland (1 frame / 10 s here): neighbouring frames are already far apart.
NORDLAND_TOLERANCE = 1

_TRAILING_NUMBER = re.compile(r'(\d+)$')


def load_paired_by_index(map_dir: str | Path, query_dir: str | Path, tolerance: int,
                         name: str) -> PlaceDataset:
    """Pair two image folders of equal length by sorted position."""
    maps, queries = list_images(map_dir), list_images(query_dir)
    if len(maps) != len(queries):
        raise DatasetError(f'{name}: {str(map_dir)!r} has {len(maps)} images but '
                           f'{str(query_dir)!r} has {len(queries)}; same-index ground truth '
                           'needs equally long traversals')
    ids = np.arange(len(maps), dtype=np.int64)
    return PlaceDataset(name=name, map_images=maps, query_images=queries,
                        ground_truth=gt_from_frame_tolerance(ids, ids, tolerance),
                        map_frame_ids=ids, query_frame_ids=ids.copy(),
                        eval_tolerance=tolerance, map_source=str(map_dir),
                        query_source=str(query_dir))


def _frame_number(path: Path) -> int:
    """Return the number at the end of a file stem (``images-00010`` -> 10)."""
    match = _TRAILING_NUMBER.search(path.stem)
    if match is None:
        raise DatasetError(f'{str(path)!r}: the file name does not end in a frame number')
    return int(match.group(1))


def load_paired_by_name(map_dir: str | Path, query_dir: str | Path, tolerance: int,
                        name: str, frame_range: tuple[int, int] | None = None
                        ) -> PlaceDataset:
    """
    Pair two image folders by file name, keeping the names present in both.

    ``frame_range`` = (first, last), inclusive, keeps the files whose name ends in a
    number within it (e.g. ``(0, 19040)`` for Nordland's suggested training part).
    """
    maps = {p.name: p for p in list_images(map_dir)}
    queries = {p.name: p for p in list_images(query_dir)}
    common = [n for n in maps if n in queries]
    if len(common) < len(maps) or len(common) < len(queries):
        LOG.warning('%s: %d map and %d query images, %d names in both; using those', name,
                    len(maps), len(queries), len(common))
    if frame_range is not None:
        lo, hi = frame_range
        common = [n for n in common if lo <= _frame_number(maps[n]) <= hi]
    if not common:
        within = '' if frame_range is None else f' within frames {frame_range!r}'
        raise DatasetError(f'{name}: no image name is present in both {str(map_dir)!r} and '
                           f'{str(query_dir)!r}{within}')
    ids = np.arange(len(common), dtype=np.int64)
    return PlaceDataset(name=name, map_images=[maps[n] for n in common],
                        query_images=[queries[n] for n in common],
                        ground_truth=gt_from_frame_tolerance(ids, ids, tolerance),
                        map_frame_ids=ids, query_frame_ids=ids.copy(),
                        eval_tolerance=tolerance, map_source=str(map_dir),
                        query_source=str(query_dir))


def load_gardens_point(root: str | Path, map_walk: str = 'day_right',
                       query_walk: str = 'day_left',
                       tolerance: int = GARDENS_POINT_TOLERANCE) -> PlaceDataset:
    """Load Gardens Point Walking: ``<root>/<walk>/ImageNNN.jpg``, same index = same place."""
    root = Path(root)
    return load_paired_by_index(root / map_walk, root / query_walk, tolerance,
                                f'gardens_point:{map_walk}->{query_walk}')


def load_nordland(root: str | Path, map_season: str = 'summer', query_season: str = 'winter',
                  tolerance: int = NORDLAND_TOLERANCE,
                  frame_range: tuple[int, int] | None = None) -> PlaceDataset:
    """Load Nordland: ``<root>/<season>/<name>``, same file name = same place."""
    root = Path(root)
    return load_paired_by_name(root / map_season, root / query_season, tolerance,
                               f'nordland:{map_season}->{query_season}', frame_range)

"""
Datasets whose file names carry UTM positions: ``@easting@northing@zone@...@.jpg``.

This is the layout of the visual geo-localization benchmark releases of Pittsburgh 30k /
250k, St Lucia, Tokyo 24/7 and others: ``<root>/images/<split>/{database,queries}/``,
each name split on ``@`` giving ``['', easting, northing, zone number, zone letter,
latitude, longitude, ...]``. Positives: database images within 25 m of the query.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vdna_pr_ros.datasets.base import list_images, PlaceDataset
from vdna_pr_ros.errors import DatasetError
from vdna_pr_ros.evaluation.ground_truth import gt_from_positions

#: The benchmark's evaluation radius in metres.
UTM_EVAL_RADIUS_M = 25.0


def parse_utm_filename(path: str | Path) -> tuple[float, float]:
    """Return (easting, northing) from a ``@easting@northing@...`` file name."""
    fields = Path(path).name.split('@')
    try:
        if len(fields) < 3:
            raise ValueError('fewer than two @ fields')
        return float(fields[1]), float(fields[2])
    except ValueError as err:
        raise DatasetError(f'{Path(path).name!r} does not follow the @easting@northing@... '
                           f'naming ({err}); expected e.g. '
                           "'@0585316.70@4477532.29@17@T@...@.jpg'") from err


def _positions(images: list[Path]) -> np.ndarray:
    """Return the (n, 2) easting/northing array parsed from image names."""
    return np.array([parse_utm_filename(p) for p in images], dtype=np.float64).reshape(-1, 2)


def load_utm_folders(map_dir: str | Path, query_dir: str | Path,
                     radius_m: float = UTM_EVAL_RADIUS_M, name: str = 'utm-names',
                     recursive: bool = True) -> PlaceDataset:
    """Load a map and a query folder of ``@easting@northing@...`` images."""
    maps, queries = list_images(map_dir, recursive), list_images(query_dir, recursive)
    map_xy, query_xy = _positions(maps), _positions(queries)
    return PlaceDataset(name=name, map_images=maps, query_images=queries,
                        ground_truth=gt_from_positions(query_xy, map_xy, radius_m),
                        map_positions=map_xy, query_positions=query_xy,
                        eval_radius_m=float(radius_m), map_source=str(map_dir),
                        query_source=str(query_dir))


def load_vg_benchmark(root: str | Path, split: str = 'test',
                      radius_m: float = UTM_EVAL_RADIUS_M) -> PlaceDataset:
    """Load ``<root>/images/<split>/{database,queries}`` (e.g. pitts30k, st_lucia)."""
    root = Path(root)
    base = root / 'images' / split
    return load_utm_folders(base / 'database', base / 'queries', radius_m,
                            f'{root.name}:{split}')

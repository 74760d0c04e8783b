"""
Mapillary Street-Level Sequences (MSLS), train/val part.

Layout: ``<root>/train_val/<city>/{database,query}/`` each with ``images/<key>.jpg``,
``postprocessed.csv`` (``key``, ``easting``, ``northing`` (UTM, m), ``night``,
``view_direction``...), ``raw.csv`` (``key``, ``lon``, ``lat``, ``ca``, ``captured_at``,
``pano``) and ``seq_info.csv`` (``key``, ``sequence_key``, ``frame_number``). The first
CSV column is an unnamed row index. Images are ordered by sequence then frame number
(when ``seq_info.csv`` exists) so windows of consecutive frames are meaningful;
panoramas are dropped as in the official loader; positives lie within 25 m in the same
city (cities lie in different UTM zones).
"""

from __future__ import annotations

import csv
import logging
from pathlib import Path
from typing import Sequence

import numpy as np

from vdna_pr_ros.datasets.base import PlaceDataset
from vdna_pr_ros.errors import DatasetError, SourceError
from vdna_pr_ros.evaluation.ground_truth import gt_from_positions

LOG = logging.getLogger(__name__)

#: MSLS evaluation radius in metres.
MSLS_EVAL_RADIUS_M = 25.0


def read_csv_columns(path: Path, required: Sequence[str]) -> dict[str, list[str]]:
    """Read a CSV with a header row into column name -> list of strings."""
    if not path.is_file():
        raise SourceError(f'CSV file {str(path)!r} does not exist')
    with open(path, newline='') as f:
        reader = csv.reader(f)
        header = [h.strip() for h in next(reader, [])]
        rows = [r for r in reader if r]
    missing = [c for c in required if c not in header]
    if missing:
        raise DatasetError(f'{str(path)!r}: header {header!r} lacks the column(s) {missing!r}')
    if any(len(r) != len(header) for r in rows):
        bad = next(i for i, r in enumerate(rows) if len(r) != len(header))
        raise DatasetError(f'{str(path)!r} row {bad + 2} has {len(rows[bad])} fields, the '
                           f'header {len(header)}')
    columns = list(zip(*rows)) if rows else [()] * len(header)
    return {name: list(col) for name, col in zip(header, columns)}


def _floats(values: list[str], what: str, path: Path) -> np.ndarray:
    """Parse a column of numbers or raise :class:`DatasetError`."""
    try:
        return np.array(values, dtype=np.float64)
    except ValueError as err:
        raise DatasetError(f'{str(path)!r}: column {what!r} is not numeric ({err})') from err


def _load_side(folder: Path, exclude_panos: bool) -> dict:
    """Read one ``database`` or ``query`` folder of a city."""
    post_path = folder / 'postprocessed.csv'
    post = read_csv_columns(post_path, ('key', 'easting', 'northing'))
    keys = np.array(post['key'], dtype=object)
    xy = np.stack([_floats(post['easting'], 'easting', post_path),
                   _floats(post['northing'], 'northing', post_path)], axis=1)
    keep = np.ones(len(keys), dtype=bool)
    if exclude_panos and (folder / 'raw.csv').is_file():
        raw = read_csv_columns(folder / 'raw.csv', ('key', 'pano'))
        panos = {k for k, p in zip(raw['key'], raw['pano']) if p.strip().lower() == 'true'}
        keep &= np.array([k not in panos for k in keys], dtype=bool)
    seq, frame = np.array([''] * len(keys), dtype=object), np.arange(len(keys))
    if (folder / 'seq_info.csv').is_file():
        info = read_csv_columns(folder / 'seq_info.csv',
                                ('key', 'sequence_key', 'frame_number'))
        lookup = dict(zip(info['key'], zip(info['sequence_key'], info['frame_number'])))
        pairs = [lookup.get(k, ('', '-1')) for k in keys]
        seq = np.array([p[0] for p in pairs], dtype=object)
        frame = _floats([p[1] for p in pairs], 'frame_number', folder / 'seq_info.csv')
    order = np.lexsort((frame, seq.astype(str)))
    order = order[keep[order]]
    images = [folder / 'images' / f'{k}.jpg' for k in keys[order]]
    missing = [p for p in images if not p.is_file()]
    if missing:
        raise DatasetError(f'MSLS: {len(missing)} of {len(images)} images listed in '
                           f'{str(post_path)!r} are missing, e.g. {str(missing[0])!r}')
    return {'images': images, 'xy': xy[order], 'seq': seq[order]}


def _city_names(base: Path, cities: Sequence[str] | str | None) -> list[str]:
    """Return the requested city names, checking they exist under ``base``."""
    if not base.is_dir():
        raise SourceError(f'MSLS folder {str(base)!r} does not exist; expected '
                          '<root>/train_val/<city>/{database,query}')
    present = sorted(p.name for p in base.iterdir() if (p / 'database').is_dir())
    if cities is None:
        names = present
    else:
        names = [c.strip() for c in cities.split(',')] if isinstance(cities, str) \
            else list(cities)
    unknown = [c for c in names if c not in present]
    if unknown or not names:
        raise DatasetError(f'MSLS: cities {unknown or names!r} not found under '
                           f'{str(base)!r}; present: {present!r}')
    return names


def load_msls(root: str | Path, cities: Sequence[str] | str | None = None,
              radius_m: float = MSLS_EVAL_RADIUS_M, split: str = 'train_val',
              exclude_panos: bool = True) -> PlaceDataset:
    """Load MSLS cities (list or comma-separated; None = all) as one dataset."""
    base = Path(root) / split
    names = _city_names(base, cities)
    sides = {'database': [], 'query': []}
    for city in names:
        for side in sides:
            part = _load_side(base / city / side, exclude_panos)
            part['city'] = np.array([city] * len(part['images']), dtype=object)
            sides[side].append(part)

    def joined(side: str, field: str):
        values = [p[field] for p in sides[side]]
        return sum(values, []) if field == 'images' else np.concatenate(values)
    seqs = {s: np.array([f'{c}/{q}' for c, q in zip(joined(s, 'city'), joined(s, 'seq'))])
            for s in sides}
    groups = {s: joined(s, 'city').astype(str) for s in sides}
    gt = gt_from_positions(joined('query', 'xy'), joined('database', 'xy'), radius_m,
                           groups['query'], groups['database'])
    return PlaceDataset(name=f'msls:{",".join(names)}', map_images=joined('database', 'images'),
                        query_images=joined('query', 'images'), ground_truth=gt,
                        map_positions=joined('database', 'xy'),
                        query_positions=joined('query', 'xy'),
                        map_sequences=seqs['database'], query_sequences=seqs['query'],
                        map_groups=groups['database'], query_groups=groups['query'],
                        eval_radius_m=float(radius_m), map_source=str(base),
                        query_source=str(base))

"""
Oxford RobotCar style runs: images named by timestamp plus a GPS/INS CSV.

Layout of one run (the RobotCar SDK's): ``<run>/stereo/centre/<timestamp>.png`` with
``timestamp`` in microseconds (UNIX epoch), and ``<run>/gps/ins.csv`` (or ``gps.csv``)
whose header names at least ``timestamp``, ``northing`` and ``easting`` (UTM, m). Each
image takes the pose of the nearest INS timestamp; images farther than ``max_gap_s``
from any pose are dropped (logged). Positives: map images within 25 m.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from vdna_pr_ros.datasets.base import list_images, PlaceDataset
from vdna_pr_ros.datasets.msls import read_csv_columns
from vdna_pr_ros.errors import DatasetError
from vdna_pr_ros.evaluation.ground_truth import gt_from_positions

LOG = logging.getLogger(__name__)

ROBOTCAR_EVAL_RADIUS_M = 25.0


def read_ins_csv(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Return (timestamps in microseconds int64, (n, 2) easting/northing), time-sorted."""
    path = Path(path)
    cols = read_csv_columns(path, ('timestamp', 'northing', 'easting'))
    try:
        stamps = np.array([int(t) for t in cols['timestamp']], dtype=np.int64)
        xy = np.stack([np.array(cols['easting'], dtype=np.float64),
                       np.array(cols['northing'], dtype=np.float64)], axis=1)
    except ValueError as err:
        raise DatasetError(f'{str(path)!r}: timestamp/northing/easting must be numbers '
                           f'({err})') from err
    if stamps.size == 0:
        raise DatasetError(f'{str(path)!r} has no poses')
    order = np.argsort(stamps, kind='stable')
    return stamps[order], xy[order]


def _image_stamps(images: list[Path]) -> np.ndarray:
    """Return the microsecond timestamps in the image names."""
    try:
        return np.array([int(p.stem) for p in images], dtype=np.int64)
    except ValueError as err:
        raise DatasetError(f'RobotCar images must be named <microsecond timestamp>.png '
                           f'({err})') from err


def _load_run(run: Path, image_subdir: str, ins_file: str, max_gap_s: float):
    """Return (images, timestamps in s, positions) of one run, poses by nearest stamp."""
    images = list_images(run / image_subdir)
    stamps = _image_stamps(images)
    ins_t, ins_xy = read_ins_csv(run / ins_file)
    after = np.searchsorted(ins_t, stamps)
    left, right = np.clip(after - 1, 0, len(ins_t) - 1), np.clip(after, 0, len(ins_t) - 1)
    nearest = np.where(np.abs(ins_t[left] - stamps) <= np.abs(ins_t[right] - stamps),
                       left, right)
    gap_s = np.abs(ins_t[nearest] - stamps) / 1e6
    keep = gap_s <= max_gap_s
    if not keep.any():
        raise DatasetError(f'{str(run)!r}: no image lies within {max_gap_s} s of a pose in '
                           f'{ins_file!r}; do the image names and the CSV share a clock?')
    if not keep.all():
        LOG.warning('%s: dropped %d of %d images more than %g s from any pose', run,
                    int((~keep).sum()), len(images), max_gap_s)
    kept = [p for p, k in zip(images, keep) if k]
    return kept, stamps[keep] / 1e6, ins_xy[nearest[keep]]


def load_robotcar(map_run: str | Path, query_run: str | Path,
                  radius_m: float = ROBOTCAR_EVAL_RADIUS_M,
                  image_subdir: str = 'stereo/centre', ins_file: str = 'gps/ins.csv',
                  max_gap_s: float = 1.0) -> PlaceDataset:
    """Load two RobotCar-style runs, ``map_run`` as the map."""
    map_run, query_run = Path(map_run), Path(query_run)
    m_img, m_t, m_xy = _load_run(map_run, image_subdir, ins_file, max_gap_s)
    q_img, q_t, q_xy = _load_run(query_run, image_subdir, ins_file, max_gap_s)
    return PlaceDataset(name=f'robotcar:{map_run.name}->{query_run.name}', map_images=m_img,
                        query_images=q_img,
                        ground_truth=gt_from_positions(q_xy, m_xy, radius_m),
                        map_positions=m_xy, query_positions=q_xy, map_timestamps=m_t,
                        query_timestamps=q_t, eval_radius_m=float(radius_m),
                        map_source=str(map_run / image_subdir),
                        query_source=str(query_run / image_subdir))

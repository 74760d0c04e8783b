"""The :class:`PlaceDataset` every adapter returns, and image-folder helpers."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
import re

import numpy as np

from vdna_pr_ros.errors import DatasetError, SourceError
from vdna_pr_ros.evaluation.ground_truth import (
    GroundTruth, gt_from_frame_tolerance, gt_from_positions)

#: File name endings treated as images when listing a folder.
IMAGE_SUFFIXES = ('.jpg', '.jpeg', '.png', '.bmp', '.ppm', '.pgm', '.tif', '.tiff', '.webp')

_DIGITS = re.compile(r'(\d+)')


def natural_key(path: str | Path) -> tuple:
    """Sort key that orders embedded numbers numerically (``img2`` before ``img10``)."""
    parts = _DIGITS.split(Path(path).name)
    return tuple((0, int(p), '') if p.isdigit() else (1, 0, p.lower()) for p in parts)


def list_images(folder: str | Path, recursive: bool = False) -> list[Path]:
    """List the image files of ``folder`` in natural order; raise if missing or empty."""
    folder = Path(folder)
    if not folder.is_dir():
        raise SourceError(f'image folder {str(folder)!r} does not exist or is not a folder')
    found = folder.rglob('*') if recursive else folder.iterdir()
    images = [p for p in found if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()]
    if not images:
        raise DatasetError(f'image folder {str(folder)!r} holds no images (looked for '
                           f'{", ".join(IMAGE_SUFFIXES)})')
    return sorted(images, key=lambda p: (natural_key(p), str(p)))


def _optional(values, count: int, what: str, shape_tail: tuple = ()) -> np.ndarray | None:
    """Return ``values`` as an array with ``count`` rows, or None; raise on a bad length."""
    if values is None:
        return None
    arr = np.asarray(values)
    if arr.shape[:1] != (count,) or arr.shape[1:] != shape_tail:
        raise DatasetError(f'{what} has shape {arr.shape!r}, expected '
                           f'{(count,) + shape_tail!r} (one per image)')
    return arr


@dataclass
class PlaceDataset:
    """
    A map (reference) and a query image list with their ground truth.

    ``ground_truth`` indexes query images -> map images. Optional per-image metadata:
    positions (UTM easting, northing in metres), frame ids (the frame index used for
    frame-tolerance ground truth), timestamps (s), sequence labels (windows of
    consecutive frames must not cross a change of label) and group labels (positives
    never cross groups, e.g. MSLS cities in different UTM zones).
    """

    name: str
    map_images: list[Path]
    query_images: list[Path]
    ground_truth: GroundTruth
    map_positions: np.ndarray | None = None
    query_positions: np.ndarray | None = None
    map_frame_ids: np.ndarray | None = None
    query_frame_ids: np.ndarray | None = None
    map_timestamps: np.ndarray | None = None
    query_timestamps: np.ndarray | None = None
    map_sequences: np.ndarray | None = None
    query_sequences: np.ndarray | None = None
    map_groups: np.ndarray | None = None
    query_groups: np.ndarray | None = None
    #: The evaluation radius (m) or frame tolerance that ``ground_truth`` was built with.
    eval_radius_m: float | None = None
    eval_tolerance: int | None = None
    map_source: str = ''
    query_source: str = ''

    def __post_init__(self) -> None:
        """Check that every per-image array and the ground truth match the image lists."""
        self.map_images = [Path(p) for p in self.map_images]
        self.query_images = [Path(p) for p in self.query_images]
        n_m, n_q = len(self.map_images), len(self.query_images)
        if n_m == 0 or n_q == 0:
            raise DatasetError(f'dataset {self.name!r} has {n_m} map and {n_q} query images; '
                               'both must be non-empty')
        self.ground_truth.require_covers(n_q, n_m, f'dataset {self.name!r}')
        for side, count in (('map', n_m), ('query', n_q)):
            for field, tail in (('positions', (2,)), ('frame_ids', ()), ('timestamps', ()),
                                ('sequences', ()), ('groups', ())):
                attr = f'{side}_{field}'
                setattr(self, attr, _optional(getattr(self, attr), count,
                                              f'{self.name} {attr}', tail))

    @property
    def has_positions(self) -> bool:
        """Whether both sides carry metric positions."""
        return self.map_positions is not None and self.query_positions is not None

    @property
    def has_frame_ids(self) -> bool:
        """Whether both sides carry frame ids."""
        return self.map_frame_ids is not None and self.query_frame_ids is not None

    def positives(self, radius_m: float | None = None,
                  tolerance: int | None = None) -> GroundTruth:
        """
        Return positives within ``radius_m`` metres or ``tolerance`` frames (give one).

        Used for training (e.g. positives within 10 m, non-negatives within 25 m).
        """
        if (radius_m is None) == (tolerance is None):
            raise DatasetError('positives(): give exactly one of radius_m and tolerance')
        if radius_m is not None:
            if not self.has_positions:
                raise DatasetError(f'dataset {self.name!r} has no positions; use a frame '
                                   'tolerance instead of a radius')
            return gt_from_positions(self.query_positions, self.map_positions, radius_m,
                                     self.query_groups, self.map_groups)
        if not self.has_frame_ids:
            raise DatasetError(f'dataset {self.name!r} has no frame ids; use a radius '
                               'instead of a frame tolerance')
        return gt_from_frame_tolerance(self.query_frame_ids, self.map_frame_ids, tolerance)

    def ground_truth_for(self, query_indices: np.ndarray,
                         map_indices: np.ndarray) -> GroundTruth:
        """
        Return the evaluation ground truth between subsets of queries and map images.

        The indices pick one image per query / map entry (for windows: the window's last
        frame). The ground truth is rebuilt from positions or frame ids with the dataset's
        evaluation radius / tolerance; without those (e.g. VPR-Bench lists) the explicit
        ground truth is restricted, so a positive counts only if it is a picked map image.
        """
        qi = np.asarray(query_indices, dtype=np.int64).reshape(-1)
        mi = np.asarray(map_indices, dtype=np.int64).reshape(-1)
        for what, idx, n in (('query', qi, len(self.query_images)),
                             ('map', mi, len(self.map_images))):
            if idx.size and (idx.min() < 0 or idx.max() >= n):
                raise DatasetError(f'{what} image index out of range 0..{n - 1} in '
                                   f'ground_truth_for() on {self.name!r}')
        if self.has_positions and self.eval_radius_m is not None:
            groups = (None, None) if self.query_groups is None or self.map_groups is None \
                else (self.query_groups[qi], self.map_groups[mi])
            return gt_from_positions(self.query_positions[qi], self.map_positions[mi],
                                     self.eval_radius_m, *groups)
        if self.has_frame_ids and self.eval_tolerance is not None:
            return gt_from_frame_tolerance(self.query_frame_ids[qi], self.map_frame_ids[mi],
                                           self.eval_tolerance)
        return self.ground_truth.subset(qi, mi)

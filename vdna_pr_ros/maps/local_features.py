"""
Local features of one image (:class:`LocalFeatures`) and of every map entry, in the map file.

Packed arrays (the map file's ``lf_*`` tensors): ``lf_offsets`` int64 (n + 1,), entry ``i``
owning rows ``offsets[i]:offsets[i + 1]`` of ``lf_keypoints`` float32 (total, 2, detection
pixels) and ``lf_descriptors`` uint8 (total, bytes); ``lf_scales`` float32 (n,) and
``lf_sizes`` int32 (n, 2) (source width, height; ``0 0`` = no features were extracted for the
entry: verification then reports "not available"; a size with no keypoints = the image was
too small or featureless: "not verifiable"). Since store version 2, entries may also hold the
dense stage's grid descriptors (:class:`GridDescriptors`, ``verify.dense``): ``lf_dense_offsets``
int64 (n + 1,) over ``lf_dense_descriptors`` float16 (total, D) and ``lf_dense_cells`` int16
(total,), ``lf_dense_grids`` int16 (n, 2) (``0 0``: none), written only when an entry has them
(version 1 maps read as maps without any). The map's ``meta['local_features']`` records the
extractor (:meth:`vdna_pr_ros.verification.features.FeatureExtractor.describe`) and the
optional camera intrinsics of the map images. Entries added later (online) live in a dict
until the next save packs them.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch

from vdna_pr_ros.errors import IncompatibleArtefactError

#: Version of the ``lf_*`` layout inside a map file (2: optional dense grids).
STORE_VERSION = 2
READABLE_VERSIONS = (1, 2)
TENSORS = ('lf_offsets', 'lf_keypoints', 'lf_descriptors', 'lf_scales', 'lf_sizes')
DENSE_TENSORS = ('lf_dense_offsets', 'lf_dense_descriptors', 'lf_dense_cells', 'lf_dense_grids')


@dataclass(frozen=True)
class GridDescriptors:
    """The dense stage's descriptors of one frame, as a map stores them."""

    #: (n, D) float16 unit descriptors of the n grid cells kept.
    descriptors: np.ndarray
    #: (n,) flat index ``row * grid_w + col`` of each kept cell.
    cells: np.ndarray
    #: (height, width) of the grid in cells.
    grid: tuple[int, int]

    def __len__(self) -> int:
        """Return the number of cells kept."""
        return int(self.cells.shape[0])


@dataclass(frozen=True)
class LocalFeatures:
    """Keypoints and descriptors of one image."""

    #: (n, 2) float32 keypoint positions in pixels of the detection image.
    keypoints: np.ndarray
    #: (n, bytes) uint8 descriptors.
    descriptors: np.ndarray
    #: Detection-image pixels per source-image pixel (< 1 shrunk, > 1 upsampled).
    scale: float
    #: Source image (width, height) in pixels.
    size: tuple[int, int]
    #: The dense stage's grid of the same frame (None: not described, verify.dense).
    dense: GridDescriptors | None = None

    def __len__(self) -> int:
        """Return the number of keypoints."""
        return int(self.keypoints.shape[0])

    def source_points(self, index: np.ndarray) -> np.ndarray:
        """Return keypoints ``index`` in pixels of the source image (float64)."""
        return self.keypoints[index].astype(np.float64) / self.scale


def empty_features(n_bytes: int, scale: float, size: tuple[int, int]) -> LocalFeatures:
    """Features of an image without any keypoint."""
    return LocalFeatures(np.zeros((0, 2), np.float32), np.zeros((0, n_bytes), np.uint8),
                         float(scale), (int(size[0]), int(size[1])))


class LocalFeatureStore:
    """Per-entry :class:`LocalFeatures` of a map (``None`` for entries without any)."""

    def __init__(self, info: dict) -> None:
        """Create an empty store for features described by ``info`` (extractor settings)."""
        self.info = dict(info)
        self.bytes = int(self.info['descriptor_bytes'])
        self._offsets = np.zeros(1, np.int64)
        self._kp = np.zeros((0, 2), np.float32)
        self._desc = np.zeros((0, self.bytes), np.uint8)
        self._scales = np.zeros(0, np.float32)
        self._sizes = np.zeros((0, 2), np.int32)
        self._extra: dict[int, LocalFeatures | None] = {}
        self._dense: _DenseArrays | None = None
        self._n = 0

    def __len__(self) -> int:
        """Return the number of entries (with or without features)."""
        return self._n

    @property
    def intrinsics(self) -> list[float] | None:
        """``[fx, fy, cx, cy, width, height]`` of the map images, or None."""
        value = self.info.get('intrinsics')
        return list(value) if value else None

    def extend(self, features: list[LocalFeatures | None]) -> None:
        """Append entries (None: no features for that entry)."""
        for feats in features:
            if feats is not None and feats.descriptors.shape[1] != self.bytes:
                raise IncompatibleArtefactError(
                    f'local features with {feats.descriptors.shape[1]}-byte descriptors '
                    f'cannot join a map of {self.info.get("kind")} ({self.bytes} bytes)')
            self._extra[self._n] = feats
            self._n += 1

    def pad_to(self, n: int) -> None:
        """Append entries without features until the store has ``n`` entries."""
        if n > self._n:
            self.extend([None] * (n - self._n))

    def put(self, i: int, feats: LocalFeatures | None) -> None:
        """Replace the features of entry ``i`` (e.g. extracted after the entry was added)."""
        if not 0 <= i < self._n:
            raise IndexError(f'local features: entry {i} does not exist ({self._n} entries)')
        self._extra[i] = feats

    def get(self, i: int) -> LocalFeatures | None:
        """Features of entry ``i``; None when none were extracted for it."""
        if i in self._extra:
            return self._extra[i]
        w, h = (int(v) for v in self._sizes[i])
        if w == 0 and h == 0:
            return None
        lo, hi = int(self._offsets[i]), int(self._offsets[i + 1])
        dense = self._dense.get(i) if self._dense is not None else None
        if lo == hi:
            return replace(empty_features(self.bytes, float(self._scales[i]), (w, h)),
                           dense=dense)
        return LocalFeatures(self._kp[lo:hi], self._desc[lo:hi], float(self._scales[i]), (w, h),
                             dense)

    def _pack(self) -> None:
        if not self._extra:
            return
        rows = [self.get(i) for i in range(self._n)]
        kp = [r.keypoints if r is not None else np.zeros((0, 2), np.float32) for r in rows]
        desc = [r.descriptors if r is not None else np.zeros((0, self.bytes), np.uint8)
                for r in rows]
        counts = np.array([len(k) for k in kp], np.int64)
        self._offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self._kp = np.concatenate(kp).astype(np.float32).reshape(-1, 2)
        self._desc = np.concatenate(desc).astype(np.uint8).reshape(-1, self.bytes)
        self._scales = np.array([r.scale if r is not None else 1.0 for r in rows], np.float32)
        self._sizes = np.array([r.size if r is not None else (0, 0) for r in rows],
                               np.int32).reshape(-1, 2)
        grids = [r.dense if r is not None else None for r in rows]
        self._dense = _DenseArrays.pack(grids) if any(g is not None for g in grids) else None
        self._extra = {}

    def tensors(self) -> dict[str, torch.Tensor]:
        """Return the packed ``lf_*`` tensors of the map file."""
        self._pack()
        arrays = {'lf_offsets': self._offsets, 'lf_keypoints': self._kp,
                  'lf_descriptors': self._desc, 'lf_scales': self._scales,
                  'lf_sizes': self._sizes}
        if self._dense is not None:
            arrays.update(self._dense.arrays())
        return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in arrays.items()}

    def meta(self) -> dict:
        """Return the map file's ``meta['local_features']``."""
        return {**self.info, 'store_version': STORE_VERSION}

    @classmethod
    def from_payload(cls, info: dict, tensors: dict, n: int) -> 'LocalFeatureStore':
        """Rebuild from a map file; ValueError when the arrays do not fit ``n`` entries."""
        if int(info.get('store_version', 0)) not in READABLE_VERSIONS:
            raise ValueError(f'local features store version {info.get("store_version")!r}, '
                             f'this reader understands {list(READABLE_VERSIONS)}')
        store = cls({k: v for k, v in info.items() if k != 'store_version'})
        arr = {k: tensors[k].numpy() for k in TENSORS}
        off = arr['lf_offsets']
        total = int(off[-1]) if off.size else -1
        if (off.shape != (n + 1,) or off[0] != 0 or np.any(np.diff(off) < 0)
                or arr['lf_keypoints'].shape != (total, 2)
                or arr['lf_descriptors'].shape != (total, store.bytes)
                or arr['lf_scales'].shape != (n,) or arr['lf_sizes'].shape != (n, 2)):
            raise ValueError(f'local feature arrays do not describe {n} entries')
        store._offsets, store._kp, store._desc = off, arr['lf_keypoints'], arr['lf_descriptors']
        store._scales, store._sizes, store._n = arr['lf_scales'], arr['lf_sizes'], n
        present = [k for k in DENSE_TENSORS if k in tensors]
        if present:
            if len(present) != len(DENSE_TENSORS):
                raise ValueError(f'dense grid arrays incomplete: {present} of {DENSE_TENSORS}')
            store._dense = _DenseArrays.load({k: tensors[k].numpy() for k in present}, n)
        return store


@dataclass
class _DenseArrays:
    """The packed ``lf_dense_*`` arrays of a store (see the module docstring)."""

    offsets: np.ndarray
    descriptors: np.ndarray
    cells: np.ndarray
    grids: np.ndarray

    @classmethod
    def pack(cls, grids: list[GridDescriptors | None]) -> '_DenseArrays':
        """Pack per-entry grids (None: none); all must have as many dimensions."""
        dims = {g.descriptors.shape[1] for g in grids if g is not None}
        if len(dims) != 1:
            raise IncompatibleArtefactError(f'dense grids of {sorted(dims)} dimensions cannot '
                                            'share one map')
        dim = dims.pop()
        counts = np.array([len(g) if g is not None else 0 for g in grids], np.int64)
        desc = [g.descriptors for g in grids if g is not None]
        cells = [g.cells for g in grids if g is not None]
        return cls(np.concatenate([[0], np.cumsum(counts)]).astype(np.int64),
                   np.concatenate(desc).astype(np.float16).reshape(-1, dim),
                   np.concatenate(cells).astype(np.int16),
                   np.array([g.grid if g is not None else (0, 0) for g in grids],
                            np.int16).reshape(-1, 2))

    @classmethod
    def load(cls, arr: dict, n: int) -> '_DenseArrays':
        """Check and wrap the arrays of a map file of ``n`` entries."""
        off = arr['lf_dense_offsets']
        total = int(off[-1]) if off.size else -1
        desc, cells, grids = arr['lf_dense_descriptors'], arr['lf_dense_cells'], \
            arr['lf_dense_grids']
        if (off.shape != (n + 1,) or off[0] != 0 or np.any(np.diff(off) < 0)
                or desc.ndim != 2 or desc.shape[0] != total or cells.shape != (total,)
                or grids.shape != (n, 2)):
            raise ValueError(f'dense grid arrays do not describe {n} entries')
        return cls(off, desc, cells, grids)

    def get(self, i: int) -> GridDescriptors | None:
        """Entry ``i``'s grid, None when it has none."""
        h, w = (int(v) for v in self.grids[i])
        if h == 0 or w == 0:
            return None
        lo, hi = int(self.offsets[i]), int(self.offsets[i + 1])
        return GridDescriptors(self.descriptors[lo:hi], self.cells[lo:hi].astype(np.int64),
                               (h, w))

    def arrays(self) -> dict[str, np.ndarray]:
        """Return the map file's ``lf_dense_*`` arrays."""
        return {'lf_dense_offsets': self.offsets, 'lf_dense_descriptors': self.descriptors,
                'lf_dense_cells': self.cells, 'lf_dense_grids': self.grids}

"""
Incremental sliding-window quantile codes: the node's fast path for ``vdna-quantile``.

The reference path (:class:`~vdna_pr_ros.vdna.histogram.Binner` ->
:class:`~vdna_pr_ros.vdna.window.SlidingWindow` -> :func:`quantile_codes_from_counts`) writes
a dense ``(neurons, bins)`` count array per frame, adds and subtracts it into the window sum
and then scans every bin of the sum: three passes over ~5 M integers per frame for MobileNetV2
at 500 bins, although a frame only holds ~0.7 M activations. Here a frame is kept sparse: per
neuron the count of activations in its *hot bin* (the bin of 0, where a ReLU puts about two
thirds of them) plus the bin index of every other activation. The window sum (plus one sum per
block of ``2**shift`` bins) is updated by counting the new frame in and the evicted frame
out, and each level's bin is found from the block sums. Same integers, same float arithmetic:
the codes are bit-identical to the reference path (``test/test_incremental_window.py``), at a
fraction of the memory traffic. Needs numba (a pinned dependency); :func:`available` says
whether it can run.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from vdna_pr_ros.vdna import kernels
from vdna_pr_ros.vdna.calibration import Calibration, check_finite
from vdna_pr_ros.vdna.histogram import Binner, check_layer_widths

#: log2 of the bins per block (16 bins: 32 blocks at 500 bins).
BLOCK_SHIFT = 4
#: Bin indices are stored as uint16.
MAX_BINS = 1 << 16


def available(calibration: Calibration) -> bool:
    """Whether the fast path can run for ``calibration`` (numba present, bins fit uint16)."""
    return kernels.move_sparse is not None and calibration.bins <= MAX_BINS


class FrameBins:
    """
    One frame, sparse: per neuron its hot-bin count and the bin indices of the rest.

    Neuron ``r``'s other indices are ``indices[offsets[r]:offsets[r + 1]]`` (uint16);
    ``max_positions`` is the largest layer's positions per neuron (it bounds window counts).
    """

    __slots__ = ('indices', 'offsets', 'hot', 'hot_counts', 'max_positions')

    def __init__(self, indices: np.ndarray, offsets: np.ndarray, hot: np.ndarray,
                 hot_counts: np.ndarray, max_positions: int) -> None:
        self.indices, self.offsets, self.hot, self.hot_counts = indices, offsets, hot, hot_counts
        self.max_positions = int(max_positions)


class IndexBinner(Binner):
    """Per-layer activations of one frame -> sparse :class:`FrameBins` (Binner's arithmetic)."""

    def __init__(self, calibration: Calibration) -> None:
        """Use the Binner's float32 per-neuron ranges."""
        super().__init__(calibration)
        self._starts = np.cumsum([0, *calibration.neurons_per_layer])
        # any bin per neuron keeps the counts exact; the bin of 0 makes the sparse part small
        with np.errstate(divide='ignore', invalid='ignore'):
            pos = -self._lo_np * np.float32(self.bins) / self._width_np
        pos = np.nan_to_num(pos, nan=0.0, posinf=0.0, neginf=0.0)
        self.hot = np.clip(pos, 0, self.bins - 1).astype(np.uint16)

    def bin_frame(self, layers: Sequence[torch.Tensor]) -> FrameBins:
        """Bin the first frame of per-layer (batch, C, P) activations; NaN/inf raise."""
        check_layer_widths(layers, self.calibration)
        total = sum(a.shape[1] * a.shape[2] for a in layers)
        indices = np.empty(total, np.uint16)
        offsets = np.empty(self.calibration.n_neurons + 1, np.int64)
        hot_counts = np.empty(self.calibration.n_neurons, np.int32)
        pos = bad = 0
        for i, act in enumerate(layers):
            x = np.ascontiguousarray(act[0].numpy(), dtype=np.float32)
            lo, hi = self._starts[i], self._starts[i + 1]
            found, pos = kernels.bin_sparse(x, self._lo_np[lo:hi], self._width_np[lo:hi],
                                            self.bins, self.hot[lo:hi], int(lo), pos, indices,
                                            offsets, hot_counts)
            bad += found
        if bad:
            check_finite(layers, self.calibration.layer_names)  # raises, naming the layer
        return FrameBins(indices[:pos], offsets, self.hot, hot_counts,
                         max(a.shape[2] for a in layers))


class IncrementalQuantiles:
    """The last ``seq_len`` frames' bin indices, their window sums and the quantile codes."""

    def __init__(self, calibration: Calibration, seq_len: int, quantiles: int) -> None:
        """Allocate the window sums and an empty ring of frames."""
        if seq_len < 1:
            raise ValueError(f'seq_len must be >= 1, got {seq_len!r}')
        self.seq_len, self.k = int(seq_len), int(quantiles)
        self._shape = (calibration.n_neurons, calibration.bins)
        # allocated on the first frame, whose positions per layer bound the window's counts
        self._sums = self._blocks = None
        self._ring: list[FrameBins | None] = [None] * self.seq_len
        self._next = 0
        self._filled = 0

    @property
    def full(self) -> bool:
        """Whether the window holds ``seq_len`` frames."""
        return self._filled == self.seq_len

    def _allocate(self, frame: FrameBins) -> None:
        # int16 sums halve the memory each frame touches when L x positions fits
        most = self.seq_len * frame.max_positions
        dtype = np.int16 if most < 1 << 15 else np.int32
        n, bins = self._shape
        self._sums = np.zeros((n, bins), dtype)
        self._blocks = np.zeros((n, -(-bins >> BLOCK_SHIFT)), dtype)

    def reset(self) -> None:
        """Forget every frame."""
        if self._sums is not None:
            self._sums.fill(0)
            self._blocks.fill(0)
        self._ring = [None] * self.seq_len
        self._next = self._filled = 0

    def push(self, frame: FrameBins) -> None:
        """Count ``frame`` in, evicting the oldest frame when the window is full."""
        if self._sums is None:
            self._allocate(frame)
        evict = self.full
        # the ring keeps the frame's own arrays: the binner allocates new ones per frame
        gone = self._ring[self._next] if evict else frame
        if evict and gone.hot is not frame.hot:
            raise ValueError('frames binned by different binners cannot share a window')
        kernels.move_sparse(self._sums, self._blocks, BLOCK_SHIFT, frame.hot, frame.indices,
                            frame.offsets, frame.hot_counts, gone.indices, gone.offsets,
                            gone.hot_counts, evict)
        self._ring[self._next] = frame
        self._next = (self._next + 1) % self.seq_len
        self._filled = min(self._filled + 1, self.seq_len)

    def codes(self) -> torch.Tensor:
        """Return the window's (neurons, k) quantile codes, bit-identical to the reference's."""
        out = np.empty((self._sums.shape[0], self.k), np.float32)
        kernels.block_quantiles(self._sums, self._blocks, BLOCK_SHIFT, self.k, out)
        return torch.from_numpy(out)

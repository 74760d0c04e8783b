"""
Streaming sliding-window VDNA: push a frame's counts, the oldest frame leaves.

The running sum is updated by one add and one subtract per frame, so a push costs
O(neurons x bins) whatever L is; memory is L compact per-frame count arrays plus one int32 sum.
"""

from __future__ import annotations

import torch

from vdna_pr_ros.vdna import kernels
from vdna_pr_ros.vdna.histogram import normalise


class SlidingWindow:
    """The last ``seq_len`` frames' per-neuron counts and their running sum."""

    def __init__(self, seq_len: int, n_neurons: int, bins: int,
                 dtype: torch.dtype = torch.int16) -> None:
        if seq_len < 1:
            raise ValueError(f'seq_len must be >= 1, got {seq_len}')
        self.seq_len = seq_len
        self._ring = torch.zeros((seq_len, n_neurons, bins), dtype=dtype)
        self._sum = torch.zeros((n_neurons, bins), dtype=torch.int32)
        self._stamps: list[int] = [0] * seq_len
        self._next = 0
        self._filled = 0

    def __len__(self) -> int:
        return self._filled

    @property
    def full(self) -> bool:
        """Whether the window holds ``seq_len`` frames."""
        return self._filled == self.seq_len

    def push(self, counts: torch.Tensor, stamp_ns: int = 0) -> None:
        """Add one frame's (neurons, bins) counts, evicting the oldest when full."""
        slot = self._ring[self._next]
        if kernels.replace_frame is not None:
            # one fused pass: sum += new - oldest; ring slot = new
            kernels.replace_frame(self._sum.view(-1).numpy(), slot.view(-1).numpy(),
                                  counts.to(slot.dtype).reshape(-1).numpy(), self.full)
        else:
            if self.full:
                self._sum -= slot
            slot.copy_(counts)
            self._sum += slot
        self._stamps[self._next] = int(stamp_ns)
        self._next = (self._next + 1) % self.seq_len
        self._filled = min(self._filled + 1, self.seq_len)

    def reset(self) -> None:
        """Forget every frame (a stamp went backwards or a gap broke the sequence)."""
        self._sum.zero_()
        self._next = 0
        self._filled = 0

    def counts(self) -> torch.Tensor:
        """Return the summed (neurons, bins) counts of the frames in the window."""
        return self._sum

    def vdna(self) -> torch.Tensor:
        """Normalised (neurons, bins) float32 histograms; each neuron sums to 1."""
        return normalise(self._sum)

    def stamps(self) -> list[int]:
        """Stamps of the frames in the window, oldest first."""
        order = [(self._next + i) % self.seq_len for i in range(self.seq_len)]
        return [self._stamps[i] for i in order][self.seq_len - self._filled:]


def window_sums(frame_counts: torch.Tensor, seq_len: int) -> torch.Tensor:
    """
    All windows' summed counts of an ordered (frames, neurons, bins) stack at once.

    Window ``i`` covers frames ``i .. i + seq_len - 1``; a cumulative sum makes every window
    one subtraction. Returns (frames - seq_len + 1, neurons, bins) int32.
    """
    n = frame_counts.shape[0]
    if n < seq_len:
        raise ValueError(f'{n} frames are fewer than one window of {seq_len}')
    csum = torch.zeros((n + 1,) + tuple(frame_counts.shape[1:]), dtype=torch.int32)
    torch.cumsum(frame_counts.to(torch.int32), dim=0, out=csum[1:])
    return csum[seq_len:] - csum[:-seq_len]

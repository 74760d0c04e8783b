"""
Windows of L consecutive frames over several traverses, and their summed histograms.

Every window gets a global id; it knows its traverse, its first frame and its place (for
frame-index ground truth the index of its last frame, for metric ground truth that frame's
position). Window histograms are sums of the cached per-frame counts, read straight from the
memory-mapped caches, for any subset of neurons.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from vdna_pr_ros.errors import DatasetError
from vdna_pr_ros.features.frames import TraverseFeatures

#: Windows summed at once by the bulk readers; bounds memory to chunk x L x neurons x bins.
BULK_CHUNK = 32


@dataclass
class WindowSet:
    """All windows of some traverses of one route, numbered 0..len-1 traverse by traverse."""

    feats: list[TraverseFeatures]
    seq_len: int
    traverse: np.ndarray   # (W,) int64 traverse of each window
    start: np.ndarray      # (W,) int64 first frame of each window in its traverse
    place: np.ndarray      # (W,) float64 frame index, or (W, 2) metres

    def __len__(self) -> int:
        return int(self.traverse.size)

    @property
    def metric(self) -> bool:
        """Whether places are positions in metres (else frame indices)."""
        return self.place.ndim == 2

    @property
    def n_neurons(self) -> int:
        """Neurons per histogram."""
        return int(self.feats[0].counts.shape[1])

    @property
    def bins(self) -> int:
        """Bins per histogram."""
        return int(self.feats[0].counts.shape[2])

    def counts(self, ids: np.ndarray, neurons: torch.Tensor | None = None) -> torch.Tensor:
        """(len(ids), neurons, bins) int32 summed counts of windows ``ids``."""
        ids = np.asarray(ids, dtype=np.int64)
        nsel = slice(None) if neurons is None else np.asarray(neurons)
        out = torch.empty((ids.size, self.n_neurons if neurons is None else len(nsel),
                           self.bins), dtype=torch.int32)
        offsets = np.arange(self.seq_len)
        for t in np.unique(self.traverse[ids]):
            rows = np.flatnonzero(self.traverse[ids] == t)
            frames = (self.start[ids[rows]][:, None] + offsets).ravel()
            order = np.argsort(frames, kind='stable')
            counts = self.feats[t].counts
            # sorted reads are sequential in the memory-mapped cache; a neuron subset is
            # gathered row by row so that only its bytes are read
            if neurons is None:
                data = np.asarray(counts[frames[order]])
            else:
                data = counts[frames[order][:, None], nsel[None, :]]
            unsorted = np.empty_like(data)
            unsorted[order] = data
            summed = torch.from_numpy(unsorted).view(rows.size, self.seq_len, *out.shape[1:])
            out[torch.from_numpy(rows)] = summed.sum(dim=1, dtype=torch.int32)
        return out

    def traverse_counts(self, t: int, neurons: torch.Tensor | None = None,
                        chunk: int = BULK_CHUNK):
        """Yield (window ids, counts) of all windows of traverse ``t`` in order, by chunks."""
        ids = np.flatnonzero(self.traverse == t)
        counts = self.feats[t].counts
        nsel = None if neurons is None else np.asarray(neurons)
        for i in range(0, ids.size, chunk):
            part = ids[i:i + chunk]
            first, last = int(self.start[part[0]]), int(self.start[part[-1]]) + self.seq_len
            frames = np.array(counts[first:last])  # a writable copy for torch
            if nsel is not None:
                frames = frames[:, nsel]
            csum = torch.zeros((frames.shape[0] + 1,) + frames.shape[1:], dtype=torch.int32)
            torch.cumsum(torch.from_numpy(frames).to(torch.int32), dim=0, out=csum[1:])
            yield part, csum[self.seq_len:] - csum[:-self.seq_len]


def make_windows(feats: Sequence[TraverseFeatures], seq_len: int,
                 metric: bool = False) -> WindowSet:
    """Give every window of ordered traverses an id and a place (frame index or pose)."""
    if len(feats) < 2:
        raise DatasetError(f'training needs at least two traverses of the same route (queries '
                           f'and a map), got {len(feats)}')
    if seq_len < 1:
        raise DatasetError(f'seq_len must be >= 1, got {seq_len!r}')
    shapes = {tuple(f.counts.shape[1:]) for f in feats}
    if len(shapes) != 1:
        raise DatasetError(f'traverses have different (neurons, bins) shapes {sorted(shapes)}; '
                           'build every cache with the same calibration')
    ids = {f.meta.get('calibration_id') for f in feats}
    if len(ids) != 1:
        raise DatasetError(f'traverses were binned under different calibrations {sorted(ids)}')
    traverse, start, place = [], [], []
    for t, f in enumerate(feats):
        n = len(f) - seq_len + 1
        if n < 1:
            raise DatasetError(f'traverse {f.meta.get("source", t)!r} has {len(f)} frames, '
                               f'fewer than one window of {seq_len}')
        first = np.arange(n, dtype=np.int64)
        traverse.append(np.full(n, t, dtype=np.int64))
        start.append(first)
        last = first + seq_len - 1
        if metric:
            if f.poses is None or not np.isfinite(f.poses[last, :2]).all():
                raise DatasetError(f'metric ground truth needs a position for every frame of '
                                   f'{f.meta.get("source", t)!r}; it has none or some are NaN')
            place.append(np.asarray(f.poses[last, :2], dtype=np.float64))
        else:
            place.append(last.astype(np.float64))
    return WindowSet(list(feats), seq_len, np.concatenate(traverse), np.concatenate(start),
                     np.concatenate(place))

"""
Windows of per-frame features: one path from frames to window descriptors, live and offline.

A :class:`WindowBatch` holds the features of a batch of windows, what every descriptor
method's :meth:`~vdna_pr_ros.methods.Method.describe_windows` reads. A
:class:`StreamingWindow` keeps, for the last L frames of a stream, the summed histogram counts
(a :class:`~vdna_pr_ros.vdna.window.SlidingWindow`) plus rings of the other per-frame features
a method reads, and hands them on as a one-window :class:`WindowBatch`. The ROS node (one frame
at a time, :class:`~vdna_pr_ros.pipeline.streaming.StreamingDescriber`) and the offline tools
(:func:`describe_stream`, batches of frames) therefore compute identical descriptors, and
neither holds more than L frames' features: memory is O(L x neurons x bins + windows x
descriptor size) whatever the traverse's length. A stamp going backwards, or a gap above
``max_gap_ns``, breaks the sequence: the window is emptied first and the reason is counted.
Whole-traverse readers (exact EMD, training) index a cached traverse with :func:`iter_windows`.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Iterator, Protocol
import uuid

import numpy as np
import torch

from vdna_pr_ros.errors import ConfigError
from vdna_pr_ros.features.frames import FrameBatch, TraverseFeatures
from vdna_pr_ros.memory.heap import release_free_memory
from vdna_pr_ros.memory.spill import DiskRows
from vdna_pr_ros.vdna.window import SlidingWindow, window_sums

#: Windows processed at once offline; bounds memory to chunk x neurons x bins int32.
WINDOW_CHUNK = 4
#: Reasons :meth:`StreamingWindow.push` may report for emptying the window first.
RESET_REASONS = ('backwards', 'gap')


@dataclass
class WindowBatch:
    """Features of a batch of windows: what every method's descriptor is computed from."""

    counts: torch.Tensor | None   # (W, N, B) int32 summed counts over the window's frames
    pooled: torch.Tensor | None   # (W, L, N) float32 per-frame mean activations
    local: torch.Tensor | None    # (W, L, C, P) float16 local features, or None
    thumbs: np.ndarray | None = None  # (W, L, h, w, 3) uint8


def iter_windows(feats: TraverseFeatures, seq_len: int,
                 chunk: int = WINDOW_CHUNK) -> Iterator[WindowBatch]:
    """
    Yield consecutive-frame windows (window i ends at frame i + seq_len - 1) in chunks.

    For whole-traverse readers (exact EMD, training) that index a cached traverse directly;
    descriptors of a stream go through :func:`describe_stream`.
    """
    n = len(feats)
    if n < seq_len:
        raise ConfigError(f'the traverse has {n} frames, fewer than one window of {seq_len}')
    for start in range(0, n - seq_len + 1, chunk):
        stop = min(start + chunk, n - seq_len + 1)
        idx = np.arange(start, stop)[:, None] + np.arange(seq_len)[None, :]
        span = slice(start, stop + seq_len - 1)
        # copies: caches are read-only memory maps, torch wants writable arrays
        counts = pooled = local = thumbs = None
        if feats.counts is not None:
            counts = window_sums(torch.from_numpy(np.array(feats.counts[span])), seq_len)
        if feats.pooled is not None:
            pooled = torch.from_numpy(np.array(feats.pooled[span])[idx - start])
        if feats.local is not None:
            local = torch.from_numpy(np.array(feats.local[span])[idx - start])
        if feats.thumbs is not None:
            thumbs = np.array(feats.thumbs[span])[idx - start]
        yield WindowBatch(counts, pooled, local, thumbs)


def window_frame_ids(n_frames: int, seq_len: int) -> np.ndarray:
    """Frame index each window is identified by: its last (newest) frame."""
    return np.arange(seq_len - 1, n_frames)


class StreamingWindow:
    """The last ``seq_len`` frames of a stream, as one window of :class:`WindowBatch` inputs."""

    def __init__(self, seq_len: int, max_gap_ns: int = 0, ordered: bool = True) -> None:
        """
        Create an empty window; ``max_gap_ns`` 0 disables the gap check.

        ``ordered`` False accepts stamps going backwards (offline sources are taken in file
        order, as they always were).
        """
        if seq_len < 1:
            raise ValueError(f'seq_len must be >= 1, got {seq_len!r}')
        self.seq_len = int(seq_len)
        self.max_gap_ns = int(max_gap_ns)
        self.ordered = ordered
        self._counts: SlidingWindow | None = None  # created on the first frame (its shape)
        self._rings = {name: deque(maxlen=self.seq_len) for name in ('pooled', 'local', 'thumbs')}
        self._frames: deque[tuple[int, int]] = deque(maxlen=self.seq_len)  # (position, stamp)
        self._pushed = 0
        self._last_stamp: int | None = None
        self.resets = dict.fromkeys(RESET_REASONS, 0)

    def __len__(self) -> int:
        """Return the number of frames in the window."""
        return len(self._frames)

    @property
    def full(self) -> bool:
        """Whether the window holds ``seq_len`` frames."""
        return len(self._frames) == self.seq_len

    def reset(self) -> None:
        """Forget every frame (the next frame starts a new sequence)."""
        if self._counts is not None:
            self._counts.reset()
        for ring in self._rings.values():
            ring.clear()
        self._frames.clear()
        self._last_stamp = None

    def _break_reason(self, stamp_ns: int) -> str | None:
        if self._last_stamp is None:
            return None
        if self.ordered and stamp_ns < self._last_stamp:
            return 'backwards'
        if self.max_gap_ns > 0 and stamp_ns - self._last_stamp > self.max_gap_ns:
            return 'gap'
        return None

    def push(self, counts: torch.Tensor | None, pooled: torch.Tensor | None, stamp_ns: int,
             local: torch.Tensor | None = None, thumb: np.ndarray | None = None) -> str | None:
        """
        Add one frame's (N, B) counts, (N,) pooled, (C, P) local features, RGB thumbnail.

        Any of them may be None when the method does not read it. Returns the reason
        (``'backwards'`` or ``'gap'``) when the sequence broke and the window was emptied
        before this frame went in, else None.
        """
        stamp_ns = int(stamp_ns)
        reason = self._break_reason(stamp_ns)
        if reason is not None:
            self.resets[reason] += 1
            self.reset()
        if counts is not None:
            if self._counts is None:
                n, bins = counts.shape
                self._counts = SlidingWindow(self.seq_len, n, bins, dtype=counts.dtype)
            self._counts.push(counts, stamp_ns)
        for name, value in (('pooled', pooled), ('local', local), ('thumbs', thumb)):
            if value is not None:
                self._rings[name].append(value)
        self._frames.append((self._pushed, stamp_ns))
        self._pushed += 1
        self._last_stamp = stamp_ns
        return reason

    def stamps(self) -> list[int]:
        """Stamps of the window's frames, oldest first."""
        return [stamp for _, stamp in self._frames]

    def positions(self) -> list[int]:
        """Return where in the stream (0 = first frame) the window's frames are, oldest first."""
        return [pos for pos, _ in self._frames]

    def _ring(self, name: str) -> Any:
        ring = self._rings[name]
        if len(ring) != self.seq_len:
            return None
        if name == 'thumbs':
            return np.stack(list(ring))[None]
        return torch.stack(list(ring))[None]

    def batch(self) -> WindowBatch:
        """Return the window as a one-window :class:`WindowBatch` (frames oldest first)."""
        if not self.full:
            raise ValueError(f'the window holds {len(self)} of {self.seq_len} frames')
        counts = None
        if self._counts is not None and len(self._counts) == self.seq_len:
            # Clone the running sum: the next push updates it in place.
            counts = self._counts.counts().clone()[None]
        return WindowBatch(counts, self._ring('pooled'), self._ring('local'),
                           self._ring('thumbs'))


def _join(batches: list[WindowBatch]) -> WindowBatch:
    """Stack one-window batches into one (None stays None)."""
    def cat(name: str) -> Any:
        parts = [getattr(b, name) for b in batches]
        if parts[0] is None:
            return None
        return np.concatenate(parts) if name == 'thumbs' else torch.cat(parts)
    return WindowBatch(cat('counts'), cat('pooled'), cat('local'), cat('thumbs'))


@dataclass
class TraverseWindows:
    """What one pass over a traverse leaves: window descriptors plus per-frame bookkeeping."""

    descriptors: np.ndarray        # (W, D) float32, windows in stream order
    window_frames: np.ndarray      # (W, L) int64 frame positions of each window, oldest first
    stamps_ns: np.ndarray          # (F,) int64
    names: list[str]
    thumbs: np.ndarray | None = None  # (F, h, w, 3) uint8, when asked for
    poses: np.ndarray | None = None   # (F, 3) float64, when the source has poses
    meta: dict | None = None

    def __len__(self) -> int:
        """Return the number of frames."""
        return len(self.names)

    @property
    def window_ids(self) -> np.ndarray:
        """Frame each window is identified by: its last (newest) one."""
        return self.window_frames[:, -1]


class _Rows:
    """A float32 (n, D) array filled a chunk at a time, grown in place (no final concat)."""

    def __init__(self, expected: int | None) -> None:
        self.expected, self.data, self.n = expected, None, 0

    def add(self, rows: np.ndarray) -> None:
        rows = rows.reshape(len(rows), -1)
        if self.data is None or self.n + len(rows) > len(self.data):
            size = max(self.expected or 0, self.n + len(rows),
                       0 if self.data is None else 2 * len(self.data))
            grown = np.empty((size, rows.shape[1]), np.float32)
            if self.data is not None:
                grown[:self.n] = self.data[:self.n]
            self.data = grown
        self.data[self.n:self.n + len(rows)] = rows
        self.n += len(rows)

    def array(self) -> np.ndarray:
        return self.data[:self.n]  # a prefix of rows: contiguous, no copy


class WindowDescriber(Protocol):
    """What :func:`describe_stream` needs of a method: descriptors of a batch of windows."""

    def describe_windows(self, batch: WindowBatch) -> torch.Tensor:
        """(W, D) float32 descriptors of a batch of windows."""


def describe_stream(batches: Iterable[FrameBatch], method: WindowDescriber, seq_len: int,
                    keep_thumbs: bool = False, chunk: int = WINDOW_CHUNK,
                    expected_windows: int | None = None,
                    spill_dir: Path | None = None) -> TraverseWindows:
    """
    Push frame batches through a :class:`StreamingWindow`; describe every full window.

    Windows are described ``chunk`` at a time, so memory stays at L frames plus ``chunk``
    windows of features however long the stream is; the descriptors are written into one
    array (sized by ``expected_windows`` when known). ``keep_thumbs`` keeps every frame's
    thumbnail (plots), which needs the batches to carry them. With ``spill_dir`` the
    descriptors go to a file there instead and come back memory-mapped
    (:mod:`vdna_pr_ros.memory.spill`: a map build holds none of them in memory).
    """
    window = StreamingWindow(seq_len, ordered=False)
    pending: list[WindowBatch] = []
    rows = _Rows(expected_windows) if spill_dir is None else \
        DiskRows(Path(spill_dir) / f'windows-{uuid.uuid4().hex}.f32')
    frames, stamps, names, thumbs = [], [], [], []

    def flush() -> None:
        if pending:
            rows.add(method.describe_windows(_join(pending)).numpy())
            pending.clear()
            release_free_memory()  # else freed batch temporaries stay resident (memory/heap.py)

    for batch in batches:
        stamps.append(batch.stamps_ns)
        names.extend(batch.names)
        if keep_thumbs:
            thumbs.append(batch.thumbs)
        for i in range(len(batch)):
            window.push(*(None if getattr(batch, name) is None else getattr(batch, name)[i]
                          for name in ('counts', 'pooled')), batch.stamps_ns[i],
                        None if batch.local is None else batch.local[i],
                        None if batch.thumbs is None else batch.thumbs[i])
            if window.full:
                pending.append(window.batch())
                frames.append(window.positions())
                if len(pending) == chunk:
                    flush()
    flush()
    if not frames:
        raise ConfigError(f'the traverse has {len(names)} frames, fewer than one window of '
                          f'{seq_len}')
    return TraverseWindows(rows.array(), np.asarray(frames, np.int64), np.concatenate(stamps),
                           names,
                           np.concatenate(thumbs) if keep_thumbs else None)

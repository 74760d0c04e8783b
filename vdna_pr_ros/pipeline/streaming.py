"""
Streaming window state: one path from frames to window descriptors, live and offline.

A :class:`StreamingWindow` keeps, for the last L frames of a stream, the summed histogram counts
(a :class:`~vdna_pr_ros.vdna.window.SlidingWindow`) plus rings of the other per-frame features
a method reads, and hands the window to :meth:`Method.describe_windows` as a
:class:`~vdna_pr_ros.methods.WindowBatch`. The ROS node (:class:`StreamingDescriber`, one frame
at a time) and the offline tools (:func:`describe_stream`, batches of frames) therefore compute
identical descriptors, and neither holds more than L frames' features: memory is
O(L x neurons x bins + windows x descriptor size) whatever the traverse's length. A stamp
going backwards, or a gap above ``max_gap_ns``, breaks the sequence: the window is emptied
first and the reason is counted.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from pathlib import Path
import threading
import time
from typing import Any, Iterable
import uuid

import numpy as np
import torch

from vdna_pr_ros.errors import ActivationError, ConfigError
from vdna_pr_ros.methods import Method, WINDOW_CHUNK, WindowBatch
from vdna_pr_ros.pipeline.features import FrameBatch, FrameEncoder, thumbnail
from vdna_pr_ros.pipeline.heap import release_free_memory
from vdna_pr_ros.pipeline.spill import DiskRows
from vdna_pr_ros.vdna.window import SlidingWindow

#: Reasons :meth:`StreamingWindow.push` may report for emptying the window first.
RESET_REASONS = ('backwards', 'gap')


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


def describe_stream(batches: Iterable[FrameBatch], method: Method, seq_len: int,
                    keep_thumbs: bool = False, chunk: int = WINDOW_CHUNK,
                    expected_windows: int | None = None,
                    spill_dir: Path | None = None) -> TraverseWindows:
    """
    Push frame batches through a :class:`StreamingWindow`; describe every full window.

    Windows are described ``chunk`` at a time, so memory stays at L frames plus ``chunk``
    windows of features however long the stream is; the descriptors are written into one
    array (sized by ``expected_windows`` when known). ``keep_thumbs`` keeps every frame's
    thumbnail (plots), which needs the batches to carry them. With ``spill_dir`` the
    descriptors go to a file there instead and come back memory-mapped (:mod:`.spill`: a map
    build holds none of them in memory).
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
            release_free_memory()  # else freed batch temporaries stay resident (heap.py)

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


def encode_frame(encoder: FrameEncoder, rgb: np.ndarray, lap=lambda stage: None) -> dict:
    """One frame through ``encoder``: :meth:`FrameEncoder.encode` of ``[rgb]``, timed."""
    return encoder.encode([rgb], lap)


class StageTimer:
    """Seconds spent per named stage since :meth:`start` (``lap`` closes one stage)."""

    def __init__(self) -> None:
        """Start timing."""
        self.stages: dict[str, float] = {}
        self._t = time.perf_counter()

    def start(self) -> None:
        """Forget every stage and restart the clock."""
        self.stages = {}
        self._t = time.perf_counter()

    def lap(self, stage: str) -> None:
        """Add the time since the previous lap to ``stage``."""
        now = time.perf_counter()
        self.stages[stage] = self.stages.get(stage, 0.0) + now - self._t
        self._t = now


class StreamingDescriber:
    """
    RGB frames in, one descriptor per full window out: encoder + window + method.

    :meth:`push` is :meth:`encode` (the backbone and binning: per frame, no window state)
    followed by :meth:`push_encoded` (window, descriptor), so that the node can run the two
    halves on two threads, the backbone of the next frame beside the window of this one.
    """

    def __init__(self, encoder: FrameEncoder, method: Method, seq_len: int,
                 max_gap_ns: int = 0) -> None:
        """Chain ``encoder``, a :class:`StreamingWindow` and ``method``."""
        self.encoder = encoder
        self.method = method
        self.window = StreamingWindow(seq_len, max_gap_ns)

    def encode(self, rgb: np.ndarray, timer: StageTimer | None = None) -> dict:
        """
        Return one frame's features (backbone and binning; thumbnails when needed).

        Raises :class:`~vdna_pr_ros.errors.ActivationError` on NaN/inf activations.
        """
        timer = timer or StageTimer()
        out = encode_frame(self.encoder, rgb, timer.lap)
        frame = {name: value[0] for name, value in out.items()}
        if 'pooled' in frame and not torch.isfinite(frame['pooled']).all():
            raise ActivationError('pooled activations contain NaN or inf; frame skipped')
        if 'thumbs' in self.encoder.needs:
            frame['thumbs'] = thumbnail(rgb)
        return frame

    def push_encoded(self, frame: dict, stamp_ns: int, timer: StageTimer | None = None,
                     ) -> tuple[torch.Tensor | None, str | None]:
        """Add one encoded frame; return ``(descriptor (D,) or None until full, reset reason)``."""
        timer = timer or StageTimer()
        reason = self.window.push(frame.get('counts'), frame.get('pooled'), stamp_ns,
                                  frame.get('local'), frame.get('thumbs'))
        timer.lap('window')
        if not self.window.full:
            return None, reason
        desc = self.method.describe_windows(self.window.batch())[0]
        timer.lap('descriptor')
        return check_descriptor(desc, self.method.name), reason

    def push(self, rgb: np.ndarray, stamp_ns: int,
             timer: StageTimer | None = None) -> tuple[torch.Tensor | None, str | None]:
        """
        Add one frame; return ``(descriptor (D,) or None until full, reset reason)``.

        Raises :class:`~vdna_pr_ros.errors.ActivationError` on NaN/inf activations (the frame
        stays out of the window) or on a NaN/inf descriptor.
        """
        timer = timer or StageTimer()
        return self.push_encoded(self.encode(rgb, timer), stamp_ns, timer)

    def reset(self) -> None:
        """Empty the window (the next L frames start a new sequence)."""
        self.window.reset()


def check_descriptor(desc: torch.Tensor, method: str) -> torch.Tensor:
    """Return ``desc``; raise ActivationError when it holds NaN or inf."""
    if not torch.isfinite(desc).all():
        raise ActivationError(f'the {method} descriptor contains NaN or inf')
    return desc


class LatestSlot:
    """
    Newest-only mailbox between a fast producer and a slow consumer (bounded: one item).

    :meth:`put` replaces an item the consumer has not taken yet and counts it as dropped, so a
    slow backbone processes the newest frame and latency stays bounded instead of a queue
    growing without limit.
    """

    def __init__(self) -> None:
        """Create an empty slot."""
        self._cond = threading.Condition()
        self._item: Any = None
        self._closed = False
        self.dropped = 0

    def put(self, item: Any) -> bool:
        """Store ``item``; return True when it replaced (dropped) an unprocessed one."""
        with self._cond:
            replaced = self._item is not None
            self.dropped += int(replaced)
            self._item = item
            self._cond.notify()
        return replaced

    def swap(self, item: Any) -> Any:
        """Store ``item``; return the unprocessed item it replaced (None: there was none)."""
        with self._cond:
            old, self._item = self._item, item
            self.dropped += int(old is not None)
            self._cond.notify()
        return old

    def get(self, timeout: float | None = None) -> Any:
        """Take the newest item, waiting up to ``timeout`` s; None on timeout or when closed."""
        with self._cond:
            if self._item is None and not self._closed:
                self._cond.wait(timeout)
            item, self._item = self._item, None
            return item

    def close(self) -> None:
        """Wake a waiting consumer for good (shutdown)."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

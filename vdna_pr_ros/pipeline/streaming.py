"""
The live describer: RGB frames in, one descriptor per full window out, plus its helpers.

:class:`StreamingDescriber` chains a :class:`~vdna_pr_ros.features.frames.FrameEncoder`, a
:class:`~vdna_pr_ros.features.windows.StreamingWindow` and a descriptor method, one frame at a
time (the ROS node); offline tools describe whole streams with
:func:`~vdna_pr_ros.features.windows.describe_stream`, which uses the same window, so both
compute identical descriptors. :class:`StageTimer` times the stages of a frame and
:class:`LatestSlot` is the newest-only mailbox between the node's threads.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import numpy as np
import torch

from vdna_pr_ros.errors import ActivationError
from vdna_pr_ros.features.frames import FrameEncoder, thumbnail
from vdna_pr_ros.features.windows import StreamingWindow
from vdna_pr_ros.methods import Method


def encode_frame(encoder: FrameEncoder, rgb: np.ndarray, lap=lambda stage: None,
                 layers_out: list | None = None) -> dict:
    """One frame through ``encoder``: :meth:`FrameEncoder.encode` of ``[rgb]``, timed."""
    return encoder.encode([rgb], lap, layers_out)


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

    def encode(self, rgb: np.ndarray, timer: StageTimer | None = None,
               layers_out: list | None = None) -> dict:
        """
        Return one frame's features (backbone and binning; thumbnails when needed).

        Raises :class:`~vdna_pr_ros.errors.ActivationError` on NaN/inf activations.
        ``layers_out``, when given, receives the backbone's layers.
        """
        timer = timer or StageTimer()
        out = encode_frame(self.encoder, rgb, timer.lap, layers_out)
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

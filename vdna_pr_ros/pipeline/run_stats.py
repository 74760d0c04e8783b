"""
What the live runner counts and how it reports it: counters, stage latencies, log throttling.

:class:`Stats` is updated from the runner's threads under its own lock;
:meth:`LiveRunner.status` turns it into a :class:`RunnerStatus`, a typed snapshot the node
publishes on ``/diagnostics`` (and tests read directly).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
import threading
import time
from typing import Any

import numpy as np

#: Frames whose stage timings feed the latency percentiles.
LATENCY_WINDOW = 200
#: Seconds between two log lines about the same kind of problem.
LOG_PERIOD_S = 10.0


class RateLimitedLog:
    """Log the first problem of each kind at once, then at most one summary per period."""

    def __init__(self, logger: Any, period_s: float = LOG_PERIOD_S) -> None:
        """Wrap a logger with ``info`` / ``warning`` / ``error`` (rclpy's or logging's)."""
        self.logger = logger
        self._period = period_s
        self._last: dict[str, float] = {}
        self._suppressed: dict[str, int] = {}
        self._lock = threading.Lock()

    def warn(self, kind: str, text: str) -> None:
        """Log ``text`` unless ``kind`` was logged less than a period ago (then count it)."""
        now = time.monotonic()
        with self._lock:
            if now - self._last.get(kind, -1e18) < self._period:
                self._suppressed[kind] = self._suppressed.get(kind, 0) + 1
                return
            self._last[kind] = now
            hidden = self._suppressed.pop(kind, 0)
        extra = f' ({hidden} more like this since the last report)' if hidden else ''
        self.logger.warning(f'{text}{extra}')


class Stats:
    """Counters and recent stage timings (updated from several threads under ``lock``)."""

    def __init__(self) -> None:
        """Start every counter at zero."""
        self.lock = threading.Lock()
        self.received = 0
        self.processed = 0
        self.windows = 0
        self.throttled = 0
        self.rejected: dict[str, int] = {}
        self.added = 0
        self.verified = 0
        self.verify_skipped = 0
        self.latency: deque[dict] = deque(maxlen=LATENCY_WINDOW)
        self._last = (time.monotonic(), 0, 0)

    def count(self, name: str, n: int = 1) -> None:
        """Add ``n`` to the counter ``name``."""
        with self.lock:
            setattr(self, name, getattr(self, name) + n)

    def reject(self, reason: str) -> None:
        """Count one rejected message."""
        with self.lock:
            self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def rates(self) -> tuple[float, float]:
        """Input and processed frames per second since the previous call."""
        now = time.monotonic()
        with self.lock:
            then, received, processed = self._last
            self._last = (now, self.received, self.processed)
        dt = max(now - then, 1e-9)
        return (self.received - received) / dt, (self.processed - processed) / dt

    def percentiles(self) -> dict[str, float]:
        """p50/p95 in ms of every stage over the recent frames."""
        with self.lock:
            rows = list(self.latency)
        out = {}
        for stage in sorted({k for row in rows for k in row}):
            values = np.array([row[stage] for row in rows if stage in row]) * 1e3
            out[f'latency_{stage}_p50_ms'] = float(np.percentile(values, 50))
            out[f'latency_{stage}_p95_ms'] = float(np.percentile(values, 95))
        return out


@dataclass(frozen=True)
class RunnerStatus:
    """A snapshot of the runner: rates, counters, map state, latency percentiles."""

    input_rate_hz: float
    processed_rate_hz: float
    received: int
    processed: int
    windows: int
    dropped_frames: int
    throttled_frames: int
    lost_frames: int
    rejected: dict[str, int]
    added_online: int
    verified_windows: int
    verify_skipped_windows: int
    map_size: int
    adding_enabled: bool
    window_resets: dict[str, int]
    camera_period_ms: float | None
    latency_ms: dict[str, float] = field(default_factory=dict)
    #: Frames lost as told by stamp gaps and by the middleware (None: it does not report).
    lost_by_stamps: int = 0
    lost_by_middleware: int | None = None
    #: ``node.expected_rate_hz`` (None: unknown) and the rate frames arrive at (stamp time).
    expected_rate_hz: float | None = None
    received_rate_hz: float | None = None
    #: Whether frames arrive at well below the expected rate.
    rate_shortfall: bool = False

    @property
    def rejected_messages(self) -> int:
        """Messages rejected for any reason."""
        return sum(self.rejected.values())

    @property
    def level(self) -> str:
        """``warn`` when frames were dropped, rejected, lost or arrive too slowly, else ``ok``."""
        problems = self.dropped_frames + self.rejected_messages + self.lost_frames
        return 'warn' if problems or self.rate_shortfall else 'ok'

    @property
    def message(self) -> str:
        """One line for a diagnostics status."""
        return (f'{self.processed_rate_hz:.1f} Hz processed of {self.input_rate_hz:.1f} Hz '
                f'in; {self.dropped_frames} dropped, {self.rejected_messages} rejected, '
                f'{self.lost_frames} lost before arrival' + self._shortfall())

    def _shortfall(self) -> str:
        if not self.rate_shortfall:
            return ''
        return (f'; frames arrive at {self.received_rate_hz:.2f} Hz, below the expected '
                f'{self.expected_rate_hz:g} Hz')

    def values(self) -> dict[str, Any]:
        """Key/value pairs in the order ``/diagnostics`` has always listed them."""
        out: dict[str, Any] = {
            'input_rate_hz': self.input_rate_hz, 'processed_rate_hz': self.processed_rate_hz,
            'received': self.received, 'processed': self.processed, 'windows': self.windows,
            'dropped_frames': self.dropped_frames, 'throttled_frames': self.throttled_frames,
            'lost_frames': self.lost_frames, 'rejected_messages': self.rejected_messages,
            'added_online': self.added_online, 'verified_windows': self.verified_windows,
            'verify_skipped_windows': self.verify_skipped_windows}
        out.update({f'rejected_{k}': v for k, v in sorted(self.rejected.items())})
        out['map_size'] = self.map_size
        out['adding_enabled'] = self.adding_enabled
        out.update({f'window_resets_{k}': v for k, v in self.window_resets.items()})
        out['lost_by_stamps'] = self.lost_by_stamps
        if self.lost_by_middleware is not None:
            out['lost_by_middleware'] = self.lost_by_middleware
        if self.camera_period_ms:
            out['camera_period_ms'] = self.camera_period_ms
        if self.expected_rate_hz:
            out['expected_rate_hz'] = self.expected_rate_hz
        if self.received_rate_hz is not None:
            out['received_rate_hz'] = self.received_rate_hz
        out.update(self.latency_ms)
        return out

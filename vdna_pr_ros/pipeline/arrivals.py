"""
Frames lost before they reached the node, told from the gaps between arrival stamps.

A camera stamps its frames at a steady period, so a step of k periods between two arriving
stamps means k - 1 frames never arrived (a transport that drops large messages, a saturated
link). The period is the nominal one the user sets (``node.expected_rate_hz``) or else an
estimate that losses cannot inflate (:func:`estimate_period`): arrivals after lost frames
are whole multiples of the period apart, so it starts from the shortest steps (a low
percentile; not the median or the mean step, which grow with the losses: 5 of 40 frames at
4 Hz once read as a 1.6 s period and 0 lost) and takes the median of the single-period
steps near it.

Steps longer than :data:`PAUSE_PERIODS` periods and :data:`PAUSE_S` seconds are a paused
camera or a new recording, not losses (the received rate starts again after one); stamps
going backwards restart the estimate. Without a nominal rate, losses among the first
:data:`MIN_STEPS` steps are counted once an estimate exists. Counts that the middleware
reports itself (DDS sample-lost status) are kept beside the stamp count: both see the same
missing frames, so the larger of the two is the loss.
"""

from __future__ import annotations

from collections import deque

import numpy as np

#: Recent steps kept to estimate the camera period (and stamps for the received rate).
STEPS_KEPT = 64
#: Steps needed before an estimated period is used.
MIN_STEPS = 4
#: A step above this many periods (and above PAUSE_S) is a pause, not a loss.
PAUSE_PERIODS = 10
#: Seconds: a step above this (and above PAUSE_PERIODS periods) is a pause, not a loss.
PAUSE_S = 5.0
#: Percentile of the recent steps that starts the period estimate.
LOW_PERCENTILE = 10
#: Times the estimate is refined from the single-period steps near it.
REFINE_ROUNDS = 3
#: Received rate below this share of the expected one is reported (diagnostics WARN).
RATE_TOLERANCE = 0.9


def estimate_period(steps: np.ndarray) -> float | None:
    """
    Camera period (ns) of positive stamp steps that may include lost frames, or None.

    Every step is a whole multiple of the period (give or take jitter): a low percentile
    (:data:`LOW_PERCENTILE`, the shortest steps but for odd ones) is the first guess, and
    the median of the steps that are one guess long (below 1.5 guesses) the next, a few
    times over (a guess that jitter made short moves back to the period).
    """
    if len(steps) < MIN_STEPS:
        return None
    steps = steps.astype(np.float64)
    period = float(np.percentile(steps, LOW_PERCENTILE, method='lower'))
    for _ in range(REFINE_ROUNDS):
        period = float(np.median(steps[steps < 1.5 * period]))
    return period


class ArrivalMonitor:
    """Count frames missing between consecutive stamps (not thread-safe: one caller)."""

    def __init__(self) -> None:
        """Start with no estimate."""
        self._steps: deque[int] = deque(maxlen=STEPS_KEPT)
        self._stamps: deque[int] = deque(maxlen=STEPS_KEPT)
        self._pending: list[int] = []
        self._nominal_ns: float | None = None
        self._last: int | None = None
        self.by_stamps = 0
        self.by_middleware: int | None = None
        self.pauses = 0

    @property
    def lost(self) -> int:
        """Frames lost before arrival: the larger of the stamp and the middleware counts."""
        return max(self.by_stamps, self.by_middleware or 0)

    @property
    def period_ns(self) -> float | None:
        """Return the nominal period, else the estimate from recent steps (or None)."""
        if self._nominal_ns is not None:
            return self._nominal_ns
        return estimate_period(np.fromiter(self._steps, np.int64, len(self._steps)))

    @property
    def received_rate_hz(self) -> float | None:
        """Frames per second of stamp time over the recent arrivals (None before MIN_STEPS)."""
        if len(self._stamps) <= MIN_STEPS:
            return None
        return (len(self._stamps) - 1) * 1e9 / (self._stamps[-1] - self._stamps[0])

    def rate_shortfall(self) -> bool:
        """Whether frames arrive at less than RATE_TOLERANCE of the nominal rate."""
        rate = self.received_rate_hz
        return self._nominal_ns is not None and rate is not None and \
            rate < RATE_TOLERANCE * 1e9 / self._nominal_ns

    def expect(self, expected_rate_hz: float) -> None:
        """Take the nominal rate (frames per second; 0 = unknown, estimate the period)."""
        self._nominal_ns = 1e9 / expected_rate_hz if expected_rate_hz > 0 else None

    def middleware_lost(self, change: int) -> None:
        """Add samples the middleware reports lost (DDS sample-lost status, its change)."""
        self.by_middleware = (self.by_middleware or 0) + max(0, int(change))

    def observe(self, stamp_ns: int, expected_rate_hz: float = 0.0) -> int:
        """Record one arriving frame; return how many frames went missing just before it."""
        self.expect(expected_rate_hz)
        last, self._last = self._last, int(stamp_ns)
        if last is None:
            self._stamps.append(int(stamp_ns))
            return 0
        step = int(stamp_ns) - last
        if step <= 0:  # replay restarted, or clock jumped back
            self._restart(stamp_ns)
            return 0
        period = self.period_ns
        if period is not None and step > max(PAUSE_PERIODS * period, PAUSE_S * 1e9):
            self.pauses += 1  # the period stands; the received rate starts again
            self._stamps.clear()
            self._stamps.append(int(stamp_ns))
            return 0
        self._stamps.append(int(stamp_ns))
        self._steps.append(step)
        self._pending.append(step)
        period = self.period_ns
        if period is None:
            return 0
        steps, self._pending = np.asarray(self._pending, np.float64), []
        missing = int(np.maximum(np.round(steps / period) - 1, 0).sum())
        self.by_stamps += missing
        return missing

    def _restart(self, stamp_ns: int) -> None:
        self._steps.clear()
        self._stamps.clear()
        self._pending = []
        self._stamps.append(int(stamp_ns))

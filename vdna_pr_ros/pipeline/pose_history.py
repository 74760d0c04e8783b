"""Odometry poses kept by stamp, so that a camera frame finds the pose nearest in time."""

from __future__ import annotations

from collections import deque
import threading

import numpy as np

#: Odometry messages kept to look up the pose of a frame by stamp.
ODOM_KEEP = 500
#: An odometry pose further than this from a frame's stamp is not used (ns).
ODOM_MAX_GAP_NS = 1_000_000_000


class PoseHistory:
    """The last :data:`ODOM_KEEP` poses (thread-safe: odometry and frames arrive apart)."""

    def __init__(self, keep: int = ODOM_KEEP, max_gap_ns: int = ODOM_MAX_GAP_NS) -> None:
        """Start empty."""
        self._poses: deque[tuple[int, np.ndarray]] = deque(maxlen=keep)
        self._max_gap = int(max_gap_ns)
        self._lock = threading.Lock()

    def add(self, stamp_ns: int, pose: np.ndarray) -> None:
        """Record the pose at ``stamp_ns``."""
        with self._lock:
            self._poses.append((int(stamp_ns), pose))

    def at(self, stamp_ns: int) -> np.ndarray | None:
        """Return the pose nearest ``stamp_ns``, or None when none is within the gap."""
        with self._lock:
            if not self._poses:
                return None
            stamps = np.fromiter((s for s, _ in self._poses), np.int64, len(self._poses))
            i = int(np.abs(stamps - stamp_ns).argmin())
            return self._poses[i][1] if abs(stamps[i] - stamp_ns) <= self._max_gap else None

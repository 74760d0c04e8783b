"""
The typed records that travel through the live runner and out of it.

A decoded camera frame enters as a :class:`Frame`; every full window leaves as a
:class:`WindowOutput`, which holds everything a face (the ROS node, a test, an offline
replay) needs to publish or score it: the :class:`~vdna_pr_ros.pipeline.live.Result`, the
map, matching, acceptance and verification summaries, and the stage latencies.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from vdna_pr_ros.pipeline.streaming import StageTimer
from vdna_pr_ros.pipeline.window_result import (
    AcceptanceSummary, MatchingSummary, Result, VerificationSummary)


@dataclass
class Frame:
    """A decoded camera frame."""

    rgb: np.ndarray
    stamp_ns: int
    frame_id: str = ''
    #: time.monotonic() when the message arrived and once it was decoded.
    received: float = 0.0
    decoded: float = 0.0
    decode_s: float = 0.0


@dataclass
class Encoded:
    """A frame through the backbone, waiting for the window stage."""

    frame: Frame
    features: Any
    timer: StageTimer


@dataclass
class VerifyJob:
    """A processed window waiting for geometric verification."""

    frame: Frame
    result: Result
    map_info: dict
    thumb: np.ndarray | None
    timer: StageTimer
    #: The claimed query frames newest first, ``(stamp_ns, RGB or None when no longer held)``,
    #: and each candidate's claimed map frames.
    frames: list
    pairs: list
    #: The runner's frame-key generation when the job was made (see VerifyStage.forget).
    generation: int = 0


@dataclass
class WindowOutput:
    """One full window, ready to publish: what ``~/candidates`` and friends are made of."""

    frame: Frame
    result: Result
    #: The candidates document's ``map`` block (id, version, size, searched, frame_id) and
    #: what its ``matching``, ``acceptance`` and ``verification`` blocks are made of.
    map_info: dict
    matching: MatchingSummary
    acceptance: AcceptanceSummary
    verification: VerificationSummary
    method: str
    #: Seconds per stage up to the hand-over to the face.
    latency_s: dict
    #: Thumbnail of the best candidate's entry when match images are on and one is stored.
    thumb: np.ndarray | None = None

    @property
    def verified(self) -> bool:
        """Whether the best candidate passed geometric verification."""
        best = self.result.candidates[0] if self.result.candidates else None
        return bool(best and (best.get('verification') or {}).get('verified'))

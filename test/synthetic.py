"""ROS-free synthetic data for tests: a textured route and a calibration of the tiny backbone."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from vdna_pr_ros.backbones import build_backbone
from vdna_pr_ros.vdna.calibration import calibrate


def route(n: int, seed: int = 0, width: int = 96, height: int = 72) -> list[np.ndarray]:
    """Frames of a camera panning along a random textured strip (consecutive frames overlap)."""
    rng = np.random.default_rng(seed)
    coarse = rng.integers(0, 256, (height // 8, (width + 6 * n) // 8 + 2, 3), dtype=np.uint8)
    strip = cv2.resize(coarse, (coarse.shape[1] * 8, height), interpolation=cv2.INTER_CUBIC)
    strip = np.clip(strip.astype(np.int16) + rng.integers(-20, 21, strip.shape), 0, 255)
    strip = strip.astype(np.uint8)
    return [np.ascontiguousarray(strip[:, 6 * i:6 * i + width]) for i in range(n)]


def tiny_calibration(path: Path, frames: list[np.ndarray], bins: int = 24) -> Path:
    """Calibrate the tiny random backbone on ``frames`` and save it to ``path``."""
    calibrate(build_backbone('tiny-random'), [frames], bins=bins, source='test').save(path)
    return path

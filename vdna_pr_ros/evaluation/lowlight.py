"""
A seeded, documented low-light transform: a day frame as a dim, noisy, soft night exposure.

The shared data hold no night walk, so verification that must survive illumination change is
tested on day frames made dark the way a camera at night makes them, in this order:

1. sRGB to linear light (gamma 2.2), because exposure and photon noise act on light, not on
   encoded pixel values;
2. blur (Gaussian, ``blur_sigma`` pixels of the input): defocus and the motion of the longer
   exposure a camera takes at night;
3. exposure drop: linear light times ``exposure`` (0.08 = 3.6 stops darker);
4. sensor noise: photon (shot) noise, Poisson in electrons with ``full_well`` electrons at
   white, plus Gaussian read noise of ``read_noise`` electrons;
5. the camera's gain ``gain`` (auto-exposure recovering part of the loss, which amplifies the
   noise with the signal), clipping at white;
6. back to sRGB, then a darker tone curve ``gamma`` (> 1 crushes the shadows, as night
   footage looks), quantised to 8 bits.

Defaults give frames whose mean brightness is about a quarter of the day frame's with visible
noise and softened edges; they were set by looking at the output, not by verification results,
and the tests use them as they are. The same ``seed`` always gives the same frame.
"""

from __future__ import annotations

import cv2
import numpy as np


def low_light(rgb: np.ndarray, seed: int, exposure: float = 0.08, gain: float = 3.0,
              gamma: float = 1.3, full_well: float = 300.0, read_noise: float = 3.0,
              blur_sigma: float = 1.5) -> np.ndarray:
    """Return ``rgb`` (HxWx3 uint8) as a low-light exposure; deterministic for a ``seed``."""
    img = np.asarray(rgb)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ValueError(f'expected an HxWx3 uint8 RGB image, got {img.shape} {img.dtype}')
    if exposure <= 0 or gain <= 0 or gamma <= 0 or full_well <= 0 or read_noise < 0:
        raise ValueError('exposure, gain, gamma and full_well must be > 0, read_noise >= 0')
    rng = np.random.default_rng(seed)
    linear = (img.astype(np.float32) / 255.0) ** 2.2
    if blur_sigma > 0:
        linear = cv2.GaussianBlur(linear, (0, 0), blur_sigma)
    electrons = rng.poisson(linear * exposure * full_well).astype(np.float32)
    electrons += rng.normal(0.0, read_noise, linear.shape).astype(np.float32)
    out = np.clip(electrons / full_well * gain, 0.0, 1.0) ** (gamma / 2.2)
    return np.clip(np.rint(out * 255.0), 0, 255).astype(np.uint8)

"""
Local features of one image for geometric verification: OpenCV ORB (default) or SIFT.

Images are shrunk so that their longer side is at most ``max_side`` before detection, so a
960x540 query and a 320x180 map frame are matched at comparable scales and the RANSAC
threshold means the same everywhere. Keypoints are kept in pixels of that detection image,
with the scale back to the source image, which is where camera intrinsics apply.
Descriptors are uint8 for both kinds: ORB's are binary (Hamming), SIFT's are integers in
0..255 that OpenCV stores as float32 (lossless as uint8, compared with L2).
"""

from __future__ import annotations

import cv2
import numpy as np

from vdna_pr_ros.errors import ConfigError
from vdna_pr_ros.maps.local_features import empty_features, LocalFeatures

#: Feature kind -> (descriptor bytes, norm used to compare descriptors).
KINDS = {'orb': (32, 'hamming'), 'sift': (128, 'l2')}


def check_kind(kind: str) -> str:
    """Return ``kind`` if it is a known feature kind, else raise ConfigError listing them."""
    if kind not in KINDS:
        raise ConfigError(f'verify.features {kind!r} is not one of {sorted(KINDS)} (or none); '
                          'AKAZE is not in this OpenCV build (opencv-python-headless 5)')
    return kind


class FeatureExtractor:
    """Detect and describe up to ``max_features`` keypoints of an RGB image."""

    def __init__(self, kind: str = 'orb', max_features: int = 1000, max_side: int = 640,
                 min_side: int = 96) -> None:
        """Create the OpenCV detector; images with a side below ``min_side`` get no features."""
        self.kind = check_kind(kind)
        if max_features < 1 or max_side < 1 or min_side < 1:
            raise ConfigError(f'local features: max_features {max_features}, max_side '
                              f'{max_side} and min_side {min_side} must all be >= 1')
        self.max_features, self.max_side, self.min_side = max_features, max_side, min_side
        self.bytes, self.norm = KINDS[kind]
        self._detector = (cv2.ORB_create(nfeatures=max_features) if kind == 'orb'
                          else cv2.SIFT_create(nfeatures=max_features))

    @classmethod
    def from_config(cls, cfg) -> 'FeatureExtractor':
        """Build from a :class:`~vdna_pr_ros.config.VerifyConfig`."""
        return cls(cfg.features, cfg.max_features, cfg.max_side, cfg.min_side)

    def describe(self) -> dict:
        """Return what a map file records to check that its features are comparable."""
        return {'kind': self.kind, 'max_features': self.max_features,
                'max_side': self.max_side, 'min_side': self.min_side,
                'descriptor_bytes': self.bytes, 'norm': self.norm}

    def verifiable(self, width: int, height: int) -> bool:
        """Whether an image of this size is large enough for local features."""
        return min(width, height) >= self.min_side

    def extract(self, rgb: np.ndarray) -> LocalFeatures:
        """Return the features of an HxWx3 uint8 RGB (or HxW grey) image (none if too small)."""
        height, width = rgb.shape[:2]
        if not self.verifiable(width, height):
            return empty_features(self.bytes, 1.0, (width, height))
        gray = rgb if rgb.ndim == 2 else cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        scale = min(1.0, self.max_side / max(width, height))
        if scale < 1.0:
            size = (max(1, round(width * scale)), max(1, round(height * scale)))
            gray = cv2.resize(gray, size, interpolation=cv2.INTER_AREA)
        keypoints, desc = self._detector.detectAndCompute(gray, None)
        if desc is None or not keypoints:
            return empty_features(self.bytes, scale, (width, height))
        points = cv2.KeyPoint_convert(keypoints).astype(np.float32).reshape(-1, 2)
        if desc.dtype != np.uint8:  # SIFT: integer values in float32
            desc = np.clip(np.rint(desc), 0, 255).astype(np.uint8)
        return LocalFeatures(points, np.ascontiguousarray(desc), scale, (width, height))

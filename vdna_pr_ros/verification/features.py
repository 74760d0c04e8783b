"""
Local features of one image for geometric verification: OpenCV ORB (default) or SIFT.

Images are shrunk so that their longer side is at most ``max_side`` before detection, so a
960x540 query and a 320x180 map frame are matched at comparable scales and the RANSAC
threshold means the same everywhere. Keypoints are kept in pixels of that detection image,
with the scale back to the source image, which is where camera intrinsics apply.
Descriptors are uint8 for both kinds: ORB's are binary (Hamming), SIFT's are integers in
0..255 that OpenCV stores as float32 (lossless as uint8, compared with L2).

Image-side help for hard frames, recorded in the maps it makes (maps made before an option
describe their features unchanged): a low FAST threshold (``fast_threshold`` 7, ORB-SLAM's
fallback for low-contrast cells: night and flat light leave corners below the default 20),
upsampling of frames whose shorter side is below ``upsample_to`` (ORB's 31-pixel border and
pyramid leave a 160x120 frame few keypoints); opt-in, CLAHE contrast normalisation of the
grey image before detection, and RootSIFT (Arandjelovic and Zisserman 2012: L1-normalise,
square root; L2 on RootSIFT is the Hellinger kernel on SIFT), stored as uint8 scaled to
0..255.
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


#: Extractor settings a map's stored features fix, with the value a map that does not record
#: one was made with (the image-side options came later and are recorded only when on).
EXTRACTOR_KEYS = {'features': None, 'max_features': None, 'max_side': None, 'min_side': None,
                  'clahe': False, 'clahe_clip': 2.0, 'clahe_tiles': 8, 'upsample_to': 0,
                  'rootsift': False, 'fast_threshold': 20, 'dense_layer': '',
                  'dense_dims': 0}


def extractor_settings(info: dict) -> dict:
    """Return the VerifyConfig extractor fields a map's local-feature record describes."""
    named = {**info, 'features': info['kind']}
    return {k: named.get(k, default) for k, default in EXTRACTOR_KEYS.items()}


class FeatureExtractor:
    """Detect and describe up to ``max_features`` keypoints of an RGB image."""

    def __init__(self, kind: str = 'orb', max_features: int = 1000, max_side: int = 640,
                 min_side: int = 96, clahe: bool = False, clahe_clip: float = 2.0,
                 clahe_tiles: int = 8, upsample_to: int = 0, rootsift: bool = False,
                 dense: dict | None = None, fast_threshold: int = 20) -> None:
        """
        Create the OpenCV detector; images with a side below ``min_side`` get no features.

        ``min_side`` is checked on the frame before any upsampling (``upsample_to``).
        ``dense``: the dense stage's settings (``DenseDescriber.describe``) when frames too
        small for local features carry a dense grid too; recorded with the map's features.
        """
        self.kind = check_kind(kind)
        if max_features < 1 or max_side < 1 or min_side < 1:
            raise ConfigError(f'local features: max_features {max_features}, max_side '
                              f'{max_side} and min_side {min_side} must all be >= 1')
        if clahe and (clahe_clip <= 0 or clahe_tiles < 1):
            raise ConfigError(f'verify.clahe_clip {clahe_clip} must be > 0 and '
                              f'verify.clahe_tiles {clahe_tiles} >= 1')
        if upsample_to < 0 or upsample_to > max_side:
            raise ConfigError(f'verify.upsample_to {upsample_to} must be in 0..max_side '
                              f'({max_side})')
        if not 1 <= fast_threshold <= 255:
            raise ConfigError(f'verify.fast_threshold {fast_threshold} must be in 1..255')
        if rootsift and kind != 'sift':
            raise ConfigError(f'verify.rootsift needs features: sift (not {kind!r})')
        self.max_features, self.max_side, self.min_side = max_features, max_side, min_side
        self.clahe, self.upsample_to, self.rootsift = bool(clahe), int(upsample_to), rootsift
        self.clahe_clip, self.clahe_tiles = float(clahe_clip), int(clahe_tiles)
        self._clahe = (cv2.createCLAHE(clipLimit=clahe_clip, tileGridSize=(clahe_tiles,) * 2)
                       if clahe else None)
        self.dense = dict(dense) if dense else None
        self.bytes, self.norm = KINDS[kind]
        self.fast_threshold = int(fast_threshold) if kind == 'orb' else 20
        self._detector = (cv2.ORB_create(nfeatures=max_features,
                                         fastThreshold=self.fast_threshold)
                          if kind == 'orb' else cv2.SIFT_create(nfeatures=max_features))

    @classmethod
    def from_config(cls, cfg) -> 'FeatureExtractor':
        """Build from a :class:`~vdna_pr_ros.config.VerifyConfig`."""
        dense = None
        if cfg.dense_layer:  # resolved for a backbone (or fixed by a map's features)
            dense = {'dense_layer': cfg.dense_layer, 'dense_dims': cfg.dense_dims}
        return cls(cfg.features, cfg.max_features, cfg.max_side, cfg.min_side, cfg.clahe,
                   cfg.clahe_clip, cfg.clahe_tiles, cfg.upsample_to, cfg.rootsift, dense,
                   cfg.fast_threshold)

    def describe(self) -> dict:
        """Return what a map file records to check that its features are comparable."""
        info = {'kind': self.kind, 'max_features': self.max_features,
                'max_side': self.max_side, 'min_side': self.min_side,
                'descriptor_bytes': self.bytes, 'norm': self.norm}
        # Only when on: maps written before these options describe their features unchanged.
        if self.clahe:
            info.update(clahe=True, clahe_clip=self.clahe_clip, clahe_tiles=self.clahe_tiles)
        if self.upsample_to:
            info['upsample_to'] = self.upsample_to
        if self.rootsift:
            info['rootsift'] = True
        if self.fast_threshold != EXTRACTOR_KEYS['fast_threshold']:
            info['fast_threshold'] = self.fast_threshold
        if self.dense:
            info.update(self.dense)
        return info

    def upsample_scale(self, width: int, height: int) -> float:
        """Return the factor (>= 1) a frame of this size is upsampled by before detection."""
        short = min(width, height)
        if not self.upsample_to or short >= self.upsample_to or short < 1:
            return 1.0
        # never past max_side on the longer side, where detection images are capped anyway
        return max(1.0, min(self.upsample_to / short, self.max_side / max(width, height)))

    def verifiable(self, width: int, height: int) -> bool:
        """
        Whether an image of this size is large enough for local features.

        Judged on the frame as it comes: upsampling lets the detector find the corners a
        small frame has, it cannot add structure a 64x32 frame never held.
        """
        return min(width, height) >= self.min_side

    def extract(self, rgb: np.ndarray) -> LocalFeatures:
        """Return the features of an HxWx3 uint8 RGB (or HxW grey) image (none if too small)."""
        height, width = rgb.shape[:2]
        if not self.verifiable(width, height):
            return empty_features(self.bytes, 1.0, (width, height))
        gray = rgb if rgb.ndim == 2 else cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        scale = min(1.0, self.max_side / max(width, height))
        up = self.upsample_scale(width, height)
        if up > 1.0:
            scale = up
            size = (max(1, round(width * scale)), max(1, round(height * scale)))
            gray = cv2.resize(gray, size, interpolation=cv2.INTER_CUBIC)
        elif scale < 1.0:
            size = (max(1, round(width * scale)), max(1, round(height * scale)))
            gray = cv2.resize(gray, size, interpolation=cv2.INTER_AREA)
        if self._clahe is not None:
            gray = self._clahe.apply(np.ascontiguousarray(gray))
        keypoints, desc = self._detector.detectAndCompute(gray, None)
        if desc is None or not keypoints:
            return empty_features(self.bytes, scale, (width, height))
        points = cv2.KeyPoint_convert(keypoints).astype(np.float32).reshape(-1, 2)
        if self.rootsift:
            desc = root_sift(desc)
        elif desc.dtype != np.uint8:  # SIFT: integer values in float32
            desc = np.clip(np.rint(desc), 0, 255).astype(np.uint8)
        return LocalFeatures(points, np.ascontiguousarray(desc), scale, (width, height))


def root_sift(desc: np.ndarray) -> np.ndarray:
    """
    Return the RootSIFT form of (n, 128) SIFT descriptors, as uint8.

    L1-normalise and take the square root (unit L2 rows), then scale to 0..255: a unit row's
    entries are at most 1, so 255 keeps the quantisation error near SIFT's own.
    """
    d = np.asarray(desc, np.float32)
    d = np.sqrt(d / np.maximum(d.sum(axis=1, keepdims=True), 1e-12))
    return np.clip(np.rint(d * 255.0), 0, 255).astype(np.uint8)

"""
Two-view geometry of one query/candidate pair: RANSAC on the matches, relative pose.

Without intrinsics the model is the fundamental matrix (``cv2.findFundamentalMat`` with
USAC MAGSAC++), which needs no calibration and allows different cameras. With intrinsics of
both images the model is the essential matrix on normalised coordinates (five-point RANSAC,
which unlike the eight-point fundamental matrix is not degenerate on planar scenes), and
``cv2.recoverPose`` gives the rotation and the translation direction; the scale of the
translation cannot be known from two views.

Pose convention: a point with coordinates ``X_q`` in the query camera frame has coordinates
``X_m = R X_q + t`` in the map entry's camera frame (OpenCV camera axes: x right, y down,
z forward); ``t`` has unit length.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import cv2
import numpy as np

from vdna_pr_ros.maps.local_features import LocalFeatures
from vdna_pr_ros.verification.matching import match

#: Verification outcomes of one candidate.
VERIFIED, REJECTED = 'verified', 'rejected'
NOT_AVAILABLE, NOT_VERIFIABLE, SKIPPED, OFF = 'not_available', 'not_verifiable', 'skipped', 'off'
STATUSES = (VERIFIED, REJECTED, NOT_AVAILABLE, NOT_VERIFIABLE, SKIPPED, OFF)
#: Fewest matches a model is fitted to (the eight-point fundamental matrix).
MIN_MATCHES = 8


class Intrinsics(NamedTuple):
    """Pinhole intrinsics in pixels of an image of ``width`` x ``height`` (0: any size)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int = 0
    height: int = 0

    def scaled_to(self, width: int, height: int) -> 'Intrinsics':
        """Return the same camera at another resolution (a resized image of the same view)."""
        if not self.width or not self.height or (width, height) == (self.width, self.height):
            return self
        sx, sy = width / self.width, height / self.height
        return Intrinsics(self.fx * sx, self.fy * sy, self.cx * sx, self.cy * sy, width, height)

    def normalise(self, points: np.ndarray) -> np.ndarray:
        """Pixel coordinates (n, 2) to normalised image coordinates."""
        return (points - (self.cx, self.cy)) / (self.fx, self.fy)


@dataclass
class PairResult:
    """Outcome of verifying one candidate."""

    status: str
    matches: int = 0
    inliers: int = 0
    #: (qx, qy, qz, qw) of R, or None (no intrinsics, or not verified).
    rotation: tuple[float, float, float, float] | None = None
    #: Unit translation (x, y, z), or None.
    translation: tuple[float, float, float] | None = None
    model: str = ''
    time_ms: float = 0.0
    #: Which claimed pair this is: the query frame ``frame_offset`` frames before the query's
    #: newest (see verification.window for the map frame it is paired with).
    frame_offset: int = 0
    #: The map entry whose newest frame is that map frame (None: not in the map).
    map_entry: int | None = None
    #: The key of that query frame (the node: its header stamp in ns; None: unknown).
    query_key: int | None = None
    #: The cascade's verifier that gave this outcome: the local features' kind (orb, sift)
    #: or dense ('' when none ran).
    verifier: str = ''

    @property
    def verified(self) -> bool:
        """Whether the candidate passed."""
        return self.status == VERIFIED

    @property
    def inlier_ratio(self) -> float:
        """Inliers over tentative matches (0 without matches)."""
        return self.inliers / self.matches if self.matches else 0.0

    def to_dict(self) -> dict:
        """Return the JSON form (the candidates schema's ``verification`` object)."""
        pose = None
        if self.rotation is not None and self.translation is not None:
            pose = {'rotation': dict(zip('xyzw', self.rotation)),
                    'translation_direction': dict(zip('xyz', self.translation)),
                    'scale': 'unknown'}
        return {'status': self.status, 'verified': self.verified, 'matches': self.matches,
                'inliers': self.inliers, 'inlier_ratio': round(self.inlier_ratio, 4),
                'model': self.model or None, 'relative_pose': pose,
                'frame_offset': int(self.frame_offset),
                'map_entry': None if self.map_entry is None else int(self.map_entry),
                'query_stamp_ns': None if self.query_key is None else int(self.query_key),
                'verifier': self.verifier}


@dataclass(frozen=True)
class GeometryParams:
    """Matching and RANSAC settings (the ``verify`` config section)."""

    norm: str = 'hamming'
    ratio: float = 0.8
    mutual: bool = True
    ransac_px: float = 2.0
    ransac_iters: int = 2000
    min_inliers: int = 20
    confidence: float = 0.999

    @classmethod
    def from_config(cls, cfg, norm: str) -> 'GeometryParams':
        """Build from a :class:`~vdna_pr_ros.config.VerifyConfig` and the features' norm."""
        return cls(norm, cfg.ratio, cfg.mutual, cfg.ransac_px, cfg.ransac_iters,
                   cfg.min_inliers)


def rotation_to_quaternion(rot: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation matrix (through the Rodrigues vector: robust near 180 deg)."""
    vec = cv2.Rodrigues(np.asarray(rot, np.float64))[0].reshape(3)
    angle = float(np.linalg.norm(vec))
    axis = vec / angle if angle > 1e-12 else np.zeros(3)
    xyz = axis * np.sin(angle / 2)
    return (float(xyz[0]), float(xyz[1]), float(xyz[2]), float(np.cos(angle / 2)))


def verify_pair(query: LocalFeatures, cand: LocalFeatures, params: GeometryParams,
                k_query: Intrinsics | None = None, k_cand: Intrinsics | None = None,
                ) -> PairResult:
    """Match, fit the two-view model with RANSAC, count inliers; pose when intrinsics known."""
    if len(query) < MIN_MATCHES or len(cand) < MIN_MATCHES:
        return PairResult(NOT_VERIFIABLE)
    qi, ci = match(query.descriptors, cand.descriptors, params.norm, params.ratio,
                   params.mutual)
    if len(qi) < max(MIN_MATCHES, params.min_inliers):
        return PairResult(REJECTED, matches=len(qi))
    if k_query is not None and k_cand is not None:
        return _essential(query, cand, qi, ci, params, k_query, k_cand)
    _, mask = cv2.findFundamentalMat(query.keypoints[qi], cand.keypoints[ci], cv2.USAC_MAGSAC,
                                     params.ransac_px, params.confidence, params.ransac_iters)
    inliers = int(mask.sum()) if mask is not None else 0
    return PairResult(VERIFIED if inliers >= params.min_inliers else REJECTED, len(qi),
                      inliers, model='fundamental')


def _essential(query: LocalFeatures, cand: LocalFeatures, qi: np.ndarray, ci: np.ndarray,
               params: GeometryParams, k_query: Intrinsics, k_cand: Intrinsics) -> PairResult:
    k_q = k_query.scaled_to(*query.size)
    k_c = k_cand.scaled_to(*cand.size)
    pq = k_q.normalise(query.source_points(qi))
    pc = k_c.normalise(cand.source_points(ci))
    # The threshold is given in detection pixels: in normalised units divide by the focal
    # length of the detection image.
    focal = np.mean([k_q.fx * query.scale, k_q.fy * query.scale,
                     k_c.fx * cand.scale, k_c.fy * cand.scale])
    essential, mask = cv2.findEssentialMat(pq, pc, np.eye(3), cv2.RANSAC, params.confidence,
                                           params.ransac_px / focal, params.ransac_iters)
    if essential is None or mask is None or essential.shape != (3, 3):
        # several solutions come stacked (3k, 3): keep the first; none: not verified
        if essential is None or mask is None:
            return PairResult(REJECTED, len(qi), 0, model='essential')
        essential = essential[:3]
    inliers = int(mask.sum())
    if inliers < params.min_inliers:
        return PairResult(REJECTED, len(qi), inliers, model='essential')
    _, rot, trans, _ = cv2.recoverPose(essential, pq, pc, np.eye(3), mask=mask.copy())
    t = trans.reshape(3) / max(float(np.linalg.norm(trans)), 1e-12)
    return PairResult(VERIFIED, len(qi), inliers, rotation_to_quaternion(rot),
                      (float(t[0]), float(t[1]), float(t[2])), 'essential')

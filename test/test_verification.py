"""Geometric verification: known two-view geometry, unrelated images, budget, re-ranking."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vdna_pr_ros.config import VerifyConfig
from vdna_pr_ros.errors import ConfigError
from vdna_pr_ros.verification import (
    FeatureExtractor, Intrinsics, NOT_AVAILABLE, NOT_VERIFIABLE, OFF, rerank, SKIPPED,
    VERIFIED, Verifier)
from vdna_pr_ros.verification.matching import match

K = Intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480)


def texture(seed: int, size: tuple[int, int] = (480, 640)) -> np.ndarray:
    """Draw a synthetic scene rich in corners: random rectangles and circles on smooth noise."""
    rng = np.random.default_rng(seed)
    coarse = rng.integers(0, 256, (size[0] // 16, size[1] // 16, 3), dtype=np.uint8)
    img = cv2.resize(coarse, size[::-1], interpolation=cv2.INTER_CUBIC)
    for _ in range(150):
        x, y = int(rng.integers(0, size[1])), int(rng.integers(0, size[0]))
        colour = [int(c) for c in rng.integers(0, 256, 3)]
        if rng.random() < 0.5:
            w, h = (int(v) for v in rng.integers(8, 60, 2))
            cv2.rectangle(img, (x, y), (x + w, y + h), colour, -1)
        else:
            cv2.circle(img, (x, y), int(rng.integers(4, 30)), colour, -1)
    return img


def rotation(yaw_deg: float, pitch_deg: float = 0.0) -> np.ndarray:
    """Rotation about the camera's y axis (yaw) then x axis (pitch)."""
    rot_y = cv2.Rodrigues(np.array([0.0, np.radians(yaw_deg), 0.0]))[0]
    rot_x = cv2.Rodrigues(np.array([np.radians(pitch_deg), 0.0, 0.0]))[0]
    return rot_x @ rot_y


def plane_view(img: np.ndarray, rot: np.ndarray, trans: np.ndarray, depth: float = 3.0,
               far: float | None = None) -> np.ndarray:
    """
    Render what camera 2 = (R, t) sees of the scene camera 1 sees in ``img``.

    The scene is the plane z = depth, or with ``far`` two depths (left half at ``depth``,
    right half at ``far``: not planar, so the essential matrix is unique).
    """
    kmat = np.array([[K.fx, 0, K.cx], [0, K.fy, K.cy], [0, 0, 1]])
    size = (img.shape[1], img.shape[0])

    def warp(src: np.ndarray, z: float) -> np.ndarray:
        homography = kmat @ (rot + np.outer(trans, [0, 0, 1]) / z) @ np.linalg.inv(kmat)
        return cv2.warpPerspective(src, homography, size)
    if far is None:
        return warp(img, depth)
    near_half = img.copy()
    near_half[:, size[0] // 2:] = 0
    mask = np.zeros(img.shape[:2], np.uint8)
    mask[:, :size[0] // 2] = 255
    out = warp(img, far)
    near_mask = warp(mask, depth) > 127
    out[near_mask] = warp(near_half, depth)[near_mask]
    return out


def angle_deg(rot_a: np.ndarray, rot_b: np.ndarray) -> float:
    """Angle of the rotation between two rotation matrices."""
    return float(np.degrees(np.linalg.norm(cv2.Rodrigues(rot_a @ rot_b.T)[0])))


def quat_to_matrix(q: dict) -> np.ndarray:
    """Rotation matrix of a {x, y, z, w} quaternion."""
    x, y, z, w = q['x'], q['y'], q['z'], q['w']
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


@pytest.mark.parametrize('kind', ['orb', 'sift'])
def test_known_rotation_is_recovered_within_two_degrees(kind):
    verifier = Verifier(VerifyConfig(features=kind, fx=K.fx, fy=K.fy, cx=K.cx, cy=K.cy))
    scene = texture(1)
    rot, trans = rotation(8.0, 3.0), np.array([0.4, 0.05, 0.1])
    other = plane_view(scene, rot, trans, depth=2.0, far=6.0)
    query = verifier.extractor.extract(scene)
    cand = verifier.extractor.extract(other)
    (result,) = verifier.verify_newest(query, [0], lambda i: cand, budget_ms=0)
    assert result.status == VERIFIED, result
    assert result.model == 'essential'
    pose = result.to_dict()['relative_pose']
    assert pose['scale'] == 'unknown'
    assert angle_deg(quat_to_matrix(pose['rotation']), rot) < 2.0
    t = np.array([pose['translation_direction'][a] for a in 'xyz'])
    assert np.degrees(np.arccos(np.clip(t @ trans / np.linalg.norm(trans), -1, 1))) < 10.0


def test_known_homography_is_verified_without_intrinsics_and_across_resolutions():
    verifier = Verifier(VerifyConfig())
    scene = texture(2)
    other = plane_view(scene, rotation(-6.0), np.array([-0.3, 0.0, 0.0]))
    small = cv2.resize(other, (320, 240), interpolation=cv2.INTER_AREA)
    query = verifier.extractor.extract(scene)
    (result,) = verifier.verify_newest(query, [0], lambda i: verifier.extractor.extract(small),
                                       budget_ms=0)
    assert result.status == VERIFIED and result.model == 'fundamental'
    assert result.inliers >= 20 and result.inlier_ratio > 0.5
    assert result.rotation is None  # no intrinsics: no pose


def test_unrelated_images_are_not_verified():
    verifier = Verifier(VerifyConfig())
    query = verifier.extractor.extract(texture(3))
    others = [verifier.extractor.extract(texture(seed)) for seed in (4, 5, 6)]
    results = verifier.verify_newest(query, [0, 1, 2], lambda i: others[i], budget_ms=0)
    assert [r.verified for r in results] == [False] * 3
    assert max(r.inliers for r in results) < VerifyConfig().min_inliers


def test_small_images_are_not_verifiable_and_missing_features_not_available():
    verifier = Verifier(VerifyConfig())
    tiny = verifier.extractor.extract(texture(7, (32, 64)))
    assert len(tiny) == 0 and tiny.size == (64, 32)
    good = verifier.extractor.extract(texture(7))
    results = verifier.verify_newest(tiny, [0, 1], lambda i: good if i == 0 else None, budget_ms=0)
    assert [r.status for r in results] == [NOT_VERIFIABLE, NOT_AVAILABLE]
    (result,) = verifier.verify_newest(good, [0], lambda i: tiny, budget_ms=0)
    assert result.status == NOT_VERIFIABLE


def test_top_k_and_budget_limit_the_work():
    verifier = Verifier(VerifyConfig(top_k=2, stop_at_verified=False))
    feats = verifier.extractor.extract(texture(8))
    results = verifier.verify_newest(feats, [0, 1, 2], lambda i: feats, budget_ms=0)
    assert [r.status for r in results] == [VERIFIED, VERIFIED, OFF]
    results = verifier.verify_newest(feats, [0, 1], lambda i: feats, budget_ms=1e-6)
    assert results[1].status == SKIPPED


def test_rerank_puts_verified_first_in_descriptor_order():
    verifier = Verifier(VerifyConfig(stop_at_verified=False))
    scene = texture(9)
    query = verifier.extractor.extract(scene)
    near = verifier.extractor.extract(plane_view(scene, rotation(2.0), np.zeros(3) + 0.05))
    far = verifier.extractor.extract(plane_view(scene, rotation(12.0), np.array([0.6, 0, 0])))
    feats = [verifier.extractor.extract(texture(10)), far, near]
    results = verifier.verify_newest(query, [0, 1, 2], lambda i: feats[i], budget_ms=0)
    assert [r.verified for r in results] == [False, True, True]
    assert results[2].inliers > results[1].inliers
    assert rerank([0.1, 0.2, 0.3], results) == [1, 2, 0]


@pytest.mark.parametrize('n_bytes', [32, 16, 61])
def test_hamming_matching_agrees_with_brute_force(n_bytes):
    # 32 bytes (ORB) take the kernel's unrolled path, others the generic one (61: padded);
    # exact duplicates make ties, whose second best is the best again (the ratio test fails)
    rng = np.random.default_rng(0)
    a = rng.integers(0, 256, (60, n_bytes), dtype=np.uint8)
    b = np.concatenate([a[:30] ^ (rng.random((30, n_bytes)) < 0.02).astype(np.uint8),
                        rng.integers(0, 256, (50, n_bytes), dtype=np.uint8), a[40:45]])
    dist = np.unpackbits(a[:, None, :] ^ b[None, :, :], axis=-1).sum(-1)
    for ratio in (0.8, 1.01):
        qi, ci = match(a, b, 'hamming', ratio=ratio, mutual=True)
        two = np.sort(dist, axis=1)[:, :2]
        expected = np.flatnonzero((two[:, 0] < ratio * two[:, 1])
                                  & (dist.argmin(0)[dist.argmin(1)] == np.arange(60)))
        assert np.array_equal(qi, expected)
        assert np.array_equal(ci, dist.argmin(1)[expected])
    assert set(range(30)) <= set(match(a, b, 'hamming', 0.8, True)[0].tolist())


def test_unknown_feature_kind_is_a_clear_error():
    with pytest.raises(ConfigError, match='akaze.*not one of'):
        FeatureExtractor('akaze')

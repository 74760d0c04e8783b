"""
Geometric verification of place-recognition candidates with local features (no ROS).

:mod:`.features` extracts ORB/SIFT keypoints, :mod:`.matching` matches descriptors (ratio
test, cross-check), :mod:`.geometry` fits the fundamental or essential matrix with RANSAC and
recovers the relative pose (every map entry's features live in the map file:
:mod:`vdna_pr_ros.maps.local_features`),
:mod:`.window` pairs the frames a candidate claims (its window and its sequence's path),
:mod:`.verifier` verifies the top candidates of a query within a time budget;
:mod:`.dense` verifies a pair on the backbone's own activation maps instead (night, tiny frames).
"""

from vdna_pr_ros.maps.local_features import LocalFeatures
from vdna_pr_ros.verification.dense import (
    calibrate_min_inliers, dense_evidence, dense_features, dense_features_batch, DenseEvidence,
    DenseFeatures, DenseParams, verify_dense)
from vdna_pr_ros.verification.features import (
    EXTRACTOR_KEYS, extractor_settings, FeatureExtractor, KINDS)
from vdna_pr_ros.verification.geometry import (
    GeometryParams, Intrinsics, NOT_AVAILABLE, NOT_VERIFIABLE, OFF, PairResult, REJECTED,
    SKIPPED, STATUSES, VERIFIED, verify_pair)
from vdna_pr_ros.verification.verifier import (
    ClaimOrder, intrinsics_from_config, Neighbours, PairMemo, rerank, status_counts, Verifier)
from vdna_pr_ros.verification.window import (
    claim_order, claimed_frames, FeatureCache, map_claim_frames, MapFrames, MapPairs, path_frames,
    query_claim_frames, QueryFrames)

__all__ = [
    'calibrate_min_inliers', 'claim_order', 'claimed_frames', 'ClaimOrder', 'dense_evidence',
    'dense_features', 'dense_features_batch', 'DenseEvidence', 'DenseFeatures', 'DenseParams',
    'EXTRACTOR_KEYS', 'extractor_settings', 'FeatureCache',
    'FeatureExtractor', 'GeometryParams', 'Intrinsics', 'intrinsics_from_config', 'KINDS',
    'LocalFeatures', 'map_claim_frames', 'MapFrames', 'MapPairs', 'Neighbours',
    'NOT_AVAILABLE', 'NOT_VERIFIABLE', 'OFF', 'PairMemo', 'PairResult', 'path_frames',
    'query_claim_frames', 'QueryFrames', 'REJECTED', 'rerank', 'SKIPPED', 'status_counts',
    'STATUSES', 'VERIFIED', 'Verifier', 'verify_dense', 'verify_pair',
]

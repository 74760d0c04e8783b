"""
Geometric verification of place-recognition candidates with local features (no ROS).

:mod:`.features` extracts ORB/SIFT keypoints, :mod:`.matching` matches descriptors (ratio
test, cross-check), :mod:`.geometry` fits the fundamental or essential matrix with RANSAC and
recovers the relative pose, :mod:`.store` keeps every map entry's features in the map file,
:mod:`.window` pairs a query window's frames with a map entry's window frames,
:mod:`.verifier` verifies the top candidates of a query within a time budget.
"""

from vdna_pr_ros.verification.features import (
    FeatureExtractor, KINDS, LocalFeatures)
from vdna_pr_ros.verification.geometry import (
    GeometryParams, Intrinsics, NOT_AVAILABLE, NOT_VERIFIABLE, OFF, PairResult, REJECTED,
    SKIPPED, STATUSES, VERIFIED, verify_pair)
from vdna_pr_ros.verification.store import LocalFeatureStore
from vdna_pr_ros.verification.verifier import (
    intrinsics_from_config, rerank, status_counts, Verifier)
from vdna_pr_ros.verification.window import FeatureCache, MapFrames, MapPairs, QueryFrames

__all__ = [
    'FeatureCache', 'FeatureExtractor', 'GeometryParams', 'Intrinsics', 'intrinsics_from_config',
    'KINDS', 'LocalFeatures', 'LocalFeatureStore', 'MapFrames', 'MapPairs', 'NOT_AVAILABLE',
    'NOT_VERIFIABLE', 'OFF',
    'PairResult', 'QueryFrames', 'REJECTED', 'rerank', 'SKIPPED', 'status_counts', 'STATUSES',
    'verify_pair', 'VERIFIED', 'Verifier',
]

# The geometric verification settings in force for one window.

# Verification on.
bool enabled
# Local features (e.g. "orb"; "none" when off).
string features
# RANSAC inliers a candidate needs to count as verified.
uint32 min_inliers
# Candidates were re-ranked (verified first, by inliers); otherwise they are by sequence score.
bool reranked
# The first candidate is verified (what a back-end should require before adding a constraint).
bool verified
# Camera intrinsics are known (relative poses are then filled).
bool intrinsics

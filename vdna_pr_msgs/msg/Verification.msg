# Geometric verification of one candidate: the frame pair it was tried on and the outcome.

string STATUS_VERIFIED=verified
string STATUS_REJECTED=rejected
string STATUS_NOT_AVAILABLE=not_available
string STATUS_NOT_VERIFIABLE=not_verifiable
string STATUS_SKIPPED=skipped
string STATUS_OFF=off
string MODEL_FUNDAMENTAL=fundamental
string MODEL_ESSENTIAL=essential
string MODEL_HOMOGRAPHY=homography
int64 NO_ENTRY=-1

# One of the STATUS_* values: verified (at least min_inliers RANSAC inliers), rejected,
# not_available (the entry has no local features), not_verifiable (image too small or
# featureless), skipped (time budget spent or verifier busy), off (disabled, beyond
# verify.top_k, or after a better-ranked candidate verified: verify.stop_at_verified).
string status
# status == verified.
bool verified
# Tentative matches after the ratio test and cross-check.
uint32 matches
# RANSAC inliers of the model and their share of the matches.
uint32 inliers
float64 inlier_ratio
# One of the MODEL_* values (fundamental without intrinsics, essential with them,
# homography for planar scenes); empty when no model was fitted.
string model
# True when verified with intrinsics: then rotation and translation_direction hold the
# relative pose, X_map = R X_query + t in OpenCV camera axes (t is a unit vector: its length,
# the scale, is unknown from two views).
bool has_relative_pose
geometry_msgs/Quaternion rotation
geometry_msgs/Vector3 translation_direction
# The frame pair: the query frame frame_offset frames before the window's newest ...
uint32 frame_offset
# ... (its header stamp; zero with has_query_stamp false when unknown) ...
bool has_query_stamp
builtin_interfaces/Time query_stamp
# ... against the map frame that is map entry map_entry's newest frame (NO_ENTRY: not a map
# entry's frame).
int64 map_entry
# The cascade's verifier that gave this outcome: orb or sift (local features), dense (the
# backbone's activation grids, for frames too small for local features), or empty.
string verifier

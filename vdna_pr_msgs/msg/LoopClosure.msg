# A decided loop closure (~/loop_closures): the constraint between two frames that a SLAM
# back-end adds, published only for windows whose decision is a loop closure.

# Covariance of relative_pose when has_relative_pose: two views fix the rotation and the
# direction of the translation, never its length. The diagonal is stated constants (not
# estimated from the geometry): ROTATION_VARIANCE rad^2 on roll, pitch and yaw and
# TRANSLATION_VARIANCE m^2 on x, y and z (the unit direction is a placeholder for an unknown
# scale: weight it down, or rescale it from odometry, before using the translation).
float64 ROTATION_VARIANCE=0.0025
float64 TRANSLATION_VARIANCE=1000000.0

# Stamp: the window's newest frame (the PlaceCandidates header it was decided on);
# frame_id: the query camera frame.
std_msgs/Header header
# The map it was matched against (identity, revision) and the frame of map_pose.
string map_id
uint64 map_version
string map_frame_id
# The two frames the constraint joins. With verification, the verifying pair: the query
# frame frame_offset frames before the newest and map entry map_entry; without, the newest
# query frame and the best candidate's entry (frame_offset 0). map_stamp: the stamp of the map
# entry's newest frame (zero when the node could not look it up).
builtin_interfaces/Time query_stamp
int64 map_entry
builtin_interfaces/Time map_stamp
uint32 frame_offset
# The window's best candidate (differs from map_entry when an older pair verified) and its
# origin (PlaceCandidate.ORIGIN_*; for store candidates the entry ids are the store's).
int64 candidate_entry
string origin
# The map entry's pose in map_frame_id, when known.
bool has_map_pose
geometry_msgs/Pose map_pose
# Pose of the query camera in the map entry's camera frame (OpenCV camera axes), when
# verified with intrinsics: orientation R and position t with X_map = R X_query + t; t is a
# unit direction (scale unknown), covariance as documented above (row-major x, y, z, roll,
# pitch, yaw).
bool has_relative_pose
geometry_msgs/PoseWithCovariance relative_pose
# Calibrated probability that the closure is correct, in [0, 1] (NaN: no calibration).
float64 confidence
# The evidence that decided (see PlaceCandidates.decided_by) and the verifier ('' none).
string decided_by
string verifier
# The supporting numbers: the best candidate's sequence score, the verifying pair's inliers.
float64 sequence_score
uint32 inliers

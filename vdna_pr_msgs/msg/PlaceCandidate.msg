# One ranked place candidate of a query window.

string ORIGIN_MAP=map
string ORIGIN_ONLINE=online
string ORIGIN_STORE=store

# 1 for the best.
uint32 rank
# The map entry index (origin store: the store's id).
int64 entry
# Header stamp of the entry's newest frame.
builtin_interfaces/Time stamp
# This window's own L2 distance to the entry in the normalised space; NaN when the entry is
# not among this window's nearest (it ranks by its sequence only).
float64 distance
# Mean relative distance along the best path through the recent windows, in [0, 1] (lower is
# better; 1 for store candidates, which the sequence stage does not cover).
float64 sequence_score
# That path's speed ratio.
float64 speed
# The decision on the window holds for this candidate (only rank 1 can be accepted).
bool accepted
# One of the ORIGIN_* values: map (prebuilt), online (added by this node), store (the shared
# map store, node.map_store).
string origin
# Store candidates: the robot and session that recorded the entry (empty otherwise).
string robot
string session
# The entry's pose in PlaceCandidates.map_frame_id, when known (has_pose).
bool has_pose
geometry_msgs/Pose pose
# Geometric verification of this candidate.
Verification verification

# The ranked place candidates of one full query window (~/candidates, one per window).

# The query image's header: the stamp and camera frame of the window's newest frame.
std_msgs/Header header
# Header stamps of the window's frames, oldest first.
builtin_interfaces/Time[] window_stamps
# The map's identity, its revision (grows by one with every entry added online), its number
# of entries, the entries this query could match (online loop closure leaves out the recent
# past) and the frame its poses are in.
string map_id
uint64 map_version
uint32 map_size
uint32 map_searched
string map_frame_id
# Descriptor method (e.g. "vdna-quantile") and the distance metric ("l2").
string method
string metric
MatchingSummary matching
Acceptance acceptance
# The decision on the best candidate (vdna_pr_ros.matching.decision): accepted by the
# matching evidence; loop_closure: accepted and, with verification on, verified (a
# LoopClosure message is published exactly for these windows); decided_by: the evidence
# that settled it (none, sequence, distance, verification, sequence_fallback); verifier: the
# verifier of the cascade whose outcome counted (empty when none); confidence: calibrated
# probability that the loop closure is correct, in [0, 1] (NaN: the map carries no
# calibration).
bool accepted
bool loop_closure
string decided_by
string verifier
float64 confidence
# Best first, at most node.top_k (store candidates follow the map's). Empty while no entry
# is searchable.
PlaceCandidate[] candidates
VerificationSettings verification
# Processing time per stage in milliseconds, from the image's arrival in the node to the
# publication (latency_stages[i] names latency_ms[i]; "total" is the whole).
string[] latency_stages
float64[] latency_ms

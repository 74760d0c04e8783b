# The acceptance evidence on a window's best candidate and the thresholds in force.

# The best candidate's sequence score (mean relative distance along its path, in [0, 1],
# lower is better).
float64 sequence_score
# Its score over the best score outside its neighbourhood (lower = more distinctive).
float64 ratio
# How many of the last agree_m detections it agrees with.
uint32 consistency
# Thresholds: sequence_score <= accept_score, ratio <= accept_ratio,
# consistency >= agree_k of agree_m, distance <= accept_distance (gate off when <= 0).
float64 accept_score
float64 accept_ratio
uint32 agree_k
uint32 agree_m
float64 accept_distance

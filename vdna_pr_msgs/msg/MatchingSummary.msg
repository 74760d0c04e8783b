# The domain normalisation and the sequence matching in force for one query window.

# Domain normalisation of the descriptors (e.g. "center", "none").
string normalisation
# Windows the sequence scores aggregate at most (vdna.seq_len).
uint32 sequence_length
# Windows they aggregate now (fewer than sequence_length just after a start or a reset).
uint32 depth
# Speed ratios (map frames per query frame) the sequence search allows.
float64 speed_min
float64 speed_max

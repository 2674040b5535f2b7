# Matching statistics of one image against one neighbour of its sliding window.

# Header stamp of the neighbour image.
builtin_interfaces/Time neighbour_stamp
# Predicted ground-footprint overlap of the pair, fraction 0..1 (coverage criterion, delta_3).
float32 footprint_overlap
# False when the pair was not matched (overlap below delta_3).
bool matched

uint32 candidate_line_matches
uint32 candidate_point_matches
uint32 accepted_line_matches
uint32 accepted_point_matches

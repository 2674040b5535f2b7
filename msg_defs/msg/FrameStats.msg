# Per-image counts and timings at every stage of the pipeline.
# header.stamp: the image's header stamp; header.frame_id: the image's frame_id.
std_msgs/Header header

# Block classification (paper 2.1)
uint32 pv_blocks
uint32 background_blocks
# Features
uint32 lines_detected
uint32 points_detected

# Neighbours of the sliding window and matching per neighbour
NeighbourStats[] neighbours
uint32 candidate_matches

# Rejections per criterion, summed over the neighbours (number of matches, except
# rejected_footprint_overlap, which counts neighbour pairs dropped by the coverage criterion)
uint32 rejected_length
uint32 rejected_slope
uint32 rejected_coordinate_difference
uint32 rejected_footprint_overlap
uint32 rejected_reprojection
uint32 rejected_post_adjustment

# Result
uint32 tie_observations
bool strip_end_turn
bool aligned

# Time per stage, milliseconds
float32 time_blocks_ms
float32 time_lines_ms
float32 time_points_ms
float32 time_matching_ms
float32 time_criteria_ms
float32 time_smoother_ms
float32 time_total_ms

# Node only: worker queue length when the image was taken, frames dropped so far
uint32 queue_length
uint32 dropped_frames

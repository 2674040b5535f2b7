# The tie points that one image produced or updated.
# header.frame_id: the local ENU map frame; header.stamp: when the array was produced.
std_msgs/Header header

# Header stamp of the image that produced these tie points.
builtin_interfaces/Time image_stamp

TiePoint[] tie_points

# One observation of a tie point in one image.

# Header stamp of the observing image, exactly as in the image message (exposure time).
builtin_interfaces/Time stamp

# Pixel coordinates in that image, OpenCV convention: pixel centres at integer coordinates,
# u to the right, v down, in the intrinsics of the image's camera_info (distorted image).
float32 u_px
float32 v_px

# For a line endpoint (TiePoint KIND_LINE_START / KIND_LINE_END): the direction of its segment in
# this image, radians from +u toward +v, in [0, pi). An endpoint is located well across its
# segment and poorly along it: weigh its error along and across this direction. NaN for a point.
float32 line_angle_rad

# One observation of a tie point in one image.

# Header stamp of the observing image, exactly as in the image message (exposure time).
builtin_interfaces/Time stamp

# Pixel coordinates in that image, OpenCV convention: pixel centres at integer coordinates,
# u to the right, v down, in the intrinsics of the image's camera_info (distorted image).
float32 u_px
float32 v_px

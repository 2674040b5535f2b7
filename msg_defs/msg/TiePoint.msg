# A tie point: one ground point (a SIFT point or a line endpoint on a panel edge) seen in
# several images, with its adjusted position.

uint8 KIND_POINT=0       # a SIFT point feature (background blocks)
uint8 KIND_LINE_START=1  # the start point of a matched LSD line segment (PV blocks)
uint8 KIND_LINE_END=2    # the end point of a matched LSD line segment (PV blocks)

# Stable track id: the same ground point keeps its id as new images observe it.
uint64 track_id
uint8 kind

# True when the point has been triangulated by the adjustment; position is valid only then.
bool triangulated
# Position in the local ENU map frame (the TiePointArray header's frame_id), metres.
geometry_msgs/Point position
# RMS of the reprojection residuals over the observations, pixels (NaN when not triangulated).
float32 reprojection_rms_px

TiePointObservation[] observations

# Parameters of matcher_node, every one with its default. Regenerate with
#   python -m pv_thermal_matcher.ros.params > config/matcher.yaml
# Use: matcher_node --ros-args --params-file config/matcher.yaml
matcher_node:
  ros__parameters:
    # frontend.mode (str; see PipelineConfig)
    frontend.mode: 'point_line'
    # paper: 100 x 100 px blocks
    frontend.blocks.block_size_px: 100
    # paper: mean B <= 64 -> PV (ironbow-like RGB palettes)
    frontend.blocks.blue_threshold: 64.0
    # frontend.blocks.hot_green_min (float; see PipelineConfig)
    frontend.blocks.hot_green_min: 128.0
    # frontend.blocks.lineless_lines_per_pv_block (float; see PipelineConfig)
    frontend.blocks.lineless_lines_per_pv_block: 3.0
    # frontend.blocks.mono_rule (str; see PipelineConfig)
    frontend.blocks.mono_rule: 'otsu'
    # native units, only for mono_rule='fixed' (e.g. deg C)
    frontend.blocks.mono_threshold: 45.0
    # frontend.blocks.mixed_fraction_min (float; see PipelineConfig)
    frontend.blocks.mixed_fraction_min: 0.08
    # frontend.blocks.pv_point_fraction_max (float; see PipelineConfig)
    frontend.blocks.pv_point_fraction_max: 0.0
    # frontend.blocks.point_panel_clearance_px (int; see PipelineConfig)
    frontend.blocks.point_panel_clearance_px: 10
    # frontend.blocks.normalise_low_percent (float; see PipelineConfig)
    frontend.blocks.normalise_low_percent: 1.0
    # frontend.blocks.normalise_high_percent (float; see PipelineConfig)
    frontend.blocks.normalise_high_percent: 99.0
    # hysteresis thresholds on the 8-bit feature image
    frontend.lines.canny_low: 40.0
    # frontend.lines.canny_high (float; see PipelineConfig)
    frontend.lines.canny_high: 120.0
    # fraction of a segment's samples on (dilated) Canny edges
    frontend.lines.edge_support_min: 0.6
    # frontend.lines.min_length_px (float; see PipelineConfig)
    frontend.lines.min_length_px: 15.0
    # longest kept: bounds LBD time
    frontend.lines.max_lines: 600
    # frontend.lines.endpoint_refine_px (float; see PipelineConfig)
    frontend.lines.endpoint_refine_px: 0.0
    # frontend.points.max_points (int; see PipelineConfig)
    frontend.points.max_points: 1500
    # OpenCV default 0.04; thermal ground texture is faint
    frontend.points.contrast_threshold: 0.02
    # frontend.points.edge_threshold (float; see PipelineConfig)
    frontend.points.edge_threshold: 10.0
    # frontend.points.scale (float; see PipelineConfig)
    frontend.points.scale: 1.0
    # frontend.points.max_size_px (float; see PipelineConfig)
    frontend.points.max_size_px: 0.0
    # frontend.points.min_features_per_megapixel (float; see PipelineConfig)
    frontend.points.min_features_per_megapixel: 0.0
    # frontend.points.contrast_threshold_min (float; see PipelineConfig)
    frontend.points.contrast_threshold_min: 0.005
    # images kept for matching at least; older ones may be forgotten
    frontend.neighbours.window_images: 120
    # earlier strips whose images stay in the window
    frontend.neighbours.window_strips: 1
    # images kept at most (memory bound); 0: window_images
    frontend.neighbours.window_images_max: 0
    # frontend.neighbours.max_neighbours (int; see PipelineConfig)
    frontend.neighbours.max_neighbours: 6
    # reserve this many slots for images of other strips
    frontend.neighbours.min_cross_strip: 2
    # heading change that starts a new strip
    frontend.neighbours.strip_yaw_change_deg: 60.0
    # frontend.neighbours.bias_images (int; see PipelineConfig)
    frontend.neighbours.bias_images: 0
    # frontend.matching.search_radius_min_px (float; see PipelineConfig)
    frontend.matching.search_radius_min_px: 24.0
    # frontend.matching.search_radius_max_px (float; see PipelineConfig)
    frontend.matching.search_radius_max_px: 96.0
    # coarse alignment on a downsampled image
    frontend.matching.align_scale: 0.5
    # frontend.matching.align_rotations_deg (list of float; see PipelineConfig)
    frontend.matching.align_rotations_deg: [0.0]
    # frontend.matching.align_margin_min (float; see PipelineConfig)
    frontend.matching.align_margin_min: 0.01
    # the same for pairs with a strip-end turn image
    frontend.matching.turn_align_margin_min: 0.05
    # frontend.matching.turn_loop_closure (bool; see PipelineConfig)
    frontend.matching.turn_loop_closure: true
    # descriptor search radius after the coarse alignment
    frontend.matching.gate_radius_px: 8.0
    # platform.md: 5 deg gate on predicted orientation
    frontend.matching.line_angle_gate_deg: 5.0
    # ratio test among the candidates inside the gate
    frontend.matching.point_ratio: 0.85
    # of 256 bits
    frontend.matching.line_hamming_max: 90
    # L2 SIFT distance
    frontend.matching.point_distance_max: 350.0
    # along-line gap under which two endpoints are one tie
    frontend.matching.endpoint_tolerance_px: 3.0
    # endpoints this close to the border are cut, not corners
    frontend.matching.border_margin_px: 4.0
    # mean height of the matched features above the ground
    frontend.matching.feature_height_m: 1.0
    # frontend.matching.relative_position_sigma_m (float; see PipelineConfig)
    frontend.matching.relative_position_sigma_m: 0.5
    # frontend.matching.relative_attitude_sigma_deg (float; see PipelineConfig)
    frontend.matching.relative_attitude_sigma_deg: 1.0
    # frontend.matching.refined_point_gate_px (float; see PipelineConfig)
    frontend.matching.refined_point_gate_px: 4.0
    # frontend.matching.min_line_ties_for_points (int; see PipelineConfig)
    frontend.matching.min_line_ties_for_points: 12
    # frontend.matching.pair_conflicts_min (int; see PipelineConfig)
    frontend.matching.pair_conflicts_min: 5
    # frontend.matching.chain_offsets (bool; see PipelineConfig)
    frontend.matching.chain_offsets: true
    # frontend.matching.offset_tolerance_m (float; see PipelineConfig)
    frontend.matching.offset_tolerance_m: 0.4
    # frontend.matching.family_merge_votes (int; see PipelineConfig)
    frontend.matching.family_merge_votes: 1
    # frontend.matching.offset_predictions (bool; see PipelineConfig)
    frontend.matching.offset_predictions: true
    # frontend.matching.offset_at_ties (bool; see PipelineConfig)
    frontend.matching.offset_at_ties: true
    # frontend.matching.plane_sweep_heights_m (list of float; see PipelineConfig)
    frontend.matching.plane_sweep_heights_m: []
    # frontend.matching.surface_from_neighbours (bool; see PipelineConfig)
    frontend.matching.surface_from_neighbours: true
    # frontend.matching.surface_raised_min_m (float; see PipelineConfig)
    frontend.matching.surface_raised_min_m: 3.0
    # frontend.matching.plane_sweep_pairs (int; see PipelineConfig)
    frontend.matching.plane_sweep_pairs: 6
    # frontend.matching.plane_sweep_margin (float; see PipelineConfig)
    frontend.matching.plane_sweep_margin: 0.02
    # coarse search radius of the sweep (cost ~ radius^2)
    frontend.matching.plane_sweep_radius_px: 32.0
    # paper's delta_1: longer/shorter - 1 above this -> rejected
    frontend.criteria.length_ratio_max: 0.1
    # paper's delta_2: ||k1| - |k2|| above this -> rejected
    frontend.criteria.slope_difference_max: 0.2
    # paper's delta_3 (50 %): pairs below are not matched
    frontend.criteria.footprint_overlap_min: 0.5
    # paper's delta_4: forward-intersection reprojection
    frontend.criteria.reprojection_error_max_px: 3.0
    # frontend.criteria.point_reprojection_error_max_px (float; see PipelineConfig)
    frontend.criteria.point_reprojection_error_max_px: 1.5
    # paper 2.2.3: residual > 3 x RMSE -> rejected
    frontend.criteria.post_adjustment_rmse_factor: 3.0
    # frontend.criteria.use_length (bool; see PipelineConfig)
    frontend.criteria.use_length: true
    # frontend.criteria.use_slope (bool; see PipelineConfig)
    frontend.criteria.use_slope: true
    # frontend.criteria.use_coordinate_difference (bool; see PipelineConfig)
    frontend.criteria.use_coordinate_difference: true
    # frontend.criteria.use_reprojection (bool; see PipelineConfig)
    frontend.criteria.use_reprojection: true
    # frontend.criteria.refine_pose (bool; see PipelineConfig)
    frontend.criteria.refine_pose: true
    # frontend.criteria.coordinate_difference_sigmas (float; see PipelineConfig)
    frontend.criteria.coordinate_difference_sigmas: 3.0
    # frontend.criteria.coordinate_difference_floor_px (float; see PipelineConfig)
    frontend.criteria.coordinate_difference_floor_px: 3.0
    # frontend.criteria.height_below_ground_max_m (float; see PipelineConfig)
    frontend.criteria.height_below_ground_max_m: 2.0
    # frontend.criteria.height_above_ground_max_m (float; see PipelineConfig)
    frontend.criteria.height_above_ground_max_m: 5.0
    # frontend.criteria.pair_below_plane_shift_max_m (float; see PipelineConfig)
    frontend.criteria.pair_below_plane_shift_max_m: 0.4
    # frontend.criteria.pair_parallax_max_gap_s (float; see PipelineConfig)
    frontend.criteria.pair_parallax_max_gap_s: 5.0
    # frontend.criteria.turn_yaw_rate_deg (float; see PipelineConfig)
    frontend.criteria.turn_yaw_rate_deg: 8.0
    # Lowe's ratio for the baseline
    frontend.baseline_ratio: 0.8
    # frontend.baseline_magsac_px (float; see PipelineConfig)
    frontend.baseline_magsac_px: 3.0
    # a point's sigma (a line endpoint's if its direction is unknown)
    smoother.pixel_sigma_px: 1.0
    # a line endpoint's sigma along its segment
    smoother.line_along_sigma_px: 3.0
    # a line endpoint's sigma across its segment
    smoother.line_across_sigma_px: 0.25
    # where: 'last' (refinement), 'all' (solves), 'none'
    smoother.line_directions: 'last'
    # Cauchy kernel width in sigmas (held to 20 % outliers, platform)
    smoother.cauchy_k_sigma: 2.0
    # times the fix's sigma; GNSS error is correlated: keep >= 1
    smoother.gnss_sigma_scale: 1.0
    # floor of the GNSS position sigma per axis
    smoother.gnss_sigma_min_m: 0.5
    # east/north
    smoother.gnss_increment_sigma_m: 0.4
    # up
    smoother.gnss_increment_sigma_up_m: 0.6
    # fixes farther apart share less of their error
    smoother.gnss_increment_max_gap_s: 10.0
    # smoother.gnss_increments_in_refinement (bool; see PipelineConfig)
    smoother.gnss_increments_in_refinement: true
    # east/north
    smoother.refine_gnss_increment_sigma_m: 0.2
    # up
    smoother.refine_gnss_increment_sigma_up_m: 0.3
    # smoother.refine_gnss_increment_max_turn_deg (float; see PipelineConfig)
    smoother.refine_gnss_increment_max_turn_deg: 180.0
    # 'walk' or 'increments' (the refinement's GNSS terms)
    smoother.refine_gnss_model: 'walk'
    # east/north, per fix
    smoother.refine_gnss_white_sigma_m: 0.15
    # up
    smoother.refine_gnss_white_sigma_up_m: 0.25
    # east/north bias wander per sqrt(second)
    smoother.refine_gnss_walk_m_per_sqrt_s: 0.05
    # up
    smoother.refine_gnss_walk_up_m_per_sqrt_s: 0.08
    # 'bias' or 'priors'
    smoother.refine_attitude_model: 'bias'
    # per image, each axis
    smoother.refine_attitude_white_sigma_deg: 0.5
    # roll and pitch (about east and north)
    smoother.refine_attitude_bias_sigma_deg: 0.6
    # yaw (about up)
    smoother.refine_attitude_bias_sigma_yaw_deg: 1.6
    # the bias's correlation time
    smoother.refine_attitude_bias_tau_s: 300.0
    # windows
    smoother.attitude_sigma_scale: 1.0
    # global refinements ('priors' in the last one)
    smoother.refine_attitude_sigma_scale: 20.0
    # floor of the attitude prior sigma
    smoother.attitude_sigma_min_deg: 0.2
    # smoother.refine_relative_attitude_sigma_deg (float; see PipelineConfig)
    smoother.refine_relative_attitude_sigma_deg: 1.0
    # consecutive images at most this far apart
    smoother.relative_attitude_max_gap_s: 3.0
    # smoother.landmark_prior_sigma_m (float; see PipelineConfig)
    smoother.landmark_prior_sigma_m: 1000.0
    # largest ray angle of a track to triangulate it
    smoother.min_triangulation_angle_deg: 1.5
    # reprojection gate of a new tie point (aligned views)
    smoother.max_triangulation_error_px: 4.0
    # the same when a view has only its prior pose
    smoother.bootstrap_triangulation_error_px: 60.0
    # 2D-3D matches for a resection (PnP RANSAC) of a new image
    smoother.min_resection_points: 8
    # PnP RANSAC inlier threshold
    smoother.resection_ransac_px: 4.0
    # a resection farther than this from the prior is wrong
    smoother.resection_max_offset_m: 15.0
    # ... or rotated more than this from it
    smoother.resection_max_rotation_deg: 5.0
    # newest images adjusted together with their tie points
    smoother.window_images: 3
    # tie points of a window at most (bounds the update time)
    smoother.window_max_tie_points: 900
    # LM iterations of a window
    smoother.window_max_iterations: 6
    # LM iterations of the global refinement
    smoother.global_max_iterations: 40
    # smoother.global_relative_error_tol (float; see PipelineConfig)
    smoother.global_relative_error_tol: 0.0001
    # smoother.last_refinement_rounds (int; see PipelineConfig)
    smoother.last_refinement_rounds: 2
    # smoother.refine_max_observations (int; see PipelineConfig)
    smoother.refine_max_observations: 200000
    # ... but every image keeps at least this share of its tracks
    smoother.refine_min_share: 20
    # smoother.refine_share_cells (int; see PipelineConfig)
    smoother.refine_share_cells: 3
    # smoother.refine_tile_sweeps (int; see PipelineConfig)
    smoother.refine_tile_sweeps: 1
    # smoother.refine_tile_core_fraction (float; see PipelineConfig)
    smoother.refine_tile_core_fraction: 0.5
    # smoother.refine_restart_gnss_rms_m (float; see PipelineConfig)
    smoother.refine_restart_gnss_rms_m: 1.0
    # smoother.refine_from_priors_above_m (float; see PipelineConfig)
    smoother.refine_from_priors_above_m: 3.0
    # smoother.refine_restart_attitude_deg (float; see PipelineConfig)
    smoother.refine_restart_attitude_deg: 2.0
    # tie observations for an image to count as aligned
    smoother.min_aligned_observations: 6
    # never reject residuals below this (pixel noise)
    smoother.post_adjustment_min_px: 1.5
    # iterations of the 3 x RMSE rejection (paper 2.2.3)
    smoother.post_adjustment_max_rounds: 8
    # run the global LM in finish()
    smoother.global_refinement: true
    # run the second pass in finish() when the images come again
    densify.enabled: true
    # a block straying more from the GNSS: no pass
    densify.block_gnss_deviation_max_m: 0.5
    # 'horizontal' or '3d'
    densify.block_gnss_deviation_axes: 'horizontal'
    # densify.detach_runs (bool; see PipelineConfig)
    densify.detach_runs: true
    # running median, images each way (flight order)
    densify.detach_window_images: 30
    # a module is ~1 m; GNSS increments are decimetres
    densify.detach_deviation_min_m: 0.6
    # a break: consecutive deviations differ by this at least
    densify.detach_step_min_m: 0.5
    # densify.detach_deviation_factor (float; see PipelineConfig)
    densify.detach_deviation_factor: 3.0
    # densify.free_end_window_images (int; see PipelineConfig)
    densify.free_end_window_images: 10
    # densify.free_end_step_min_deg (float; see PipelineConfig)
    densify.free_end_step_min_deg: 0.5
    # densify.free_end_noise_factor (float; see PipelineConfig)
    densify.free_end_noise_factor: 3.0
    # densify.free_end_agreement (bool; see PipelineConfig)
    densify.free_end_agreement: false
    # densify.detach_after_pass_rounds (int; see PipelineConfig)
    densify.detach_after_pass_rounds: 3
    # densify.rematch_after_cut (bool; see PipelineConfig)
    densify.rematch_after_cut: true
    # densify.detach_rounds_without_pass (int; see PipelineConfig)
    densify.detach_rounds_without_pass: 3
    # densify.split_pairs (bool; see PipelineConfig)
    densify.split_pairs: true
    # densify.split_pair_gap_s (float; see PipelineConfig)
    densify.split_pair_gap_s: 20.0
    # densify.split_pair_min_m (float; see PipelineConfig)
    densify.split_pair_min_m: 1.0
    # densify.split_pair_factor (float; see PipelineConfig)
    densify.split_pair_factor: 3.0
    # densify.match_unaligned (bool; see PipelineConfig)
    densify.match_unaligned: true
    # densify.unaligned_points_per_megapixel (float; see PipelineConfig)
    densify.unaligned_points_per_megapixel: 500.0
    # densify.unaligned_when_gated (bool; see PipelineConfig)
    densify.unaligned_when_gated: true
    # a pair sharing more tracks than this was matched already
    densify.shared_tracks_max: 5
    # densify.pass_rounds (int; see PipelineConfig)
    densify.pass_rounds: 1
    # new pairs of one image at most, best overlap first
    densify.pairs_per_image_max: 4
    # block minus GNSS, b relative to a, east/north at most
    densify.gnss_relative_max_m: 0.35
    # refined poses, between the two images
    densify.relative_position_sigma_m: 0.15
    # refined attitudes, between the two images
    densify.relative_attitude_sigma_deg: 0.1
    # coarse alignment search radius at least
    densify.search_radius_min_px: 8.0
    # ... and at most (a module is ~28 px at 40 m)
    densify.search_radius_max_px: 24.0
    # a pair whose median 3D difference is larger is not linked
    densify.shift_max_m: 1.5
    # a tie farther than this from the median is skipped
    densify.tie_deviation_max_m: 0.4
    # neighbourhood of a pair, images each way on both sides
    densify.consensus_images: 5
    # a pair off its neighbours' median by more: dropped
    densify.consensus_tolerance_m: 0.4
    # the wider neighbourhood (images each way, both sides)
    densify.consensus_wide_images: 30
    # a pair off its median by more: dropped
    densify.consensus_wide_tolerance_m: 0.5
    # the pairs around a pair (images each way, both sides); 0: off
    densify.track_images: 0
    # ... at least this many of them, or the block's prediction
    densify.track_min_pairs: 3
    # a larger median is not used (its pairs may be off themselves)
    densify.track_max_m: 0.6
    # ties on tracks higher above the ground: skipped
    densify.raised_above_ground_m: 3.0
    # grid cell of the local ground (m)
    densify.ground_cell_m: 25.0
    # a pair with fewer accepted ties is not linked
    densify.min_ties: 12
    # contradicting ties of a pair at most (fraction)
    densify.conflict_fraction_max: 0.2
    # first image's height above ground: the initial ground height
    flight_height_m: 40.0
    # weight of each image's tie-point height estimate
    ground_height_update_weight: 0.3
    # ground_height_percentile (float; see PipelineConfig)
    ground_height_percentile: 20.0
    # ground_height_free_images (int; see PipelineConfig)
    ground_height_free_images: 5
    # ground_height_max_step_m (float; see PipelineConfig)
    ground_height_max_step_m: 0.1
    # ground_height_source (str; see PipelineConfig)
    ground_height_source: 'raw_ties'
    # ground_height_raw_images (int; see PipelineConfig)
    ground_height_raw_images: 15
    # predict_from_refined_poses (bool; see PipelineConfig)
    predict_from_refined_poses: false
    # flight_height_candidates_m (list of float; see PipelineConfig)
    flight_height_candidates_m: [20.0, 25.0, 30.0, 35.0, 40.0, 45.0, 50.0, 55.0, 60.0, 70.0, 80.0, 90.0, 100.0, 115.0, 130.0, 150.0]
    # flight_height_probe_images (int; see PipelineConfig)
    flight_height_probe_images: 8
    # flight_height_probe_min_ties (int; see PipelineConfig)
    flight_height_probe_min_ties: 30
    # agreeing measured pairs for a decision
    flight_height_probe_pairs_min: 3
    # flight_height_probe_density_tolerance (float; see PipelineConfig)
    flight_height_probe_density_tolerance: 0.1
    # flight_height_tolerance (float; see PipelineConfig)
    flight_height_tolerance: 0.25
    # both bracketing fixes within this of the image (5-10 Hz GNSS)
    sync.gnss_tolerance_s: 0.5
    # both bracketing attitudes within this (10-50 Hz)
    sync.attitude_tolerance_s: 0.1
    # an image waits this long (newest stamp seen) for its GNSS/attitude
    sync.max_wait_s: 3.0
    # images waiting for their GNSS/attitude; the oldest is dropped
    sync.max_pending_images: 8
    # sigma from NavSatFix covariance when it is known
    sync.use_fix_covariance: true
    # one-sigma east/north when the covariance is unknown or unused
    sync.position_sigma_m: 2.0
    # one-sigma up when the covariance is unknown or unused
    sync.position_sigma_up_m: 3.0
    # one-sigma of the attitude prior (~0.3-1 deg gimbal IMU)
    sync.attitude_sigma_deg: 1.0
    # s; 0.3 measured (see the README)
    sync.attitude_fit_half_window_s: 0.0
    # ENU origin: the first accepted fix, or the fields below
    sync.origin_mode: 'first_fix'
    # used when origin_mode == 'configured'
    sync.origin_latitude_deg: 0.0
    # sync.origin_longitude_deg (float; see SyncConfig)
    sync.origin_longitude_deg: 0.0
    # ellipsoidal
    sync.origin_altitude_m: 0.0
    # images wait for a camera_info instead of the defaults
    sync.require_camera_info: false
    # paper 3.1
    sync.focal_length_mm: 13.5
    # paper 3.1
    sync.pixel_pitch_um: 12.2873
    # sync.width_px (int; see SyncConfig)
    sync.width_px: 640
    # sync.height_px (int; see SyncConfig)
    sync.height_px: 512
    # Image; CompressedImage at <topic>/compressed
    image_topic: 'thermal/image_raw'
    # raw (Image) or compressed (CompressedImage)
    image_transport: 'raw'
    # sensor_msgs/CameraInfo
    camera_info_topic: 'thermal/camera_info'
    # sensor_msgs/NavSatFix, ellipsoidal altitude
    fix_topic: 'gnss/fix'
    # QuaternionStamped or Vector3Stamped (DJI)
    attitude_topic: 'thermal/attitude'
    # quaternion (optical -> ENU) or dji_angles (deg)
    attitude_source: 'quaternion'
    # sensor_data (best effort) or reliable for the inputs
    sensor_qos: 'sensor_data'
    # history depth of fix/attitude/camera_info (small messages)
    sensor_qos_depth: 500
    # history depth of the image subscription (~1 MB each)
    image_qos_depth: 10
    # publisher history depth of the outputs (reliable)
    output_qos_depth: 10
    # frame_id of everything in local ENU
    map_frame: 'map'
    # frames waiting for the pipeline worker; the oldest is dropped when full
    queue_size: 4
    # MCAP log of every published output; empty: no log
    mcap_log_path: ''
    # also log the raw input messages to the MCAP file
    log_inputs: false
    # none or zstd (per chunk)
    mcap_compression: 'none'
    # trajectory (Path) and tie-point cloud of the whole survey
    publish_cumulative: true
    # the cumulative cloud with every n-th frame (it grows)
    cloud_interval_frames: 10
    # run the global refinement and publish/log it at shutdown
    finish_on_shutdown: true
    # period of the diagnostic_msgs status
    diagnostics_period_s: 1.0
    # a repeated warning of the same reason at most this often
    warning_throttle_s: 5.0

"""Frozen per-stage configuration with units and the paper's values.

Every field of every stage config is also a ROS parameter of ``matcher_node`` with the name
``<stage>.<field>`` (for example ``criteria.length_ratio_max``), and ``config/matcher.yaml``
holds the defaults. Invalid values raise :class:`ConfigError` naming the field and what is allowed.

Paper: "Sparse matching via point and line feature fusion for robust aerial triangulation of
photovoltaic power stations' thermal infrared imagery", Table 1 (delta_1..delta_4) and section 2.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from .errors import ConfigError


def check_range(obj: Any, name: str, low: float | None = None, high: float | None = None, *,
                low_open: bool = False) -> None:
    """Raise ConfigError unless ``obj.name`` is a finite number within [low, high]."""
    value = getattr(obj, name)
    label = f'{type(obj).__name__}.{name}'
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        msg = f'{label} must be a finite number, got {value!r}'
        raise ConfigError(msg)
    if low is not None and (value <= low if low_open else value < low):
        msg = f'{label} must be {">" if low_open else ">="} {low}, got {value}'
        raise ConfigError(msg)
    if high is not None and value > high:
        msg = f'{label} must be <= {high}, got {value}'
        raise ConfigError(msg)


def check_bool(obj: Any, *names: str) -> None:
    """Raise ConfigError unless each ``obj.name`` is True or False."""
    for name in names:
        value = getattr(obj, name)
        if not isinstance(value, bool):
            msg = f'{type(obj).__name__}.{name} must be true or false, got {value!r}'
            raise ConfigError(msg)


def check_numbers(obj: Any, name: str, low: float, high: float, *, nonempty: bool) -> None:
    """Raise ConfigError unless ``obj.name`` is a tuple of numbers within [low, high] (and not
    empty when ``nonempty``)."""
    value = getattr(obj, name)
    if (nonempty and not value) or not all(
            isinstance(v, (int, float)) and not isinstance(v, bool) and low <= v <= high
            for v in value):
        what = 'a non-empty tuple' if nonempty else 'a tuple'
        msg = f'{type(obj).__name__}.{name} must be {what} of numbers within {low}..{high}, ' \
              f'got {value!r}'
        raise ConfigError(msg)


def check_choice(obj: Any, name: str, choices: tuple[str, ...]) -> None:
    """Raise ConfigError unless ``obj.name`` is one of ``choices``."""
    value = getattr(obj, name)
    if value not in choices:
        msg = f'{type(obj).__name__}.{name} must be one of {", ".join(choices)}, got {value!r}'
        raise ConfigError(msg)


@dataclass(frozen=True)
class BlockConfig:
    """Block classification into PV and background (paper 2.1)."""

    block_size_px: int = 100  # paper: 100 x 100 px blocks
    blue_threshold: float = 64.0  # paper: mean B <= 64 -> PV (ironbow-like RGB palettes)
    # Palette saturation (blocks.py): a pixel with green at or above this is at the palette's
    # hot end (pale yellow to white: panels where they are the hottest thing in view) and a
    # panel pixel too; 256 switches it off (the paper's blue rule alone).
    hot_green_min: float = 128.0
    # An image whose PV blocks hold fewer straight segments than this on average has no panels
    # in view: the auto-ranged palette renders warm soil orange, which the blue rule calls PV
    # (a 3758-image survey had runs of such images with 17-32 "PV" blocks, 1-27 lines, almost
    # no SIFT points, not aligned). Its points are then taken from every block. 0: off.
    lineless_lines_per_pv_block: float = 3.0
    # Mono / radiometric input (mono8, mono16, 32FC1): the equivalent rule on intensity. 'otsu'
    # splits the image's own intensity histogram (palette- and unit-free); 'fixed' uses
    # mono_threshold in the image's native unit (DN, or deg C for 32FC1): warmer -> PV.
    mono_rule: str = 'otsu'
    mono_threshold: float = 45.0  # native units, only for mono_rule='fixed' (e.g. deg C)
    # Partly covered blocks (utility rows): a background block with at least this panel-pixel
    # fraction feeds the line extractor too, so panel edges in mostly-ground blocks are not lost.
    mixed_fraction_min: float = 0.08
    # A PV block with at most this panel fraction also feeds the point extractor (0: the
    # paper's split, no points on PV blocks: SIFT on cell and module texture repeats).
    pv_point_fraction_max: float = 0.0
    # Points keep this distance from panel pixels: a SIFT blob on a panel border mixes the
    # raised panel with the ground behind it and moves with parallax (not a 3D point).
    point_panel_clearance_px: int = 10
    # Image normalisation to 8 bit for the detectors: percentiles clipped for mono16 / 32FC1.
    normalise_low_percent: float = 1.0
    normalise_high_percent: float = 99.0

    def __post_init__(self) -> None:
        check_range(self, 'block_size_px', 8, 4096)
        check_range(self, 'blue_threshold', 0, 255)
        check_range(self, 'hot_green_min', 0, 256)
        check_range(self, 'lineless_lines_per_pv_block', 0.0, 1000.0)
        check_choice(self, 'mono_rule', ('otsu', 'fixed'))
        check_range(self, 'mono_threshold')
        check_range(self, 'mixed_fraction_min', 0.0, 0.5)
        check_range(self, 'pv_point_fraction_max', 0.0, 1.0)
        check_range(self, 'point_panel_clearance_px', 0, 200)
        check_range(self, 'normalise_low_percent', 0.0, 50.0)
        check_range(self, 'normalise_high_percent', 50.0, 100.0)


@dataclass(frozen=True)
class CriteriaConfig:
    """Mismatch rejection criteria (paper 2.2.1-2.3.2, Table 1). Each one can be switched off."""

    length_ratio_max: float = 0.1  # paper's delta_1: longer/shorter - 1 above this -> rejected
    slope_difference_max: float = 0.2  # paper's delta_2: ||k1| - |k2|| above this -> rejected
    footprint_overlap_min: float = 0.5  # paper's delta_3 (50 %): pairs below are not matched
    reprojection_error_max_px: float = 3.0  # paper's delta_4: forward-intersection reprojection
    # SIFT points (the paper's supplement) on soft thermal ground texture: blobs next to raised
    # edges move with parallax and pass 3 px; measured on the rotated utility survey, point
    # pairs went from 91 % to 100 % correct at 1.5 px with 80 % of them kept.
    point_reprojection_error_max_px: float = 1.5
    post_adjustment_rmse_factor: float = 3.0  # paper 2.2.3: residual > 3 x RMSE -> rejected
    use_length: bool = True
    use_slope: bool = True
    use_coordinate_difference: bool = True
    use_reprojection: bool = True
    # delta_4 needs relative poses better than the raw GNSS/attitude (metres, ~1 deg, far above
    # 3 px): the new image's pose is refined from each pair's matches first (criteria.py).
    # False checks against the raw prior (for measuring what the refinement buys).
    refine_pose: bool = True
    # Coordinate difference (2.2.3): a match is a gross error when its displacement residual
    # after the pair's mapping deviates from the pair's median by more than this many robust
    # sigmas (1.4826 MAD), but never below the floor (parallax of panels vs. ground).
    coordinate_difference_sigmas: float = 3.0
    coordinate_difference_floor_px: float = 3.0
    # Forward intersection (2.3.2): the triangulated point must also lie in a plausible height
    # band around the mean ground height; repetition shifts along the epipolar line intersect
    # well but land metres above or below the site.
    height_below_ground_max_m: float = 2.0
    height_above_ground_max_m: float = 5.0
    # The same band for a whole pair, seen through the raw priors: the refined pose above
    # absorbs a repetition shift (it makes the ties fit the plane), the priors of two images a
    # few seconds apart do not (their relative error is decimetres). A pair whose ties,
    # intersected with the two priors, lie below the line plane by more than this parallax
    # (their median, as a ground shift, m; a module is 1 m) is aligned on a repetition and
    # rejected whole: a rooftop array predicted at the ground is a module off along the flight
    # line and intersects metres below the site. Pairs further apart in time than
    # ``pair_parallax_max_gap_s`` are not judged (GNSS wander). 0 switches it off.
    pair_below_plane_shift_max_m: float = 0.4
    pair_parallax_max_gap_s: float = 5.0
    # Strip-end turns: yaw change between consecutive images above this -> slope skipped.
    turn_yaw_rate_deg: float = 8.0

    def __post_init__(self) -> None:
        check_range(self, 'length_ratio_max', 0.0, low_open=True)
        check_range(self, 'slope_difference_max', 0.0, low_open=True)
        check_range(self, 'footprint_overlap_min', 0.0, 1.0)
        check_range(self, 'reprojection_error_max_px', 0.0, low_open=True)
        check_range(self, 'point_reprojection_error_max_px', 0.0, low_open=True)
        check_range(self, 'post_adjustment_rmse_factor', 1.0)
        check_range(self, 'coordinate_difference_sigmas', 0.5)
        check_range(self, 'coordinate_difference_floor_px', 0.0)
        check_range(self, 'height_below_ground_max_m', 0.0)
        check_range(self, 'height_above_ground_max_m', 0.0)
        check_range(self, 'pair_below_plane_shift_max_m', 0.0)
        check_range(self, 'pair_parallax_max_gap_s', 0.0)
        check_range(self, 'turn_yaw_rate_deg', 0.0, 180.0, low_open=True)


@dataclass(frozen=True)
class LineConfig:
    """PV-block line features: Canny, LSD segments, LBD descriptors (paper 2.2)."""

    canny_low: float = 40.0  # hysteresis thresholds on the 8-bit feature image
    canny_high: float = 120.0
    edge_support_min: float = 0.6  # fraction of a segment's samples on (dilated) Canny edges
    min_length_px: float = 15.0
    max_lines: int = 600  # longest kept: bounds LBD time
    # Each end moved along its segment to where the edge's gradient across it falls to half its
    # level inside the segment (a blurred corner's gradient falls to half at the corner under
    # any symmetric blur; LSD ends 1.5-3 px short of it), searched up to this far beyond LSD's
    # end (px). 0 (default): LSD's ends. 3.5 halves the endpoints' truth error along their
    # segment and helps the small surveys, but made both 1000-image surveys it ran on worse
    # (README, Limits, session 28).
    endpoint_refine_px: float = 0.0

    def __post_init__(self) -> None:
        check_range(self, 'endpoint_refine_px', 0.0, 10.0)
        check_range(self, 'canny_low', 0.0, 1000.0)
        check_range(self, 'canny_high', 0.0, 1000.0)
        check_range(self, 'edge_support_min', 0.0, 1.0)
        check_range(self, 'min_length_px', 2.0)
        check_range(self, 'max_lines', 1, 100000)


@dataclass(frozen=True)
class PointConfig:
    """Background-block point features (paper 2.3: SIFT)."""

    max_points: int = 1500
    contrast_threshold: float = 0.02  # OpenCV default 0.04; thermal ground texture is faint
    edge_threshold: float = 10.0
    # OpenCV's SIFT always doubles the image first; 0.5 runs it at half size, which is the
    # same as COLMAP's first_octave=0 and about 4x faster (platform.md timings).
    scale: float = 1.0
    # Large SIFT blobs localise poorly on soft thermal texture; above this size (diameter, px
    # of the full image) keypoints are dropped. 0 keeps all.
    max_size_px: float = 0.0
    # Feature-poor images (background only, faint ground: no panels to give lines): while the
    # line segments plus the keypoints passing ``contrast_threshold`` are fewer than this per
    # megapixel of the image (500: 164 in a 640 x 512 frame), the strongest weaker keypoints
    # down to ``contrast_threshold_min`` make up the count (ORB-SLAM's FAST fallback, for SIFT's
    # contrast). 0 (default): off in the first pass, where on both 1000-image surveys it
    # aligned the faint images but its weak points made other pairs fail or match a module
    # off (README, Limits); the second pass uses it for the images left unaligned
    # (DensifyConfig.unaligned_points_per_megapixel).
    min_features_per_megapixel: float = 0.0
    contrast_threshold_min: float = 0.005

    def __post_init__(self) -> None:
        check_range(self, 'max_points', 0, 100000)
        check_range(self, 'min_features_per_megapixel', 0.0, 1e6)
        check_range(self, 'contrast_threshold_min', 0.0, 1.0)
        check_range(self, 'max_size_px', 0.0, 1000.0)
        check_range(self, 'contrast_threshold', 0.0, 1.0)
        check_range(self, 'edge_threshold', 1.0)
        check_range(self, 'scale', 0.1, 2.0)


@dataclass(frozen=True)
class NeighbourConfig:
    """Sliding window of neighbour images chosen by predicted footprint overlap (paper 2.3.1)."""

    window_images: int = 120  # images kept for matching at least; older ones may be forgotten
    # Raising ``window_images_max`` keeps the images of the previous ``window_strips`` strips
    # too: the adjacent strip's image beside a new one was taken up to two strip lengths ago, so
    # a 120-image window leaves the middle 45 % of 165-image strips without cross-strip ties.
    # Off by default: the long-gap cross-strip pairs it adds were 74 % correct on a 1000-image
    # utility survey (95 % without them) and 88 % on the dense one (rooftop aliasing): the
    # prediction across minutes is not yet good enough (README, Limits).
    window_strips: int = 1  # earlier strips whose images stay in the window
    window_images_max: int = 0  # images kept at most (memory bound); 0: window_images
    max_neighbours: int = 6
    min_cross_strip: int = 2  # reserve this many slots for images of other strips
    strip_yaw_change_deg: float = 60.0  # heading change that starts a new strip
    # When the refined poses of earlier images live in another datum than the GNSS (ground
    # control, truth), the new image's prior is corrected by the mean prior error of the most
    # recent this many refined images; 0 (default): the smoother's poses share the GNSS datum.
    bias_images: int = 0

    def __post_init__(self) -> None:
        check_range(self, 'window_images', 1, 100000)
        check_range(self, 'window_strips', 0, 1000)
        check_range(self, 'window_images_max', 0, 100000)
        if 0 < self.window_images_max < self.window_images:
            msg = (f'NeighbourConfig.window_images_max must be 0 or >= window_images '
                   f'({self.window_images}), got {self.window_images_max}')
            raise ConfigError(msg)
        check_range(self, 'max_neighbours', 1, 1000)
        check_range(self, 'min_cross_strip', 0, 1000)
        check_range(self, 'strip_yaw_change_deg', 0.0, 180.0, low_open=True)
        check_range(self, 'bias_images', 0, 1000)


@dataclass(frozen=True)
class MatchConfig:
    """Prior-guided pair matching: predicted mapping, coarse alignment, gated descriptors."""

    # Prior uncertainty -> search radius of the coarse alignment: 3 sigma of the predicted
    # displacement, from position and attitude sigmas, clipped to this range.
    search_radius_min_px: float = 24.0
    search_radius_max_px: float = 96.0
    align_scale: float = 0.5  # coarse alignment on a downsampled image
    # Rotations (deg, about the new image's centre) tried by the coarse alignment against the
    # relative attitude error. Measured on the rotated utility survey, (-1.5 .. 1.5 by 0.75)
    # lowered pair precision (98.7 -> 97.9 %: more freedom, more repetition peaks) at 5x the
    # cost, so only the predicted rotation by default.
    align_rotations_deg: tuple[float, ...] = (0.0,)
    # A pair whose best alignment beats the best one a gate or more away by less than this
    # (correlation units) is ambiguous (pure repetition in the overlap) and not matched.
    align_margin_min: float = 0.01
    turn_align_margin_min: float = 0.05  # the same for pairs with a strip-end turn image
    # A new turn image's pair whose margin falls between align_margin_min and
    # turn_align_margin_min is held, not dropped, while both images are in the window; a later
    # image that matches both closes a triangle with it, and the held pair is accepted when
    # the three pairs' ground offsets add up (within offset_tolerance_m). The later image's own
    # alignment error cancels in that loop; a repetition-shifted held pair does not.
    turn_loop_closure: bool = True
    gate_radius_px: float = 8.0  # descriptor search radius after the coarse alignment
    line_angle_gate_deg: float = 5.0  # platform.md: 5 deg gate on predicted orientation
    point_ratio: float = 0.85  # ratio test among the candidates inside the gate
    line_hamming_max: int = 90  # of 256 bits
    point_distance_max: float = 350.0  # L2 SIFT distance
    endpoint_tolerance_px: float = 3.0  # along-line gap under which two endpoints are one tie
    border_margin_px: float = 4.0  # endpoints this close to the border are cut, not corners
    feature_height_m: float = 1.0  # mean height of the matched features above the ground
    # Relative prior error between two overlapping images: GNSS errors are mostly a common
    # offset (platform.md: ~0.3 m after removing it) and attitude errors a slow bias, so the
    # error of the predicted displacement is far below the priors' absolute sigmas. One sigma,
    # per image pair.
    relative_position_sigma_m: float = 0.5
    relative_attitude_sigma_deg: float = 1.0
    # Points are matched again through the pose refined from the pair's line ties (panel
    # corners), on the ground plane, with this tighter gate, when at least this many ties agree.
    refined_point_gate_px: float = 4.0
    min_line_ties_for_points: int = 12
    # A pair whose ties contradict the other pairs of the image at least this often (and more
    # often than they confirm them) is misaligned by a repetition and dropped whole.
    pair_conflicts_min: int = 5
    # Footprint offsets (core.offsets): each pair's alignment measures the priors' horizontal
    # error; chained nearest-in-time first, the later pairs are predicted from corrected poses,
    # and a pair whose implied offset disagrees with the image's consensus by more than this
    # (m; a module is 1 m) is rejected as misaligned.
    chain_offsets: bool = True
    offset_tolerance_m: float = 0.4
    # Two families of images (connected by accepted pairs; a chain breaks where an image, a
    # strip-end turn, matched nothing) are joined only when this many images' pairs between
    # them agree on how their offsets relate (offsets.merge_decision); the ties of those pairs
    # are held until then and kept only when they agree with the decision. Until the join
    # each image predicts its pairs with the other family from the raw priors, so the votes
    # are independent draws of their relative error. 1: the first image with two agreeing
    # pairs joins them (all its pairs share its prior). Measured (session 17): with the ground
    # from the incremental solution, 3 votes lifted the first 400 images of a 1000-image
    # utility survey from 95.1 to 97.2 % pair precision (one bad prior had put the next
    # strip one module off); with the ground from the raw tie heights 1 and 3 are equal on
    # the first 400 images of both 1000-image surveys, and end to end 1 was as good or
    # better (dense 993 vs 987 aligned, 0.163 vs 0.240 m; utility 1000 vs 998, 0.360 vs
    # 0.363 m; held pairs skip the cross-pair contradiction check, a likely reason, not
    # traced). Hence 1.
    family_merge_votes: int = 1
    # Predict the later pairs from poses corrected by the offsets (True) or from the raw priors
    # (False: offsets only judge the pairs).
    offset_predictions: bool = True
    # Measure a pair's offset at its ties (median ground displacement from the prediction;
    # offsets.tie_shift_m) instead of at the centre of its fitted mapping (ground_shift_m),
    # which a few ties in one corner of a feature-poor image extrapolate by metres.
    offset_at_ties: bool = True
    # Local surface height (plane sweep): rooftop arrays stand metres above the ground, where a
    # plane prediction at the mean ground height is off by a whole module along the flight line
    # (a perfect alias). The coarse alignment of the image's nearest-in-time pairs is scored at
    # the ground plane and at these heights above it (m); the best, if it beats the ground by
    # ``plane_sweep_margin`` (correlation units), is the plane of the image's line matching.
    # Off by default (empty: ground plane only). Measured with (2.5, 5, 7.5, 10): on a 1000-image
    # dense survey with rooftop arrays the pairs touching roofs went from 63 % to 91 % correct,
    # but the rotated utility survey fell from 99.85 % to 92 % and the front end took ~80 % more
    # time (frontend only, seed 0; README, Limits).
    plane_sweep_heights_m: tuple[float, ...] = ()
    # Without the sweep: the local surface is the image before's tie height (its short-gap
    # pairs' ties intersected with the raw priors; see CriteriaConfig.pair_parallax_max_gap_s)
    # less ``feature_height_m`` when that is ``surface_raised_min_m`` or more above the ground:
    # a flight over a rooftop array predicts the next image at the roof. Panel tops are at
    # 2.6 m at most; the height of one short-gap pair is good to ~1-3 m (attitude noise).
    surface_from_neighbours: bool = True
    surface_raised_min_m: float = 3.0
    plane_sweep_pairs: int = 6
    plane_sweep_margin: float = 0.02
    plane_sweep_radius_px: float = 32.0  # coarse search radius of the sweep (cost ~ radius^2)

    def __post_init__(self) -> None:
        check_range(self, 'search_radius_min_px', 0.0)
        check_range(self, 'search_radius_max_px', 1.0)
        check_range(self, 'align_scale', 0.1, 1.0)
        check_range(self, 'align_margin_min', 0.0, 1.0)
        check_range(self, 'turn_align_margin_min', 0.0, 1.0)
        check_numbers(self, 'align_rotations_deg', -30.0, 30.0, nonempty=True)
        check_range(self, 'gate_radius_px', 0.5, 200.0)
        check_range(self, 'line_angle_gate_deg', 0.1, 90.0)
        check_range(self, 'point_ratio', 0.0, 1.0, low_open=True)
        check_range(self, 'line_hamming_max', 0, 256)
        check_range(self, 'point_distance_max', 0.0, low_open=True)
        check_range(self, 'endpoint_tolerance_px', 0.0, low_open=True)
        check_range(self, 'border_margin_px', 0.0)
        check_range(self, 'feature_height_m', -50.0, 50.0)
        check_range(self, 'relative_position_sigma_m', 0.0, 100.0, low_open=True)
        check_range(self, 'relative_attitude_sigma_deg', 0.0, 30.0, low_open=True)
        check_range(self, 'refined_point_gate_px', 0.5, 100.0)
        check_range(self, 'offset_tolerance_m', 0.0, 100.0, low_open=True)
        check_range(self, 'family_merge_votes', 1, 50)
        check_numbers(self, 'plane_sweep_heights_m', -50.0, 200.0, nonempty=False)
        check_range(self, 'surface_raised_min_m', 0.0)
        check_range(self, 'plane_sweep_pairs', 1, 20)
        check_range(self, 'plane_sweep_margin', 0.0, 1.0)
        check_range(self, 'plane_sweep_radius_px', 1.0, 500.0)
        check_bool(self, 'chain_offsets', 'offset_predictions', 'offset_at_ties',
                   'turn_loop_closure',
                   'surface_from_neighbours')
        check_range(self, 'min_line_ties_for_points', 6, 100000)
        check_range(self, 'pair_conflicts_min', 1, 100000)


@dataclass(frozen=True)
class FrontendConfig:
    """The whole matching front end. mode='sift_baseline' is the paper's SIFT row: SIFT on all
    blocks, ratio test + MAGSAC, no lines, no prior gate, no criteria (neighbours still chosen
    by footprint overlap)."""

    mode: str = 'point_line'
    blocks: BlockConfig = BlockConfig()
    lines: LineConfig = LineConfig()
    points: PointConfig = PointConfig()
    neighbours: NeighbourConfig = NeighbourConfig()
    matching: MatchConfig = MatchConfig()
    criteria: CriteriaConfig = CriteriaConfig()
    baseline_ratio: float = 0.8  # Lowe's ratio for the baseline
    baseline_magsac_px: float = 3.0

    def __post_init__(self) -> None:
        check_choice(self, 'mode', ('point_line', 'sift_baseline'))
        check_range(self, 'baseline_ratio', 0.0, 1.0, low_open=True)
        check_range(self, 'baseline_magsac_px', 0.1, 100.0)


def replace(config: Any, **changes: Any) -> Any:
    """A copy of a frozen config with fields changed (validated again)."""
    return dataclasses.replace(config, **changes)


__all__ = ['BlockConfig', 'CriteriaConfig', 'FrontendConfig', 'LineConfig', 'MatchConfig',
           'NeighbourConfig', 'PointConfig', 'check_choice', 'check_range', 'field', 'flatten',
           'replace', 'unflatten']


def flatten(config: Any, prefix: str = '') -> dict[str, Any]:
    """Nested frozen config -> flat ``{'stage.field': value}`` (the ROS parameter names)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        name = f'{prefix}{f.name}'
        if dataclasses.is_dataclass(value):
            out.update(flatten(value, f'{name}.'))
        else:
            out[name] = value
    return out


def unflatten(cls: type, values: dict[str, Any], prefix: str = '') -> Any:
    """Build a nested frozen config of type ``cls`` from defaults overridden by flat ``values``.

    Unknown names raise ConfigError, so a typo in a parameter file is reported, not ignored.
    """
    known = set(flatten(cls(), prefix))
    unknown = sorted(k for k in values if k.startswith(prefix) and k not in known)
    if unknown and not prefix:
        msg = f'unknown configuration names: {", ".join(unknown)}'
        raise ConfigError(msg)
    kwargs: dict[str, Any] = {}
    defaults = cls()
    for f in dataclasses.fields(cls):
        name = f'{prefix}{f.name}'
        default = getattr(defaults, f.name)
        if dataclasses.is_dataclass(default):
            kwargs[f.name] = unflatten(type(default), values, f'{name}.')
        elif name in values:
            value = values[name]
            is_int = isinstance(value, int) and not isinstance(value, bool)
            if isinstance(default, float) and is_int:
                value = float(value)
            if isinstance(default, tuple) and isinstance(value, list):
                value = tuple(value)
            kwargs[f.name] = value
    return cls(**kwargs)


# --- sync (issue 6) ---


@dataclass(frozen=True)
class SyncConfig:
    """Assembling frames: GNSS and attitude interpolated to each image stamp (core/sync.py).

    Times are in seconds of message (header) time, not wall time, so a replayed or offline bag is
    assembled exactly like the live stream.
    """

    gnss_tolerance_s: float = 0.5  # both bracketing fixes within this of the image (5-10 Hz GNSS)
    attitude_tolerance_s: float = 0.1  # both bracketing attitudes within this (10-50 Hz)
    max_wait_s: float = 3.0  # an image waits this long (newest stamp seen) for its GNSS/attitude
    max_pending_images: int = 8  # images waiting for their GNSS/attitude; the oldest is dropped
    use_fix_covariance: bool = True  # sigma from NavSatFix covariance when it is known
    position_sigma_m: float = 2.0  # one-sigma east/north when the covariance is unknown or unused
    position_sigma_up_m: float = 3.0  # one-sigma up when the covariance is unknown or unused
    attitude_sigma_deg: float = 1.0  # one-sigma of the attitude prior (~0.3-1 deg gimbal IMU)
    # The attitude at an image: a local quadratic fit (Savitzky-Golay) of the attitude samples
    # within this of its stamp, on the rotation from the slerp of the two samples around it;
    # 0 (or fewer than 2 samples on a side): that slerp. A quadratic keeps a turn's steady
    # angular acceleration; the fit averages the sensor's sample-to-sample noise, which the
    # relative attitude of two images carries twice (measured on the 1000-image utility bag's
    # 20 Hz stream, consecutive images' roll/pitch error difference 0.35 -> 0.18 deg RMS, yaw
    # 0.35 -> 0.32 deg; a linear fit over 0.15 s: 0.17 deg but yaw 0.37 deg at the turns).
    # Off by default: on, the 1000-image surveys came out at 0.110 / 0.105 m in 3D (off 0.132 /
    # 0.165 m), but the rooftop surveys lost images (32FC1 62/64, off 64/64; 60 m cameras
    # 0.124/0.127/0.084 m, off 0.072/0.075/0.068 m) and the 3758-image one cross-strip pairs
    # (88.6 % right, off 92.4 %). (Its first trial also had the 100 m survey's flight-height
    # probe agree on a row alias, fixed by the probe's density rule.)
    attitude_fit_half_window_s: float = 0.0  # s; 0.3 measured (see the README)
    origin_mode: str = 'first_fix'  # ENU origin: the first accepted fix, or the fields below
    origin_latitude_deg: float = 0.0  # used when origin_mode == 'configured'
    origin_longitude_deg: float = 0.0
    origin_altitude_m: float = 0.0  # ellipsoidal
    require_camera_info: bool = False  # images wait for a camera_info instead of the defaults
    # Intrinsics used until (or without) a camera_info: the DJI Zenmuse H20T thermal camera.
    focal_length_mm: float = 13.5  # paper 3.1
    pixel_pitch_um: float = 12.2873  # paper 3.1
    width_px: int = 640
    height_px: int = 512

    def __post_init__(self) -> None:
        check_range(self, 'gnss_tolerance_s', 0.0, 60.0, low_open=True)
        check_range(self, 'attitude_tolerance_s', 0.0, 60.0, low_open=True)
        check_range(self, 'attitude_fit_half_window_s', 0.0, 5.0)
        check_range(self, 'max_wait_s', 0.0, 600.0)
        check_range(self, 'max_pending_images', 1, 1000)
        check_range(self, 'position_sigma_m', 0.0, 1000.0, low_open=True)
        check_range(self, 'position_sigma_up_m', 0.0, 1000.0, low_open=True)
        check_range(self, 'attitude_sigma_deg', 0.0, 180.0, low_open=True)
        check_choice(self, 'origin_mode', ('first_fix', 'configured'))
        check_range(self, 'origin_latitude_deg', -90.0, 90.0)
        check_range(self, 'origin_longitude_deg', -180.0, 360.0)
        check_range(self, 'origin_altitude_m', -1000.0, 100000.0)
        check_range(self, 'focal_length_mm', 0.0, 1000.0, low_open=True)
        check_range(self, 'pixel_pitch_um', 0.0, 1000.0, low_open=True)
        check_range(self, 'width_px', 1, 16384)
        check_range(self, 'height_px', 1, 16384)
        check_bool(self, 'use_fix_covariance', 'require_camera_info')
        if not isinstance(self.max_pending_images, int) or not isinstance(self.width_px, int) \
                or not isinstance(self.height_px, int):
            msg = 'SyncConfig.max_pending_images, width_px and height_px must be integers'
            raise ConfigError(msg)


# ----------------------------------------------------------------------------------------------
# Smoother (issue 5): incremental aerial triangulation with GTSAM, see core/smoother.py


@dataclass(frozen=True)
class SmootherConfig:
    """Incremental aerial triangulation: per image resection, a bounded local window adjustment
    and a global Levenberg-Marquardt refinement at the end (core/smoother.py)."""

    pixel_sigma_px: float = 1.0  # a point's sigma (a line endpoint's if its direction is unknown)
    # A line endpoint's error lies along its segment (where LSD ends it), barely across it (the
    # edge's position): the simulator's truth transfers a pair's endpoints with 0.54 px RMS
    # along, 0.13 px across, its SIFT points with 0.37/0.45 px in u/v (session 27). Along it
    # the error also depends on the view: endpoint pairs across strips are off along their
    # segment by 0.29 px on average (within a strip 0.00; dense 1000), a bias the block took
    # as a tilt about the strips' axis (0.04-0.08 deg, growing across the strips). At 3 px the
    # end counts a ninth as much: rotation median 0.074 -> 0.055 deg on dense 1000, 0.053 ->
    # 0.046 on utility seed 2, the small surveys' positions as before (10 px: 0.050, 0.045,
    # but the small surveys' cameras 8 % worse; session 31). That view-dependent part was
    # LSD's coordinate offset (lines.py: 0.125 px in u and v, doubled between opposite
    # headings), corrected since session 32; after it 1 px again gave the 11 small surveys
    # 0.61 deg of rotation summed against 0.53 at 3 px (session 32), so 3 px stays.
    line_along_sigma_px: float = 3.0  # a line endpoint's sigma along its segment
    line_across_sigma_px: float = 0.25  # a line endpoint's sigma across its segment
    # Where those two weigh: 'last' (the last refinement, as the GNSS and attitude states; the
    # windows and the refinements the cuts and the pass judge weigh alike), 'all', 'none'.
    line_directions: str = 'last'  # where: 'last' (refinement), 'all' (solves), 'none'
    cauchy_k_sigma: float = 2.0  # Cauchy kernel width in sigmas (held to 20 % outliers, platform)
    gnss_sigma_scale: float = 1.0  # times the fix's sigma; GNSS error is correlated: keep >= 1
    gnss_sigma_min_m: float = 0.5  # floor of the GNSS position sigma per axis
    # Difference of consecutive fixes (their offset and slow wander cancel): holds a window's
    # scale and shape. Measured on the simulator: 0.1-0.3 m per step on strips, ~1 m at turns,
    # hence a robust kernel and sigmas above the receivers' white noise.
    gnss_increment_sigma_m: float = 0.4  # east/north
    gnss_increment_sigma_up_m: float = 0.6  # up
    gnss_increment_max_gap_s: float = 10.0  # fixes farther apart share less of their error
    # In the global refinement too, nearer the receiver's white noise (0.08/0.15 m per fix in
    # the simulator, ~0.1 m per step): the block's soft modes (a strip's roll with a sideways
    # shift, a run bent by a wrong pair) are held by the GNSS shape, not only by 1.5 m priors
    # that include the offset. Batch LM on the final tie points of the 1000-image surveys:
    # dense 0.125/0.123/0.069 m -> 0.099/0.090/0.060 m, utility 0.157/0.169/0.123 m ->
    # 0.136/0.087/0.089 m (off / on at 0.2/0.3 m; on at 0.4/0.6 m: 0.103/0.098/0.059 and
    # 0.147/0.123/0.111 m). Before the detached-run rules it bent a 7-image block to a turn's
    # GNSS error (0.10 m vs 0.03 m without them).
    gnss_increments_in_refinement: bool = True
    refine_gnss_increment_sigma_m: float = 0.2  # east/north
    refine_gnss_increment_sigma_up_m: float = 0.3  # up
    # ... between images whose attitude priors differ by at most this (180: across turns
    # too). 10 deg kept them off the turns while the simulator's path was kinked at each image
    # and its turn images' fixes stepped up to ~1 m off (the 7-image test survey: 0.035/0.126 m
    # with them across its turn, 0.024/0.037 m without). On the smooth path a turn's GNSS
    # difference is good to 0.14 m median (strips 0.11), and without the increments a turn
    # image is held by its 0.5 m prior alone: at 120 m a few ties trade its shift for a tilt
    # (utility 120 m survey: 0.139/0.152 m at 10 deg, 0.090/0.093 m at 180; Limits, session 23).
    refine_gnss_increment_max_turn_deg: float = 180.0
    # ... or (refine_gnss_model 'walk') the GNSS error as states: a bias per image that wanders
    # as a random walk between consecutive images (sigma = rate x sqrt(seconds)), the fix =
    # position + bias + white noise, the biases' mean held to zero at the fix's own sigma
    # (the datum is the fixes' mean; Smoother._add_gnss_walk). The increments treat each
    # step's white noise as independent and sum to a random walk of 0.2 m per image; the
    # per-image 1.5 m priors, independent, average to a shape over a strip that the wander
    # does not have. The walk holds the shape over tens of seconds (0.3-0.5 m over a minute)
    # and lets it go over minutes. Its defaults are about twice the simulator's receiver
    # (white 0.08/0.15 m, wander 0.25/0.45 m over 180 s: 0.026/0.047 m per sqrt(s)).
    refine_gnss_model: str = 'walk'  # 'walk' or 'increments' (the refinement's GNSS terms)
    refine_gnss_white_sigma_m: float = 0.15  # east/north, per fix
    refine_gnss_white_sigma_up_m: float = 0.25  # up
    refine_gnss_walk_m_per_sqrt_s: float = 0.05  # east/north bias wander per sqrt(second)
    refine_gnss_walk_up_m_per_sqrt_s: float = 0.08  # up
    # ... and the attitude error as states ('bias', with either GNSS model): the attitude
    # sensor's bias, a first-order Gauss-Markov process in the world frame (sigma
    # per axis, correlation time), plus white noise per image (Smoother._add_attitude_bias). The
    # block's tilt is then held to the bias's mean instead of following the GNSS heights'
    # wander between strips; 'priors': each image's attitude prior at
    # refine_attitude_sigma_scale and the relative attitudes below. The defaults are about
    # twice a gimbal IMU's (the simulator's: white 0.3 deg, bias 0.3/0.3/0.8 deg over 120 s).
    refine_attitude_model: str = 'bias'  # 'bias' or 'priors'
    refine_attitude_white_sigma_deg: float = 0.5  # per image, each axis
    refine_attitude_bias_sigma_deg: float = 0.6  # roll and pitch (about east and north)
    refine_attitude_bias_sigma_yaw_deg: float = 1.6  # yaw (about up)
    refine_attitude_bias_tau_s: float = 300.0  # the bias's correlation time
    # Attitude errors are correlated too (a bias of ~1 deg over minutes): at the prior's own
    # sigma, hundreds of images pin the block's orientation to that bias in the global
    # refinement (118 images: 0.51 m absolute X error at 1x, 0.15 m at 20x, GNSS 0.11 m). A
    # window needs it at face value: at 20x the first images of a 300-image survey tilted by
    # 10 deg and the chain never recovered.
    attitude_sigma_scale: float = 1.0  # windows
    refine_attitude_sigma_scale: float = 20.0  # global refinements ('priors' in the last one)
    attitude_sigma_min_deg: float = 0.2  # floor of the attitude prior sigma
    # ... but the attitude of consecutive images differs by the sensor's white noise alone
    # (the bias cancels), so the refinement ties each image's rotation to the next one's by
    # the priors' relative rotation (Huber, per axis; 0: off). Without it a run of images
    # can tilt against its neighbours with a matching shift (a nadir camera over flat ground
    # sees nearly the same image): the dense 1000-image survey's first refinement left images
    # 304-362 at 3.7 deg median (8 deg max) rotation error and 3.7 m position error, with
    # 5-13 deg jumps between consecutive images whose priors differ by 0.5 deg (median).
    # 1 deg, not the simulator's 0.4 deg of relative noise: as strong, on the dense survey's
    # first refinement, as 0.5 deg (0.46 m both, 0.69 m without), and on 118 images 0.5 deg
    # cost 0.029/0.030 -> 0.038/0.036 m (X/Y) where 1 deg gave 0.028/0.026 m.
    # (In the last refinement only with refine_attitude_model 'priors'; 'bias' has its own.)
    refine_relative_attitude_sigma_deg: float = 1.0
    relative_attitude_max_gap_s: float = 3.0  # consecutive images at most this far apart
    # Weak prior on each tie point: no rank-deficient two-view point. Thousands of them add up,
    # so it must be very weak or they hold the block where it was (they once held it 2 m off).
    landmark_prior_sigma_m: float = 1000.0
    min_triangulation_angle_deg: float = 1.5  # largest ray angle of a track to triangulate it
    max_triangulation_error_px: float = 4.0  # reprojection gate of a new tie point (aligned views)
    bootstrap_triangulation_error_px: float = 60.0  # the same when a view has only its prior pose
    min_resection_points: int = 8  # 2D-3D matches for a resection (PnP RANSAC) of a new image
    resection_ransac_px: float = 4.0  # PnP RANSAC inlier threshold
    resection_max_offset_m: float = 15.0  # a resection farther than this from the prior is wrong
    resection_max_rotation_deg: float = 5.0  # ... or rotated more than this from it
    window_images: int = 3  # newest images adjusted together with their tie points
    window_max_tie_points: int = 900  # tie points of a window at most (bounds the update time)
    window_max_iterations: int = 6  # LM iterations of a window
    global_max_iterations: int = 40  # LM iterations of the global refinement
    # ... which stops when an iteration lowers the cost by less than this fraction. The
    # block's soft modes (a region's roll with a sideways shift of its points) cost little, so
    # 1e-4 stops them early: the real-kernel solve after the wide one ran 0 iterations on the
    # dense 1000-image survey (batch LM on its final tie points: rotation 0.165 -> 0.150 deg at
    # 1e-9, 17 iterations; perfect ties 0.40 -> 0.19 deg). But the pipeline's cuts and splits
    # were tuned on the 1e-4 solutions: at 1e-6 end to end dense 0.126 -> 0.120 m, 0.147 ->
    # 0.157 deg, utility 0.122 -> 0.123 m, 0.125 -> 0.117 deg (noise), and the split test's
    # strips (test_densify) followed the GNSS to 0.35 m instead of 0.19 m (909 tracks split,
    # not 614). So 1e-4 until the cuts are judged on converged blocks.
    global_relative_error_tol: float = 1e-4
    # Rounds of the last refinement: the first judges every observation again against the
    # global solution (3 x RMSE, then solved once more without the rejected); each further
    # round solves the block again on the observations the round before kept and rejects at
    # its own, smaller RMSE. With 2 (session 35) the 1000-image surveys' rotation median
    # went dense 0.049 -> 0.038 deg, utility seed 2 0.068 -> 0.058, seed 0 0.032 as before,
    # the 11 small surveys as before or a few mm better; batch LM from the priors on the kept
    # ties had shown the gap (0.035 / 0.060 deg). 1: the single round.
    last_refinement_rounds: int = 2
    # Observations in the global LM at most (0: no limit); beyond it each image gets an equal
    # share from its longest tracks (the largest share within the limit; the limit was once
    # only divided by the images, and long tracks took the LM to 333k observations at 1000
    # images and +1.3 GB at 3758) and the rest are triangulated again at the adjusted poses.
    # Bounds memory (1000 images x 524 observations, all in: 1.8 GB peak); on 118 images a
    # share of 400 of ~800 per image cost 0.066 vs 0.056 deg median rotation error. 200k
    # instead of 400k on the dense 1000-image survey (process_bag): cameras 0.448 vs 0.439 m
    # (3D, after similarity), rotation 0.334 vs 0.335 deg, peak RSS 1.23 GB; at 3758 images
    # peak RSS 2.52 GB (2.98 GB with 400k and the previous front end), refinement 315 s.
    # Session 15, 400k with the LM converged to 1e-6 (above): batch LM on the dense survey's
    # final tie points 0.150 -> 0.121 deg, but end to end (process_bag) dense 997 -> 990
    # aligned, Z 0.051 -> 0.127 m, utility 0.122 -> 0.213 m (3D), peak RSS 0.91 -> 1.30 GB:
    # not kept.
    refine_max_observations: int = 200_000
    refine_min_share: int = 20  # ... but every image keeps at least this share of its tracks
    # ... a share split evenly over a cells x cells grid of the image: a nadir camera's roll
    # and pitch are held by the perspective of its points far from the centre, and the
    # longest tracks alone may cluster (1: the image's share as a whole).
    refine_share_cells: int = 3
    # ... then the block again in overlapping tiles with every observation each tile sees
    # (Smoother._sweep_tiles; 0 sweeps: off): a core of this fraction of
    # refine_max_observations grown to all of it, the rest of the block fixed.
    refine_tile_sweeps: int = 1
    refine_tile_core_fraction: float = 0.5
    # refine() restarts from the priors when the solution strays from GNSS by more than this
    # (per-axis RMS after the median offset): 998 images in strips of ~100, window by window,
    # drifted to 2-4 m and LM from there stopped at 1-2 m; from the priors it reached 0.04 m.
    refine_restart_gnss_rms_m: float = 1.0
    # ... and starts from the priors right away when the incremental solution strayed more than
    # this before the refinement: 3758 images (20 strips of 186) drifted to 5-9 m; refined from
    # there they ended at 0.54/0.49/0.15 m (within the restart limit), from the priors at
    # 0.07/0.08/0.05 m. (A 300-image survey that strayed 1.5 m refined best from its solution.)
    refine_from_priors_above_m: float = 3.0
    # ... or when the refined attitudes stray from the attitude priors by more than this (median
    # angle over the aligned images; the priors' own error is ~1 deg): over flat ground a common
    # roll of the cameras with a sideways shift of the points is a soft mode the tie points
    # barely resist. 1000-image utility survey: refined from the incremental solution, the
    # first strips ended rolled by 8 deg, the rest by 2.4 deg (1.91 deg median after the
    # similarity); from the priors 0.82 deg.
    refine_restart_attitude_deg: float = 2.0
    min_aligned_observations: int = 6  # tie observations for an image to count as aligned
    post_adjustment_min_px: float = 1.5  # never reject residuals below this (pixel noise)
    post_adjustment_max_rounds: int = 8  # iterations of the 3 x RMSE rejection (paper 2.2.3)
    global_refinement: bool = True  # run the global LM in finish()

    def __post_init__(self) -> None:
        for name in ('pixel_sigma_px', 'line_along_sigma_px', 'line_across_sigma_px',
                     'cauchy_k_sigma', 'gnss_sigma_min_m',
                     'gnss_increment_sigma_m', 'gnss_increment_sigma_up_m',
                     'refine_gnss_increment_sigma_m', 'refine_gnss_increment_sigma_up_m',
                     'refine_gnss_white_sigma_m', 'refine_gnss_white_sigma_up_m',
                     'refine_gnss_walk_m_per_sqrt_s', 'refine_gnss_walk_up_m_per_sqrt_s',
                     'refine_attitude_white_sigma_deg', 'refine_attitude_bias_sigma_deg',
                     'refine_attitude_bias_sigma_yaw_deg', 'refine_attitude_bias_tau_s',
                     'gnss_increment_max_gap_s',
                     'attitude_sigma_min_deg', 'landmark_prior_sigma_m',
                     'max_triangulation_error_px', 'bootstrap_triangulation_error_px',
                     'resection_ransac_px', 'resection_max_offset_m',
                     'resection_max_rotation_deg', 'post_adjustment_min_px',
                     'refine_restart_gnss_rms_m', 'refine_from_priors_above_m',
                     'refine_restart_attitude_deg', 'relative_attitude_max_gap_s'):
            check_range(self, name, 0.0, low_open=True)
        check_range(self, 'refine_relative_attitude_sigma_deg', 0.0, 30.0)
        check_range(self, 'refine_gnss_increment_max_turn_deg', 0.0, 180.0)
        check_choice(self, 'refine_gnss_model', ('walk', 'increments'))
        check_choice(self, 'refine_attitude_model', ('priors', 'bias'))
        check_choice(self, 'line_directions', ('last', 'all', 'none'))
        check_range(self, 'gnss_sigma_scale', 0.1, 100.0)
        check_range(self, 'attitude_sigma_scale', 0.1, 1000.0)
        check_range(self, 'refine_attitude_sigma_scale', 0.1, 1000.0)
        check_range(self, 'min_triangulation_angle_deg', 0.0, 45.0)
        for name in ('min_resection_points', 'window_images', 'window_max_tie_points',
                     'window_max_iterations',
                     'global_max_iterations', 'refine_max_observations', 'refine_min_share',
                     'refine_tile_sweeps', 'refine_share_cells',
                     'min_aligned_observations', 'post_adjustment_max_rounds',
                     'last_refinement_rounds'):
            if isinstance(getattr(self, name), bool) or not isinstance(getattr(self, name), int):
                msg = f'SmootherConfig.{name} must be an integer, got {getattr(self, name)!r}'
                raise ConfigError(msg)
        check_range(self, 'min_resection_points', 4, 10000)
        check_range(self, 'last_refinement_rounds', 1, 10)
        check_range(self, 'window_images', 1, 1000)
        check_range(self, 'window_max_tie_points', 10, 1000000)
        check_range(self, 'window_max_iterations', 1, 1000)
        check_range(self, 'global_max_iterations', 0, 10000)
        check_range(self, 'global_relative_error_tol', 0.0, 1.0)
        check_range(self, 'refine_max_observations', 0, 10**9)
        check_range(self, 'refine_min_share', 1, 10**6)
        check_range(self, 'refine_tile_sweeps', 0, 10)
        check_range(self, 'refine_share_cells', 1, 20)
        check_range(self, 'refine_tile_core_fraction', 0.0, 1.0, low_open=True)
        check_range(self, 'min_aligned_observations', 1, 10000)
        check_range(self, 'post_adjustment_max_rounds', 0, 100)
        check_bool(self, 'gnss_increments_in_refinement', 'global_refinement')


# --- the guided second pass (core/densify.py) ---


@dataclass(frozen=True)
class DensifyConfig:
    """A second matching pass after the global refinement (core/densify.py): image pairs that
    overlap by delta_3 but were never matched (the sliding window had forgotten one of them:
    the middle of the adjacent strip, flown minutes earlier) are matched with the refined
    poses as the prediction, their ties join the tracks (extending or merging them) and the
    block is refined again. It needs the images again: process_bag reads the bag a second
    time; the live node does not run it.
    """

    enabled: bool = True  # run the second pass in finish() when the images come again
    # Only a block that follows the GNSS track can guide (per-axis RMS of block minus GNSS
    # after their median offset, Smoother.gnss_deviation_rms_m): 0.29 and 0.21 m on the
    # 1000-image dense and utility surveys (the pass improved both), 0.94 m on the 3758-image
    # survey, where it cut pair precision from 97.4 to 91.2 % (cameras the same).
    block_gnss_deviation_max_m: float = 0.5  # a block straying more from the GNSS: no pass
    # The axes that deviation is judged on: 'horizontal' (east/north) or '3d'. The pass
    # resolves the rows' horizontal repetition; a block bent in height mis-scales a prediction
    # by (off-nadir tangent) x (height error) only, and the GNSS's height is the loosest
    # (3 m per fix here): the 1000-image utility survey's first block stood 1.4-1.7 m off in
    # height over two stretches (Z 0.68 m RMS, east/north 0.24/0.39 m) and its pass, let run,
    # made no wrong pair there (its wrong pairs sat where the block was off sideways).
    block_gnss_deviation_axes: str = 'horizontal'  # 'horizontal' or '3d'
    # Detached runs, first: the first pass can align a run of images one module off against
    # everything around it (the run's own ties right, all its ties with the block wrong: on
    # the 1000-image utility survey 16 consecutive images, 2.9 % of all pairs). The block then
    # puts the run a module from where the GNSS puts it relative to its neighbours, which GNSS
    # (a common offset and a slow wander) never does. An image whose block-minus-GNSS offset
    # (east/north) is off the running median over ``detach_window_images`` each way by
    # ``detach_deviation_min_m`` or more starts a run, grown over the images next to it off by
    # half that in the same direction; each run is cut loose (Smoother.detach: its tracks with
    # the block split), moved by its median deviation back onto the GNSS and matched to the
    # block again by this pass.
    detach_runs: bool = True
    detach_window_images: int = 30  # running median, images each way (flight order)
    detach_deviation_min_m: float = 0.6  # a module is ~1 m; GNSS increments are decimetres
    detach_step_min_m: float = 0.5  # a break: consecutive deviations differ by this at least
    # ... both limits (and the half-way one) raised where the block itself is noisier against
    # the GNSS: to this many times the median deviation over all images, when that is larger.
    # At 120 m (utility, 40 images, every pair right) the median was 0.30 m and single images
    # 0.6-0.8 m off were cut and left unaligned (7 cuts, 35/40 aligned); on the 1000-image
    # surveys at 40 m the median is far below 0.2 m and nothing changes. 0: off.
    detach_deviation_factor: float = 3.0
    # A strip's free end: the first pass ties adjacent strips only where they meet (the
    # window), so the first strip's start and the last strip's end keep no tie with another
    # strip, and their roll rides on the along-track ties and the attitude priors alone. On
    # utility seed 2 (1000 images) the last strip's last 108 images stood 0.6-0.8 deg about
    # north off the truth before the pass (the rest of that strip -0.2), a step at the last
    # image tied across; the pass predicted their pairs 13-31 px off and matched every one a
    # module (29 px) off, and the refinement moved the strip 0.94 m. Where the median
    # attitude bias (estimate against prior, about east and north) of the first
    # ``free_end_window_images`` untied images steps from that of the last as many tied ones
    # by ``free_end_step_min_deg`` or more, and by ``free_end_noise_factor`` times the noise
    # of such a difference (from the bias's image-to-image scatter: the priors' white noise,
    # 0.3 deg in the simulator, giving 0.5 deg), the pass predicts the free end with the
    # slow part of its bias replaced by the tied side's (its own image-to-image detail kept).
    # 0: off. The tied side is not always the better reference: the 3758-image survey's last
    # strip's free end (124 images) stood 0.36 deg off the truth and 1.06 after (its tied side
    # was the odd one, as utility seed 2's first strip's was: 0.07 -> 0.59 deg relative to the
    # strip beside it), yet both still matched right (3758: cameras the same to the mm, 3747
    # instead of 3746 aligned); utility seed 0, dense 1000 and the small surveys unchanged.
    free_end_window_images: int = 10
    free_end_step_min_deg: float = 0.5
    free_end_noise_factor: float = 3.0
    # Which side of such a step drifted the rule cannot tell (above), so each pair with an
    # image of a re-predicted free end is matched a second time, from the block's own poses,
    # and linked only when the two matches put the pair's two images in the same place (their
    # block differences within ``consensus_tolerance_m``; a module is ~1 m): a prediction the
    # search absorbs gives the same ties either way, a step it cannot absorb gives one of them
    # a module off, and the pair is dropped (``rejected_free_end``) rather than linked on a
    # guess. False: the free end's prediction alone. Off: measured, it drops right pairs
    # where the tied side was right, and the end then drifts without them (utility seed 0:
    # 42 of its free end's 177 pairs dropped, images 940-950 0.7 m off, cameras 0.016 ->
    # 0.091 m in X, rotation 0.032 -> 0.052 deg; seed 2: 240 of 356 dropped, Z 0.031 ->
    # 0.039 m; the 3758-image survey the same).
    free_end_agreement: bool = False
    # ... and again after the pass and its refinement: a run the pass matched to the block a
    # module off again (or one dragged off by a wrong pair it linked) is cut loose the same way
    # and stays so, in rounds each followed by a refinement until a round cuts nothing new (at
    # most this many; 0: off; a run of images cut in an earlier round is not cut again). On
    # the 1000-image surveys' final blocks this detector's runs were the worst cameras
    # (utility: 15 runs, 0.5-1.5 m; dense: 8 runs, 0.3-1.3 m); a cut can leave a run tied to
    # the block by one wrong pair only (utility, one round: images 91-103 held by 103's wrong
    # ties with the next strip, 0.4-1.5 m off). A single image so cut keeps no tie point and
    # is not aligned.
    detach_after_pass_rounds: int = 3
    # ... and then the images left unaligned (a single image cut for good, one the pass
    # could not tie) are predicted from that block and their pairs matched once more, as
    # the pass's own (match_unaligned, without its cut), before the last refinement. Dense
    # 1000: 993 -> 998 aligned (15 pairs of 7 images linked), cameras 0.077/0.042/0.047 ->
    # 0.028/0.038/0.028 m, rotation 0.076 -> 0.049 deg; utility seed 2 and the 11 small
    # surveys the same (nothing of theirs to link). Session 30 measured it only together with
    # a fix of the coarse alignment, which moved the pass itself, and reverted both.
    rematch_after_cut: bool = True
    # The same cut where no pass runs (the live node keeps no images to read again): rounds of
    # the detector after the first refinement (then refined without the increments), then the
    # last refinement with them; 0: off (the one refinement, with the increments). 1000-image
    # utility survey without the pass: pair precision 97.0 -> 99.3 %, cameras 0.201/0.156/0.261
    # -> 0.167/0.157/0.260 m, 998 -> 997 aligned, refinement 249 -> 314 s.
    detach_rounds_without_pass: int = 3
    # Pairs tied against the GNSS: where the first pass tied two strips a row off, the block
    # bends both towards each other, smoothly (no break for the run detector: on the
    # 3758-image survey stretches of adjacent strips 2-3 m off the GNSS in opposite
    # directions). Two images more than ``split_pair_gap_s`` apart (two passes over the
    # ground) that the block ties together but puts apart, relative to each other, otherwise
    # than the GNSS does (east/north) by more than ``split_pair_min_m`` and more than
    # ``split_pair_factor`` times the median of that over all such pairs (the GNSS's wander
    # between strips) have their tracks split between them (Smoother.split_pairs), before the
    # pass (then refined) and in each round of the cut after it or without it.
    split_pairs: bool = True
    split_pair_gap_s: float = 20.0
    split_pair_min_m: float = 1.0
    split_pair_factor: float = 3.0
    # The images the first pass left unaligned get a pose from their priors and the aligned
    # images around them (the block's local offset from the GNSS and attitude bias), and their
    # pairs are planned like any other (dense 1000-image survey: images 0 and 999, low
    # texture, no pair matched in the first pass).
    match_unaligned: bool = True
    # ... and those images and the images of their pairs are described with at least this
    # many SIFT points per megapixel, whatever their lines (PointConfig.
    # min_features_per_megapixel: the strongest weaker points make up the count): the
    # unaligned ones are mostly background over faint ground with 47-75 points. 0: off.
    unaligned_points_per_megapixel: float = 500.0
    # ... and their pairs are tried even when the block strays too far from the GNSS for the
    # rest of the pass (block_gnss_deviation_max_m): a single image has no block to bend.
    unaligned_when_gated: bool = True
    # Pairs: overlap >= delta_3 (footprints from the refined poses at each image's tie height),
    # as in the first pass, and not matched there.
    shared_tracks_max: int = 5  # a pair sharing more tracks than this was matched already
    # The pass in rounds: the first pass ties adjacent strips only by their shared turn (where
    # the window held both), so the block's error between them grows towards their far ends,
    # where it follows the GNSS's wander (3758-image survey: half a module off, and those
    # pairs matched the repetition). Round k of n matches the planned pairs flown closest in
    # time (the shortest 1/(n-k+1) of the gaps between their two images, of the pairs planned
    # now), links them and refines the block before the next round plans again from it: each
    # strip pair is tied from its turn outward. Pairs linked share tracks and are not planned
    # again. 1: one pass.
    pass_rounds: int = 1
    pairs_per_image_max: int = 4  # new pairs of one image at most, best overlap first
    # ... and where the block's relative position of the two images agrees with the GNSS's:
    # GNSS error is mostly a common offset and a slow wander (decimetres between strips), a
    # break in the block (images aligned one module off) is a module.
    gnss_relative_max_m: float = 0.35  # block minus GNSS, b relative to a, east/north at most
    # One-sigma relative error of the refined poses of two images of adjacent strips; the
    # search radius is 3 sigma of the predicted displacement (~14 px, 0.5 m at 40 m), clipped
    # to the range below. Wider (0.3 m, 0.2 deg, 16-48 px): 1000-image utility survey cameras
    # 0.55 m instead of 0.43 m after the similarity (more pairs aligned on the block's errors).
    relative_position_sigma_m: float = 0.15  # refined poses, between the two images
    relative_attitude_sigma_deg: float = 0.1  # refined attitudes, between the two images
    search_radius_min_px: float = 8.0  # coarse alignment search radius at least
    search_radius_max_px: float = 24.0  # ... and at most (a module is ~28 px at 40 m)
    # Where the block puts the two sides of each tie (the two tracks' points, or a track's
    # point and the other image's ray): the pair's median difference is the block's local error
    # between the two images, a tie off that median is matched on a repetition (a module is
    # 1 m; rooftop arrays, where one plane cannot predict both roof and ground).
    shift_max_m: float = 1.5  # a pair whose median 3D difference is larger is not linked
    tie_deviation_max_m: float = 0.4  # a tie farther than this from the median is skipped
    # The pair's median against the medians of the pairs around it (both images within this
    # many images in flight order): the block's error is smooth, a repetition is a module.
    consensus_images: int = 5  # neighbourhood of a pair, images each way on both sides
    consensus_tolerance_m: float = 0.4  # a pair off its neighbours' median by more: dropped
    # ... and against the pairs of a wider neighbourhood: a stretch of several pairs aligned
    # one module off agrees with itself but not with the strips' pairs around it (the GNSS
    # wanders by ~0.1 m over 30 s here, the block with it; a module is 1 m). 0: off.
    consensus_wide_images: int = 30  # the wider neighbourhood (images each way, both sides)
    consensus_wide_tolerance_m: float = 0.5  # a pair off its median by more: dropped
    # Predictions tracked along the strips: a pair is matched with its second image's pose
    # moved by the median east/north block difference of the pairs matched before it around
    # it (both images within this many images in flight order; at least
    # ``track_min_pairs`` of them, the median at most ``track_max_m``). The block's error
    # between two strips grows from where they were tied in the first pass (their shared
    # turn) to 0.3-0.5 m at their far ends (the GNSS's wander between strips flown minutes
    # apart); pairs there were predicted half a module off, and a stretch of them matched the
    # repetition (3758-image survey, strips 5-7 against 8-9). The pass reads the images in
    # flight order, so it meets a strip pair from its tied end first. Off by default: on the
    # first 1800 images of that survey it left a third fewer wrong cross-strip ties (pair
    # precision 96.6 -> 97.7 %) but the cluster stayed and the cameras moved from
    # 0.335/0.088/0.146 to 0.297/0.132/0.244 m; 1000 images: dense 0.165 -> 0.132 m, utility
    # 0.132 -> 0.163 m (rotation 0.151 -> 0.121 deg; session 21, README Limits).
    track_images: int = 0  # the pairs around a pair (images each way, both sides); 0: off
    track_min_pairs: int = 3  # ... at least this many of them, or the block's prediction
    track_max_m: float = 0.6  # a larger median is not used (its pairs may be off themselves)
    # Rooftop arrays: a cross-strip pair's plane cannot predict both the roof and the ground
    # (metres of parallax over the strip spacing), and the surface it misses matches one
    # module off. Ties on tracks higher than this above the pair's ground are not linked
    # (panel tops stand 2.6 m up at most).
    raised_above_ground_m: float = 3.0  # ties on tracks higher above the ground: skipped
    # The ground around an image: the lowest of the 10th-percentile tie heights of the grid
    # cells (this size, m) around its centre (an image over a roof sees only the roof).
    ground_cell_m: float = 25.0  # grid cell of the local ground (m)
    min_ties: int = 12  # a pair with fewer accepted ties is not linked
    # A pair whose ties contradict the tracks (a track already in the other image at another
    # pixel, or two tracks to merge that share an image: two points) is not linked at all.
    conflict_fraction_max: float = 0.2  # contradicting ties of a pair at most (fraction)

    def __post_init__(self) -> None:
        check_bool(self, 'enabled')
        check_range(self, 'block_gnss_deviation_max_m', 0.0, 1000.0, low_open=True)
        check_choice(self, 'block_gnss_deviation_axes', ('horizontal', '3d'))
        check_bool(self, 'detach_runs', 'match_unaligned', 'split_pairs', 'unaligned_when_gated',
                   'free_end_agreement', 'rematch_after_cut')
        check_range(self, 'unaligned_points_per_megapixel', 0.0, 1e6)
        check_range(self, 'detach_window_images', 1, 10**6)
        check_range(self, 'detach_deviation_min_m', 0.0, 1000.0, low_open=True)
        check_range(self, 'detach_step_min_m', 0.0, 1000.0, low_open=True)
        check_range(self, 'detach_deviation_factor', 0.0, 100.0)
        check_range(self, 'free_end_window_images', 1, 10000)
        check_range(self, 'free_end_step_min_deg', 0.0, 180.0)
        check_range(self, 'free_end_noise_factor', 0.0, 100.0)
        check_range(self, 'detach_after_pass_rounds', 0, 100)
        check_range(self, 'detach_rounds_without_pass', 0, 100)
        check_range(self, 'split_pair_min_m', 0.0, 1000.0, low_open=True)
        check_range(self, 'split_pair_factor', 0.0, 1000.0)
        check_range(self, 'split_pair_gap_s', 0.0, 10**6)
        check_range(self, 'shared_tracks_max', 0, 10**6)
        check_range(self, 'pass_rounds', 1, 100)
        check_range(self, 'pairs_per_image_max', 0, 1000)
        check_range(self, 'gnss_relative_max_m', 0.0, 1000.0, low_open=True)
        check_range(self, 'relative_position_sigma_m', 0.0, 100.0, low_open=True)
        check_range(self, 'relative_attitude_sigma_deg', 0.0, 30.0, low_open=True)
        check_range(self, 'search_radius_min_px', 0.0)
        check_range(self, 'search_radius_max_px', 1.0)
        check_range(self, 'shift_max_m', 0.0, 100.0, low_open=True)
        check_range(self, 'tie_deviation_max_m', 0.0, 100.0, low_open=True)
        check_range(self, 'consensus_images', 0, 10**6)
        check_range(self, 'consensus_tolerance_m', 0.0, 100.0, low_open=True)
        check_range(self, 'consensus_wide_images', 0, 10**6)
        check_range(self, 'consensus_wide_tolerance_m', 0.0, 100.0, low_open=True)
        check_range(self, 'track_images', 0, 10**6)
        check_range(self, 'track_min_pairs', 1, 10**6)
        check_range(self, 'track_max_m', 0.0, 100.0, low_open=True)
        check_range(self, 'raised_above_ground_m', 0.0, 1000.0, low_open=True)
        check_range(self, 'ground_cell_m', 0.0, 10000.0, low_open=True)
        check_range(self, 'min_ties', 1, 10**6)
        check_range(self, 'conflict_fraction_max', 0.0, 1.0)

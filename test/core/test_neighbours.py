"""Neighbour selection by footprint overlap (delta_3), cross-strip slots, strips and turns."""

import numpy as np

from pv_thermal_matcher.core.config import CriteriaConfig, NeighbourConfig
from pv_thermal_matcher.core.geometry import CameraIntrinsics, CameraPose, enu_from_optical_dji
from pv_thermal_matcher.core.neighbours import (
    StripTracker,
    predicted_footprint,
    select_neighbours,
    yaw_difference_deg,
)

K = CameraIntrinsics()


def _footprint(east: float, north: float, yaw: float = 0.0) -> np.ndarray:
    pose = CameraPose([east, north, 40.0], enu_from_optical_dji(0.0, -90.0, yaw))
    return predicted_footprint(pose, K, 0.0)


def test_footprint_of_a_nadir_image_has_the_collinearity_size():
    fp = _footprint(0.0, 0.0)
    width = fp[:, 0].max() - fp[:, 0].min()
    height = fp[:, 1].max() - fp[:, 1].min()
    assert np.isclose(width, 40.0 * K.width_px / K.fx_px, rtol=1e-6)
    assert np.isclose(height, 40.0 * K.height_px / K.fy_px, rtol=1e-6)


def test_looking_above_the_horizon_has_no_footprint():
    pose = CameraPose([0.0, 0.0, 40.0], enu_from_optical_dji(0.0, 0.0, 0.0))
    assert predicted_footprint(pose, K, 0.0) is None


def test_neighbours_pass_the_coverage_criterion_best_first():
    # Footprint ~23.3 m wide, ~18.6 m tall: 4 m along track is 78 % overlap, 12 m is 35 %.
    new = _footprint(0.0, 0.0)
    cands = [(1, _footprint(0.0, -4.0), 0), (2, _footprint(0.0, -12.0), 0),
             (3, _footprint(0.0, -8.0), 0), (4, _footprint(200.0, 0.0), 0), (5, None, 0)]
    chosen, rejected = select_neighbours(new, 0, cands)
    assert [c.stamp_ns for c in chosen] == [1, 3]
    assert all(c.overlap >= CriteriaConfig().footprint_overlap_min for c in chosen)
    assert rejected == 1  # stamp 2 overlaps, below delta_3; stamp 4 does not overlap at all


def test_other_strips_get_reserved_slots():
    new = _footprint(0.0, 0.0)
    same = [(i, _footprint(0.0, -1.0 * i), 0) for i in range(1, 6)]
    other = [(100, _footprint(7.0, 0.0, 180.0), 1)]
    chosen, _ = select_neighbours(new, 0, same + other,
                                  NeighbourConfig(max_neighbours=3, min_cross_strip=1))
    assert len(chosen) == 3
    assert [c.stamp_ns for c in chosen if c.cross_strip] == [100]


def test_no_footprint_or_no_candidates_gives_no_neighbours():
    assert select_neighbours(None, 0, [(1, _footprint(0, 0), 0)]) == ([], 0)
    assert select_neighbours(_footprint(0, 0), 0, []) == ([], 0)


def test_strip_tracker_flags_turns_and_counts_strips():
    tracker = StripTracker()
    yaws = [0.0, 0.5, 359.8, 0.2, 45.0, 100.0, 150.0, 180.0, 179.5, 180.3]
    out = [tracker.update(y) for y in yaws]
    strips = [s for s, _ in out]
    turns = [t for _, t in out]
    assert turns == [False, False, False, False, True, True, True, True, False, False]
    assert strips[0] == strips[3] == 0 and strips[-1] > 0
    assert yaw_difference_deg(359.0, 1.0) == 2.0


def test_a_turn_s_heading_steps_are_no_strips():
    tracker = StripTracker()
    # Strip 0 north, a 180 deg turn in two 90 deg steps (two strip ids), strip back south.
    ids = [tracker.update(yaw)[0] for yaw in [0.0] * 5 + [90.0, 180.0] + [180.0] * 4]
    assert ids[-1] == 2 and ids[5] == 1
    assert tracker.strips_flown_since(0) == 1  # strip 0; the turn's id 1 holds no straight image
    assert tracker.strips_flown_since(1) == 0

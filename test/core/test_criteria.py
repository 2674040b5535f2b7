"""The paper's criteria on synthetic truth: length, slope, coordinate difference, reprojection."""

import math

import numpy as np

from pv_thermal_matcher.core import criteria as crit
from pv_thermal_matcher.core.geometry import CameraIntrinsics, CameraPose, enu_from_optical_dji
from pv_thermal_matcher.core.lines import LineFeatures

K = CameraIntrinsics()


def _lines(segments) -> LineFeatures:
    seg = np.asarray(segments, dtype=np.float64)
    return LineFeatures(seg, np.zeros((len(seg), 32), np.uint8))


def test_length_criterion_uses_the_paper_ratio():
    a = _lines([[0, 0, 100, 0], [0, 0, 100, 0]])
    b = _lines([[0, 0, 109, 0], [0, 0, 112, 0]])
    pairs = np.array([[0, 0], [1, 1]])
    assert crit.length_ok(a, b, pairs, 0.1).tolist() == [True, False]


def test_slope_criterion_compares_orientations_so_verticals_behave():
    # Near vertical: slopes +57 and -57 differ hugely, orientations by 2 deg only.
    a = _lines([[0, 0, 1, 57.3], [0, 0, 100, 0], [0, 0, 100, 0]])
    b = _lines([[0, 0, -1, 57.3], [100, 5, 0, 0], [0, 0, 100, 30]])
    pairs = np.array([[0, 0], [1, 1], [2, 2]])
    # Reversed direction (180 deg rotation between strips) is the same orientation.
    assert crit.slope_ok(a, b, pairs, 0.2).tolist() == [True, True, False]


def test_slope_is_skipped_for_turns_and_rotated_pairs():
    assert crit.slope_applies(0.0, 180.5, False, 0.2)
    assert not crit.slope_applies(0.0, 180.5, True, 0.2)
    assert not crit.slope_applies(0.0, 40.0, False, 0.2)


def test_coordinate_difference_rejects_the_odd_displacement():
    rng = np.random.default_rng(0)
    resid = rng.normal(0.0, 0.5, (50, 2)) + [4.0, -3.0]
    resid[7] += [25.0, 0.0]  # one panel over
    ok = crit.coordinate_difference_ok(resid, 3.0, 3.0)
    assert not ok[7] and ok.sum() == 49
    assert crit.coordinate_difference_ok(np.zeros((0, 2)), 3.0, 3.0).shape == (0,)


def test_endpoint_cut_keeps_agreeing_corners_away_from_borders():
    a = _lines([[100, 100, 200, 100], [100, 200, 300, 200], [0.5, 300, 100, 300]])
    b = _lines([[101, 100, 201, 100], [100, 200, 260, 200], [0.5, 300, 100, 300]])
    pairs = np.array([[0, 0], [1, 1], [2, 2]])
    li, end, uva, uvb = crit.endpoint_ties(a, b, pairs, np.eye(3), K, K, 3.0, 4.0)
    got = set(zip(li.tolist(), end.tolist()))
    assert got == {(0, 0), (0, 1), (1, 0), (2, 1)}  # (1, 1) cut short, (2, 0) on the border
    assert np.allclose(uvb[(li == 0) & (end == 1)], [[201, 100]])


def _two_cameras():
    pa = CameraPose([0.0, 0.0, 40.0], enu_from_optical_dji(0.0, -90.0, 0.0))
    pb = CameraPose([0.0, 3.7, 40.0], enu_from_optical_dji(0.0, -90.0, 0.0))
    return pa, pb


def _observe(points, pa, pb):
    uva, _ = pa.project(points, K)
    uvb, _ = pb.project(points, K)
    return uva, uvb


def test_forward_intersection_recovers_points_and_rejects_shifted_matches():
    rng = np.random.default_rng(1)
    pa, pb = _two_cameras()
    pts = np.column_stack([rng.uniform(-8, 8, 60), rng.uniform(-4, 8, 60),
                           rng.uniform(0, 2.0, 60)])
    uva, uvb = _observe(pts, pa, pb)
    x = crit.triangulate(pa, pb, K, K, uva, uvb)
    assert np.allclose(x, pts, atol=1e-6)
    # A whole-module shift along the epipolar line (flight direction) intersects well but
    # lands far above the ground; one across it does not intersect.
    uvb_bad = uvb.copy()
    uvb_bad[:5, 1] -= 28.0
    uvb_bad[5:10, 0] += 28.0
    # The prior of b is 0.6 m and 1 deg off: the criterion refines it from the matches.
    rot_err = enu_from_optical_dji(0.5, -89.2, 0.7)
    prior_b = CameraPose(pb.position_enu_m + [0.4, -0.3, 0.3], rot_err)
    ok, refined = crit.reprojection_ok(pa, prior_b, K, K, uva, uvb_bad, np.full(60, 1.0),
                                       error_max_px=3.0, ground_height_m=0.0, below_m=2.0,
                                       above_m=5.0)
    assert not ok[:10].any()
    assert ok[10:].mean() > 0.95
    assert math.isfinite(float(refined.position_enu_m.sum()))


def test_reprojection_of_nothing_is_empty():
    pa, pb = _two_cameras()
    ok, pose = crit.reprojection_ok(pa, pb, K, K, np.zeros((0, 2)), np.zeros((0, 2)),
                                    np.zeros(0), error_max_px=3.0, ground_height_m=0.0,
                                    below_m=2.0, above_m=5.0)
    assert ok.shape == (0,) and pose is pb


def test_a_pair_aligned_a_module_off_intersects_below_the_ground():
    """A rooftop array 7 m up, matched a module (28 px) off along the flight line: through the
    two priors its ties land metres below the ground; matched right, on the roof."""
    rng = np.random.default_rng(2)
    pa, pb = _two_cameras()
    roof = np.column_stack([rng.uniform(-6, 6, 40), rng.uniform(-2, 6, 40), np.full(40, 7.0)])
    uva, uvb = _observe(roof, pa, pb)
    right = crit.parallax_below_plane_m(pa, pb, crit.raw_tie_height_m(pa, pb, K, K, uva, uvb),
                                        0.0)
    # Above the ground by 7 m: parallax of baseline x 7 / 33 m, negative (not below).
    assert math.isclose(right, -3.7 * 7.0 / 33.0, rel_tol=1e-6)
    off = uvb.copy()
    off[:, 1] -= 34.0  # the next module of the roof array, one period along the flight line
    below = crit.parallax_below_plane_m(pa, pb, crit.raw_tie_height_m(pa, pb, K, K, uva, off),
                                        0.0)
    assert below > 0.4  # the default pair_below_plane_shift_max_m
    assert crit.raw_tie_height_m(pa, pb, K, K, uva[:5], uvb[:5]) is None

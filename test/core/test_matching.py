"""Prior-guided matching kernels on a repetitive synthetic panel grid with known geometry."""

import math

import numpy as np
from synthetic_scenes import panel_grid, textured, warp

from pv_thermal_matcher.core.config import MatchConfig
from pv_thermal_matcher.core.geometry import CameraIntrinsics, CameraPose, apply_homography
from pv_thermal_matcher.core.lines import detect_lines
from pv_thermal_matcher.core.matching import (
    align_image,
    best_two,
    coarse_shift,
    hamming,
    match_lines,
    match_points,
    predicted_mapping,
    prior_sigma_px,
    radius_pairs,
)
from pv_thermal_matcher.core.points import detect_points


def _h_true() -> np.ndarray:
    a = math.radians(1.0)
    return np.array([[math.cos(a), -math.sin(a), 37.0], [math.sin(a), math.cos(a), -12.0],
                     [0.0, 0.0, 1.0]])


def _prior_error(h: np.ndarray, dx: float, dy: float) -> np.ndarray:
    return np.array([[1.0, 0.0, dx], [0.0, 1.0, dy], [0.0, 0.0, 1.0]]) @ h


def test_radius_pairs_equals_brute_force():
    rng = np.random.default_rng(0)
    q, r = rng.uniform(0, 100, (200, 2)), rng.uniform(0, 100, (300, 2))
    r[5] = np.nan
    qi, ri, d = radius_pairs(q, r, 6.0)
    full = np.linalg.norm(q[:, None] - r[None], axis=2)
    expect = set(zip(*np.nonzero(full < 6.0)))
    assert set(zip(qi.tolist(), ri.tolist())) == {(int(a), int(b)) for a, b in expect}
    assert np.allclose(d, full[qi, ri])


def test_best_two_and_hamming():
    best, c1, c2 = best_two(np.array([0, 0, 0, 2]), np.array([4, 5, 6, 1]),
                            np.array([3.0, 1.0, 2.0, 9.0]), 3)
    assert best.tolist() == [5, -1, 1] and c1[0] == 1.0 and c2[0] == 2.0 and np.isinf(c2[2])
    a = np.zeros((2, 32), np.uint8)
    b = a.copy()
    b[1, 0] = 0b1011
    assert hamming(a, b).tolist() == [0, 3]


def test_coarse_shift_recovers_the_prior_error_on_a_repetitive_grid():
    a = panel_grid(seed=1)
    h = _h_true()
    b = warp(a, h)
    shift, score, margin = coarse_shift(align_image(a, 0.5), align_image(b, 0.5),
                                        _prior_error(h, 15.0, -9.0), 40.0, 20.0, 0.5)
    assert np.allclose(shift, [-15.0, 9.0], atol=2.0)
    assert score > 0.5 and margin > 0.0


def test_coarse_shift_of_blank_images_is_zero_and_flagged():
    blank = np.zeros((512, 640), np.uint8)
    shift, score, margin = coarse_shift(blank, blank, np.eye(3), 30.0, 10.0, 0.5)
    assert np.allclose(shift, 0.0) and math.isnan(score) and math.isinf(margin)


def test_gated_line_matches_pick_the_true_panel_not_its_neighbour():
    a = panel_grid(seed=2)
    h = _h_true()
    b = warp(a, h)
    la, lb = detect_lines(a), detect_lines(b)
    pairs = match_lines(la, lb, _prior_error(h, 1.5, -1.0), 8.0, MatchConfig())
    assert len(pairs) > 60
    mapped = apply_homography(h, la.segments_px[pairs[:, 0]].reshape(-1, 2)).reshape(-1, 4)
    mid_a = 0.5 * (mapped[:, :2] + mapped[:, 2:])
    sb = lb.segments_px[pairs[:, 1]]
    d = sb[:, 2:] - sb[:, :2]
    n = np.stack([-d[:, 1], d[:, 0]], axis=1) / np.linalg.norm(d, axis=1, keepdims=True)
    perp = np.abs(np.einsum('ij,ij->i', mid_a - sb[:, :2], n))
    assert (perp < 2.0).mean() > 0.97


def test_gated_point_matches_follow_the_true_mapping():
    a = textured(seed=3)
    h = _h_true()
    b = warp(a, h)
    pa, pb = detect_points(a), detect_points(b)
    pairs = match_points(pa, pb, _prior_error(h, 3.0, 2.0), 8.0, MatchConfig())
    assert len(pairs) > 100
    err = np.linalg.norm(apply_homography(h, pa.uv_px[pairs[:, 0]]) - pb.uv_px[pairs[:, 1]],
                         axis=1)
    assert (err < 2.0).mean() > 0.97


def test_no_features_no_matches():
    empty_l = detect_lines(np.zeros((64, 64), np.uint8))
    empty_p = detect_points(np.zeros((64, 64), np.uint8))
    assert match_lines(empty_l, empty_l, np.eye(3), 8.0, MatchConfig()).shape == (0, 2)
    assert match_points(empty_p, empty_p, np.eye(3), 8.0, MatchConfig()).shape == (0, 2)


def test_predicted_mapping_is_a_translation_for_two_nadir_cameras():
    k = CameraIntrinsics()
    nadir = np.diag([1.0, -1.0, -1.0])  # optical x east, y south, z down
    pa = CameraPose([0.0, 0.0, 40.0], nadir)
    pb = CameraPose([2.0, 0.0, 40.0], nadir)
    h = predicted_mapping(pa, pb, k, k, 0.0)
    centre = np.array([[k.cx_px, k.cy_px]])
    shift = apply_homography(h, centre) - centre
    assert np.allclose(shift, [[-2.0 * k.fx_px / 40.0, 0.0]], atol=1e-6)
    sigma = prior_sigma_px(pa, pb, k, 0.0, 0.5, 1.0)
    assert math.isclose(sigma, math.hypot(k.fx_px * 0.5 / 40.0, k.fx_px * math.radians(1.0)),
                        rel_tol=1e-9)

"""Line features: Canny-supported LSD segments with LBD descriptors."""

import cv2
import numpy as np
import pytest
from synthetic_scenes import panel_grid

from pv_thermal_matcher.core.config import LineConfig
from pv_thermal_matcher.core.errors import ConfigError
from pv_thermal_matcher.core.lines import LBD_BYTES, detect_lines, edge_support, refine_endpoints


def test_panel_edges_become_segments_with_descriptors():
    gray = panel_grid()
    lines = detect_lines(gray)
    assert len(lines) > 100
    assert lines.descriptors.shape == (len(lines), LBD_BYTES)
    assert lines.descriptors.dtype == np.uint8
    # Panel edges are axis-aligned: every segment is near 0 or 90 deg.
    ang = np.degrees(lines.angles_rad()) % 90.0
    assert (np.minimum(ang, 90.0 - ang) < 3.0).mean() > 0.95
    assert (lines.lengths_px() >= LineConfig().min_length_px).all()


def test_segments_outside_the_mask_are_dropped():
    gray = panel_grid()
    mask = np.zeros_like(gray)
    mask[:, :320] = 255
    lines = detect_lines(gray, mask)
    mid_u = 0.5 * (lines.segments_px[:, 0] + lines.segments_px[:, 2])
    assert len(lines) > 30 and (mid_u < 321).all()


def test_max_lines_keeps_the_longest():
    gray = panel_grid()
    # LSD's lengths choose (the ends are refined after the choice)
    few = detect_lines(gray, config=LineConfig(max_lines=10, endpoint_refine_px=0.0))
    all_lines = detect_lines(gray, config=LineConfig(endpoint_refine_px=0.0))
    assert len(few) == 10
    assert few.lengths_px().min() >= np.sort(all_lines.lengths_px())[-10] - 1e-6


def test_blank_image_and_empty_mask_give_no_lines():
    gray = panel_grid()
    assert len(detect_lines(np.zeros((100, 100), np.uint8))) == 0
    assert len(detect_lines(gray, np.zeros_like(gray))) == 0


def test_edge_support_counts_samples_on_edges():
    edges = np.zeros((50, 50), np.uint8)
    edges[10, :] = 255
    seg = np.array([[0.0, 10.0, 49.0, 10.0], [0.0, 30.0, 49.0, 30.0]])
    assert edge_support(seg, edges).tolist() == [1.0, 0.0]


def _blurred_rectangles(rng, n=12, size=(512, 640), blur_px=0.8, noise=1.0):
    """Rotated bright rectangles on a dark ground, antialiased (8x supersampled) and blurred
    like the simulator's optics; returns the image and each rectangle's corners (4, 2)."""
    up = 8
    canvas = np.full((size[0] * up, size[1] * up), 40, np.uint8)
    corners = []
    for k in range(n):
        c = np.array([70.0 + (k % 4) * 150.0, 80.0 + (k // 4) * 160.0]) + rng.uniform(-5, 5, 2)
        a = rng.uniform(0, np.pi)
        d, e = np.array([np.cos(a), np.sin(a)]), np.array([-np.sin(a), np.cos(a)])
        quad = np.array([c + sx * 40 * d + sy * 22 * e for sx, sy in
                         ((-1, -1), (1, -1), (1, 1), (-1, 1))])
        corners.append(quad)
        # pixel centres at integers: (x + 0.5) * up - 0.5 in the supersampled canvas
        pts = np.rint(((quad + 0.5) * up - 0.5) * 16).astype(np.int32)
        cv2.fillPoly(canvas, [pts], 200, lineType=cv2.LINE_8, shift=4)
    img = cv2.resize(canvas, (size[1], size[0]), interpolation=cv2.INTER_AREA).astype(np.float32)
    img = cv2.GaussianBlur(img, (0, 0), blur_px) + rng.normal(0, noise, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8), np.array(corners).reshape(-1, 2)


def _end_errors(lines, corners):
    """Distance (px) from each segment end to the nearest true corner, ends within 4 px."""
    ends = lines.segments_px.reshape(-1, 2)
    dist = np.linalg.norm(ends[:, None, :] - corners[None, :, :], axis=2).min(axis=1)
    return dist[dist < 4.0]


def test_refined_endpoints_sit_on_the_blurred_corners():
    # LSD ends a segment where its aligned gradient fades, up to ~2 px inside a blurred
    # corner depending on direction; the refinement finds the half-level crossing.
    rng = np.random.default_rng(4)
    gray, corners = _blurred_rectangles(rng)
    lsd = detect_lines(gray, config=LineConfig(min_length_px=20, endpoint_refine_px=0.0))
    refined = detect_lines(gray, config=LineConfig(min_length_px=20, endpoint_refine_px=3.5))
    e_lsd, e_ref = _end_errors(lsd, corners), _end_errors(refined, corners)
    assert len(e_ref) >= 0.8 * len(corners)
    assert np.median(e_ref) < 0.35 < np.median(e_lsd), (np.median(e_ref), np.median(e_lsd))
    # The ends move along their segments only: the lines' directions are unchanged.
    assert len(refined) == len(lsd)
    np.testing.assert_allclose(np.cos(refined.angles_rad() - lsd.angles_rad()), 1.0, atol=1e-6)


def test_an_edge_running_off_the_image_keeps_its_end():
    gray = np.full((200, 300), 40, np.uint8)
    gray[60:140, :] = 200  # a band through both borders: its edges have no corner inside
    gray = cv2.GaussianBlur(gray, (0, 0), 0.8)
    seg = np.array([[10.0, 59.5, 120.0, 59.5]])  # ends on a straight edge that goes on
    out = refine_endpoints(gray, seg, 3.5)
    np.testing.assert_array_equal(out, seg)


def test_endpoint_refine_reach_out_of_range_is_refused():
    for bad in (-1.0, 11.0):
        with pytest.raises(ConfigError, match='endpoint_refine_px'):
            LineConfig(endpoint_refine_px=bad)


def _step_edge(position_px: float, vertical: bool, size: int = 120) -> np.ndarray:
    """A blurred step edge at ``position_px`` (pixel centres at integers), area-averaged."""
    sub = (np.arange(8) + 0.5) / 8 - 0.5
    x = np.arange(size, dtype=np.float64)
    profile = np.mean([(x + o) > position_px for o in sub], axis=0)
    img = np.tile(40 + 160 * profile, (size, 1))
    img = cv2.GaussianBlur(img.astype(np.float32), (0, 0), 1.0)
    img = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    return img if vertical else np.ascontiguousarray(img.T)


def test_segments_sit_where_the_camera_model_puts_pixel_centres():
    # LSD detects on the image resampled by 0.8 and scales back without the half pixel: its
    # segments sat 0.125 px left of and above the edge, 0.25 px between opposite headings.
    for vertical in (True, False):
        errors = []
        for position in 55.0 + np.arange(0.0, 5.0, 0.1):  # four periods of the 0.8 resampling
            seg = detect_lines(_step_edge(position, vertical)).segments_px
            assert len(seg) >= 1
            best = seg[np.argmax(np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1]))]
            across = (best[0] + best[2]) / 2 if vertical else (best[1] + best[3]) / 2
            errors.append(across - position)
        assert abs(np.mean(errors)) < 0.02, (vertical, np.mean(errors))
        assert np.max(np.abs(errors)) < 0.25

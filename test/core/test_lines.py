"""Line features: Canny-supported LSD segments with LBD descriptors."""

import numpy as np
from synthetic_scenes import panel_grid

from pv_thermal_matcher.core.config import LineConfig
from pv_thermal_matcher.core.lines import LBD_BYTES, detect_lines, edge_support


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
    few = detect_lines(gray, config=LineConfig(max_lines=10))
    all_lines = detect_lines(gray)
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

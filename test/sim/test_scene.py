"""Scene geometry: ray casting and projection agree, the layout is reproducible and realistic."""

import math

import numpy as np
import pytest

from pv_thermal_matcher.core.errors import ConfigError
from pv_thermal_matcher.sim.scene import (
    KIND_GROUND,
    KIND_PANEL,
    RowGeometry,
    Scene,
    SceneConfig,
    scene_preset,
)
from pv_thermal_matcher.sim.thermal import ThermalModel


def _pixels(n, seed=0):
    return np.random.default_rng(seed).uniform([0, 0], [639, 511], (n, 2))


def test_raycast_then_project_returns_the_pixel(dense_survey):
    truth = dense_survey.truth
    stamp = truth.stamps_ns[1]
    uv = _pixels(2000)
    pts = truth.raycast(stamp, uv)
    back, depth = truth.project(stamp, pts)
    assert np.isfinite(pts).all()
    assert np.abs(back - uv).max() < 1e-6
    assert (depth > 30).all() and (depth < 45).all()


def test_point_seen_in_two_images_is_the_same_surface_point(dense_survey):
    truth = dense_survey.truth
    a, b = truth.stamps_ns[0], truth.stamps_ns[1]
    pts = truth.raycast(a, _pixels(2000, 1))
    vis = truth.visible(b, pts)
    assert vis.mean() > 0.5  # 80 % front overlap, minus occlusion by the panel rows
    uv_b, _ = truth.project(b, pts[vis])
    again = truth.raycast(b, uv_b)
    assert np.abs(again - pts[vis]).max() < 1e-6
    assert (truth.surface_id(a, truth.project(a, pts[vis])[0])
            == truth.surface_id(b, uv_b)).all()


def test_transfer_gives_the_exact_correspondence_or_nan(dense_survey):
    truth = dense_survey.truth
    a, b = truth.stamps_ns[0], truth.stamps_ns[4]  # a straight image and a turn image
    uv = _pixels(500, 4)
    moved = truth.transfer(a, uv, b)
    ok = np.isfinite(moved).all(axis=1)
    assert 0.05 < ok.mean() < 0.95  # partly outside image b
    assert np.array_equal(ok, truth.visible(b, truth.raycast(a, uv)))
    assert np.allclose(truth.raycast(b, moved[ok]), truth.raycast(a, uv[ok]))


def test_panel_hits_lie_on_the_tilted_planes(dense_survey):
    scene = dense_survey.scene
    pose = dense_survey.true_poses[0]
    dirs = pose.rays_enu(_pixels(3000, 2), dense_survey.intrinsics)
    hits = scene.intersect(pose.position_enu_m, dirs)
    pan = hits.kind == KIND_PANEL
    assert pan.mean() > 0.5  # the survey is centred on a dense array
    arr = scene.arrays[int(hits.obj[pan][0])]
    g = arr.geometry
    tilt = math.radians(g.tilt_deg)
    mine = pan & (hits.obj == arr.index)
    # each row stands on the terrain at its centre; the hit's height above it follows the slope
    height = hits.point[mine, 2] - arr.origin_enu_m[2] - arr.row_dz_m[hits.row[mine]]
    assert np.allclose(height, g.low_edge_height_m + hits.w_m[mine] * math.sin(tilt))
    assert (hits.w_m[mine] >= 0).all() and (hits.w_m[mine] <= g.slope_length_m + 1e-9).all()
    ground = hits.point[hits.kind == KIND_GROUND]
    assert np.allclose(ground[:, 2], scene.terrain.height(ground[:, 0], ground[:, 1]), atol=1e-6)
    assert abs(scene.mean_ground_height_m) < 1.0


def test_scene_rebuilds_identically_from_config_and_seed(dense_survey):
    scene = dense_survey.scene
    again = Scene.build(SceneConfig.from_dict(scene.config.to_dict()), scene.seed,
                        scene.extent_en_m)
    pose = dense_survey.true_poses[2]
    dirs = pose.rays_enu(_pixels(500, 3), dense_survey.intrinsics)
    h1 = scene.intersect(pose.position_enu_m, dirs)
    h2 = again.intersect(pose.position_enu_m, dirs)
    assert np.array_equal(h1.surface_id, h2.surface_id)
    fp = h1.t / dense_survey.intrinsics.fx_px
    assert np.array_equal(ThermalModel(scene).shade(h1, dirs, fp),
                          ThermalModel(again).shade(h2, dirs, fp))


def test_dense_and_utility_rows_differ_in_spacing():
    dense, utility = scene_preset('dense').rows, scene_preset('utility').rows
    assert dense.depth_m / dense.row_pitch_m > 0.8  # panels fill most of a dense block
    assert utility.depth_m / utility.row_pitch_m < 0.5  # wide utility-scale spacing


def test_rotated_rows_follow_the_azimuth():
    scene = Scene.build(scene_preset('dense', row_azimuth_deg=150.0), 4, (-30, -30, 30, 30))
    x_ax, _ = scene.arrays[0].axes
    # rows run perpendicular to the facing direction (150 deg: SSE)
    face = np.array([math.sin(math.radians(150)), math.cos(math.radians(150)), 0.0])
    assert abs(float(x_ax @ face)) < 1e-12


def test_invalid_geometry_is_rejected_naming_the_field():
    with pytest.raises(ConfigError, match='row_pitch_m'):
        RowGeometry(row_pitch_m=1.0)
    with pytest.raises(ConfigError, match='layout'):
        scene_preset('desert')

"""Camera model, collinearity, footprints and frames on synthetic truth."""

import math

import numpy as np
import pytest

from pv_thermal_matcher.core.errors import ConfigError, GeometryError
from pv_thermal_matcher.core.geometry import (
    CameraIntrinsics,
    CameraPose,
    EnuFrame,
    apply_homography,
    dji_angles_from_enu_from_optical,
    enu_from_optical_dji,
    footprint_en,
    footprint_overlap,
    intersect_plane,
    matrix_from_quaternion_xyzw,
    plane_homography,
    quaternion_xyzw_from_matrix,
    rotation_angle_deg,
    rotation_from_vector,
    rotation_vector,
)

INTR = CameraIntrinsics()


def _nadir(east_m=0.0, north_m=0.0, up_m=40.0, yaw_deg=0.0, roll_deg=0.0, pitch_deg=-90.0):
    return CameraPose([east_m, north_m, up_m], enu_from_optical_dji(roll_deg, pitch_deg, yaw_deg))


def test_h20t_defaults_match_the_paper():
    assert INTR.width_px == 640 and INTR.height_px == 512
    assert INTR.fx_px == pytest.approx(13.5 / 0.0122873)
    assert (INTR.cx_px, INTR.cy_px) == (319.5, 255.5)


def test_projection_and_plane_intersection_round_trip():
    rng = np.random.default_rng(1)
    pose = _nadir(3.0, -2.0, 41.0, yaw_deg=37.0, roll_deg=2.0, pitch_deg=-87.0)
    uv = rng.uniform([0, 0], [639, 511], size=(50, 2))
    ground = intersect_plane(pose, INTR, uv, height_m=1.5)
    assert np.allclose(ground[:, 2], 1.5)
    back, depth = pose.project(ground, INTR)
    assert np.all(depth > 0)
    assert np.allclose(back, uv, atol=1e-9)


def test_nadir_image_up_points_along_heading():
    for yaw in (0.0, 90.0, 180.0, 271.0):
        pose = _nadir(yaw_deg=yaw)
        assert pose.yaw_deg() == pytest.approx(yaw % 360.0, abs=1e-9)
        # A point ahead of the drone (along the heading) appears above the image centre.
        ahead = np.array([[math.sin(math.radians(yaw)) * 5, math.cos(math.radians(yaw)) * 5, 0]])
        uv, _ = pose.project(ahead, INTR)
        assert uv[0, 1] < INTR.cy_px and uv[0, 0] == pytest.approx(INTR.cx_px, abs=1e-6)


def test_points_behind_the_camera_project_to_nan():
    uv, depth = _nadir().project(np.array([[0.0, 0.0, 50.0]]), INTR)
    assert depth[0] < 0 and np.isnan(uv).all()


def test_plane_homography_maps_like_the_plane_points():
    a = _nadir(0, 0, 40, yaw_deg=10)
    b = _nadir(6, 1, 40.5, yaw_deg=190, roll_deg=1)
    uv_a = np.array([[100.0, 100.0], [320.0, 256.0], [600.0, 480.0]])
    ground = intersect_plane(a, INTR, uv_a, 0.0)
    uv_b, _ = b.project(ground, INTR)
    h = plane_homography(a, b, INTR, INTR, 0.0)
    assert np.allclose(apply_homography(h, uv_a), uv_b, atol=1e-6)


def test_footprint_overlap_of_shifted_images():
    a = footprint_en(_nadir(0, 0), INTR, 0.0)
    width_m = a[:, 0].max() - a[:, 0].min()
    assert width_m == pytest.approx(640 * 40 / INTR.fx_px, rel=1e-6)
    assert footprint_overlap(a, a) == pytest.approx(1.0)
    half = footprint_en(_nadir(width_m / 2, 0), INTR, 0.0)
    assert footprint_overlap(a, half) == pytest.approx(0.5, abs=1e-6)
    far = footprint_en(_nadir(3 * width_m, 0), INTR, 0.0)
    assert footprint_overlap(a, far) == 0.0


def test_footprint_of_a_camera_looking_at_the_sky_is_an_error():
    with pytest.raises(GeometryError):
        footprint_en(_nadir(pitch_deg=10.0), INTR, 0.0)


def test_quaternion_round_trip_and_angle():
    rng = np.random.default_rng(2)
    for _ in range(20):
        q = rng.normal(size=4)
        r = matrix_from_quaternion_xyzw(q)
        assert np.allclose(r @ r.T, np.eye(3), atol=1e-12)
        q2 = quaternion_xyzw_from_matrix(r)
        assert np.allclose(matrix_from_quaternion_xyzw(q2), r, atol=1e-12)
    r0 = enu_from_optical_dji(0, -90, 0)
    assert rotation_angle_deg(r0, enu_from_optical_dji(0, -90, 3)) == pytest.approx(3.0)


@pytest.mark.parametrize('angles', [(0.0, -90.0, 0.0), (1.5, -88.0, 123.0), (-2.0, -45.0, 359.0)])
def test_dji_angles_round_trip(angles):
    r = enu_from_optical_dji(*angles)
    recovered = dji_angles_from_enu_from_optical(r)
    assert np.allclose(recovered, angles, atol=1e-9)
    assert rotation_angle_deg(r, enu_from_optical_dji(*recovered)) < 1e-9


def test_enu_round_trip_and_bad_origin():
    frame = EnuFrame(23.2, 113.3, 30.0)
    enu = np.array([[100.0, -250.0, 12.0], [0.0, 0.0, 0.0]])
    geo = frame.geodetic_from_enu(enu)
    assert np.allclose(frame.enu_from_geodetic(geo[:, 0], geo[:, 1], geo[:, 2]), enu, atol=1e-6)
    with pytest.raises(ConfigError):
        EnuFrame(123.0, 0.0, 0.0)


@pytest.mark.parametrize('vector', [[0.1, -0.2, 0.3], [1e-13, 0.0, 0.0], [0.0, 3.0, 0.0]])
def test_rotation_vectors_round_trip_and_measure_the_angle(vector):
    r = rotation_from_vector(vector)
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(rotation_vector(r), vector, atol=1e-9)
    assert rotation_angle_deg(np.eye(3), r) == pytest.approx(np.degrees(np.linalg.norm(vector)),
                                                            abs=1e-9)

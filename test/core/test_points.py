"""Point features: SIFT on the background mask, at full or reduced scale."""

import cv2
import numpy as np
import pytest
from synthetic_scenes import textured

from pv_thermal_matcher.core.config import PointConfig
from pv_thermal_matcher.core.points import detect_points


def test_sift_finds_points_inside_the_mask_only():
    gray = textured()
    mask = np.zeros_like(gray)
    mask[100:300, 200:500] = 255
    pts = detect_points(gray, mask)
    assert len(pts) > 50
    assert pts.descriptors.shape == (len(pts), 128) and pts.descriptors.dtype == np.uint8
    u, v = pts.uv_px[:, 0], pts.uv_px[:, 1]
    assert (u >= 199).all() and (u <= 500).all() and (v >= 99).all() and (v <= 300).all()


def test_half_scale_keypoints_land_on_full_resolution_pixels():
    gray = textured(seed=1)
    full = detect_points(gray)
    half = detect_points(gray, config=PointConfig(scale=0.5))
    assert len(half) > 20
    # Each half-scale keypoint has a full-scale keypoint close by (same blob).
    d = np.linalg.norm(half.uv_px[:, None, :] - full.uv_px[None, :, :], axis=2).min(axis=1)
    assert np.median(d) < 1.5


def test_shifted_image_gives_shifted_points():
    gray = textured(seed=2)
    shifted = cv2.warpAffine(gray, np.float32([[1, 0, 7], [0, 1, -4]]), gray.shape[::-1],
                             borderMode=cv2.BORDER_REFLECT)
    a, b = detect_points(gray), detect_points(shifted)
    d = np.linalg.norm((a.uv_px + [7, -4])[:, None, :] - b.uv_px[None], axis=2).min(axis=1)
    assert (d < 0.5).mean() > 0.8


def test_blank_image_empty_mask_and_zero_budget_give_no_points():
    gray = textured()
    assert len(detect_points(np.full((80, 80), 9, np.uint8))) == 0
    assert len(detect_points(gray, np.zeros_like(gray))) == 0
    assert len(detect_points(gray, config=PointConfig(max_points=0))) == 0


_FLOOR = PointConfig(min_features_per_megapixel=500.0)


def _faint(gray: np.ndarray, contrast: float = 0.08) -> np.ndarray:
    return (128 + (gray.astype(np.float32) - 128) * contrast).astype(np.uint8)


def test_rich_image_keeps_the_nominal_detection():
    gray = textured(seed=3)
    nominal = detect_points(gray, config=PointConfig(max_points=20000,
                                                     min_features_per_megapixel=0))
    # Detected at the floor threshold, selected by response: exactly OpenCV's own keypoints.
    floor = detect_points(gray, config=PointConfig(max_points=20000,
                                                   min_features_per_megapixel=500.0))
    assert len(nominal) > 1000
    np.testing.assert_array_equal(floor.uv_px, nominal.uv_px)
    np.testing.assert_array_equal(floor.descriptors, nominal.descriptors)


def test_feature_poor_image_is_made_up_with_weaker_keypoints():
    gray = _faint(textured(seed=4))
    nominal = detect_points(gray)
    wanted = round(500.0 * gray.size * 1e-6)
    made_up = detect_points(gray, config=_FLOOR)
    assert len(nominal) < 100
    assert len(made_up) == wanted
    # The nominal keypoints are all kept.
    d = np.linalg.norm(nominal.uv_px[:, None, :] - made_up.uv_px[None], axis=2).min(axis=1)
    assert d.max() < 1e-9
    # Line segments count towards the floor: with enough of them nothing changes.
    assert len(detect_points(gray, config=_FLOOR, lines=wanted - 100)) == 100
    np.testing.assert_array_equal(detect_points(gray, config=_FLOOR, lines=wanted).uv_px,
                                  nominal.uv_px)
    mask = np.zeros_like(gray)
    mask[:, :320] = 255
    half = detect_points(gray, mask, _FLOOR)
    assert len(half) == wanted and (half.uv_px[:, 0] <= 320).all()
    # Off when the floor is not below the nominal threshold.
    same = detect_points(gray, config=PointConfig(min_features_per_megapixel=500.0,
                                                  contrast_threshold_min=0.05))
    np.testing.assert_array_equal(same.uv_px, nominal.uv_px)


def test_weaker_keypoints_are_texture_not_noise():
    gray = _faint(textured(seed=5))
    shifted = cv2.warpAffine(gray, np.float32([[1, 0, -6], [0, 1, 5]]), gray.shape[::-1],
                             borderMode=cv2.BORDER_REFLECT)
    a, b = detect_points(gray, config=_FLOOR), detect_points(shifted, config=_FLOOR)
    assert len(a) > 150 and len(b) > 150
    d = np.linalg.norm((a.uv_px + [-6, 5])[:, None, :] - b.uv_px[None], axis=2).min(axis=1)
    assert (d < 0.5).mean() > 0.7


def _blobs(rng, n_side=4, size=160):
    """Gaussian blobs (area-averaged over each pixel) at known sub-pixel centres, pixel centres
    at integers."""
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float64)
    img, centres = np.full((size, size), 60.0), []
    step = size // n_side
    for i in range(n_side):
        for j in range(n_side):
            c = np.array([step * (j + 0.5), step * (i + 0.5)]) + rng.uniform(-0.5, 0.5, 2)
            s = rng.uniform(2.0, 3.5)
            sub = (np.arange(4) + 0.5) / 4 - 0.5
            img += 150 * sum(np.exp(-((xx + ox - c[0]) ** 2 + (yy + oy - c[1]) ** 2)
                                    / (2 * s * s)) for oy in sub for ox in sub) / 16
            centres.append(c)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8), np.array(centres)


@pytest.mark.parametrize('scale', [1.0, 0.5])
def test_keypoints_sit_where_the_camera_model_puts_pixel_centres(scale):
    # OpenCV's SIFT returns its keypoints 0.25 px right of and below the blob (its doubled
    # first octave); between images flown in opposite directions that is half a pixel.
    rng, errors = np.random.default_rng(0), []
    for _ in range(10):
        gray, centres = _blobs(rng)
        uv = detect_points(gray, config=PointConfig(scale=scale)).uv_px
        d = np.linalg.norm(uv[None, :, :] - centres[:, None, :], axis=2)
        near = d.min(axis=1) < 1.5
        errors.append(uv[d.argmin(axis=1)[near]] - centres[near])
    errors = np.concatenate(errors)
    assert len(errors) > 100
    assert np.abs(errors.mean(axis=0)).max() < 0.05, errors.mean(axis=0)

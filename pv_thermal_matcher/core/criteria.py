"""The paper's mismatch criteria (2.2.1-2.2.3, 2.3.2) and the line-endpoint cut.

Each function returns a keep mask so the caller can count what each criterion rejected.

* Length (delta_1): longer / shorter - 1 <= delta_1 on raw image lengths (the paper: stable
  altitude, so corresponding segments have equal image lengths).
* Slope (delta_2): the paper compares |slope|, which is equal for corresponding segments under a
  translation or a 180 deg rotation. Slopes explode near vertical, so the orientations are
  compared instead (undirected, modulo 180 deg) with the equivalent tolerance atan(delta_2) =
  11.3 deg; a pair whose headings differ by more than that from 0 / 180 deg (strip-end turns,
  detected from the yaw) skips the criterion, as in the paper.
* Coordinate difference (2.2.3): the residual displacement of each match after the pair's
  mapping must agree with the robust centre of all matches of the pair (median, 1.4826 MAD).
  (Across pairs, the front end also drops a pair whose ties contradict the image's other pairs.)
* Reprojection (delta_4): forward intersection and reprojection. Raw GNSS / attitude errors alone
  exceed 3 px, so the new image's pose is first refined from the pair's surviving matches: a
  RANSAC PnP of the stored image's rays cut at the mean ground (plus feature) height, then PnP
  once more on the intersected inliers (a two-view adjustment with the stored image fixed; the
  scale comes from the plane cut). The error is the SUM of both images' reprojection errors:
  the linear intersection splits a mismatch between the two images, so one image shows only
  half of it. The intersected point must also fall inside a height band around the ground: a
  whole-module shift along the epipolar line intersects perfectly but metres above or below.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from .geometry import CameraIntrinsics, CameraPose
from .lines import LineFeatures


def length_ok(a: LineFeatures, b: LineFeatures, pairs: np.ndarray, ratio_max: float
              ) -> np.ndarray:
    """Keep mask (L,): length ratio of matched segments within 1 + delta_1."""
    if len(pairs) == 0:
        return np.zeros(0, bool)
    la = a.lengths_px()[pairs[:, 0]]
    lb = b.lengths_px()[pairs[:, 1]]
    ratio = np.maximum(la, lb) / np.maximum(np.minimum(la, lb), 1e-9)
    return ratio - 1.0 <= ratio_max


def orientation_difference_deg(a: LineFeatures, b: LineFeatures, pairs: np.ndarray
                               ) -> np.ndarray:
    """Undirected orientation difference (L,) in degrees [0, 90] of matched raw segments."""
    ta = np.degrees(a.angles_rad()[pairs[:, 0]]) % 180.0
    tb = np.degrees(b.angles_rad()[pairs[:, 1]]) % 180.0
    d = np.abs(ta - tb) % 180.0
    return np.minimum(d, 180.0 - d)


def slope_ok(a: LineFeatures, b: LineFeatures, pairs: np.ndarray, slope_difference_max: float
             ) -> np.ndarray:
    """Keep mask (L,): orientations agree within atan(delta_2)."""
    if len(pairs) == 0:
        return np.zeros(0, bool)
    return orientation_difference_deg(a, b, pairs) <= math.degrees(math.atan(slope_difference_max))


def slope_applies(yaw_a_deg: float, yaw_b_deg: float, turn: bool,
                  slope_difference_max: float) -> bool:
    """Whether the slope criterion holds: not a turn image and headings 0 / 180 deg apart."""
    if turn:
        return False
    d = (yaw_a_deg - yaw_b_deg) % 180.0
    return min(d, 180.0 - d) <= math.degrees(math.atan(slope_difference_max))


def coordinate_difference_ok(residuals_px: np.ndarray, sigmas: float, floor_px: float
                             ) -> np.ndarray:
    """Keep mask (K,) of residual displacements (K, 2) or (K,) consistent with their median."""
    r = np.asarray(residuals_px, dtype=np.float64)
    if len(r) == 0:
        return np.zeros(0, bool)
    r = r.reshape(len(r), -1)
    centre = np.median(r, axis=0)
    dev = np.linalg.norm(r - centre, axis=1)
    if len(r) < 4:
        return dev <= floor_px
    mad = 1.4826 * float(np.median(dev))
    return dev <= max(floor_px, sigmas * mad)


def endpoint_ties(a: LineFeatures, b: LineFeatures, pairs: np.ndarray, h_ab: np.ndarray,
                  intrinsics_a: CameraIntrinsics, intrinsics_b: CameraIntrinsics,
                  tolerance_px: float, margin_px: float
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Cut matched segments into endpoint tie points.

    An end (start or end of b's directed segment) is a tie point when a's corresponding end,
    mapped into b, lies within ``tolerance_px`` along the line of b's end and neither end touches
    an image border (a border cuts the segment, so that end is not a physical corner). The tie's
    pixels are the detected endpoints in each image, never a projection.

    Returns (pair index (T,), end (T,) 0=start 1=end, uv_a (T, 2), uv_b (T, 2)).
    """
    from .geometry import apply_homography

    if len(pairs) == 0:
        return np.zeros(0, int), np.zeros(0, int), np.zeros((0, 2)), np.zeros((0, 2))
    sa = a.segments_px[pairs[:, 0]].reshape(-1, 2, 2)
    sb = b.segments_px[pairs[:, 1]].reshape(-1, 2, 2)
    mapped = apply_homography(h_ab, sa.reshape(-1, 2)).reshape(-1, 2, 2)
    gap = np.linalg.norm(mapped - sb, axis=2)  # (L, 2): start-start and end-end
    inside_a = intrinsics_a.contains(sa.reshape(-1, 2), margin_px).reshape(-1, 2)
    inside_b = intrinsics_b.contains(sb.reshape(-1, 2), margin_px).reshape(-1, 2)
    ok = (gap <= tolerance_px) & inside_a & inside_b
    li, end = np.nonzero(ok)
    return li, end, sa[li, end], sb[li, end]


def _rt(pose: CameraPose) -> tuple[np.ndarray, np.ndarray]:
    r_cw = pose.enu_from_optical.T
    return r_cw, -r_cw @ pose.position_enu_m


def _pose(rvec: np.ndarray, tvec: np.ndarray) -> CameraPose:
    r_cw, _ = cv2.Rodrigues(rvec)
    return CameraPose(-r_cw.T @ tvec.reshape(3), r_cw.T)


def refine_pose(pose_a: CameraPose, pose_b: CameraPose, intrinsics_a: CameraIntrinsics,
                intrinsics_b: CameraIntrinsics, uv_a: np.ndarray, uv_b: np.ndarray,
                heights_m: np.ndarray) -> CameraPose:
    """b's pose refined from matches with a held fixed (see module doc); b's input pose when the
    matches cannot support it (fewer than 6, degenerate)."""
    if len(uv_a) < 6:
        return pose_b
    # Per-match plane heights: cut each ray at its own plane.
    d = pose_a.rays_enu(uv_a, intrinsics_a)
    with np.errstate(divide='ignore', invalid='ignore'):
        t = (heights_m - pose_a.position_enu_m[2]) / d[:, 2]
    x = pose_a.position_enu_m + t[:, None] * d
    ok = np.isfinite(x).all(axis=1) & (t > 0)
    if ok.sum() < 6:
        return pose_b
    k = intrinsics_b.matrix
    r_cw, t_cw = _rt(pose_b)
    rvec, _ = cv2.Rodrigues(r_cw)
    tvec = t_cw.reshape(3, 1).copy()
    # Pass 1, robust: the plane cut is wrong by the features' height (metres of parallax), and
    # repetition outliers are still in, so a loose RANSAC threshold.
    found, rvec, tvec, inliers = cv2.solvePnPRansac(
        x[ok], uv_b[ok].astype(np.float64), k, None, rvec, tvec, useExtrinsicGuess=True,
        iterationsCount=200, reprojectionError=8.0, confidence=0.999,
        flags=cv2.SOLVEPNP_ITERATIVE)
    if not found or inliers is None or len(inliers) < 6:
        return pose_b
    refined = _pose(rvec, tvec)
    # Pass 2 on intersected inliers: removes the plane assumption's height error.
    idx = np.nonzero(ok)[0][inliers.ravel()]
    x2 = triangulate(pose_a, refined, intrinsics_a, intrinsics_b, uv_a[idx], uv_b[idx])
    err = reprojection_errors(pose_a, refined, intrinsics_a, intrinsics_b, uv_a[idx], uv_b[idx],
                              x2)
    good = np.isfinite(x2).all(axis=1) & (err <= 2.0 * max(1.0, float(np.median(err))))
    if good.sum() >= 6:
        found, rvec2, tvec2 = cv2.solvePnP(x2[good], uv_b[idx][good].astype(np.float64), k, None,
                                           rvec.copy(), tvec.copy(), useExtrinsicGuess=True,
                                           flags=cv2.SOLVEPNP_ITERATIVE)
        if found:
            refined = _pose(rvec2, tvec2)
    if not np.isfinite(refined.position_enu_m).all():
        return pose_b
    return refined


def triangulate(pose_a: CameraPose, pose_b: CameraPose, intrinsics_a: CameraIntrinsics,
                intrinsics_b: CameraIntrinsics, uv_a: np.ndarray, uv_b: np.ndarray) -> np.ndarray:
    """Forward intersection (linear, two views): ENU points (K, 3); NaN where degenerate."""
    if len(uv_a) == 0:
        return np.zeros((0, 3))
    ra, ta = _rt(pose_a)
    rb, tb = _rt(pose_b)
    pa = intrinsics_a.matrix @ np.hstack([ra, ta.reshape(3, 1)])
    pb = intrinsics_b.matrix @ np.hstack([rb, tb.reshape(3, 1)])
    xh = cv2.triangulatePoints(pa, pb, uv_a.T.astype(np.float64), uv_b.T.astype(np.float64))
    with np.errstate(divide='ignore', invalid='ignore'):
        x = (xh[:3] / xh[3]).T
    x[~np.isfinite(x).all(axis=1)] = np.nan
    return x


def reprojection_errors(pose_a: CameraPose, pose_b: CameraPose, intrinsics_a: CameraIntrinsics,
                        intrinsics_b: CameraIntrinsics, uv_a: np.ndarray, uv_b: np.ndarray,
                        points_enu_m: np.ndarray) -> np.ndarray:
    """Sum of the two images' reprojection errors (K,) in px; inf where undefined.

    The linear intersection splits a mismatch across the epipolar line between both images, so
    either image alone shows about half of it; the sum is the whole inconsistency.
    """
    if len(uv_a) == 0:
        return np.zeros(0)
    pa, _ = pose_a.project(points_enu_m, intrinsics_a)
    pb, _ = pose_b.project(points_enu_m, intrinsics_b)
    e = np.linalg.norm(pa - uv_a, axis=1) + np.linalg.norm(pb - uv_b, axis=1)
    e[~np.isfinite(e)] = np.inf
    return e


def reprojection_check(pose_a: CameraPose, pose_b: CameraPose, intrinsics_a: CameraIntrinsics,
                       intrinsics_b: CameraIntrinsics, uv_a: np.ndarray, uv_b: np.ndarray, *,
                       error_max_px: float, ground_height_m: float, below_m: float,
                       above_m: float) -> np.ndarray:
    """Keep mask (K,): forward intersection with the given (refined) poses reprojects within
    ``error_max_px`` (sum over both images) and lands in the height band around the ground."""
    if len(uv_a) == 0:
        return np.zeros(0, bool)
    x = triangulate(pose_a, pose_b, intrinsics_a, intrinsics_b, uv_a, uv_b)
    err = reprojection_errors(pose_a, pose_b, intrinsics_a, intrinsics_b, uv_a, uv_b, x)
    h = x[:, 2] - ground_height_m
    with np.errstate(invalid='ignore'):
        band = (h >= -below_m) & (h <= above_m)
    return (err <= error_max_px) & band


def reprojection_ok(pose_a: CameraPose, pose_b: CameraPose, intrinsics_a: CameraIntrinsics,
                    intrinsics_b: CameraIntrinsics, uv_a: np.ndarray, uv_b: np.ndarray,
                    heights_m: np.ndarray, *, error_max_px: float, ground_height_m: float,
                    below_m: float, above_m: float, refine: bool = True
                    ) -> tuple[np.ndarray, CameraPose]:
    """Keep mask (K,) of the reprojection criterion and the refined pose of b it used
    (``refine=False``: b's input pose as it is)."""
    if len(uv_a) == 0:
        return np.zeros(0, bool), pose_b
    refined = (refine_pose(pose_a, pose_b, intrinsics_a, intrinsics_b, uv_a, uv_b, heights_m)
               if refine else pose_b)
    return reprojection_check(pose_a, refined, intrinsics_a, intrinsics_b, uv_a, uv_b,
                              error_max_px=error_max_px, ground_height_m=ground_height_m,
                              below_m=below_m, above_m=above_m), refined


def raw_tie_height_m(pose_a: CameraPose, pose_b: CameraPose, intrinsics_a: CameraIntrinsics,
                     intrinsics_b: CameraIntrinsics, uv_a: np.ndarray, uv_b: np.ndarray
                     ) -> float | None:
    """Median height (ENU up, m) of a pair's ties intersected with the poses as given (the raw
    priors: see ``CriteriaConfig.pair_below_plane_shift_max_m``). None: fewer than 6 ties
    intersect."""
    x = triangulate(pose_a, pose_b, intrinsics_a, intrinsics_b, uv_a, uv_b)
    heights = x[np.isfinite(x).all(axis=1), 2]
    return float(np.median(heights)) if len(heights) >= 6 else None


def parallax_below_plane_m(pose_a: CameraPose, pose_b: CameraPose, tie_height_m: float,
                           plane_height_m: float) -> float | None:
    """How far below the plane ties at ``tie_height_m`` (``raw_tie_height_m``) lie, as the
    parallax it takes (m, on the ground: baseline x depth below the plane / height of the
    cameras above the ties; positive below). None when the cameras are not above the ties."""
    baseline = float(np.linalg.norm((pose_b.position_enu_m - pose_a.position_enu_m)[:2]))
    above = 0.5 * (pose_a.position_enu_m[2] + pose_b.position_enu_m[2]) - tie_height_m
    if not above > 0.0:
        return None
    return baseline * (plane_height_m - tie_height_m) / above

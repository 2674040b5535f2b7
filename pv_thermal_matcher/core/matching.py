"""Prior-guided pair matching: predicted mapping, coarse alignment, gated descriptor matching.

Every panel looks like its neighbour, so nearest-descriptor matching picks whole-module and
whole-row shifts (platform.md: 4 % correct). The prior geometry resolves it:

1. Predicted mapping: the ground-plane homography between the two images from their poses (the
   smoother's estimate of the stored image when present, the GNSS/attitude prior otherwise), at
   the mean ground height plus the features' typical height.
2. Coarse alignment: the prior's error (metres of GNSS, about a degree of attitude) is tens of
   pixels, larger than a module. The stored image, warped by the predicted mapping, is
   correlated with the new one over a search radius sized to the prior's 3-sigma uncertainty;
   the whole image (row ends, roads, shadows, hot modules) is not periodic even where single
   features are, so the correlation peak closest to the prior is the true shift.
3. Gated matching: each feature is matched only to features predicted within a few pixels of it,
   with a ratio test among the candidates inside the gate (two look-alikes in the gate means
   ambiguity, not a match). Lines are gated by directed angle and perpendicular distance.
4. Refinement: a MAGSAC homography per feature family (lines lie on panels, points mostly on the
   ground: a single plane ignores panel height) corrects the residual rotation, then the gate is
   applied again, tighter, around the refined mapping.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import cv2
import numpy as np

from .config import MatchConfig
from .geometry import CameraIntrinsics, CameraPose, apply_homography, plane_homography
from .lines import LineFeatures
from .points import PointFeatures

_POPCOUNT = np.array([bin(i).count('1') for i in range(256)], dtype=np.uint16)
#: Weight of the Gaussian prior on the coarse shift, in correlation units per sigma squared.
PRIOR_WEIGHT = 0.02


@dataclass(frozen=True)
class PairMatches:
    """Matches between a stored image (a) and the new image (b).

    ``points`` (K, 2) int: indices into a's and b's point features; ``lines`` (L, 2) int: indices
    into a's and b's line features. ``h_ab`` (3, 3): the refined mapping a -> b used for lines
    (``h_ab_points`` for points). ``shift_px`` (2,): coarse-alignment correction (full-resolution
    pixels); ``align_score``: its normalised correlation (nan when not run).
    """

    points: np.ndarray
    lines: np.ndarray
    h_ab: np.ndarray
    h_ab_points: np.ndarray
    shift_px: np.ndarray
    align_score: float
    candidate_points: int = 0
    candidate_lines: int = 0
    align_margin: float = float('inf')

    @staticmethod
    def empty(h_ab: np.ndarray | None = None) -> PairMatches:
        h = np.eye(3) if h_ab is None else h_ab
        return PairMatches(np.zeros((0, 2), int), np.zeros((0, 2), int), h, h, np.zeros(2),
                           float('nan'))


def hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise Hamming distances (K,) of two uint8 descriptor arrays (K, B)."""
    return _POPCOUNT[np.bitwise_xor(a, b)].sum(axis=1)


def radius_pairs(query_xy: np.ndarray, ref_xy: np.ndarray,
                 radius: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """All (query, ref) index pairs closer than ``radius`` and their distances, via a grid hash.

    query_xy (N, 2), ref_xy (M, 2) float; NaN rows never pair. Returns (qi, ri, dist) (K,).
    """
    empty = (np.zeros(0, int), np.zeros(0, int), np.zeros(0))
    ok_r = np.isfinite(ref_xy).all(axis=1)
    ok_q = np.isfinite(query_xy).all(axis=1)
    if not ok_r.any() or not ok_q.any() or radius <= 0:
        return empty
    r_idx = np.nonzero(ok_r)[0]
    q_idx = np.nonzero(ok_q)[0]
    cell = float(radius)
    rc = np.floor(ref_xy[r_idx] / cell).astype(np.int64)
    qc = np.floor(query_xy[q_idx] / cell).astype(np.int64)
    off = 1 << 20
    rkey = (rc[:, 0] + off) * (2 * off) + (rc[:, 1] + off)
    order = np.argsort(rkey, kind='stable')
    rkey_sorted = rkey[order]
    qs, rs = [], []
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            key = (qc[:, 0] + dx + off) * (2 * off) + (qc[:, 1] + dy + off)
            lo = np.searchsorted(rkey_sorted, key, 'left')
            hi = np.searchsorted(rkey_sorted, key, 'right')
            n = hi - lo
            if n.sum() == 0:
                continue
            q_rep = np.repeat(np.arange(len(q_idx)), n)
            start = np.repeat(lo - np.cumsum(n) + n, n)
            pos = np.arange(n.sum()) + start
            qs.append(q_rep)
            rs.append(order[pos])
    if not qs:
        return empty
    qi = q_idx[np.concatenate(qs)]
    ri = r_idx[np.concatenate(rs)]
    d = np.linalg.norm(query_xy[qi] - ref_xy[ri], axis=1)
    keep = d < radius
    return qi[keep], ri[keep], d[keep]


def best_two(qi: np.ndarray, ri: np.ndarray, cost: np.ndarray,
             n_query: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per query: best ref index (-1 = none), its cost and the second-best cost (inf if none)."""
    best_r = np.full(n_query, -1, dtype=int)
    best_c = np.full(n_query, np.inf)
    second_c = np.full(n_query, np.inf)
    if len(qi) == 0:
        return best_r, best_c, second_c
    order = np.lexsort((cost, qi))
    qo, ro, co = qi[order], ri[order], cost[order]
    first = np.ones(len(qo), bool)
    first[1:] = qo[1:] != qo[:-1]
    best_r[qo[first]] = ro[first]
    best_c[qo[first]] = co[first]
    second = np.zeros(len(qo), bool)
    second[1:] = (~first[1:]) & first[:-1]
    second_c[qo[second]] = co[second]
    return best_r, best_c, second_c


def select_mutual(qi: np.ndarray, ri: np.ndarray, cost: np.ndarray, n_query: int, n_ref: int,
                  cost_max: float, ratio: float) -> np.ndarray:
    """Matches (K, 2) [ref index, query index] among candidate pairs: best cost per query below
    ``cost_max``, ``ratio`` test against the query's second candidate, and mutual best."""
    best_r, best_c, second_c = best_two(qi, ri, cost, n_query)
    back_q, _, _ = best_two(ri, qi, cost, n_ref)
    sel = np.nonzero((best_r >= 0) & (best_c <= cost_max) & (best_c < ratio * second_c))[0]
    ref = best_r[sel]
    mutual = back_q[ref] == sel
    return np.stack([ref[mutual], sel[mutual]], axis=1)


def prior_sigma_px(pose_a: CameraPose, pose_b: CameraPose, intrinsics: CameraIntrinsics,
                   ground_height_m: float, position_sigma_m: float,
                   attitude_sigma_deg: float) -> float:
    """One-sigma error (px) of the predicted displacement between two images from their priors'
    position (metres, combined) and attitude (degrees, combined) sigmas."""
    altitude = max(1.0, 0.5 * (pose_a.position_enu_m[2] + pose_b.position_enu_m[2])
                   - ground_height_m)
    f = 0.5 * (intrinsics.fx_px + intrinsics.fy_px)
    return math.hypot(f * position_sigma_m / altitude, f * math.radians(attitude_sigma_deg))


def predicted_mapping(pose_a: CameraPose, pose_b: CameraPose, intrinsics_a: CameraIntrinsics,
                      intrinsics_b: CameraIntrinsics, plane_height_m: float) -> np.ndarray | None:
    """Plane homography a -> b (3, 3) at ``plane_height_m``, or None when undefined."""
    try:
        h = plane_homography(pose_a, pose_b, intrinsics_a, intrinsics_b, plane_height_m)
    except Exception:  # GeometryError or a singular matrix: no prediction, no pair
        return None
    return h if np.isfinite(h).all() else None


def _tiled_correlation(warped: np.ndarray, valid: np.ndarray, b: np.ndarray, r: int,
                       tiles: int, valid_min: float = 0.5) -> np.ndarray | None:
    """Mean over tiles of the zero-mean normalised correlation surfaces (2r+1, 2r+1).

    A tall object (a tree, a building) moves by metres of parallax against the ground; in one
    global correlation its high-contrast blob wins. Averaging per-tile surfaces gives every
    region one vote, so the scene's majority (ground and panels) decides the shift.
    """
    h, w = b.shape
    search = cv2.copyMakeBorder(b, r, r, r, r, cv2.BORDER_REFLECT)
    total = np.zeros((2 * r + 1, 2 * r + 1), np.float32)
    used = 0
    ys = np.linspace(0, h, tiles + 1).astype(int)
    xs = np.linspace(0, w, tiles + 1).astype(int)
    for y0, y1 in zip(ys[:-1], ys[1:]):
        for x0, x1 in zip(xs[:-1], xs[1:]):
            tile_valid = valid[y0:y1, x0:x1] > 0
            if tile_valid.mean() < valid_min:
                continue
            templ = warped[y0:y1, x0:x1].copy()
            # Outside a's warped footprint: the tile's own mean, which adds nothing to the
            # zero-mean correlation (rotated pairs at strip ends keep their partial tiles).
            templ[~tile_valid] = float(templ[tile_valid].mean())
            if templ.std() < 2.0:
                continue
            win = search[y0:y1 + 2 * r, x0:x1 + 2 * r]
            res = cv2.matchTemplate(win, templ, cv2.TM_CCOEFF_NORMED)
            total += np.maximum(res, 0.0)
            used += 1
    return total / used if used else None


def align_image(gray: np.ndarray, scale: float) -> np.ndarray:
    """The downsampled grey image (round(H * scale), round(W * scale)) uint8 the coarse
    alignment works on; the window stores only this, not the full image."""
    if scale == 1.0:
        return gray
    return cv2.resize(gray, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)


def coarse_shift(small_a: np.ndarray, small_b: np.ndarray, h_ab: np.ndarray, radius_px: float,
                 sigma_px: float, scale: float, tiles: int = 4, excl_px: float = 12.0
                 ) -> tuple[np.ndarray, float, float]:
    """Residual shift (2,) in full-resolution pixels that best aligns a warped by ``h_ab`` with b,
    its normalised correlation, and the score margin over the best shift farther than
    ``excl_px`` from it; (0, nan, inf) when the overlap has no texture.

    small_a, small_b: :func:`align_image` of the two images at ``scale``; ``h_ab`` maps
    full-resolution pixels. The score is the correlation minus a
    weak Gaussian prior on the shift (sigma_px), so between near-equal repetition peaks the one
    the prior expects wins.
    """
    s = np.diag([scale, scale, 1.0])
    h_small = s @ h_ab @ np.linalg.inv(s)
    a, b = small_a.astype(np.float32), small_b.astype(np.float32)
    hb, wb = b.shape
    r = max(1, int(math.ceil(radius_px * scale)))
    warped = cv2.warpPerspective(a, h_small, (wb, hb), flags=cv2.INTER_LINEAR, borderValue=0.0)
    inside = cv2.warpPerspective(np.ones_like(a), h_small, (wb, hb), flags=cv2.INTER_NEAREST,
                                 borderValue=0.0)
    valid = cv2.erode((inside > 0.5).astype(np.uint8), np.ones((5, 5), np.uint8))
    if valid.sum() < 400:
        return np.zeros(2), float('nan'), float('inf')
    if b.std() < 1.0:
        return np.zeros(2), float('nan'), float('inf')
    res = _tiled_correlation(warped, valid, b, r, tiles)
    if res is None:
        return np.zeros(2), float('nan'), float('inf')
    dy, dx = np.mgrid[0:res.shape[0], 0:res.shape[1]]
    d2 = ((dx - r) ** 2 + (dy - r) ** 2) / max(1e-6, (sigma_px * scale) ** 2)
    score = res - PRIOR_WEIGHT * d2
    iy, ix = np.unravel_index(int(np.argmax(score)), score.shape)
    sub = np.zeros(2)
    # Parabolic sub-pixel peak on the correlation itself.
    for k, (i, n) in enumerate(((ix, res.shape[1]), (iy, res.shape[0]))):
        if 0 < i < n - 1:
            lo, mid, hi = ((res[iy, i - 1], res[iy, i], res[iy, i + 1]) if k == 0
                           else (res[i - 1, ix], res[i, ix], res[i + 1, ix]))
            den = lo - 2 * mid + hi
            if den < 0:
                sub[k] = 0.5 * (lo - hi) / den
    shift_small = np.array([ix - r + sub[0], iy - r + sub[1]])
    # Runner-up outside the gate around the peak: a repetition shift that scores almost as
    # well makes the alignment ambiguous.
    far = (dx - ix) ** 2 + (dy - iy) ** 2 > (excl_px * scale) ** 2
    margin = float(score[iy, ix] - score[far].max()) if far.any() else float('inf')
    return shift_small / scale, float(res[iy, ix]), margin


def search_radius_px(sigma_px: float, config: MatchConfig) -> float:
    """Coarse search radius: 3 sigma of the predicted displacement, clipped to the config."""
    return min(config.search_radius_max_px, max(config.search_radius_min_px, 3.0 * sigma_px))


def alignment_score(small_a: np.ndarray, small_b: np.ndarray, h_ab: np.ndarray,
                    sigma_px: float, config: MatchConfig, radius_px: float) -> float:
    """How well the best coarse shift within ``radius_px`` of ``h_ab`` aligns the two images:
    its correlation minus the prior's penalty on the shift (-inf when the overlap has no
    texture). Used to compare predictions made at different plane heights."""
    shift, corr, _ = coarse_shift(small_a, small_b, h_ab, radius_px, sigma_px,
                                  config.align_scale, excl_px=2.0 * config.gate_radius_px)
    if not math.isfinite(corr):
        return float('-inf')
    return corr - PRIOR_WEIGHT * float(shift @ shift) / max(1e-6, sigma_px ** 2)


def _rotated(h_ab: np.ndarray, angle_rad: float, centre_px: np.ndarray) -> np.ndarray:
    """``h_ab`` followed by a rotation of b's pixels by ``angle_rad`` about ``centre_px``."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    cx, cy = centre_px
    r = np.array([[c, -s, cx - c * cx + s * cy], [s, c, cy - s * cx - c * cy], [0.0, 0.0, 1.0]])
    return r @ h_ab


def _shifted(h_ab: np.ndarray, shift_px: np.ndarray) -> np.ndarray:
    t = np.array([[1.0, 0.0, shift_px[0]], [0.0, 1.0, shift_px[1]], [0.0, 0.0, 1.0]])
    return t @ h_ab


def match_points(a: PointFeatures, b: PointFeatures, h_ab: np.ndarray, gate_px: float,
                 config: MatchConfig) -> np.ndarray:
    """Gated SIFT matches (K, 2) [index in a, index in b]: b's points against a's predicted in b
    within ``gate_px``, ratio test inside the gate, mutual best."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((0, 2), int)
    pred = apply_homography(h_ab, a.uv_px)
    qi, ri, _ = radius_pairs(b.uv_px, pred, gate_px)
    if len(qi) == 0:
        return np.zeros((0, 2), int)
    diff = b.descriptors[qi].astype(np.float32) - a.descriptors[ri].astype(np.float32)
    cost = np.sqrt(np.einsum('ij,ij->i', diff, diff))
    return select_mutual(qi, ri, cost, len(b), len(a), config.point_distance_max,
                         config.point_ratio)


def map_segments(h_ab: np.ndarray, segments_px: np.ndarray) -> np.ndarray:
    """Segments (N, 4) mapped endpoint by endpoint with a homography."""
    if len(segments_px) == 0:
        return np.zeros((0, 4))
    p = apply_homography(h_ab, segments_px.reshape(-1, 2))
    return p.reshape(-1, 4)


def match_lines(a: LineFeatures, b: LineFeatures, h_ab: np.ndarray, gate_px: float,
                config: MatchConfig) -> np.ndarray:
    """Gated LBD matches (L, 2) [index in a, index in b].

    A candidate must have a directed angle within ``line_angle_gate_deg`` of b's segment after
    mapping, both midpoints within ``gate_px`` of the other line, and overlap along the line.
    """
    if len(a) == 0 or len(b) == 0:
        return np.zeros((0, 2), int)
    pa = map_segments(h_ab, a.segments_px)
    ok = np.isfinite(pa).all(axis=1)
    sb = b.segments_px
    db = sb[:, 2:] - sb[:, :2]
    lb = np.maximum(np.hypot(db[:, 0], db[:, 1]), 1e-9)
    ub = db / lb[:, None]
    da = np.where(ok[:, None], pa[:, 2:] - pa[:, :2], 0.0)
    la = np.maximum(np.hypot(da[:, 0], da[:, 1]), 1e-9)
    ua = da / la[:, None]
    # Directed angle first, then exact tests on the surviving pairs only. Written out instead
    # of ``ub @ ua.T``: BLAS would spread this small product over threads that busy-wait.
    cos = ub[:, :1] * ua[:, 0] + ub[:, 1:] * ua[:, 1]
    jb, ia = np.nonzero((cos >= math.cos(math.radians(config.line_angle_gate_deg)))
                        & ok[None, :])
    mb = 0.5 * (sb[jb, :2] + sb[jb, 2:])
    ma = 0.5 * (pa[ia, :2] + pa[ia, 2:])
    near = np.linalg.norm(ma - mb, axis=1) <= gate_px + 0.5 * (la[ia] + lb[jb])
    jb, ia, mb, ma = jb[near], ia[near], mb[near], ma[near]
    u_b, u_a = ub[jb], ua[ia]
    rel = ma - sb[jb, :2]  # a's midpoint relative to b's start
    perp_a = np.abs(rel[:, 0] * u_b[:, 1] - rel[:, 1] * u_b[:, 0])
    along = rel[:, 0] * u_b[:, 0] + rel[:, 1] * u_b[:, 1]
    rel2 = mb - pa[ia, :2]
    perp_b = np.abs(rel2[:, 0] * u_a[:, 1] - rel2[:, 1] * u_a[:, 0])
    half = 0.5 * la[ia]
    keep = ((perp_a <= gate_px) & (perp_b <= gate_px) & (along + half >= 0)
            & (along - half <= lb[jb]))  # overlap along b's direction
    jb, ia = jb[keep], ia[keep]
    if len(jb) == 0:
        return np.zeros((0, 2), int)
    cost = hamming(b.descriptors[jb], a.descriptors[ia]).astype(np.float64)
    return select_mutual(jb, ia, cost, len(b), len(a), config.line_hamming_max,
                         config.point_ratio)


def line_correspondences(a: LineFeatures, b: LineFeatures, pairs: np.ndarray,
                         h_ab: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Point correspondences (2L, 2) in a and b from line matches: b's endpoints and their feet
    on a's line (found through the current mapping). They constrain the mapping across the line
    exactly and along it not at all beyond the current estimate."""
    if len(pairs) == 0:
        return np.zeros((0, 2)), np.zeros((0, 2))
    h_ba = np.linalg.inv(h_ab)
    sb = b.segments_px[pairs[:, 1]].reshape(-1, 2)
    back = apply_homography(h_ba, sb).reshape(-1, 2, 2)
    sa = a.segments_px[pairs[:, 0]]
    p0, d = sa[:, :2], sa[:, 2:] - sa[:, :2]
    dn = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
    t = np.einsum('lek,lk->le', back - p0[:, None, :], dn)
    feet = p0[:, None, :] + t[..., None] * dn[:, None, :]
    return feet.reshape(-1, 2), sb


def refine_mapping(src: np.ndarray, dst: np.ndarray, h_init: np.ndarray,
                   threshold_px: float) -> np.ndarray:
    """MAGSAC homography src -> dst (3, 3); ``h_init`` when there are too few inliers."""
    if len(src) < 12:
        return h_init
    h, inl = cv2.findHomography(src.astype(np.float64), dst.astype(np.float64), cv2.USAC_MAGSAC,
                                threshold_px, maxIters=2000, confidence=0.999)
    if h is None or inl is None or int(inl.sum()) < 10 or not np.isfinite(h).all():
        return h_init
    # A correction, not a new model: reject if it moves the image centre implausibly far.
    c = np.array([[320.0, 256.0]])
    if np.linalg.norm(apply_homography(h, c) - apply_homography(h_init, c)) > 4 * threshold_px:
        return h_init
    return h / h[2, 2]


def match_pair(a_points: PointFeatures, a_lines: LineFeatures, a_small: np.ndarray,
               b_points: PointFeatures, b_lines: LineFeatures, b_small: np.ndarray, *,
               pose_a: CameraPose, pose_b: CameraPose, intrinsics_a: CameraIntrinsics,
               intrinsics_b: CameraIntrinsics, ground_height_m: float, sigma_px: float,
               config: MatchConfig = MatchConfig(), margin_min: float | None = None
               ) -> PairMatches:
    """Match a stored image a to the new image b guided by their poses (see module doc).

    ``a_small`` / ``b_small``: :func:`align_image` of the two images at ``config.align_scale``.
    ``margin_min`` overrides ``config.align_margin_min`` (stricter at strip-end turns).
    """
    h0 = predicted_mapping(pose_a, pose_b, intrinsics_a, intrinsics_b,
                           ground_height_m + config.feature_height_m)
    if h0 is None:
        return PairMatches.empty()
    radius = search_radius_px(sigma_px, config)
    # The attitude error also rotates the images against each other (a degree is 5-8 px at
    # the corners); config.align_rotations_deg lists the rotations about b's centre to try,
    # the best-correlated one is kept.
    centre = np.array([(intrinsics_b.width_px - 1) / 2.0, (intrinsics_b.height_px - 1) / 2.0])
    best = None
    for angle in config.align_rotations_deg:
        h_rot = _rotated(h0, math.radians(angle), centre)
        shift, score, margin = coarse_shift(a_small, b_small, h_rot, radius, sigma_px,
                                            config.align_scale,
                                            excl_px=2.0 * config.gate_radius_px)
        if best is None or (np.isfinite(score) and not score <= best[2]):
            best = (h_rot, shift, score, margin)
    h0, shift, score, margin = best
    if margin < (config.align_margin_min if margin_min is None else margin_min):
        # Repetition: another shift aligns the images about as well; no match is safer than
        # a whole pair one module off (its ties would spread through the tracks).
        return dataclasses.replace(PairMatches.empty(h0), shift_px=shift, align_score=score,
                                   align_margin=margin)
    h1 = _shifted(h0, shift)
    wide = 1.5 * config.gate_radius_px
    p1 = match_points(a_points, b_points, h1, wide, config)
    l1 = match_lines(a_lines, b_lines, h1, wide, config)
    # Refine per family: lines sit on panels, points mostly on the ground.
    src_l, dst_l = line_correspondences(a_lines, b_lines, l1, h1)
    src_p, dst_p = a_points.uv_px[p1[:, 0]], b_points.uv_px[p1[:, 1]]
    h_all = refine_mapping(np.vstack([src_l, src_p]), np.vstack([dst_l, dst_p]), h1, 4.0)
    h_lines = refine_mapping(src_l, dst_l, h_all, 3.0) if len(src_l) >= 40 else h_all
    h_points = refine_mapping(src_p, dst_p, h_all, 3.0) if len(src_p) >= 20 else h_all
    gate = config.gate_radius_px
    points = match_points(a_points, b_points, h_points, gate, config)
    lines = match_lines(a_lines, b_lines, h_lines, gate, config)
    return PairMatches(points, lines, h_lines, h_points, shift, score,
                       candidate_points=len(points), candidate_lines=len(lines),
                       align_margin=margin)

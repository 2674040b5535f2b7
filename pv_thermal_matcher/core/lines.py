"""Line features of the PV blocks: Canny edges, LSD segments, LBD descriptors (paper 2.2).

LSD runs on the grey image (it needs gradients; on a binary edge map it returns each edge twice);
the Canny map then keeps only segments that lie on real edges, which is the role the paper gives
Canny. LSD's segment direction follows the gradient (the brighter side is on the right), so a
directed segment distinguishes a panel's left edge from its right edge: the matcher compares
directed angles, which halves the repetition it has to resolve.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .config import LineConfig

LBD_BYTES = 32  # LBD descriptors are 256 bits


@dataclass(frozen=True)
class LineFeatures:
    """Segments (N, 4) float64 x1, y1, x2, y2 in pixels (OpenCV convention) and their LBD
    descriptors (N, 32) uint8."""

    segments_px: np.ndarray
    descriptors: np.ndarray

    def __len__(self) -> int:
        return len(self.segments_px)

    @staticmethod
    def empty() -> LineFeatures:
        return LineFeatures(np.zeros((0, 4)), np.zeros((0, LBD_BYTES), np.uint8))

    def lengths_px(self) -> np.ndarray:
        d = self.segments_px[:, 2:] - self.segments_px[:, :2]
        return np.hypot(d[:, 0], d[:, 1])

    def angles_rad(self) -> np.ndarray:
        """Directed angles (N,) in (-pi, pi], image axes (v down)."""
        d = self.segments_px[:, 2:] - self.segments_px[:, :2]
        return np.arctan2(d[:, 1], d[:, 0])


_LSD = None
_LSD_SCALE = 0.8  # LSD's own default: it detects on the image resampled by this factor
# ... and divides its coordinates by the factor without the half pixel of the pixel-centre
# convention ((x + 0.5) / scale - 0.5), so its segments sit 0.5 (1 / scale - 1) = 0.125 px
# left of and above the camera model's (measured: edges at known sub-pixel positions over all
# phases, -0.124 .. -0.130 px in x and y, angle-independent; 0.000 with scale 1). Between
# images flown in opposite directions that was 0.25 px: the endpoint pairs across strips of
# the 1000-image surveys erred -0.25 / -0.26 px in the later image's u and v, within 0.01 px
# of zero between images flown the same way.
_LSD_OFFSET_PX = 0.5 * (1.0 / _LSD_SCALE - 1.0)
_LBD = None


def _detectors():
    global _LSD, _LBD
    if _LSD is None:
        _LSD = cv2.createLineSegmentDetector(cv2.LSD_REFINE_STD, _LSD_SCALE)
        _LBD = cv2.line_descriptor.BinaryDescriptor_createBinaryDescriptor()
    return _LSD, _LBD


def _keyline(i: int, seg: np.ndarray) -> cv2.line_descriptor.KeyLine:
    x1, y1, x2, y2 = (float(v) for v in seg)
    k = cv2.line_descriptor.KeyLine()
    k.startPointX, k.startPointY, k.endPointX, k.endPointY = x1, y1, x2, y2
    k.sPointInOctaveX, k.sPointInOctaveY, k.ePointInOctaveX, k.ePointInOctaveY = x1, y1, x2, y2
    length = float(np.hypot(x2 - x1, y2 - y1))
    k.lineLength = length
    k.angle = float(np.arctan2(y2 - y1, x2 - x1))
    k.octave = 0
    k.class_id = i
    k.pt = ((x1 + x2) / 2.0, (y1 + y2) / 2.0)
    k.size = length
    k.response = 1.0
    k.numOfPixels = max(1, int(length))
    return k


def edge_support(segments_px: np.ndarray, edges: np.ndarray, samples: int = 16) -> np.ndarray:
    """Fraction (N,) of samples along each segment that fall on a non-zero pixel of ``edges``."""
    if len(segments_px) == 0:
        return np.zeros(0)
    t = np.linspace(0.0, 1.0, samples)
    p = segments_px[:, None, :2] + t[None, :, None] * (segments_px[:, None, 2:]
                                                       - segments_px[:, None, :2])
    u = np.clip(np.rint(p[..., 0]).astype(int), 0, edges.shape[1] - 1)
    v = np.clip(np.rint(p[..., 1]).astype(int), 0, edges.shape[0] - 1)
    return (edges[v, u] > 0).mean(axis=1)


_STEP_PX = 0.25  # sampling step along a segment for the endpoint refinement
_START_PX = 1.0  # the walk outward starts this far inside LSD's end (LSD ends short, rarely long)
_INSIDE_PX = (2.0, 6.0)  # the edge's level: its median gradient this far inside each end


def refine_endpoints(gray: np.ndarray, segments_px: np.ndarray, reach_px: float) -> np.ndarray:
    """Segments (N, 4) with each end moved along its line to where the gradient across the line
    falls to half its level inside the segment (bilinear Sobel samples every ``_STEP_PX``, a
    0.75 px running mean), walking outward from ``_START_PX`` inside LSD's end up to
    ``reach_px`` beyond it; an end without that crossing (the edge goes on, or leaves the image)
    stays where LSD put it.

    LSD ends a segment where its pixels' gradient directions stop agreeing, which near a
    blurred corner is 1.5-3 px inside it depending on the direction and the contrast (measured
    on the simulator's images); under any symmetric blur the gradient across a straight edge
    that ends at a corner falls to half at the corner itself."""
    if len(segments_px) == 0 or reach_px <= 0:
        return segments_px
    img = gray.astype(np.float32)
    gx = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3)
    seg = segments_px.reshape(-1, 2, 2)
    d = seg[:, 1] - seg[:, 0]
    length = np.linalg.norm(d, axis=1)
    d = d / np.maximum(length, 1e-9)[:, None]
    normal = np.stack([-d[:, 1], d[:, 0]], axis=1)
    # s: distance outward from the end (negative: inside the segment)
    s = np.arange(-_INSIDE_PX[1], reach_px + 2.0 + 1e-9, _STEP_PX)
    inside = (s >= -_INSIDE_PX[1]) & (s <= -_INSIDE_PX[0])
    walk = (s >= -_START_PX) & (s <= reach_px)
    rows = np.arange(len(seg))
    out = seg.copy()
    for end, outward in ((0, -d), (1, d)):
        q = seg[:, end, None, :] + s[None, :, None] * outward[:, None, :]  # (N, S, 2)
        mx = q[..., 0].astype(np.float32)
        my = q[..., 1].astype(np.float32)
        sx = cv2.remap(gx, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                       borderValue=np.nan)
        sy = cv2.remap(gy, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                       borderValue=np.nan)
        g = np.abs(sx * normal[:, None, 0] + sy * normal[:, None, 1])  # (N, S)
        level = np.median(g[:, inside], axis=1)
        # a 3-sample running mean along the line (0.75 px) against the noise
        gs = np.concatenate([g[:, :1], (g[:, :-2] + g[:, 1:-1] + g[:, 2:]) / 3.0, g[:, -1:]],
                            axis=1)
        gi = gs / level[:, None]
        below = ~(gi >= 0.5) & walk[None, :]  # NaN (off the image) counts as below
        k0 = np.argmax(below, axis=1)  # the first sample below half, walking outward
        k_above = np.maximum(k0 - 1, 0)
        g1, g0 = gi[rows, k0], gi[rows, k_above]
        ok = (below.any(axis=1) & (s[k0] > -_START_PX) & np.isfinite(g1) & np.isfinite(level)
              & (level > 0) & (length > 2 * _INSIDE_PX[1]))
        # ok: a crossing within reach, above half where the walk starts, on the image
        with np.errstate(divide='ignore', invalid='ignore'):
            cross = s[k_above] + (g0 - 0.5) / (g0 - g1) * _STEP_PX
        out[ok, end] = seg[ok, end] + cross[ok, None] * outward[ok]
    return out.reshape(-1, 4)


def detect_lines(gray: np.ndarray, mask: np.ndarray | None = None,
                 config: LineConfig = LineConfig()) -> LineFeatures:
    """Canny + LSD + LBD on ``gray`` (H, W) uint8, keeping segments whose midpoint lies in
    ``mask`` (H, W) uint8 (non-zero = PV). Returns at most ``max_lines`` longest segments."""
    if gray.size == 0 or int(gray.max()) == int(gray.min()):
        return LineFeatures.empty()
    if mask is not None and not mask.any():
        return LineFeatures.empty()
    lsd, lbd = _detectors()
    found = lsd.detect(gray)[0]
    if found is None:
        return LineFeatures.empty()
    seg = found.reshape(-1, 4).astype(np.float64) + _LSD_OFFSET_PX
    length = np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])
    seg = seg[length >= config.min_length_px]
    if mask is not None and len(seg):
        mid = np.rint((seg[:, :2] + seg[:, 2:]) / 2.0).astype(int)
        mid[:, 0] = np.clip(mid[:, 0], 0, gray.shape[1] - 1)
        mid[:, 1] = np.clip(mid[:, 1], 0, gray.shape[0] - 1)
        seg = seg[mask[mid[:, 1], mid[:, 0]] > 0]
    if len(seg) == 0:
        return LineFeatures.empty()
    edges = cv2.Canny(gray, config.canny_low, config.canny_high)
    edges = cv2.dilate(edges, np.ones((3, 3), np.uint8))  # LSD and Canny differ by ~1 px
    seg = seg[edge_support(seg, edges) >= config.edge_support_min]
    if len(seg) == 0:
        return LineFeatures.empty()
    length = np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])
    seg = seg[np.argsort(-length, kind='stable')[:config.max_lines]]
    seg = refine_endpoints(gray, seg, config.endpoint_refine_px)
    keylines, desc = lbd.compute(gray, [_keyline(i, s) for i, s in enumerate(seg)])
    if desc is None or len(keylines) == 0:
        return LineFeatures.empty()
    kept = np.array([k.class_id for k in keylines], dtype=int)
    return LineFeatures(seg[kept], np.ascontiguousarray(desc, dtype=np.uint8))

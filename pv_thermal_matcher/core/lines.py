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
_LBD = None


def _detectors():
    global _LSD, _LBD
    if _LSD is None:
        _LSD = cv2.createLineSegmentDetector(cv2.LSD_REFINE_STD)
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
    seg = found.reshape(-1, 4).astype(np.float64)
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
    keylines, desc = lbd.compute(gray, [_keyline(i, s) for i, s in enumerate(seg)])
    if desc is None or len(keylines) == 0:
        return LineFeatures.empty()
    kept = np.array([k.class_id for k in keylines], dtype=int)
    return LineFeatures(seg[kept], np.ascontiguousarray(desc, dtype=np.uint8))

"""Point features of the background blocks: SIFT (paper 2.3).

Descriptors are stored as uint8 (OpenCV's SIFT values are integers clipped to 0..255), a quarter
of the float32 memory, which keeps the sliding window small.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .config import PointConfig


@dataclass(frozen=True)
class PointFeatures:
    """Keypoints (N, 2) float64 pixels (OpenCV convention) and SIFT descriptors (N, 128) uint8."""

    uv_px: np.ndarray
    descriptors: np.ndarray

    def __len__(self) -> int:
        return len(self.uv_px)

    @staticmethod
    def empty() -> PointFeatures:
        return PointFeatures(np.zeros((0, 2)), np.zeros((0, 128), np.uint8))


_SIFT: dict[tuple, cv2.SIFT] = {}
_OCTAVE_LAYERS = 3  # OpenCV's default; its contrast test is response * layers >= threshold
# OpenCV's SIFT builds its first octave by doubling the image (resize, pixel centres mapped
# centre to centre: x2 = 2 x + 0.5) and halves the keypoints' coordinates back without the
# half pixel, so every keypoint sits 0.25 px right of and below the pixel-centre convention of
# the camera model (measured: blobs at known sub-pixel centres, +0.249 / +0.250 px, std 0.02).
# Within one image that is a shift, but between two images flown in opposite directions it is
# half a pixel, and against the lines of the same image (LSD: lines.py) 0.375 px.
_SIFT_OFFSET_PX = 0.25


def _sift(max_points: int, contrast_threshold: float, edge_threshold: float) -> cv2.SIFT:
    key = (max_points, contrast_threshold, edge_threshold)
    if key not in _SIFT:
        _SIFT[key] = cv2.SIFT_create(nfeatures=max_points, nOctaveLayers=_OCTAVE_LAYERS,
                                     contrastThreshold=contrast_threshold,
                                     edgeThreshold=edge_threshold)
    return _SIFT[key]


def _detect(crop: np.ndarray, mask: np.ndarray | None, config: PointConfig,
            wanted: float) -> tuple[list[cv2.KeyPoint], np.ndarray | None]:
    """Keypoints and descriptors at ``contrast_threshold``, made up to ``wanted`` points.

    Without the fallback this is OpenCV's own detection. With it, one detection at the floor
    threshold: every keypoint that passes ``contrast_threshold`` (exactly the nominal set: the
    test is on the response) and, while they fall short, the strongest of the weaker ones.
    """
    floor = min(config.contrast_threshold_min, config.contrast_threshold)
    if wanted < 1 or floor >= config.contrast_threshold:
        return _sift(config.max_points, config.contrast_threshold,
                     config.edge_threshold).detectAndCompute(crop, mask)
    keypoints, desc = _sift(0, floor, config.edge_threshold).detectAndCompute(crop, mask)
    if desc is None or len(keypoints) == 0:
        return keypoints, desc
    response = np.array([k.response for k in keypoints])
    order = np.argsort(-response, kind='stable')
    strong = int((response * _OCTAVE_LAYERS >= config.contrast_threshold).sum())
    keep = np.sort(order[:min(max(strong, round(wanted)), config.max_points or len(order))])
    return [keypoints[i] for i in keep], desc[keep]


def detect_points(gray: np.ndarray, mask: np.ndarray | None = None,
                  config: PointConfig = PointConfig(), *, lines: int = 0) -> PointFeatures:
    """SIFT keypoints and descriptors of ``gray`` (H, W) uint8 inside ``mask`` (H, W) uint8.

    ``lines``: the image's line segments, which count towards
    ``config.min_features_per_megapixel`` (weaker keypoints make up what they leave short).

    With ``config.scale`` != 1 SIFT runs on the resized image and keypoints are scaled back.
    Only the mask's bounding box is processed, so a mostly-PV image costs little.
    """
    if config.max_points == 0 or gray.size == 0 or int(gray.max()) == int(gray.min()):
        return PointFeatures.empty()
    if mask is not None:
        if not mask.any():
            return PointFeatures.empty()
        rows, cols = np.nonzero(mask.any(axis=1))[0], np.nonzero(mask.any(axis=0))[0]
        r0, r1, c0, c1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    else:
        r0, r1, c0, c1 = 0, gray.shape[0], 0, gray.shape[1]
    crop = gray[r0:r1, c0:c1]
    sub_mask = None if mask is None else mask[r0:r1, c0:c1]
    s = config.scale
    if s != 1.0:
        size = (max(8, round(crop.shape[1] * s)), max(8, round(crop.shape[0] * s)))
        crop = cv2.resize(crop, size, interpolation=cv2.INTER_AREA)
        if sub_mask is not None:
            sub_mask = cv2.resize(sub_mask, size, interpolation=cv2.INTER_NEAREST)
    if min(crop.shape) < 16:
        return PointFeatures.empty()
    wanted = config.min_features_per_megapixel * gray.size * 1e-6 - lines
    keypoints, desc = _detect(crop, sub_mask, config, wanted)
    if desc is None or len(keypoints) == 0:
        return PointFeatures.empty()
    uv = np.array([k.pt for k in keypoints], dtype=np.float64) - _SIFT_OFFSET_PX
    if config.max_size_px > 0:
        size = np.array([k.size for k in keypoints]) / s
        small = size <= config.max_size_px
        uv, desc = uv[small], desc[small]
        if len(uv) == 0:
            return PointFeatures.empty()
    # Pixel centres at integers: scaling maps centre to centre.
    if s != 1.0:
        factor = np.array([crop.shape[1] / (c1 - c0), crop.shape[0] / (r1 - r0)])
        uv = (uv + 0.5) / factor - 0.5
    uv += (c0, r0)
    return PointFeatures(uv, np.clip(np.rint(desc), 0, 255).astype(np.uint8))

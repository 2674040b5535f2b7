"""PV / background block classification (paper 2.1) and the 8-bit feature image.

The paper splits the image into 100 x 100 px blocks and calls a block PV when the mean blue of an
ironbow-like RGB rendering is <= 64 (hot panels render yellow-red, cool ground blue-purple). For
mono8 / mono16 / 32FC1 (radiometric) input the equivalent rule is on intensity: warm -> PV, with
the split either from the image's own histogram (Otsu, unit- and palette-free) or a fixed value in
the native unit (deg C for 32FC1).

Palette saturation: the camera scales its palette to each image's own range, so where panels
are few and the hottest thing in view they render pale yellow to white, where blue is high
again (measured: a utility image with one row in view had panel pixels at blue 152 median and
not one PV block). A pixel at the palette's hot end (green >= ``hot_green_min``: ironbow's green
only rises from orange on) is a panel pixel too, and a block that such pixels fill to half or
more is PV: the paper's rule stays, saturated panels are added to it.

Utility-scale rows leave many blocks only partly covered by panels; with the block rule alone such
a block goes to the point side and its panel edges are lost to the line matcher. Each block's
panel-pixel fraction is therefore measured too: partly covered background blocks feed the line
extractor as well, and PV blocks up to a panel fraction feed the point extractor as well.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .config import BlockConfig
from .errors import InputError


@dataclass(frozen=True)
class BlockMap:
    """Classification of one image.

    ``pv`` (rows, cols) bool: the paper's rule on block means. ``pv_fraction`` (rows, cols)
    float64: share of panel pixels per block. ``line_mask`` / ``point_mask`` (H, W) uint8, 255
    where the line / point extractor works (PV and partly covered blocks / background and
    partly covered blocks).
    """

    block_size_px: int
    pv: np.ndarray
    pv_fraction: np.ndarray
    line_mask: np.ndarray
    point_mask: np.ndarray

    @property
    def pv_blocks(self) -> int:
        return int(self.pv.sum())

    @property
    def background_blocks(self) -> int:
        return int(self.pv.size - self.pv.sum())

    @property
    def partly_covered_blocks(self) -> int:
        """Background blocks that still feed the line extractor (panel edges inside)."""
        b = self.block_size_px
        return int(((self.line_mask[::b, ::b] > 0) & ~self.pv).sum())


def check_image(image: np.ndarray, encoding: str) -> None:
    """Raise InputError unless ``image`` has the shape and dtype its encoding promises."""
    expected = {'rgb8': (3, np.uint8), 'bgr8': (3, np.uint8), 'mono8': (2, np.uint8),
                'mono16': (2, np.uint16), '32FC1': (2, np.float32)}
    if encoding not in expected:
        msg = f'unsupported encoding {encoding!r}'
        raise InputError(msg)
    ndim, dtype = expected[encoding]
    if not isinstance(image, np.ndarray) or image.dtype != dtype or image.ndim != ndim:
        msg = f'{encoding} image must be {dtype.__name__} with {ndim} dims, got ' \
              f'{getattr(image, "dtype", type(image))} {getattr(image, "shape", "")}'
        raise InputError(msg)
    if ndim == 3 and image.shape[2] != 3:
        msg = f'{encoding} image must have 3 channels, got shape {image.shape}'
        raise InputError(msg)
    if image.shape[0] < 8 or image.shape[1] < 8:
        msg = f'image too small: {image.shape}'
        raise InputError(msg)


def feature_image(image: np.ndarray, encoding: str, config: BlockConfig = BlockConfig()
                  ) -> np.ndarray:
    """The 8-bit grey image (H, W) uint8 the detectors work on, warm = bright.

    RGB palettes go through the luma; mono16 / 32FC1 are stretched between robust percentiles so
    that a hot spot does not flatten the rest. Non-finite 32FC1 pixels become the minimum.
    """
    check_image(image, encoding)
    if encoding == 'rgb8':
        return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    if encoding == 'bgr8':
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if encoding == 'mono8':
        return image
    values = image.astype(np.float32)
    finite = np.isfinite(values)
    if not finite.any():
        return np.zeros(image.shape, np.uint8)
    lo, hi = np.percentile(values[finite], [config.normalise_low_percent,
                                            config.normalise_high_percent])
    values = np.where(finite, values, lo)
    scale = 255.0 / (hi - lo) if hi > lo else 0.0
    return np.clip((values - lo) * scale, 0, 255).astype(np.uint8)


def panel_pixels(image: np.ndarray, encoding: str, gray: np.ndarray,
                 config: BlockConfig = BlockConfig()) -> np.ndarray:
    """Per-pixel panel mask (H, W) bool: the block rule applied to single pixels."""
    if encoding in ('rgb8', 'bgr8'):
        blue = image[:, :, 2] if encoding == 'rgb8' else image[:, :, 0]
        return (blue <= config.blue_threshold) | (image[:, :, 1] >= config.hot_green_min)
    if config.mono_rule == 'fixed':
        values = image.astype(np.float32)
        return np.isfinite(values) & (values >= config.mono_threshold)
    if int(gray.max()) - int(gray.min()) < 8:  # uniform: no split exists
        return np.zeros(gray.shape, bool)
    threshold, _ = cv2.threshold(gray, 0, 255, cv2.THRESH_BINARY + cv2.THRESH_OTSU)
    return gray > threshold


def classify_blocks(image: np.ndarray, encoding: str, gray: np.ndarray | None = None,
                    config: BlockConfig = BlockConfig()) -> BlockMap:
    """Classify the blocks of one image (paper 2.1) and build the extractors' masks.

    The paper's rule decides PV from the block mean (mean B <= blue_threshold for RGB, or half
    the block at the palette's hot end; for mono input the block's mean panel-pixel fraction
    >= 0.5, the intensity equivalent). Edge blocks smaller than a full block are classified
    like the others.
    """
    check_image(image, encoding)
    if gray is None:
        gray = feature_image(image, encoding, config)
    h, w = gray.shape
    b = config.block_size_px
    rows, cols = -(-h // b), -(-w // b)
    panel = panel_pixels(image, encoding, gray, config).astype(np.float32)
    rgb = encoding in ('rgb8', 'bgr8')
    hot = (image[:, :, 1] >= config.hot_green_min).astype(np.float32) if rgb else None
    pv = np.zeros((rows, cols), bool)
    fraction = np.zeros((rows, cols))
    line_mask = np.zeros((h, w), np.uint8)
    point_mask = np.zeros((h, w), np.uint8)
    for r in range(rows):
        for c in range(cols):
            sl = (slice(r * b, min(h, (r + 1) * b)), slice(c * b, min(w, (c + 1) * b)))
            fraction[r, c] = float(panel[sl].mean())
            if rgb:
                ch = 2 if encoding == 'rgb8' else 0
                pv[r, c] = float(image[sl + (ch,)].mean()) <= config.blue_threshold or \
                    float(hot[sl].mean()) >= 0.5
            else:
                pv[r, c] = fraction[r, c] >= 0.5
            if pv[r, c] or fraction[r, c] >= config.mixed_fraction_min:
                line_mask[sl] = 255
            if not pv[r, c] or fraction[r, c] <= config.pv_point_fraction_max:
                point_mask[sl] = 255
    r = config.point_panel_clearance_px
    if r > 0 and panel.any():
        near_panel = cv2.dilate(panel.astype(np.uint8), np.ones((2 * r + 1, 2 * r + 1), np.uint8))
        point_mask[near_panel > 0] = 0
    return BlockMap(block_size_px=b, pv=pv, pv_fraction=fraction, line_mask=line_mask,
                    point_mask=point_mask)

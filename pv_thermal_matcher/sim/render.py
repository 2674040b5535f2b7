"""Thermal image rendering: per-pixel ray casting, then what a DJI H20T-like camera adds.

Pipeline per image (one ray per pixel centre, vectorised numpy):

1. Ray cast the scene at the camera pose: temperature (deg C), depth along the optical axis (m) and
   the surface id of every pixel; pixels on geometric edges average 4 more sub-pixel rays.
   Sub-pixel structure (module gaps, frames, cell lines) is blended by its coverage of the pixel
   footprint (range / focal length), so it does not alias.
2. Optics and sensor: Gaussian blur (``blur_sigma_px``), vignetting, column and row fixed-pattern
   noise (fixed per camera, slowly drifting), temporal noise (NETD).
3. Output by palette:

   * ``ironbow`` (default, rgb8): per-image automatic gain (percentile range with jitter, so levels
     change between neighbouring images as DJI AGC does) through an ironbow-like LUT (black, blue,
     purple, magenta, orange, yellow, white): warm panels come out orange/yellow (mean blue well
     below 64 on a panel block), cool ground blue/purple (blue well above 64), then a JPEG round
     trip.
   * ``whitehot`` (mono8): the same AGC, grey levels, JPEG round trip.
   * ``celsius`` (32FC1): radiometric temperature in deg C (no AGC, no JPEG).
   * ``counts`` (mono16): radiometric counts = round(100 * kelvin) (centikelvin).

Public API: :class:`RenderConfig`, :data:`PALETTES`, :data:`PALETTE_ENCODINGS`,
:func:`ironbow_lut`, :class:`Renderer` (``render(pose, index)`` -> :class:`RenderedImage`).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..core.config import check_choice, check_range
from ..core.errors import ConfigError
from ..core.geometry import CameraIntrinsics, CameraPose
from .scene import Scene
from .thermal import ThermalModel

PALETTES = ('ironbow', 'whitehot', 'celsius', 'counts')
PALETTE_ENCODINGS = {'ironbow': 'rgb8', 'whitehot': 'mono8', 'celsius': '32FC1',
                     'counts': 'mono16'}


@dataclass(frozen=True)
class RenderConfig:
    """Camera realism; temperatures in deg C, sizes in pixels."""

    palette: str = 'ironbow'
    blur_sigma_px: float = 0.8  # uncooled microbolometer optics: a slightly soft image
    temporal_noise_c: float = 0.06  # NETD ~50 mK (H20T spec: <= 50 mK)
    column_fpn_c: float = 0.15  # column fixed-pattern noise after NUC
    row_fpn_c: float = 0.04
    fpn_drift: float = 0.15  # fraction of the FPN that changes from image to image
    vignetting_c: float = 0.6  # centre-to-corner apparent temperature fall-off
    agc_low_percentile: float = 1.0
    agc_high_percentile: float = 99.5
    agc_jitter: float = 0.04  # random change of the AGC range per image (fraction of the span)
    agc_min_span_c: float = 6.0
    agc_headroom: float = 0.14  # the high percentile maps below white; hot spots saturate
    agc_floor: float = 0.08  # the low percentile maps above black: cold shadows stay dark blue
    jpeg_quality: int = 88  # 0 disables the JPEG round trip of 8-bit palettes
    edge_supersampling: bool = True  # 4 extra rays per pixel at geometric edges (no staircases)

    def __post_init__(self) -> None:
        check_choice(self, 'palette', PALETTES)
        for name, low, high in (
                ('blur_sigma_px', 0.0, 10.0), ('temporal_noise_c', 0.0, 10.0),
                ('column_fpn_c', 0.0, 10.0), ('row_fpn_c', 0.0, 10.0), ('fpn_drift', 0.0, 1.0),
                ('vignetting_c', 0.0, 20.0), ('agc_low_percentile', 0.0, 50.0),
                ('agc_high_percentile', 50.0, 100.0), ('agc_jitter', 0.0, 0.5),
                ('agc_min_span_c', 0.1, 200.0), ('agc_headroom', 0.0, 0.9),
                ('agc_floor', 0.0, 0.5), ('jpeg_quality', 0, 100)):
            check_range(self, name, low, high)
        if self.agc_floor + self.agc_headroom >= 0.9:
            msg = 'RenderConfig.agc_floor + agc_headroom must leave at least 10 % of the levels'
            raise ConfigError(msg)

    @property
    def encoding(self) -> str:
        return PALETTE_ENCODINGS[self.palette]


# Ironbow-like control points (position in [0, 1], R, G, B): OpenCV has no ironbow; this follows
# the usual FLIR/DJI look: cold black-navy, blue, purple, magenta-red, orange, yellow, hot white.
_IRONBOW = np.array([
    [0.00, 0, 0, 30], [0.10, 20, 5, 115], [0.25, 85, 5, 155], [0.40, 155, 15, 150],
    [0.52, 205, 45, 100], [0.62, 235, 90, 35], [0.75, 250, 150, 5], [0.88, 255, 210, 30],
    [0.97, 255, 245, 150], [1.00, 255, 255, 230]])


def ironbow_lut() -> np.ndarray:
    """The ironbow-like palette as a (256, 3) uint8 RGB lookup table."""
    x = np.linspace(0.0, 1.0, 256)
    return np.stack([np.interp(x, _IRONBOW[:, 0], _IRONBOW[:, k]) for k in (1, 2, 3)],
                    axis=1).round().astype(np.uint8)


@dataclass(frozen=True)
class RenderedImage:
    """One rendered image.

    ``image``: (H, W, 3) uint8 rgb8, (H, W) uint8 mono8, (H, W) float32 deg C (32FC1) or (H, W)
    uint16 centikelvin (mono16). ``jpeg`` holds the JPEG bytes the 8-bit image was decoded from
    (a CompressedImage writer stores them as they are), else None. ``temperature_c`` (H, W) float32
    is the noise-free scene temperature, ``depth_m`` (H, W) float32 the depth along the optical
    axis, ``surface_id`` (H, W) int64 as in :class:`~pv_thermal_matcher.sim.scene.Hits`.
    """

    image: np.ndarray
    encoding: str
    jpeg: bytes | None
    temperature_c: np.ndarray
    depth_m: np.ndarray
    surface_id: np.ndarray


class Renderer:
    """Renders a scene through one camera model; image noise is seeded per image index."""

    def __init__(self, scene: Scene, intrinsics: CameraIntrinsics, config: RenderConfig,
                 seed: int) -> None:
        self.scene = scene
        self.thermal = ThermalModel(scene)
        self.intrinsics = intrinsics
        self.config = config
        self.seed = seed
        w, h = intrinsics.width_px, intrinsics.height_px
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        d = np.stack([(u.ravel() - intrinsics.cx_px) / intrinsics.fx_px,
                      (v.ravel() - intrinsics.cy_px) / intrinsics.fy_px, np.ones(w * h)], axis=1)
        self._cos_axis = 1.0 / np.linalg.norm(d, axis=1)  # depth = range * cos(off-axis angle)
        self._dirs_cam = d * self._cos_axis[:, None]
        rng = np.random.default_rng([seed, 9])
        self._col_fpn = rng.normal(0.0, config.column_fpn_c, w).astype(np.float32)
        self._row_fpn = rng.normal(0.0, config.row_fpn_c, h).astype(np.float32)
        r2 = ((u - intrinsics.cx_px) ** 2 + (v - intrinsics.cy_px) ** 2) \
            / (intrinsics.cx_px ** 2 + intrinsics.cy_px ** 2)
        self._vignette = (-config.vignetting_c * r2).astype(np.float32)
        self._lut_bgr = ironbow_lut()[:, ::-1].reshape(256, 1, 3).copy()

    def raycast(self, pose: CameraPose) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Noise-free temperature (H, W) float32, depth (H, W) float32 and surface id (H, W)."""
        h, w = self.intrinsics.height_px, self.intrinsics.width_px
        dirs = self._dirs_cam @ np.ascontiguousarray(pose.enu_from_optical.T)
        hits = self.scene.intersect(pose.position_enu_m, dirs)
        footprint = hits.t / self.intrinsics.fx_px
        temp = self.thermal.shade(hits, dirs, footprint)
        depth = (hits.t * self._cos_axis).astype(np.float32)
        sid = hits.surface_id.reshape(h, w)
        if self.config.edge_supersampling:
            temp = self._supersample_edges(pose, temp.reshape(-1), sid)
        return temp.reshape(h, w), depth.reshape(h, w), sid

    # 2 x 2 sub-pixel offsets (px) averaged with the centre sample at geometric edges
    _SUB = np.array([[-0.25, -0.25], [0.25, -0.25], [-0.25, 0.25], [0.25, 0.25]])

    def _supersample_edges(self, pose: CameraPose, temp: np.ndarray, sid: np.ndarray
                           ) -> np.ndarray:
        """Average 4 sub-pixel rays (plus the centre) where a pixel's neighbourhood spans two
        surfaces (panel rows and tables against the ground, roof edges, tree rims): a detector
        pixel integrates over its area, so geometric edges are not staircases. Module gaps and
        frames inside a table need no rays: the thermal model blends them by coverage."""
        body = sid >> 8  # kind, object, row, table: the geometric surfaces
        edge = np.zeros(sid.shape, dtype=bool)
        edge[:, 1:] |= body[:, 1:] != body[:, :-1]
        edge[:, :-1] |= body[:, 1:] != body[:, :-1]
        edge[1:, :] |= body[1:, :] != body[:-1, :]
        edge[:-1, :] |= body[1:, :] != body[:-1, :]
        idx = np.nonzero(edge.ravel())[0]
        if not len(idx):
            return temp
        k = self.intrinsics
        w = k.width_px
        uv = np.stack([idx % w, idx // w], axis=1).astype(np.float64)
        acc = temp[idx].astype(np.float64)
        for off in self._SUB:
            dirs = pose.rays_enu(uv + off, k)
            hits = self.scene.intersect(pose.position_enu_m, dirs)
            acc += self.thermal.shade(hits, dirs, 0.5 * hits.t / k.fx_px)
        out = temp.copy()
        out[idx] = (acc / (1 + len(self._SUB))).astype(np.float32)
        return out

    def render(self, pose: CameraPose, index: int) -> RenderedImage:
        """Render image number ``index`` (seeds its noise and AGC) at ``pose``."""
        cfg = self.config
        temp, depth, sid = self.raycast(pose)
        rng = np.random.default_rng([self.seed, 13, index])
        img = cv2.GaussianBlur(temp, (0, 0), cfg.blur_sigma_px) if cfg.blur_sigma_px > 0 \
            else temp.copy()
        drift = 1.0 + cfg.fpn_drift * rng.standard_normal()
        img += self._vignette + drift * (self._col_fpn[None, :] + self._row_fpn[:, None])
        img += rng.normal(0.0, cfg.temporal_noise_c, img.shape).astype(np.float32)
        jpeg = None
        if cfg.palette == 'celsius':
            out = img.astype(np.float32)
        elif cfg.palette == 'counts':
            out = np.clip(np.round((img + 273.15) * 100.0), 0, 65535).astype(np.uint16)
        else:
            level = self._agc(img, rng)
            if cfg.palette == 'ironbow':
                bgr = cv2.applyColorMap(level, self._lut_bgr)
            else:
                bgr = level
            if cfg.jpeg_quality > 0:
                ok, buf = cv2.imencode('.jpg', bgr, [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality])
                jpeg = buf.tobytes() if ok else None
                if jpeg is not None:
                    bgr = cv2.imdecode(buf, cv2.IMREAD_COLOR if bgr.ndim == 3
                                       else cv2.IMREAD_GRAYSCALE)
            out = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB) if bgr.ndim == 3 else bgr
        return RenderedImage(out, cfg.encoding, jpeg, temp, depth, sid)

    def _agc(self, img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """8-bit levels (H, W) uint8 from the image's percentile range, jittered per image."""
        cfg = self.config
        sample = img[::4, ::4]
        lo, hi = np.percentile(sample, [cfg.agc_low_percentile, cfg.agc_high_percentile])
        span = max(float(hi - lo), cfg.agc_min_span_c)
        lo = float(lo) + cfg.agc_jitter * span * rng.standard_normal()
        span *= 1.0 + cfg.agc_jitter * rng.standard_normal()
        scale = 255.0 * (1.0 - cfg.agc_headroom - cfg.agc_floor) / max(span, 1e-3)
        return np.clip((img - lo) * scale + 255.0 * cfg.agc_floor, 0, 255).astype(np.uint8)

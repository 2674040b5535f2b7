"""Daytime apparent surface temperatures of the scene's hits (what the thermal camera sees).

Sunny-day values (paper 2.1: PV panels generally above 60 deg C, the background much cooler):

* panels: per-array and per-module offsets (a seeded hash of the module's index, so the station
  is a pure function of SceneConfig + seed), faint cell-to-cell spread and cell lines, hot cells
  and hot substrings (bypass diodes) on a few modules, whole warmer tables (open strings), warmer
  towards the top of each table, cooler at oblique view (sky reflection), and module frames
  (cooler) and gaps (the shaded ground) blended by their coverage of the pixel footprint, so they
  do not alias;
* ground: grass / bare soil by a land-cover texture, gravel service tracks and concrete roads on
  the block borders, all with multi-scale texture that never repeats visibly, and cool panel
  shadows (a shadow ray towards the sun);
* roofs (concrete, or low-emissivity metal that reflects the cold sky), walls and trees.

Public API: :class:`ThermalModel` (``ThermalModel(scene).shade(hits, dirs, footprint_m)``) and
:func:`hash_uniform`.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from .scene import KIND_GROUND, KIND_PANEL, KIND_ROOF, KIND_TREE, KIND_WALL, Hits, Scene


def hash_uniform(*keys: np.ndarray) -> np.ndarray:
    """Deterministic uniform [0, 1) float64 from integer keys (arrays broadcast; splitmix64)."""
    h = np.full(np.broadcast(*keys).shape, 0x9E3779B97F4A7C15, dtype=np.uint64)
    with np.errstate(over='ignore'):
        for k in keys:
            key = np.asarray(k).astype(np.int64).astype(np.uint64)
            h = h ^ (key + np.uint64(0x632BE59BD9B4E019) + (h << np.uint64(6))
                     + (h >> np.uint64(2)))
            h = (h ^ (h >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
            h = (h ^ (h >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
            h = h ^ (h >> np.uint64(31))
    return (h >> np.uint64(11)).astype(np.float64) * (1.0 / 9007199254740992.0)


def _noise_tile(rng: np.random.Generator, size: int, beta: float) -> np.ndarray:
    """Tileable 1/f^beta noise (size, size) float32 with zero mean and unit std."""
    white = rng.standard_normal((size, size))
    f = np.fft.fftfreq(size)
    k = np.sqrt(f[:, None] ** 2 + f[None, :] ** 2)
    k[0, 0] = 1.0
    spec = np.fft.fft2(white) / k ** beta
    spec[0, 0] = 0.0
    out = np.real(np.fft.ifft2(spec))
    return ((out - out.mean()) / out.std()).astype(np.float32)


class _Texture:
    """Multi-channel noise sampled in metres: each channel is a weighted sum of tiles at
    incommensurate scales, so it never repeats visibly over a station (a single periodic tile would
    plant false matches). ``weights`` is (layers, channels)."""

    def __init__(self, rng: np.random.Generator, texel_m: tuple[float, ...], beta: float,
                 weights: np.ndarray, size: int = 256) -> None:
        w = np.asarray(weights, dtype=np.float32).reshape(len(texel_m), -1)
        self.channels = w.shape[1]
        self.layers = []
        for texel, lw in zip(texel_m, w, strict=True):
            tile = np.stack([_noise_tile(rng, size, beta) * c for c in lw], axis=2)
            self.layers.append((np.ascontiguousarray(tile), texel, rng.uniform(0, size, 2)))
        self.size = size

    def sample(self, e_m: np.ndarray, n_m: np.ndarray) -> np.ndarray:
        """Texture values (N, channels) float32 at east/north metres (N,)."""
        n = e_m.size
        out = np.zeros((n, self.channels), dtype=np.float32)
        if n == 0:
            return out
        # cv2.remap wants 2D maps below 32767 per side: lay the samples out in rows of 1024
        cols = 1024
        rows = -(-n // cols)
        pad = rows * cols - n
        e32 = np.pad(e_m.reshape(-1).astype(np.float32), (0, pad)).reshape(rows, cols)
        n32 = np.pad(n_m.reshape(-1).astype(np.float32), (0, pad)).reshape(rows, cols)
        for tile, texel, offset in self.layers:
            mx = np.mod(e32 * np.float32(1.0 / texel) + np.float32(offset[0]), self.size)
            my = np.mod(n32 * np.float32(1.0 / texel) + np.float32(offset[1]), self.size)
            val = cv2.remap(tile, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
            out += val.reshape(rows * cols, self.channels)[:n]
        return out


def _box_coverage(p: np.ndarray, half_fp: np.ndarray, a: float, b: float,
                  period: float) -> np.ndarray:
    """Fraction of the window [p - half_fp, p + half_fp] covered by the periodic band [a, b)."""
    width = b - a

    def cum(x: np.ndarray) -> np.ndarray:
        q = np.floor(x / period)
        return q * width + np.clip(x - q * period - a, 0.0, width)

    return (cum(p + half_fp) - cum(p - half_fp)) / (2.0 * half_fp)


class ThermalModel:
    """Temperatures of a :class:`~pv_thermal_matcher.sim.scene.Scene`'s surfaces (textures are
    seeded by the scene's seed)."""

    def __init__(self, scene: Scene) -> None:
        self.scene = scene
        rng = np.random.default_rng([scene.seed, 7])
        # ground channels: land cover (grass vs soil), soil, grass and gravel detail
        self._ground_tex = _Texture(rng, (3.1, 0.87, 0.23, 0.061), 1.3,
                                    [[1.0, 0.3, 0.2, 0.0], [0.3, 1.0, 0.8, 1.0],
                                     [0.0, 0.6, 0.7, 0.6], [0.0, 0.35, 0.6, 0.3]])
        self._roof_tex = _Texture(rng, (0.37, 0.089), 1.0, [[1.0], [0.5]])
        self._tree_tex = _Texture(rng, (0.21, 0.07), 0.8, [[1.0], [0.8]])

    def shade(self, hits: Hits, dirs: np.ndarray, footprint_m: np.ndarray) -> np.ndarray:
        """Apparent temperature (N,) float32 deg C of the hits seen along ``dirs`` (N, 3); the
        pixel footprint (N,) in metres sets how sub-pixel lines (frames, gaps, cells) blend."""
        cfg = self.scene.config
        n = len(hits.t)
        temp = np.full(n, cfg.soil_temperature_c, dtype=np.float32)
        fp = np.maximum(np.asarray(footprint_m, dtype=np.float64).reshape(-1), 1e-3)
        groups = {k: np.nonzero(hits.kind == k)[0] for k in
                  (KIND_GROUND, KIND_PANEL, KIND_ROOF, KIND_WALL, KIND_TREE)}
        if len(groups[KIND_GROUND]):
            temp[groups[KIND_GROUND]] = self._shade_ground(hits.point[groups[KIND_GROUND]],
                                                           fp[groups[KIND_GROUND]])
        if len(groups[KIND_PANEL]):
            temp[groups[KIND_PANEL]] = self._shade_panels(hits, groups[KIND_PANEL], dirs, fp)
        for k in (KIND_ROOF, KIND_WALL):
            idx = groups[k]
            if len(idx):
                metal = np.array([b.metal_roof for b in self.scene.buildings])[hits.obj[idx]]
                base = np.where(metal, cfg.metal_roof_temperature_c, cfg.roof_temperature_c) \
                    if k == KIND_ROOF else np.full(len(idx), cfg.wall_temperature_c)
                p = hits.point[idx]
                temp[idx] = base + 1.2 * self._roof_tex.sample(p[:, 0] + p[:, 2], p[:, 1])[:, 0]
                if k == KIND_ROOF:
                    temp[idx] = np.where(self._in_shadow(p), base - 9.0, temp[idx])
        idx = groups[KIND_TREE]
        if len(idx):
            p = hits.point[idx]
            temp[idx] = cfg.tree_temperature_c + 1.5 * self._tree_tex.sample(
                p[:, 0] + p[:, 2], p[:, 1] - p[:, 2])[:, 0]
        return temp

    def _in_shadow(self, points: np.ndarray) -> np.ndarray:
        """True where the sun is hidden by a panel (ground and roofs)."""
        origins = points + 1e-3 * self.scene.sun_dir_enu
        sh = self.scene.intersect(origins, np.broadcast_to(self.scene.sun_dir_enu, points.shape),
                            panels_only=True)
        return sh.kind == KIND_PANEL

    def _shade_ground(self, p: np.ndarray, fp: np.ndarray) -> np.ndarray:
        cfg = self.scene.config
        e, n = p[:, 0], p[:, 1]
        tex = self._ground_tex.sample(e, n)
        grass = np.clip((tex[:, 0] - 0.2) / 0.5 + 0.5, 0.0, 1.0)
        soil_t = cfg.soil_temperature_c + 1.4 * tex[:, 1]
        grass_t = cfg.grass_temperature_c + 1.8 * tex[:, 2]
        temp = grass * grass_t + (1.0 - grass) * soil_t
        # tracks and roads: bands on the block borders, in the site frame
        sx, sy = self.scene.site_coords(p)
        bx, by = cfg.block_size_m
        half = fp / 2.0
        road_fx = np.zeros(len(p))
        track_fx = np.zeros(len(p))
        for coord, size in ((sx, bx), (sy, by)):
            period = size * cfg.road_every_blocks
            w = cfg.road_width_m
            road_fx = np.maximum(road_fx, _box_coverage(coord + w / 2, half, 0.0, w, period))
            w = cfg.track_width_m
            track_fx = np.maximum(track_fx, _box_coverage(coord + w / 2, half, 0.0, w, size))
        track_fx = np.maximum(track_fx - road_fx, 0.0)
        road_t = cfg.road_temperature_c + 0.5 * tex[:, 3]
        track_t = cfg.track_temperature_c + 1.0 * tex[:, 3]
        temp = (1.0 - road_fx - track_fx) * temp + road_fx * road_t + track_fx * track_t
        shadow = self._in_shadow(p)
        temp = np.where(shadow, cfg.shadow_temperature_c + 0.6 * tex[:, 1], temp)
        return temp.astype(np.float32)

    def _shade_panels(self, hits: Hits, pan: np.ndarray, dirs: np.ndarray,
                      fp: np.ndarray) -> np.ndarray:
        cfg = self.scene.config
        table, col, up = self.scene.module_index(hits, pan)
        ai = hits.obj[pan]
        rows = hits.row[pan]
        out = np.empty(len(pan), dtype=np.float64)
        for a in np.unique(ai):
            m = ai == a
            arr = self.scene.arrays[a]
            g = arr.geometry
            # module-level randoms on the unique modules in view (a few hundred), then spread
            mkey = (np.int64(a) << 36) | (rows[m].astype(np.int64) << 20) | (table[m] << 8) \
                | (col[m] * g.modules_up + up[m])
            uniq, inv = np.unique(mkey, return_inverse=True)
            seed = np.int64(self.scene.seed)

            def rnd(salt: int, uniq=uniq, inv=inv, seed=seed) -> np.ndarray:
                return hash_uniform(seed, uniq, np.int64(salt))[inv]

            mod_t = arr.temperature_c + cfg.module_sigma_c * _gauss(rnd(1), rnd(2))
            # open strings: a whole table runs warmer (no current flows), a common survey finding
            tkey = mkey >> 8
            t_uniq, t_inv = np.unique(tkey, return_inverse=True)
            open_string = hash_uniform(seed, t_uniq, np.int64(11))[t_inv] \
                < cfg.open_string_probability
            lo_o, hi_o = cfg.open_string_excess_c
            mod_t = mod_t + open_string * (lo_o + (hi_o - lo_o)
                                           * hash_uniform(seed, t_uniq, np.int64(12))[t_inv])
            # position inside the module (metres): along the row u, up the slope v
            tp = g.table_length_m + g.table_gap_m
            u = hits.x_m[pan][m] - table[m] * tp - col[m] * (g.module_width_m + g.module_gap_m)
            v = hits.w_m[pan][m] - up[m] * (g.module_length_m + g.module_gap_m)
            half = fp[pan][m] / 2.0
            cell_u = np.clip(np.floor(u / g.module_width_m * g.cells_across), 0,
                             g.cells_across - 1)
            cell_v = np.clip(np.floor(v / g.module_length_m * g.cells_along), 0,
                             g.cells_along - 1)
            ckey = (mkey << 12) | (cell_v * g.cells_across + cell_u).astype(np.int64)
            cell_t = mod_t + cfg.cell_sigma_c * (hash_uniform(ckey ^ seed) - 0.5) * 3.46
            hot = rnd(4) < cfg.hot_cell_probability
            hot_cell = hot & (cell_u == np.floor(rnd(5) * g.cells_across)) \
                & (cell_v == np.floor(rnd(6) * g.cells_along))
            lo_c, hi_c = cfg.hot_cell_excess_c
            cell_t = cell_t + hot_cell * (lo_c + (hi_c - lo_c) * rnd(7))
            sub = rnd(8) < cfg.hot_substring_probability
            in_sub = sub & (np.floor(cell_u / g.cells_across * 3) == np.floor(rnd(9) * 3))
            lo_s, hi_s = cfg.hot_substring_excess_c
            cell_t = cell_t + in_sub * (lo_s + (hi_s - lo_s) * rnd(10))
            # warmer towards the top of the table (convection), cooler at oblique view (sky)
            cell_t = cell_t + 1.5 * (hits.w_m[pan][m] / g.slope_length_m - 0.5)
            mw, ml = g.module_width_m, g.module_length_m
            pu, pv = mw + g.module_gap_m, ml + g.module_gap_m
            fw = g.frame_width_m
            gap_u = _box_coverage(u, half, mw, pu, pu)
            gap_v = _box_coverage(v, half, ml, pv, pv)
            fr_u = _box_coverage(u, half, 0.0, fw, pu) + _box_coverage(u, half, mw - fw, mw, pu)
            fr_v = _box_coverage(v, half, 0.0, fw, pv) + _box_coverage(v, half, ml - fw, ml, pv)
            line_w = 0.004
            cl_u = _box_coverage(u + line_w / 2, half, 0.0, line_w, mw / g.cells_across)
            cl_v = _box_coverage(v + line_w / 2, half, 0.0, line_w, ml / g.cells_along)
            cells = np.clip(1.0 - gap_u - fr_u, 0, 1) * np.clip(1.0 - gap_v - fr_v, 0, 1)
            gaps = 1.0 - np.clip(1.0 - gap_u, 0, 1) * np.clip(1.0 - gap_v, 0, 1)
            frames = np.clip(1.0 - cells - gaps, 0.0, 1.0)
            cell_t = cell_t - 2.5 * np.clip(cl_u + cl_v, 0.0, 1.0)
            out[m] = cells * cell_t + frames * cfg.frame_temperature_c \
                + gaps * cfg.shadow_temperature_c
        # sky reflection: apparent temperature drops with the angle to the panel normal
        normals = self._panel_normals(ai)
        cos_v = np.abs(np.einsum('ij,ij->i', normals, np.asarray(dirs)[pan]))
        out -= 6.0 * (1.0 - cos_v)
        return out.astype(np.float32)

    def _panel_normals(self, ai: np.ndarray) -> np.ndarray:
        table = np.zeros((len(self.scene.arrays), 3))
        for arr in self.scene.arrays:
            _, y_ax = arr.axes
            tilt = math.radians(arr.geometry.tilt_deg)
            table[arr.index] = -math.sin(tilt) * y_ax + np.array([0.0, 0.0, math.cos(tilt)])
        return table[ai]


def _gauss(u1: np.ndarray, u2: np.ndarray) -> np.ndarray:
    """Standard normal samples from two uniforms (Box-Muller)."""
    return np.sqrt(-2.0 * np.log(np.maximum(u1, 1e-12))) * np.cos(2.0 * math.pi * u2)

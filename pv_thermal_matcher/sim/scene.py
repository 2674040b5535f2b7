"""A PV station with known 3D geometry: layout and exact ray casting.

Everything lives in the local ENU frame (metres). The bare ground is a gentle terrain
(``terrain_sigma_m``, default 0.5 m std over ~160 m wavelengths) around up = 0;
``Scene.mean_ground_height_m`` is its mean over the extent (``Survey.mean_ground_height_m``, the
paper's H_average, is the mean under the images). The station is laid out on a grid of blocks in a
*site frame* rotated so that the rows run along its first axis (``row_azimuth_deg`` is the
direction the tilted panels face, clockwise from north; 180 = south-facing rows that run
east-west); the block under the extent's centre is always PV. Each block is one of:

* ``pv``: an array of parallel rows. A row is a chain of *tables* (``modules_per_table`` modules
  along the row, ``modules_up`` modules up the slope, portrait 1.0 x 1.7 m modules with 2 cm gaps
  and aluminium frames); each row stands on the terrain at its centre. The tilted table surfaces
  are exact planes; module gaps, frames and cell lines are left to the thermal model, which blends
  them by pixel-footprint coverage.
* ``building``: a box with a flat roof, optionally carrying a dense rooftop array.
* ``vegetation`` / ``soil``: open ground, with trees (spheres) scattered on vegetation.

Service tracks run on every block border and wider roads every few blocks (see
:mod:`.thermal`, which also gives every surface its temperature). Repetition is real: every
module of every row has the same geometry.

Public API: :class:`RowGeometry`, :class:`SceneConfig`, :func:`scene_preset`, :data:`LAYOUTS`,
:class:`Scene` (``Scene.build(config, seed, extent_en_m)``, ``scene.intersect(origins, dirs)``),
:class:`Hits`, :class:`Terrain` and the surface kinds ``KIND_*``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from ..core.config import check_choice, check_range
from ..core.errors import ConfigError

LAYOUTS = ('dense', 'utility', 'rooftop')

KIND_NONE = -1  # ray leaves the scene (never for downward rays: the ground is infinite)
KIND_GROUND = 0
KIND_PANEL = 1
KIND_ROOF = 2
KIND_WALL = 3
KIND_TREE = 4



@dataclass(frozen=True)
class RowGeometry:
    """Geometry of the rows of one array (all rows of an array are identical)."""

    module_width_m: float = 1.0  # along the row (portrait 60-cell module ~1.0 x 1.7 m)
    module_length_m: float = 1.7  # up the slope
    module_gap_m: float = 0.02  # between modules, both directions
    frame_width_m: float = 0.035  # aluminium frame
    cells_across: int = 6  # 60-cell module: 6 x 10 cells
    cells_along: int = 10
    modules_up: int = 2  # "2P" tables
    modules_per_table: int = 20
    table_gap_m: float = 0.5  # between tables along a row
    tilt_deg: float = 25.0
    low_edge_height_m: float = 0.6  # lower edge above the mounting surface
    row_pitch_m: float = 3.7  # horizontal distance between row starts

    def __post_init__(self) -> None:
        for name, low, high in (
                ('module_width_m', 0.2, 5.0), ('module_length_m', 0.2, 5.0),
                ('module_gap_m', 0.0, 0.5), ('frame_width_m', 0.0, 0.2), ('cells_across', 1, 50),
                ('cells_along', 1, 50), ('modules_up', 1, 10), ('modules_per_table', 1, 500),
                ('table_gap_m', 0.0, 20.0), ('tilt_deg', 0.0, 60.0),
                ('low_edge_height_m', 0.0, 10.0), ('row_pitch_m', 0.5, 50.0)):
            check_range(self, name, low, high)
        if self.row_pitch_m < self.depth_m:
            msg = (f'RowGeometry.row_pitch_m must be >= the rows\' horizontal depth '
                   f'{self.depth_m:.2f} m, got {self.row_pitch_m}')
            raise ConfigError(msg)

    @property
    def slope_length_m(self) -> float:
        """Table length up the slope."""
        return self.modules_up * (self.module_length_m + self.module_gap_m) - self.module_gap_m

    @property
    def depth_m(self) -> float:
        """Horizontal depth of a table across the row."""
        return self.slope_length_m * math.cos(math.radians(self.tilt_deg))

    @property
    def table_length_m(self) -> float:
        """Table length along the row."""
        pitch = self.module_width_m + self.module_gap_m
        return self.modules_per_table * pitch - self.module_gap_m


_ROOFTOP_ROWS = RowGeometry(modules_up=1, modules_per_table=12, table_gap_m=0.4, tilt_deg=10.0,
                            low_edge_height_m=0.3, row_pitch_m=1.9)


@dataclass(frozen=True)
class SceneConfig:
    """A PV station layout. Temperatures are apparent surface temperatures in deg C (sunny day)."""

    layout: str = 'dense'
    rows: RowGeometry = field(default_factory=RowGeometry)
    rooftop_rows: RowGeometry = _ROOFTOP_ROWS
    row_azimuth_deg: float = 180.0  # direction the panels face, clockwise from north
    block_size_m: tuple[float, float] = (85.0, 56.0)  # along rows x across rows, incl. roads
    track_width_m: float = 3.0  # service tracks on every block border
    road_width_m: float = 5.0  # concrete road every `road_every_blocks` borders
    road_every_blocks: int = 4
    block_margin_m: float = 1.5  # between the track edge and the first row
    # block kinds drawn with these weights: pv, building, vegetation, soil
    block_weights: tuple[float, float, float, float] = (0.8, 0.1, 0.07, 0.03)
    rooftop_array_probability: float = 0.7  # buildings carrying a rooftop array
    trees_per_hectare: float = 25.0  # on vegetation blocks and along roads
    terrain_sigma_m: float = 0.5  # gentle undulation of the ground (std), tables follow it
    terrain_wavelength_m: float = 160.0
    sun_azimuth_deg: float = 200.0
    sun_elevation_deg: float = 58.0
    panel_temperature_c: float = 62.0  # paper 2.1: PV panels in the sun generally above 60 deg C
    array_sigma_c: float = 2.0  # array-to-array spread
    module_sigma_c: float = 1.0  # module-to-module spread
    cell_sigma_c: float = 0.25
    hot_cell_probability: float = 0.02  # per module
    hot_cell_excess_c: tuple[float, float] = (8.0, 25.0)
    hot_substring_probability: float = 0.01  # per module: one third of the module warmer
    hot_substring_excess_c: tuple[float, float] = (3.0, 8.0)
    open_string_probability: float = 0.01  # per table: a disconnected string, all modules warmer
    open_string_excess_c: tuple[float, float] = (3.0, 6.0)
    frame_temperature_c: float = 42.0  # frames read cooler (aluminium, low emissivity)
    soil_temperature_c: float = 40.0
    grass_temperature_c: float = 31.0
    track_temperature_c: float = 41.0  # gravel
    road_temperature_c: float = 45.0  # concrete
    shadow_temperature_c: float = 29.0  # ground in panel shadow
    tree_temperature_c: float = 26.0
    roof_temperature_c: float = 47.0
    metal_roof_temperature_c: float = 24.0  # low emissivity reflects the cold sky
    wall_temperature_c: float = 36.0

    def __post_init__(self) -> None:
        check_choice(self, 'layout', LAYOUTS)
        check_range(self, 'row_azimuth_deg', -360.0, 360.0)
        for value in self.block_size_m:
            if not (math.isfinite(value) and 10.0 <= value <= 1000.0):
                msg = ('SceneConfig.block_size_m must be within [10, 1000] m, '
                       f'got {self.block_size_m}')
                raise ConfigError(msg)
        for name, low, high in (
                ('track_width_m', 0.0, 20.0), ('road_width_m', 0.0, 30.0),
                ('road_every_blocks', 1, 100), ('block_margin_m', 0.0, 20.0),
                ('rooftop_array_probability', 0.0, 1.0), ('trees_per_hectare', 0.0, 500.0),
                ('terrain_sigma_m', 0.0, 5.0), ('terrain_wavelength_m', 20.0, 10000.0),
                ('sun_azimuth_deg', -360.0, 360.0), ('sun_elevation_deg', 5.0, 90.0),
                ('array_sigma_c', 0.0, 20.0), ('module_sigma_c', 0.0, 20.0),
                ('cell_sigma_c', 0.0, 20.0), ('hot_cell_probability', 0.0, 1.0),
                ('hot_substring_probability', 0.0, 1.0), ('open_string_probability', 0.0, 1.0)):
            check_range(self, name, low, high)
        for f in dataclasses.fields(self):  # every temperature: physically plausible deg C
            if f.name.endswith('_temperature_c'):
                check_range(self, f.name, -40.0, 120.0)
        if len(self.block_weights) != 4 or min(self.block_weights) < 0 \
                or sum(self.block_weights) <= 0:
            msg = ('SceneConfig.block_weights must be 4 non-negative weights, '
                   f'got {self.block_weights}')
            raise ConfigError(msg)

    def to_dict(self) -> dict:
        """JSON-ready dict (nested dataclasses become dicts, tuples lists)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, values: dict) -> SceneConfig:
        """Inverse of :meth:`to_dict`."""
        kwargs = dict(values)
        for name in ('rows', 'rooftop_rows'):
            if name in kwargs:
                kwargs[name] = RowGeometry(**kwargs[name])
        for f in dataclasses.fields(cls):
            if f.name in kwargs and isinstance(kwargs[f.name], list):
                kwargs[f.name] = tuple(kwargs[f.name])
        return cls(**kwargs)


def scene_preset(name: str = 'dense', **overrides) -> SceneConfig:
    """A named layout: ``dense`` (default: large dense ground arrays, panels cover ~85 % of a
    block, plus buildings), ``utility`` (utility-scale rows with wide spacing, ~40 % cover) or
    ``rooftop`` (mostly buildings with dense rooftop arrays). ``overrides`` replace fields."""
    if name not in LAYOUTS:
        msg = f'layout must be one of {", ".join(LAYOUTS)}, got {name!r}'
        raise ConfigError(msg)
    if name == 'dense':
        base = SceneConfig(layout='dense')
    elif name == 'utility':
        base = SceneConfig(layout='utility',
                           rows=RowGeometry(row_pitch_m=7.5, modules_per_table=28),
                           block_size_m=(120.0, 75.0), block_weights=(0.85, 0.03, 0.09, 0.03),
                           trees_per_hectare=12.0)
    else:
        base = SceneConfig(layout='rooftop', block_size_m=(48.0, 36.0),
                           block_weights=(0.1, 0.6, 0.25, 0.05), rooftop_array_probability=0.9,
                           trees_per_hectare=40.0)
    return dataclasses.replace(base, **overrides)


# ----------------------------------------------------------------------------------------------
# Scene objects


class Terrain:
    """Gentle ground undulation: a few long-wavelength cosines (seeded), std terrain_sigma_m."""

    _WAVES = 4

    def __init__(self, config: SceneConfig, seed: int) -> None:
        rng = np.random.default_rng([seed, 17])
        k = self._WAVES
        angle = rng.uniform(0.0, 2 * math.pi, k)
        wavelength = config.terrain_wavelength_m * rng.uniform(0.7, 1.4, k)
        self._kx = 2 * math.pi * np.cos(angle) / wavelength
        self._ky = 2 * math.pi * np.sin(angle) / wavelength
        self._phase = rng.uniform(0.0, 2 * math.pi, k)
        self._amp = config.terrain_sigma_m * math.sqrt(2.0 / k)  # var of a cosine: amp^2 / 2
        self.max_slope = float(self._amp * np.sum(np.hypot(self._kx, self._ky)))
        self.lowest_m = -self._amp * k  # no ground point is lower

    def height(self, e_m: np.ndarray, n_m: np.ndarray) -> np.ndarray:
        """Ground height (N,) float64 in metres (ENU up) at east/north (N,).

        Evaluated in float32 (10x faster cosines; ~1e-6 m error): this function *is* the
        terrain, so every ray and every test sees the same surface."""
        e = np.asarray(e_m, dtype=np.float32)
        n = np.asarray(n_m, dtype=np.float32)
        out = np.zeros(np.broadcast(e, n).shape, dtype=np.float32)
        if self._amp == 0.0:
            return out.astype(np.float64)
        for kx, ky, ph in zip(self._kx, self._ky, self._phase, strict=True):
            out += np.cos(np.float32(kx) * e + np.float32(ky) * n + np.float32(ph))
        return self._amp * out.astype(np.float64)


@dataclass(frozen=True)
class PvArray:
    """Parallel rows in a local frame: x along the rows, y up the slope (horizontal), z up."""

    index: int
    origin_enu_m: np.ndarray  # (3,) row 0's low edge at x = 0; z = lowest mounting surface
    azimuth_deg: float
    geometry: RowGeometry
    n_rows: int
    row_length_m: float
    temperature_c: float
    row_dz_m: np.ndarray  # (n_rows,) >= 0: each row's mounting height above origin z (terrain)

    @property
    def axes(self) -> tuple[np.ndarray, np.ndarray]:
        """ENU unit vectors of local x (along the rows) and y (horizontal, up the slope)."""
        a = math.radians(self.azimuth_deg)
        face = np.array([math.sin(a), math.cos(a), 0.0])  # horizontal direction panels face
        return np.array([-face[1], face[0], 0.0]), -face

    def corners_en(self) -> np.ndarray:
        """(4, 2) east/north corners of the array's ground outline."""
        x_ax, y_ax = self.axes
        depth = (self.n_rows - 1) * self.geometry.row_pitch_m + self.geometry.depth_m
        length = self.row_length_m
        pts = [self.origin_enu_m + x_ax * x + y_ax * y
               for x, y in ((0, 0), (length, 0), (length, depth), (0, depth))]
        return np.array(pts)[:, :2]


@dataclass(frozen=True)
class Building:
    """A box: centre (E, N), half sizes along its axes, yaw of its first axis, height."""

    index: int
    centre_en_m: np.ndarray
    half_size_m: tuple[float, float]
    yaw_deg: float  # first axis direction, degrees counter-clockwise from east
    height_m: float
    metal_roof: bool
    base_m: float = 0.0  # terrain height at the centre; the roof is at base_m + height_m


@dataclass(frozen=True)
class Tree:
    index: int
    centre_enu_m: np.ndarray
    radius_m: float


@dataclass
class Hits:
    """Ray hits (N,): distance along the ray, ENU point, surface kind and the local coordinates
    shading needs. ``surface_id`` packs kind, object, row, table and module into one int64."""

    t: np.ndarray
    point: np.ndarray  # (N, 3)
    kind: np.ndarray  # int8
    obj: np.ndarray  # int32: array / building / tree index
    row: np.ndarray  # int32: panel row
    x_m: np.ndarray  # along the row (panels)
    w_m: np.ndarray  # up the slope (panels)
    panel_bits: np.ndarray | None = None  # int64 row/table/module bits of panel hits

    @property
    def surface_id(self) -> np.ndarray:
        """int64 (N,): 0 ground, else kind << 56 | obj << 36 | row << 20 | table << 8 | module."""
        sid = np.zeros(len(self.t), dtype=np.int64)
        hit = self.kind > 0
        sid[hit] = (self.kind[hit].astype(np.int64) << 56) | (self.obj[hit].astype(np.int64) << 36)
        return sid if self.panel_bits is None else sid | self.panel_bits


class Scene:
    """The station: PV arrays, buildings, trees, roads and textured ground. Build with
    :meth:`build`; the result depends only on (config, seed, extent)."""

    def __init__(self, config: SceneConfig, seed: int, extent_en_m: tuple[float, ...],
                 arrays: list[PvArray], buildings: list[Building], trees: list[Tree]) -> None:
        self.config = config
        self.seed = seed
        self.extent_en_m = tuple(float(v) for v in extent_en_m)
        self.arrays = arrays
        self.buildings = buildings
        self.trees = trees
        a = math.radians(config.row_azimuth_deg)
        self._site_x = np.array([-math.cos(a), math.sin(a)])  # along rows (EN)
        self._site_y = np.array([-math.sin(a), -math.cos(a)])  # across rows, up the slope
        self._site_origin = _site_origin(config, self.extent_en_m)
        self.terrain = Terrain(config, seed)
        e0, n0, e1, n1 = self.extent_en_m
        ge, gn = np.meshgrid(np.linspace(e0, e1, 65), np.linspace(n0, n1, 65))
        #: the paper's H_average: mean height of the bare ground over the extent
        self.mean_ground_height_m = float(self.terrain.height(ge, gn).mean())
        # culling bound: nothing in the scene reaches higher
        tops = [2.0] + [a.origin_enu_m[2] + float(a.row_dz_m.max()) + a.geometry.low_edge_height_m
                        + a.geometry.slope_length_m for a in arrays] \
            + [b.base_m + b.height_m for b in buildings] \
            + [tr.centre_enu_m[2] + tr.radius_m for tr in trees]
        self.top_m = float(max(tops)) + 0.1
        el, az = math.radians(config.sun_elevation_deg), math.radians(config.sun_azimuth_deg)
        self.sun_dir_enu = np.array([math.cos(el) * math.sin(az), math.cos(el) * math.cos(az),
                                     math.sin(el)])

    # ------------------------------------------------------------------------------------------
    @classmethod
    def build(cls, config: SceneConfig, seed: int, extent_en_m: tuple[float, float, float, float]
              ) -> Scene:
        """Lay out blocks covering ``extent_en_m`` = (east_min, north_min, east_max, north_max)."""
        e0, n0, e1, n1 = (float(v) for v in extent_en_m)
        if not (e1 > e0 and n1 > n0):
            msg = f'scene extent must have positive size, got {extent_en_m}'
            raise ConfigError(msg)
        rng = np.random.default_rng([seed, 1])
        terrain = Terrain(config, seed)
        a = math.radians(config.row_azimuth_deg)
        sx = np.array([-math.cos(a), math.sin(a)])
        sy = np.array([-math.sin(a), -math.cos(a)])
        corners = np.array([[e0, n0], [e1, n0], [e1, n1], [e0, n1]])
        bx, by = config.block_size_m
        ox, oy = _site_origin(config, (e0, n0, e1, n1))
        cx, cy = corners @ sx - ox, corners @ sy - oy
        weights = np.asarray(config.block_weights, dtype=np.float64)
        weights = weights / weights.sum()
        arrays: list[PvArray] = []
        buildings: list[Building] = []
        trees: list[Tree] = []
        half_track = config.track_width_m / 2.0
        for i in range(int(math.floor(cx.min() / bx)), int(math.ceil(cx.max() / bx))):
            for j in range(int(math.floor(cy.min() / by)), int(math.ceil(cy.max() / by))):
                # the block under the survey's centre is PV: the flight surveys the station
                kind = 0 if (i, j) == (0, 0) else int(rng.choice(4, p=weights))
                lo_x = ox + i * bx + half_track + config.block_margin_m
                lo_y = oy + j * by + half_track + config.block_margin_m
                size_x = bx - 2 * (half_track + config.block_margin_m)
                size_y = by - 2 * (half_track + config.block_margin_m)
                if kind == 0:
                    arrays.append(cls._make_array(config, config.rows, rng, len(arrays), sx, sy,
                                                  lo_x, lo_y, size_x, size_y, terrain))
                elif kind == 1:
                    shrink = rng.uniform(0.6, 0.9, 2)
                    hx, hy = size_x * shrink[0] / 2, size_y * shrink[1] / 2
                    c_site = np.array([lo_x + size_x / 2, lo_y + size_y / 2])
                    c_en = c_site[0] * sx + c_site[1] * sy
                    height = float(rng.uniform(4.0, 10.0))
                    yaw = math.degrees(math.atan2(sx[1], sx[0]))
                    base = float(terrain.height(c_en[0], c_en[1]))
                    buildings.append(Building(len(buildings), c_en, (hx, hy), yaw, height,
                                              bool(rng.random() < 0.3), base))
                    if rng.random() < config.rooftop_array_probability:
                        m = 1.0
                        arrays.append(cls._make_array(
                            config, config.rooftop_rows, rng, len(arrays), sx, sy,
                            c_site[0] - hx + m, c_site[1] - hy + m, 2 * hx - 2 * m,
                            2 * hy - 2 * m, base + height))
                elif kind == 2:
                    area_ha = bx * by / 1e4
                    for _ in range(rng.poisson(config.trees_per_hectare * area_ha * 3.0)):
                        p = np.array([rng.uniform(lo_x, lo_x + size_x),
                                      rng.uniform(lo_y, lo_y + size_y)])
                        trees.append(cls._make_tree(rng, len(trees), p[0] * sx + p[1] * sy,
                                                    terrain))
                if kind != 0:  # roadside trees, never beside panel rows (they would shade them)
                    for _ in range(rng.poisson(config.trees_per_hectare * bx * by / 1e4 * 0.4)):
                        p = np.array([ox + rng.uniform(i * bx, (i + 1) * bx),
                                      oy + j * by + half_track + rng.uniform(2.0, 3.0)])
                        trees.append(cls._make_tree(rng, len(trees), p[0] * sx + p[1] * sy,
                                                    terrain))
        return cls(config, seed, (e0, n0, e1, n1), arrays, buildings, trees)

    @staticmethod
    def _make_array(config: SceneConfig, geom: RowGeometry, rng: np.random.Generator, index: int,
                    sx: np.ndarray, sy: np.ndarray, lo_x: float, lo_y: float, size_x: float,
                    size_y: float, base: Terrain | float) -> PvArray:
        """An array filling the site-frame rectangle; ``base`` is a roof height or the terrain,
        which each row follows (its mounting height is the terrain at the row's centre)."""
        table_pitch = geom.table_length_m + geom.table_gap_m
        n_tables = max(1, int((size_x + geom.table_gap_m) // table_pitch))
        n_rows = max(1, int((size_y - geom.depth_m) // geom.row_pitch_m) + 1)
        length = n_tables * table_pitch - geom.table_gap_m
        origin_en = lo_x * sx + lo_y * sy
        if isinstance(base, Terrain):
            centres = (origin_en + length / 2 * sx)[None, :] \
                + ((np.arange(n_rows) * geom.row_pitch_m + geom.depth_m / 2)[:, None] * sy)
            row_z = base.height(centres[:, 0], centres[:, 1])
        else:
            row_z = np.full(n_rows, float(base))
        return PvArray(index, np.array([origin_en[0], origin_en[1], float(row_z.min())]),
                       config.row_azimuth_deg, geom, n_rows, length,
                       config.panel_temperature_c + float(rng.normal(0.0, config.array_sigma_c)),
                       row_z - row_z.min())

    @staticmethod
    def _make_tree(rng: np.random.Generator, index: int, en: np.ndarray, terrain: Terrain
                   ) -> Tree:
        r = float(rng.uniform(1.3, 3.2))
        z = float(terrain.height(en[0], en[1])) + r + float(rng.uniform(1.5, 3.5))
        return Tree(index, np.array([en[0], en[1], z]), r)

    # ------------------------------------------------------------------------------------------
    # Ray casting

    def intersect(self, origins: np.ndarray, dirs: np.ndarray, *, panels_only: bool = False
                  ) -> Hits:
        """Closest hits of rays ``origins`` (N, 3) or (3,) + t ``dirs`` (N, 3), ENU metres.

        Downward rays always hit something (the ground is an infinite plane at up = 0); upward rays
        that miss every object get kind KIND_NONE and t = inf. ``panels_only`` tests only the
        panels (shadow rays).
        """
        d = np.asarray(dirs, dtype=np.float64).reshape(-1, 3)
        n = len(d)
        o = np.asarray(origins, dtype=np.float64)
        single = o.ndim == 1
        o = o.reshape(1, 3) if single else o.reshape(-1, 3)  # one origin broadcasts over rays
        t = np.full(n, np.inf)
        kind = np.full(n, KIND_NONE, dtype=np.int8)
        obj = np.zeros(n, dtype=np.int32)
        row = np.zeros(n, dtype=np.int32)
        x_m = np.zeros(n)
        w_m = np.zeros(n)
        dz = d[:, 2]
        with np.errstate(divide='ignore', invalid='ignore'):
            s0 = (self.terrain.lowest_m - 0.01 - o[:, 2]) / dz
            s1 = (self.top_m - o[:, 2]) / dz
        if not panels_only:
            self._intersect_ground(o, d, t, kind)
        if n == 0:
            return Hits(t, np.zeros((0, 3)), kind, obj, row, x_m, w_m)
        # EN bounding boxes of the rays between the lowest ground and the tallest object (culling)
        s0 = np.where(np.isfinite(s0), np.clip(s0, 0.0, 1e4), 0.0)
        s1 = np.where(np.isfinite(s1), np.clip(s1, 0.0, 1e4), 0.0)
        e0, e1 = o[:, 0] + s0 * d[:, 0], o[:, 0] + s1 * d[:, 0]
        n0, n1 = o[:, 1] + s0 * d[:, 1], o[:, 1] + s1 * d[:, 1]
        lo_e, hi_e = np.minimum(e0, e1), np.maximum(e0, e1)
        lo_n, hi_n = np.minimum(n0, n1), np.maximum(n0, n1)
        box = (lo_e.min(), lo_n.min(), hi_e.max(), hi_n.max())

        def candidates(lo: np.ndarray, hi: np.ndarray) -> np.ndarray | None:
            if hi[0] < box[0] or hi[1] < box[1] or lo[0] > box[2] or lo[1] > box[3]:
                return None
            sel = np.nonzero((hi_e >= lo[0]) & (lo_e <= hi[0]) & (hi_n >= lo[1])
                             & (lo_n <= hi[1]))[0]
            return sel if len(sel) else None

        def sub(sel: np.ndarray) -> np.ndarray:
            return o if single else o[sel]

        for arr in self.arrays:
            c = arr.corners_en()
            sel = candidates(c.min(axis=0), c.max(axis=0))
            if sel is not None:
                self._intersect_array(arr, sub(sel), d[sel], sel, t, kind, obj, row, x_m, w_m)
        if not panels_only:
            for b in self.buildings:
                r = math.hypot(*b.half_size_m)
                sel = candidates(b.centre_en_m - r, b.centre_en_m + r)
                if sel is not None:
                    self._intersect_building(b, np.broadcast_to(sub(sel), (len(sel), 3)),
                                             d[sel], sel, t, kind, obj)
            for tr in self.trees:
                c = tr.centre_enu_m[:2]
                sel = candidates(c - tr.radius_m, c + tr.radius_m)
                if sel is not None:
                    self._intersect_tree(tr, np.broadcast_to(sub(sel), (len(sel), 3)), d[sel],
                                         sel, t, kind, obj)
        finite = np.isfinite(t)
        point = o + np.where(finite, t, 0.0)[:, None] * d
        point[~finite] = np.nan
        hits = Hits(t, point, kind, obj, row, x_m, w_m)
        hits.panel_bits = self._panel_bits(hits)
        return hits

    def site_coords(self, points_en: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Site-frame coordinates (N,), (N,) of east/north points (N, 2+): along the rows and up
        the slope, from the corner of block (0, 0); block borders (roads) are at multiples of
        ``block_size_m``."""
        p = np.asarray(points_en)[:, :2]
        return p @ self._site_x - self._site_origin[0], p @ self._site_y - self._site_origin[1]

    def _intersect_ground(self, o: np.ndarray, d: np.ndarray, t: np.ndarray,
                          kind: np.ndarray) -> None:
        """Downward rays meet the terrain: fixed-point iteration t = (h(p(t)) - o_z) / d_z, which
        contracts by slope x tan(off-nadir) (< 0.05 here) per step."""
        down = np.nonzero(d[:, 2] < -1e-9)[0]
        if not len(down):
            return
        od = o if len(o) == 1 else o[down]
        ox, oy, oz = od[:, 0], od[:, 1], od[:, 2]
        dx, dy, inv_dz = d[down, 0], d[down, 1], 1.0 / d[down, 2]
        tt = (self.mean_ground_height_m - oz) * inv_dz
        if self.terrain.max_slope > 0:
            for _ in range(4):  # contraction < 0.05 per step: 2 m -> 1e-5 m
                tt = (self.terrain.height(ox + tt * dx, oy + tt * dy) - oz) * inv_dz
        ok = tt > 0
        t[down[ok]] = tt[ok]
        kind[down[ok]] = KIND_GROUND

    @staticmethod
    def _intersect_array(arr: PvArray, o: np.ndarray, d: np.ndarray, sel: np.ndarray,
                         t: np.ndarray, kind: np.ndarray, obj: np.ndarray, row: np.ndarray,
                         x_m: np.ndarray, w_m: np.ndarray) -> None:
        """Hits of rays (origins (1 or M, 3), dirs (M, 3)) with the array's tilted row planes.

        A ray crosses the panels' height band over a short stretch of y; only the rows that
        stretch touches (at most two for downward-looking rays) can be hit."""
        g = arr.geometry
        x_ax, y_ax = arr.axes
        rel = o - arr.origin_enu_m
        ox, oy, oz = rel @ x_ax, rel @ y_ax, rel[:, 2]
        dx, dy, dz = d @ x_ax, d @ y_ax, d[:, 2]
        tilt = math.radians(g.tilt_deg)
        st, ct = math.sin(tilt), math.cos(tilt)
        h_lo = g.low_edge_height_m
        h_hi = h_lo + g.slope_length_m * st + float(arr.row_dz_m.max())
        pitch = g.row_pitch_m
        table_pitch = g.table_length_m + g.table_gap_m
        with np.errstate(divide='ignore', invalid='ignore'):
            slope = dy / dz
            ya = oy + (h_hi - oz) * slope
            yb = oy + (h_lo - oz) * slope
            denom = ct * dz - st * dy
        valid = np.isfinite(ya) & np.isfinite(yb) & (denom != 0)
        y_min = np.where(valid, np.minimum(ya, yb), -1e9)
        y_max = np.where(valid, np.maximum(ya, yb), -1e9)
        num0 = st * oy - ct * oz  # plane k: ct z - st y = ct h_lo - st k pitch
        best = t[sel].copy()
        k_best = np.full(len(sel), -1, dtype=np.int64)
        x_best = np.zeros(len(sel))
        w_best = np.zeros(len(sel))
        k_lo = np.floor(np.clip(y_min, -pitch, (arr.n_rows + 1) * pitch) / pitch)
        k_hi = np.floor(np.clip(y_max, -pitch, (arr.n_rows + 1) * pitch) / pitch)
        for k_all, idx in ((k_lo, None), (k_hi, np.nonzero(k_hi != k_lo)[0])):
            k = k_all if idx is None else k_all[idx]
            dd = denom if idx is None else denom[idx]
            n0 = num0 if (idx is None or np.ndim(num0) == 0 or len(num0) == 1) else num0[idx]
            dz_k = arr.row_dz_m[np.clip(k, 0, arr.n_rows - 1).astype(np.int64)]
            with np.errstate(divide='ignore', invalid='ignore'):
                tk = (ct * (h_lo + dz_k) - st * pitch * k + n0) / dd
            y0 = oy if (idx is None or len(oy) == 1) else oy[idx]
            x0 = ox if (idx is None or len(ox) == 1) else ox[idx]
            ddy = dy if idx is None else dy[idx]
            ddx = dx if idx is None else dx[idx]
            yk = y0 + tk * ddy - k * pitch
            xk = x0 + tk * ddx
            cur = best if idx is None else best[idx]
            ok = ((k >= 0) & (k < arr.n_rows) & (tk > 0) & (tk < cur) & (yk >= 0)
                  & (yk <= g.depth_m) & (xk >= 0) & (xk <= arr.row_length_m)
                  & (np.mod(xk, table_pitch) <= g.table_length_m))
            where = np.nonzero(ok)[0] if idx is None else idx[ok]
            best[where] = tk[ok]
            k_best[where] = k[ok]
            x_best[where] = xk[ok]
            w_best[where] = yk[ok] / ct
        hit = np.nonzero(k_best >= 0)[0]
        idx = sel[hit]
        t[idx] = best[hit]
        kind[idx] = KIND_PANEL
        obj[idx] = arr.index
        row[idx] = k_best[hit]
        x_m[idx] = x_best[hit]
        w_m[idx] = w_best[hit]

    @staticmethod
    def _intersect_building(b: Building, o: np.ndarray, d: np.ndarray, sel: np.ndarray,
                            t: np.ndarray, kind: np.ndarray, obj: np.ndarray) -> None:
        yaw = math.radians(b.yaw_deg)
        ax = np.array([math.cos(yaw), math.sin(yaw)])
        ay = np.array([-ax[1], ax[0]])
        rel = o[:, :2] - b.centre_en_m
        # walls reach a metre below the base so sloping ground never shows a gap under them
        lo = np.array([-b.half_size_m[0], -b.half_size_m[1], b.base_m - 1.0])
        hi = np.array([b.half_size_m[0], b.half_size_m[1], b.base_m + b.height_m])
        oo = np.stack([rel @ ax, rel @ ay, o[:, 2]], axis=1)
        dd = np.stack([d[:, :2] @ ax, d[:, :2] @ ay, d[:, 2]], axis=1)
        with np.errstate(divide='ignore', invalid='ignore'):
            t1 = (lo - oo) / dd
            t2 = (hi - oo) / dd
        tmin = np.nanmax(np.minimum(t1, t2), axis=1)
        tmax = np.nanmin(np.maximum(t1, t2), axis=1)
        ok = (tmax >= tmin) & (tmin > 0) & (tmin < t[sel])
        idx = sel[ok]
        t[idx] = tmin[ok]
        # roof when the entry is through the top face
        top = np.isclose(oo[ok, 2] + tmin[ok] * dd[ok, 2], b.base_m + b.height_m, atol=1e-6)
        kind[idx] = np.where(top, KIND_ROOF, KIND_WALL)
        obj[idx] = b.index

    @staticmethod
    def _intersect_tree(tr: Tree, o: np.ndarray, d: np.ndarray, sel: np.ndarray, t: np.ndarray,
                        kind: np.ndarray, obj: np.ndarray) -> None:
        rel = o - tr.centre_enu_m
        b = np.einsum('ij,ij->i', rel, d)
        c = np.einsum('ij,ij->i', rel, rel) - tr.radius_m ** 2
        disc = b * b - c
        ok = disc >= 0
        tt = np.where(ok, -b - np.sqrt(np.where(ok, disc, 0.0)), np.inf)
        ok &= (tt > 0) & (tt < t[sel])
        idx = sel[ok]
        t[idx] = tt[ok]
        kind[idx] = KIND_TREE
        obj[idx] = tr.index

    def _panel_bits(self, hits: Hits) -> np.ndarray:
        bits = np.zeros(len(hits.t), dtype=np.int64)
        pan = np.nonzero(hits.kind == KIND_PANEL)[0]
        if len(pan) == 0:
            return bits
        table, col, up = self.module_index(hits, pan)
        g_up = np.array([arr.geometry.modules_up for arr in self.arrays])[hits.obj[pan]]
        module = col * g_up + up
        bits[pan] = ((hits.row[pan].astype(np.int64) & 0xFFFF) << 20) \
            | ((table & 0xFFF) << 8) | (module & 0xFF)
        return bits

    def module_index(self, hits: Hits, pan: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Table, module column along the table and module up the slope of panel hits."""
        table = np.zeros(len(pan), dtype=np.int64)
        col = np.zeros(len(pan), dtype=np.int64)
        up = np.zeros(len(pan), dtype=np.int64)
        for ai in np.unique(hits.obj[pan]):
            m = hits.obj[pan] == ai
            g = self.arrays[ai].geometry
            tp = g.table_length_m + g.table_gap_m
            x = hits.x_m[pan][m]
            table[m] = np.floor(x / tp).astype(np.int64)
            xt = x - table[m] * tp
            col[m] = np.clip(np.floor(xt / (g.module_width_m + g.module_gap_m)), 0,
                             g.modules_per_table - 1).astype(np.int64)
            up[m] = np.clip(np.floor(hits.w_m[pan][m] / (g.module_length_m + g.module_gap_m)), 0,
                            g.modules_up - 1).astype(np.int64)
        return table, col, up

def _site_origin(config: SceneConfig, extent_en_m: tuple[float, ...]) -> tuple[float, float]:
    """Site-frame corner of block (0, 0), placed so that the extent's centre is that block's."""
    a = math.radians(config.row_azimuth_deg)
    c = np.array([(extent_en_m[0] + extent_en_m[2]) / 2, (extent_en_m[1] + extent_en_m[3]) / 2])
    bx, by = config.block_size_m
    return (float(c @ [-math.cos(a), math.sin(a)]) - bx / 2,
            float(c @ [-math.sin(a), -math.cos(a)]) - by / 2)

"""The in-memory survey API: one call builds scene, flight, sensors and truth; frames render
lazily.

    from pv_thermal_matcher.sim.survey import SurveyConfig, simulate
    from pv_thermal_matcher.sim.flight import FlightConfig

    survey = simulate(SurveyConfig(layout='dense', seed=3,
                                   flight=FlightConfig(strips=2, images_per_strip=8)))
    for f in survey.frames():          # rendered one at a time (bounded memory)
        f.stamp_ns, f.image, f.encoding, f.intrinsics, f.true_pose, f.prior
        f.as_frame()                   # core.types.Frame for the pipeline
    survey.truth.raycast(stamp_ns, uv_px)   # (N, 3) ENU points, NaN where nothing
    survey.truth.transfer(stamp_a, uv_px, stamp_b)   # the exact correspondences in image b
    survey.save_truth(directory)            # truth/ files as simulate_flight writes them
    survey.enu, survey.sensors (SensorStreams)
    survey.mean_ground_height_m             # paper's H_average: mean terrain under the images

``SimFrame.prior`` is what the sensors give at the image stamp: GNSS fixes interpolated linearly
and attitude samples slerped to the stamp (ENU, :func:`~pv_thermal_matcher.sim.sensors.prior_at`);
it carries the GNSS common offset of metres, the slow wander and the attitude bias/noise.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core.config import check_range
from ..core.errors import ConfigError
from ..core.geometry import CameraIntrinsics, CameraPose, EnuFrame, intersect_plane
from ..core.types import Frame, PosePrior
from .flight import FlightConfig, FlightPlan, plan_flight
from .render import RenderConfig, RenderedImage, Renderer
from .scene import LAYOUTS, Scene, SceneConfig, scene_preset
from .sensors import SensorConfig, SensorStreams, prior_at, simulate_sensors
from .truth import GroundTruth, save_truth

# Baiyun District, Guangzhou (the paper's site); ellipsoidal height of the ground there ~ 10 m.
DEFAULT_ORIGIN = (23.2500, 113.2700, 10.0)


@dataclass(frozen=True)
class SurveyConfig:
    """Everything that defines a simulated survey. ``scene`` overrides the ``layout`` preset."""

    layout: str = 'dense'
    seed: int = 0
    flight: FlightConfig = field(default_factory=FlightConfig)
    sensors: SensorConfig = field(default_factory=SensorConfig)
    render: RenderConfig = field(default_factory=RenderConfig)
    intrinsics: CameraIntrinsics = field(default_factory=CameraIntrinsics)
    scene: SceneConfig | None = None
    origin_lat_lon_alt: tuple[float, float, float] = DEFAULT_ORIGIN  # ENU origin (deg, deg, m)

    def __post_init__(self) -> None:
        if self.layout not in LAYOUTS:
            msg = f'SurveyConfig.layout must be one of {", ".join(LAYOUTS)}, got {self.layout!r}'
            raise ConfigError(msg)
        check_range(self, 'seed', 0, 2 ** 63 - 1)

    @property
    def scene_config(self) -> SceneConfig:
        return self.scene if self.scene is not None else scene_preset(self.layout)

    def to_dict(self) -> dict:
        """JSON-ready record of the configuration."""
        return dataclasses.asdict(dataclasses.replace(self, scene=self.scene_config))


@dataclass(frozen=True)
class SimFrame:
    """One rendered image with its truth and prior."""

    index: int
    stamp_ns: int
    image: np.ndarray  # as RenderedImage.image
    encoding: str
    jpeg: bytes | None
    intrinsics: CameraIntrinsics
    true_pose: CameraPose
    prior: PosePrior
    strip: int  # -1 on strip-end turns
    depth_m: np.ndarray  # (H, W) float32, depth along the optical axis
    temperature_c: np.ndarray  # (H, W) float32, noise-free scene temperature
    surface_id: np.ndarray  # (H, W) int64: >> 56 gives the kind (scene.KIND_*, 1 = panel)

    def as_frame(self) -> Frame:
        """The pipeline's input type (image + prior, no truth)."""
        return Frame(self.stamp_ns, self.image, self.encoding, self.intrinsics, self.prior)


class Survey:
    """A simulated survey; build with :func:`simulate`."""

    def __init__(self, config: SurveyConfig) -> None:
        self.config = config
        self.intrinsics = config.intrinsics
        self.enu = EnuFrame(*config.origin_lat_lon_alt)
        self.plan: FlightPlan = plan_flight(config.flight, config.intrinsics, config.seed)
        extent = self.plan.coverage_en_m(config.intrinsics, config.flight.altitude_m)
        self.scene = Scene.build(config.scene_config, config.seed, extent)
        self.stamps_ns = self.plan.stamps_ns
        self.true_poses = self.plan.true_poses()
        self.mean_ground_height_m = self._measurement_area_height()
        self.sensors: SensorStreams = simulate_sensors(self.plan.trajectory, self.stamps_ns,
                                                       self.enu, config.sensors, config.seed)
        self.truth = GroundTruth(self.scene, config.intrinsics, self.enu,
                                 {int(s): p for s, p in zip(self.stamps_ns, self.true_poses,
                                                            strict=True)},
                                 {int(s): int(k) for s, k in zip(self.stamps_ns, self.plan.strip,
                                                                 strict=True)},
                                 mean_ground_height_m=self.mean_ground_height_m)
        self.renderer = Renderer(self.scene, config.intrinsics, config.render, config.seed)

    def _measurement_area_height(self) -> float:
        """The paper's H_average: mean terrain height under the images (a 9 x 9 grid of each
        image's rays, met at the scene's mean height; the terrain is too gentle to matter)."""
        k = self.intrinsics
        u, v = np.meshgrid(np.linspace(0, k.width_px - 1, 9), np.linspace(0, k.height_px - 1, 9))
        grid = np.stack([u.ravel(), v.ravel()], axis=1)
        pts = np.vstack([intersect_plane(p, k, grid, self.scene.mean_ground_height_m)
                         for p in self.true_poses])
        ok = np.isfinite(pts).all(axis=1)
        return float(self.scene.terrain.height(pts[ok, 0], pts[ok, 1]).mean())

    def __len__(self) -> int:
        return len(self.stamps_ns)

    def prior(self, index: int) -> PosePrior:
        return prior_at(self.sensors, int(self.stamps_ns[index]))

    def render(self, index: int) -> RenderedImage:
        return self.renderer.render(self.true_poses[index], index)

    def frame(self, index: int) -> SimFrame:
        """Render image ``index`` (deterministic: the same pixels whatever the order)."""
        r = self.render(index)
        return SimFrame(index, int(self.stamps_ns[index]), r.image, r.encoding, r.jpeg,
                        self.intrinsics, self.true_poses[index], self.prior(index),
                        int(self.plan.strip[index]), r.depth_m, r.temperature_c, r.surface_id)

    def save_truth(self, directory: str | Path) -> None:
        """Write the ground truth (cameras.csv, priors.csv, scene.json; see :mod:`.truth`)."""
        priors = {int(s): self.prior(i).pose for i, s in enumerate(self.stamps_ns)}
        save_truth(Path(directory), self.truth, seed=self.config.seed,
                   survey=self.config.to_dict(), priors=priors)

    def frames(self, indices: range | list[int] | None = None) -> Iterator[SimFrame]:
        """Render frames one at a time, in stamp order by default."""
        for i in (range(len(self)) if indices is None else indices):
            yield self.frame(i)


def simulate(config: SurveyConfig | None = None) -> Survey:
    """Build a survey (scene, flight, sensor streams, truth); images render lazily."""
    return Survey(config or SurveyConfig())

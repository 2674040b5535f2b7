"""Frame in -> tie points, poses and stats out: the frontend and the smoother composed.

The same object serves the live node, the offline bag processor and the benchmarks, so they
cannot drift apart. It owns the mean ground height the frontend's footprints and homographies
use: initialised from the first prior minus the configured flight height above ground, then
updated from the heights of the triangulated tie points.
"""

from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from .config import (
    DensifyConfig,
    FrontendConfig,
    SmootherConfig,
    check_choice,
    check_numbers,
    check_range,
)
from .criteria import triangulate
from .densify import (
    DensifyStats,
    PassRounds,
    densify,
    detach_after_pass,
    deviation_after_cut,
    pass_frontend_config,
    split_disagreeing,
)
from .errors import ConfigError, InputError, PvThermalError
from .frontend import Frontend
from .geometry import footprint_en, footprint_overlap
from .neighbours import yaw_difference_deg
from .smoother import Smoother, SmootherUpdate, release_freed_memory
from .types import Frame, FrameResult, FrameStats, SurveyResult


@dataclass(frozen=True)
class PipelineConfig:
    """All stage configs plus the pipeline's own; flattened they are the node's ROS parameters
    (``frontend.criteria.length_ratio_max``, ``smoother.window_images``, ...)."""

    frontend: FrontendConfig = field(default_factory=FrontendConfig)
    smoother: SmootherConfig = field(default_factory=SmootherConfig)
    densify: DensifyConfig = field(default_factory=DensifyConfig)
    flight_height_m: float = 40.0  # first image's height above ground: the initial ground height
    ground_height_update_weight: float = 0.3  # weight of each image's tie-point height estimate
    # The ground follows the terrain, not every roof or a bad live pose: the estimate is a low
    # percentile of the recent tie points' heights (panel corners stand 0.6-2.6 m up, ground
    # points at 0), and after the first images it moves at most ``ground_height_max_step_m``
    # per image. Measured on a 1000-image survey with rooftop arrays: the unbounded median
    # followed the roofs and swung from -23 to +13 m around a ground at 4.9 m (pair precision
    # 84 %).
    ground_height_percentile: float = 20.0
    ground_height_free_images: int = 5
    ground_height_max_step_m: float = 0.1
    # Where each image's measurement of the ground comes from. ``raw_ties``: the frontend's tie
    # height of the image (its short-gap pairs' ties intersected through the raw priors, the
    # median weighted by the squared baseline) less ``frontend.matching.feature_height_m``,
    # the median over the last ``ground_height_raw_images`` images matched on the ground (not
    # a raised surface); each image's is off by its pairs' relative attitude error (+-1.5 m)
    # but never drifts. ``smoother``: the ``ground_height_percentile`` of the incremental
    # solution's recent tie-point heights (in the priors' datum). Measured on a 1000-image
    # utility survey: the incremental solution's heights of one strip jumped between -27 and
    # -46 m (and -450 m) around a ground at -39.7 m, the ground estimate ratcheted down to
    # -46 m, and every prediction across the strips went one module off (95.1 % pair
    # precision, 75 % across strips, over the first 400 images). With ``raw_ties`` the
    # estimate waits for ``ground_height_free_images`` measurements before it moves (a single
    # pair's tie height is metres off). With ``predict_from_refined_poses`` the ground lives
    # in the solution's datum: ``smoother``.
    ground_height_source: str = 'raw_ties'
    ground_height_raw_images: int = 15
    # Predict matches from the raw GNSS/attitude priors (False) or from the smoother's current
    # poses of the window images (True). Priors: on a 298-image survey with 98-image strips the
    # incremental solution drifted along the strips, predictions from it locked onto whole-module
    # shifts (82 % pair precision, 2 m camera error) where the priors gave 99.96 % and 0.12 m.
    predict_from_refined_poses: bool = False
    # An unknown flight height: every predicted displacement scales with the height above
    # the ground, so a wrong ``flight_height_m`` mispredicts each shift by a share of the
    # baseline (a 60 m flight read as 40 m: ~50 px, two modules; no tie in the first 21
    # images of a 64-image survey). Each of the first ``flight_height_probe_images`` images is
    # matched again against the image before it at each of these heights
    # above the ground (priors as the prediction); the ties of the height nearest the
    # configured one among those whose ties per predicted overlap come within
    # ``flight_height_probe_density_tolerance`` of the best (and that give
    # ``flight_height_probe_min_ties``), intersected through the priors, measure the ground
    # (``ground_height_percentile``). One pair's measurement is only as good as the
    # priors' relative attitude (half a degree is 10 % of a 100 px parallax: 68.6 m on an
    # 80 m flight) or off by a module when the pair matched a repetition, so the median of the
    # largest group of measurements within 10 % of each other is taken (at least
    # ``flight_height_probe_pairs_min``; turn images and pairs across a turn are not probed).
    # It replaces the configured ground when the two flight heights differ by more than
    # ``flight_height_tolerance``. () turns it off.
    flight_height_candidates_m: tuple[float, ...] = (
        20.0, 25.0, 30.0, 35.0, 40.0, 45.0, 50.0, 55.0, 60.0, 70.0, 80.0, 90.0, 100.0, 115.0,
        130.0, 150.0)
    flight_height_probe_images: int = 8
    flight_height_probe_min_ties: int = 30
    flight_height_probe_pairs_min: int = 3  # agreeing measured pairs for a decision
    # A row alias matched at a lower height than the flight's (a longer predicted shift, one
    # row too far) predicts less overlap but finds fewer ties still (its repetition lacks the
    # scene's unique features): the 100 m survey's 55 m alias gave 0.78-0.81 of the true
    # height's ties per overlap, and with more than half the most ties it passed the old rule
    # (nearest the configured height among those) in three pairs that agreed on it. One at a higher
    # height overlaps more and gives more ties at about the same density: within this
    # fraction of the best the configured height decides.
    flight_height_probe_density_tolerance: float = 0.1
    flight_height_tolerance: float = 0.25

    def __post_init__(self) -> None:
        if not isinstance(self.frontend, FrontendConfig) or \
                not isinstance(self.smoother, SmootherConfig) or \
                not isinstance(self.densify, DensifyConfig):
            msg = ('PipelineConfig.frontend / .smoother / .densify must be FrontendConfig / '
                   'SmootherConfig / DensifyConfig')
            raise ConfigError(msg)
        check_range(self, 'flight_height_m', 0.0, 10000.0, low_open=True)
        check_range(self, 'ground_height_update_weight', 0.0, 1.0)
        check_range(self, 'ground_height_percentile', 0.0, 100.0)
        check_range(self, 'ground_height_free_images', 0, 1000000)
        check_range(self, 'ground_height_max_step_m', 0.0, 1000.0)
        check_choice(self, 'ground_height_source', ('raw_ties', 'smoother'))
        check_range(self, 'ground_height_raw_images', 1, 100000)
        check_numbers(self, 'flight_height_candidates_m', 1.0, 10000.0, nonempty=False)
        check_range(self, 'flight_height_probe_images', 0, 1000000)
        check_range(self, 'flight_height_probe_min_ties', 1, 1000000)
        check_range(self, 'flight_height_probe_pairs_min', 1, 1000000)
        check_range(self, 'flight_height_probe_density_tolerance', 0.0, 1.0)
        check_range(self, 'flight_height_tolerance', 0.0, 10.0)


def probe_height_choice(candidates: Sequence[tuple[float, int, float]], configured_m: float,
                        density_tolerance: float) -> int:
    """Index of the flight height a probed pair is measured at, of (height m, tie count,
    predicted footprint overlap) candidates: the one nearest ``configured_m`` among those whose
    ties per overlap come within ``density_tolerance`` of the best. Not the most ties: a
    shorter predicted shift matched on a repetition (a row one baseline short) overlaps more
    and gives more ties (a 40 m flight at 70 % overlap: 120 m won), a longer one fewer but
    more than half the most (the 100 m survey's 55 m alias)."""
    density = [n / max(overlap, 0.1) for _, n, overlap in candidates]  # (no overlap: 0.1)
    keep = (1.0 - density_tolerance) * max(density)
    return min((i for i, d in enumerate(density) if d >= keep),
               key=lambda i: abs(math.log(candidates[i][0] / configured_m)))


@dataclass(frozen=True)
class FlightHeightProbe:
    """The flight height measured from the first pairs (PipelineConfig.flight_height_*)."""

    measured_m: float  # prior altitude minus the median measured ground (m)
    pairs: int  # pairs in the agreeing group the measurement is the median of
    applied: bool  # it replaced the configured flight height (beyond the tolerance)


def _check_frame(frame: Frame) -> None:
    """Raise InputError for a frame the smoother cannot take (non-finite or improper prior)."""
    pose = frame.prior.pose
    r = pose.enu_from_optical
    sigma = np.asarray(frame.prior.position_sigma_m, dtype=np.float64).reshape(-1)
    if not (np.all(np.isfinite(pose.position_enu_m)) and np.all(np.isfinite(r))):
        msg = f'image {frame.stamp_ns}: prior pose is not finite'
        raise InputError(msg)
    if not np.allclose(r.T @ r, np.eye(3), atol=1e-6) or np.linalg.det(r) <= 0:
        msg = f'image {frame.stamp_ns}: prior rotation is not a proper rotation matrix'
        raise InputError(msg)
    if sigma.shape != (3,) or not np.all(np.isfinite(sigma)) or np.any(sigma <= 0) \
            or not (math.isfinite(frame.prior.attitude_sigma_deg)
                    and frame.prior.attitude_sigma_deg > 0):
        msg = f'image {frame.stamp_ns}: prior sigmas must be finite and positive'
        raise InputError(msg)


class Pipeline:
    """Image by image matching and incremental aerial triangulation; ``finish()`` refines."""

    def __init__(self, config: PipelineConfig = PipelineConfig()) -> None:
        self.config = config
        self.frontend = Frontend(config.frontend)
        self.smoother = self._new_smoother()
        self._stats: dict[int, FrameStats] = {}
        self._ground_height_m: float | None = None
        self._ground_updates = 0
        self._raw_grounds: deque[float] = deque(maxlen=config.ground_height_raw_images)
        self._probe_grounds: list[float] = []  # grounds measured by probed pairs (ENU up, m)
        self._probe_frames: list[Frame] = []  # the frames so far while probing (a restart)
        self._probe_last = None  # the previous probed frame's features
        self._probes_left = config.flight_height_probe_images if \
            config.flight_height_candidates_m else 0
        self.flight_height_probe: FlightHeightProbe | None = None  # None: nothing measured
        self.errors = 0  # frames that failed and were counted
        self.densify_stats: DensifyStats | None = None  # the second pass, when finish() ran it

    def _new_smoother(self) -> Smoother:
        return Smoother(self.config.smoother, post_adjustment_rmse_factor=(
            self.config.frontend.criteria.post_adjustment_rmse_factor))

    def release(self) -> None:
        """After :meth:`finish`: forget the triangulation (its SurveyResult holds the cameras
        and tie points) and hand the freed heap back, so exports do not stack on it (at 3758
        images the smoother's tracks and poses are ~1 GB). Frames processed after this start
        a new block."""
        self.smoother = self._new_smoother()
        release_freed_memory()

    @property
    def ground_height_m(self) -> float | None:
        """The current mean ground height (ENU up, m); None before the first frame."""
        return self._ground_height_m

    @property
    def frame_stats(self) -> tuple[FrameStats, ...]:
        return tuple(self._stats.values())

    def process(self, frame: Frame) -> FrameResult:
        """Match one image against its neighbours and update the triangulation.

        Never raises for a bad frame: a PvThermalError is caught, set as ``stats.error``,
        counted, and the frame contributes nothing (a frame the frontend could not match still
        enters the smoother with its prior and is reported as not aligned).
        """
        t0 = time.perf_counter()
        stamp = int(frame.stamp_ns)
        stats = FrameStats(stamp_ns=stamp)
        tie_points, cameras = (), ()
        try:
            if stamp in self._stats:
                msg = f'image {stamp} was already processed'
                raise InputError(msg)
            _check_frame(frame)
            if self._ground_height_m is None:
                self._ground_height_m = float(frame.prior.pose.position_enu_m[2]
                                              - self.config.flight_height_m)
            if self._probes_left:
                self._probe_flight_height(frame)
            refined = {}
            if self.config.predict_from_refined_poses:
                refined = {e.stamp_ns: e.pose for e in
                           self.smoother.camera_estimates(self.frontend.window_stamps)
                           if e.aligned}
            out = self.frontend.process(frame, ground_height_m=self._ground_height_m,
                                        refined_poses=refined)
            stats = out.stats
            up = self.smoother.add_image(stamp, frame.prior, frame.intrinsics, out.observations)
            stats.time_smoother_ms = up.time_ms
            stats.rejected_post_adjustment += up.rejected_post_adjustment
            stats.aligned = up.aligned
            self._update_ground_height()
            tie_points = self.smoother.tie_points(up.tracks)
            cameras = self.smoother.camera_estimates(up.cameras)
        except PvThermalError as exc:
            stats.error = f'{type(exc).__name__}: {exc}'
            self.errors += 1
        stats.time_total_ms = (time.perf_counter() - t0) * 1e3
        self._stats.setdefault(stamp, stats)
        return FrameResult(stamp, stats, tie_points, cameras)

    def _probe_flight_height(self, frame: Frame) -> None:
        """Before the new image is matched: measure the ground from its pair with the image
        before it (PipelineConfig.flight_height_*). As soon as
        ``flight_height_probe_pairs_min`` measurements agree, their group's median replaces
        the ground when the flight heights differ beyond the tolerance, and the images
        matched so far at the wrong height are matched again from a fresh front end and
        smoother (their wrong ties would stay in the block: an 80 m utility survey kept 10 %
        wrong pairs and metres of camera error from four such images); the probing ends."""
        self._probes_left -= 1
        try:
            new = self.frontend.describe(frame)
        except Exception:  # a bad image: no measurement (its matching counts the error)
            new = None
        last, self._probe_last = self._probe_last, new
        if last is not None and new is not None and yaw_difference_deg(
                last.prior.pose.yaw_deg(), new.prior.pose.yaw_deg()) <= \
                self.config.frontend.criteria.turn_yaw_rate_deg:
            ground = self._measure_ground(last, new)  # a turn's attitude prior is the worst
            if ground is not None:
                self._probe_grounds.append(ground)
        earlier, self._probe_frames = self._probe_frames, [*self._probe_frames, frame]
        altitude_m = float(frame.prior.pose.position_enu_m[2])
        heights = altitude_m - np.array(self._probe_grounds)
        # The largest group of measurements within 10 % of each other: one pair's is off by its
        # priors' relative attitude (+-8 %), a pair matched on a repetition by a module or a row.
        near = [np.abs(heights - h) <= 0.1 * h for h in heights]
        decided = bool(near) and \
            max(map(np.sum, near)) >= self.config.flight_height_probe_pairs_min
        if decided or not self._probes_left:
            self._probes_left = 0
            self._probe_frames, self._probe_last = [], None
        if not decided:
            return  # probe the next image (as many as flight_height_probe_images)
        group = max(near, key=lambda m: (int(m.sum()), -float(np.std(heights[m]))))
        ground_m = altitude_m - float(np.median(heights[group]))
        configured = self.config.flight_height_m
        applied = abs(ground_m - (altitude_m - configured)) > \
            self.config.flight_height_tolerance * configured
        self.flight_height_probe = FlightHeightProbe(altitude_m - ground_m, int(group.sum()),
                                                     applied)
        if applied:
            self._ground_height_m = ground_m
            self._match_again(earlier)

    def _match_again(self, frames: list[Frame]) -> None:
        """Forget the block and match these frames again (after the flight-height probe)."""
        self.frontend = Frontend(self.config.frontend)
        self.smoother = self._new_smoother()
        self._ground_updates = 0
        self._raw_grounds.clear()
        for f in frames:
            old = self._stats.pop(int(f.stamp_ns), None)
            self.errors -= bool(old is not None and old.error)
        for f in frames:
            self.process(f)

    def _measure_ground(self, old, new) -> float | None:
        """One pair's ground (ENU up, m, the priors' datum): matched at every candidate height,
        the ties of the height nearest ``flight_height_m`` among those whose ties per predicted
        footprint overlap come within ``flight_height_probe_density_tolerance`` of the best,
        intersected through the priors, at the ground percentile; None when no height gives
        ``flight_height_probe_min_ties``. (The tie count is flat over the heights the coarse
        search can correct: it says where the pair matches, the intersection how high the
        ground is.)"""
        altitude_m = float(new.prior.pose.position_enu_m[2])
        need = self.config.flight_height_probe_min_ties
        tried = []  # (height, tie count, predicted overlap, ties)
        for height_m in self.config.flight_height_candidates_m:
            ground = altitude_m - height_m
            ties, _ = self.frontend.match_stored(old, new, old.prior.pose, new.prior.pose,
                                                 ground_height_m=ground, surface_m=ground)
            if len(ties.keys_b) < need:
                continue
            overlap = footprint_overlap(footprint_en(old.prior.pose, old.intrinsics, ground),
                                        footprint_en(new.prior.pose, new.intrinsics, ground))
            tried.append((height_m, len(ties.keys_b), overlap, ties))
        if not tried:
            return None
        best = tried[probe_height_choice([t[:3] for t in tried], self.config.flight_height_m,
                                         self.config.flight_height_probe_density_tolerance)][3]
        x = triangulate(old.prior.pose, new.prior.pose, old.intrinsics, new.intrinsics,
                        best.uv_a, best.uv_b)
        heights = x[np.isfinite(x).all(axis=1), 2]
        heights = heights[heights < altitude_m]
        if len(heights) < need:
            return None
        return float(np.percentile(heights, self.config.ground_height_percentile))

    def _update_ground_height(self) -> None:
        cfg = self.config
        if self._ground_height_m is None:
            return
        raised = self.frontend.last_surface_m is not None and \
            self.frontend.last_surface_m > self._ground_height_m
        if cfg.ground_height_source == 'raw_ties' and not cfg.predict_from_refined_poses:
            tie_height = self.frontend.last_tie_height_m
            if tie_height is not None and not raised:
                self._raw_grounds.append(tie_height
                                         - cfg.frontend.matching.feature_height_m)
            # One image's measurement is metres off: the first wait for a few more.
            enough = len(self._raw_grounds) >= max(1, min(cfg.ground_height_free_images,
                                                          cfg.ground_height_raw_images))
            h = float(np.median(self._raw_grounds)) if enough else None
        else:
            h = self.smoother.ground_height_m(prior_frame=not cfg.predict_from_refined_poses,
                                              percentile=cfg.ground_height_percentile)
        if h is None:
            return
        step = cfg.ground_height_update_weight * (h - self._ground_height_m)
        # Nothing stands below the ground: the first images may lower it freely, but raise it
        # only at the bounded rate, and not at all while the image in view is matched on a
        # raised surface (a rooftop array: its ties say nothing of the ground). A flight that
        # starts over a roof otherwise lifted the ground to the roof, and the ground images
        # after it then intersected below that ground and were rejected (six images of the
        # dense 1000-image survey not aligned).
        if raised:
            step = min(step, 0.0)
        if self._ground_updates >= cfg.ground_height_free_images:
            step = float(np.clip(step, -cfg.ground_height_max_step_m,
                                 cfg.ground_height_max_step_m))
        else:
            step = min(step, cfg.ground_height_max_step_m)
        self._ground_height_m += step
        self._ground_updates += 1

    def finish(self, revisit: Callable[[], Iterable[Frame]] | None = None) -> SurveyResult:
        """Global refinement (batch LM over all images and tie points, post-adjustment
        rejection), then every camera and tie point. The frame stats carry the final
        ``aligned`` flags and the rejections made against the global solution. The front
        end's window is released first (its features are not needed any more), so later
        frames are matched against nothing.

        ``revisit``: the survey's frames again, in flight order (process_bag reads the bag a
        second time). With it and ``densify.enabled``, the guided second pass (core.densify)
        matches the overlapping pairs the window never saw with the refined poses, links
        their ties into the tracks and refines again, cuts loose the runs the block then puts
        off the GNSS (``detach_after_pass_rounds``, each round refined) and refines a last
        time, with the GNSS increments (``gnss_increments_in_refinement``; the refinements
        before it go without, so a run's step stays visible); ``densify_stats`` says what it
        did. Tracks it merges keep the id of the longer one. Without ``revisit`` (the live
        node) and with ``densify.detach_rounds_without_pass``, the detector's rounds run
        after the first refinement the same way, and then the last refinement."""
        self.frontend.release()
        cfg = self.config
        if cfg.smoother.global_refinement and self.smoother.image_count:
            second_pass = revisit is not None and cfg.densify.enabled
            # Without the images again (the live node) the runs can still be cut for good.
            cut_only = not second_pass and cfg.densify.detach_rounds_without_pass > 0
            # A block searched for detached runs is refined without the GNSS increments (they
            # spread a run's step into its neighbours); the last refinement has them.
            searched = second_pass or cut_only
            up = self.smoother.refine(gnss_increments=False if searched else None,
                                      tiles=not searched)
            release_freed_memory()  # the LM's freed GBs, before the exports allocate
            stats = DensifyStats()
            first_deviation_m = deviation_after_cut(self.smoother, cfg.densify) \
                if second_pass else 0.0  # the pass's gate: the block before the split
            if searched and split_disagreeing(self.smoother, cfg.densify, stats):
                # Strips tied a row off bend towards each other: refined apart first, so the
                # run detector sees the block the GNSS holds (the gate judged it before).
                up = self.smoother.refine(gnss_increments=False, tiles=False)
                release_freed_memory()
            rematched = False
            if second_pass:
                changed = False
                rounds, shared = cfg.densify.pass_rounds, PassRounds()
                for k in range(rounds):
                    # Round k matches the closest 1/(rounds - k) of the pairs planned now.
                    done = self._densify(revisit(), stats if k == 0 else DensifyStats(),
                                         first_deviation_m if k == 0 else None,
                                         share=1.0 / (rounds - k), rounds=shared)
                    if k == 0:
                        self.densify_stats = done
                    else:
                        self.densify_stats.add_round(done)
                    if done.changed_block:
                        changed = True
                        up = self.smoother.refine(gnss_increments=False, tiles=False)
                        release_freed_memory()
                if changed:
                    up = self._cut_for_good(cfg.densify.detach_after_pass_rounds, up)
                if cfg.densify.rematch_after_cut and self.densify_stats.detached_after_images:
                    # The images left unaligned by the cut (or by the pass): their pairs
                    # once more, predicted from the block the cut left; the last refinement
                    # below judges the ties.
                    again = self._densify(revisit(), DensifyStats(), None, share=1.0,
                                          rounds=PassRounds(), unaligned_only=True)
                    self.densify_stats.rematch_predicted = again.unaligned_predicted
                    self.densify_stats.rematch_linked_pairs = again.linked_pairs
                    self.densify_stats.errors += again.errors  # its bad images counted too
                    self.densify_stats.time_s += again.time_s
                    rematched = again.changed_block
            elif cut_only:
                stats.skipped = 'no second pass (only the cut of detached runs)'
                self.densify_stats = stats
                up = self._cut_for_good(cfg.densify.detach_rounds_without_pass, up)
            # ... and the tiles (both only here: they spread or smooth what the cuts judge).
            if searched and (cfg.smoother.gnss_increments_in_refinement
                             or cfg.smoother.refine_tile_sweeps or rematched):
                up = self.smoother.refine()
                release_freed_memory()
            # Further rounds of the last refinement, each on the observations the one before
            # kept (SmootherConfig.last_refinement_rounds); their rejections add up.
            for _ in range(cfg.smoother.last_refinement_rounds - 1):
                more = self.smoother.refine(rejudge=False)
                release_freed_memory()
                for stamp, n in up.rejected_by_stamp.items():
                    more.rejected_by_stamp[stamp] = more.rejected_by_stamp.get(stamp, 0) + n
                up = more
            # The global solution judges every observation again: its counts replace the
            # window counts made against partial solutions.
            for stamp, stats in self._stats.items():
                stats.rejected_post_adjustment = up.rejected_by_stamp.get(stamp, 0)
        cameras = self.smoother.camera_estimates()
        for cam in cameras:
            if cam.stamp_ns in self._stats:
                self._stats[cam.stamp_ns].aligned = cam.aligned
        return SurveyResult(cameras, self.smoother.tie_points(), tuple(self._stats.values()))

    def _cut_for_good(self, rounds: int, up: SmootherUpdate) -> SmootherUpdate:
        """Rounds of the detached-run detector on the refined block, each cut refined (without
        the GNSS increments), until one cuts nothing new; counted in ``densify_stats``."""
        cut: set[int] = set()
        for _ in range(rounds):
            if not detach_after_pass(self.smoother, self.config.densify, self.densify_stats,
                                     cut):
                break
            up = self.smoother.refine(gnss_increments=False, tiles=False)
            release_freed_memory()
        return up

    def _densify(self, frames: Iterable[Frame], stats: DensifyStats,
                 deviation_m: float | None, *, share: float, rounds: PassRounds,
                 unaligned_only: bool = False) -> DensifyStats:
        """A round of the second pass with a front end that predicts from the refined poses."""
        dc, fc = self.config.densify, self.config.frontend
        frontend = Frontend(pass_frontend_config(fc, dc))
        turns = {s: st.strip_end_turn for s, st in self._stats.items()}
        ground = self._ground_height_m if self._ground_height_m is not None else 0.0
        return densify(self.smoother, frontend, frames, dc, turns=turns,
                       overlap_min=fc.criteria.footprint_overlap_min, ground_height_m=ground,
                       stats=stats, deviation_m=deviation_m, share=share, rounds=rounds,
                       unaligned_only=unaligned_only)

"""The matching front end: one image in, tie-point observations with stable track ids out.

Composition of the stages, in the paper's order (figure 2): block classification, line features
on PV blocks and point features on background blocks, neighbour selection by footprint overlap
(coverage criterion), prior-guided pair matching, the line criteria (length, slope, coordinate
difference), the endpoint cut, the reprojection criterion with a pose refined from the pair's
line ties, points matched again through that pose on the ground plane (height-aware), the pair's
height through the raw priors (a pair below the ground is aligned on a repetition; the image's
tie height is the local surface its successor is matched on: rooftop arrays), the
cross-pair consistency check (a pair aligned on a repetition shift contradicts the image's other
pairs), and tracks.

``FrontendConfig(mode='sift_baseline')`` is the paper's SIFT row for comparison: SIFT on every
block, nearest neighbour with Lowe's ratio test and a MAGSAC fundamental matrix per pair, no
lines, no prior gate and no criteria (neighbours are still chosen by footprint overlap, so both
modes see the same pairs).
"""

from __future__ import annotations

import dataclasses
import time
from collections import OrderedDict, defaultdict
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from . import criteria as crit
from .blocks import classify_blocks, feature_image
from .config import FrontendConfig
from .geometry import CameraIntrinsics, CameraPose, apply_homography
from .lines import LineFeatures, detect_lines
from .matching import (
    PairMatches,
    align_image,
    alignment_score,
    match_pair,
    match_points,
    predicted_mapping,
    prior_sigma_px,
)
from .neighbours import StripTracker, predicted_footprint, select_neighbours
from .offsets import (
    MergeVote,
    Offset,
    OffsetBook,
    consensus,
    corrected_pose,
    ground_shift_m,
    merge_decision,
    tie_shift_m,
)
from .points import PointFeatures, detect_points
from .tracks import TrackBook, TrackObservation
from .types import Frame, FrameStats, NeighbourStats, PosePrior, TieKind

__all__ = ['Frontend', 'FrontendOutput', 'TrackObservation']


@dataclass(frozen=True)
class FrontendOutput:
    """What one image added: its stats and the new observations (see ``Frontend.process``)."""

    stamp_ns: int
    stats: FrameStats
    observations: tuple[TrackObservation, ...]


@dataclass
class _Stored:
    """A window image: what later images are matched against."""

    stamp_ns: int
    intrinsics: CameraIntrinsics
    prior: PosePrior
    small: np.ndarray  # matching.align_image of the feature image
    points: PointFeatures
    lines: LineFeatures
    strip_id: int
    turn: bool
    # Median height (ENU up, m) of its accepted ties intersected with the raw priors of its
    # short-gap pairs; None when it has none (see ``Frontend._neighbour_surface``).
    tie_height_m: float | None = None


@dataclass(frozen=True)
class _Ties:
    """Accepted ties of one pair: keys and pixels in the stored (a) and new (b) image, and
    each line endpoint's segment direction in each (rad, NaN for a point; TrackObservation)."""

    keys_a: list
    keys_b: list
    uv_a: np.ndarray
    uv_b: np.ndarray
    kinds: list
    angles_a_rad: np.ndarray
    angles_b_rad: np.ndarray
    h_ab: np.ndarray | None = None  # the pair's refined mapping (None: SIFT baseline)
    held: bool = False  # a turn pair aligned by a margin only a closed loop can confirm
    # Median height of the ties through the raw priors (short-gap pairs only, else None).
    raw_height_m: float | None = None

    def drop(self) -> _Ties:
        return _Ties([], [], self.uv_a[:0], self.uv_b[:0], [], self.angles_a_rad[:0],
                     self.angles_b_rad[:0], self.h_ab)

    def links(self) -> Iterator[tuple]:
        """Per tie: (key a, key b, uv a, uv b, kind, angle a, angle b), TrackBook.link's order
        less the stamps."""
        return zip(self.keys_a, self.keys_b, map(tuple, self.uv_a), map(tuple, self.uv_b),
                   self.kinds, map(float, self.angles_a_rad), map(float, self.angles_b_rad))


@dataclass
class _Pass:
    """One matching pass of a new image (``Frontend._match_neighbours``)."""

    pair_ties: list  # (stored image, _Ties, NeighbourStats) per chosen neighbour
    measured: list  # (pair index, family, offset of b) of the accepted pairs
    edges: dict  # stored stamp -> offset of b minus a's (EN m), this image
    held: list  # (stored stamp, ties, offset difference) of the held turn pairs
    offset_b: Offset | None

    def tie_count(self) -> int:
        return sum(len(ties.keys_b) for _, ties, _ in self.pair_ties)


_COUNTERS = ('candidate_matches', 'rejected_length', 'rejected_slope',
             'rejected_coordinate_difference', 'rejected_reprojection')


def _counters(stats: FrameStats) -> tuple:
    """The counts a matching pass adds to (to undo a pass that is not kept)."""
    return tuple(getattr(stats, n) for n in _COUNTERS), list(stats.neighbours)


def _restore(stats: FrameStats, counts: tuple) -> None:
    values, neighbours = counts
    for name, value in zip(_COUNTERS, values):
        setattr(stats, name, value)
    stats.neighbours[:] = neighbours


def _nearest_in_time(choices: list, stamp_ns: int) -> list:
    """Neighbour choices ordered by time from the new image (the best predicted first)."""
    return sorted(choices, key=lambda c: (abs(c.stamp_ns - stamp_ns), c.stamp_ns))


class Frontend:
    """Stateful matcher over a sliding window of images (not thread-safe: one caller)."""

    def __init__(self, config: FrontendConfig = FrontendConfig(), *,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        """``clock`` times the stages (seconds); benchmarks pass ``time.thread_time`` to measure
        single-core CPU time on a shared machine."""
        self._config = config
        self._clock = clock
        self._window: OrderedDict[int, _Stored] = OrderedDict()
        self._tracks = TrackBook()
        self._strips = StripTracker(config.neighbours, config.criteria)
        self._offsets = OffsetBook()
        # Held turn pairs by (a, b) stamps: their ties and b's ground offset minus a's (EN m)
        # (MatchConfig.turn_loop_closure).
        self._held: dict[tuple[int, int], tuple[_Ties, np.ndarray]] = {}
        self.held_pairs_confirmed = 0  # held turn pairs a later image's loop accepted
        self.held_pairs_expired = 0  # held turn pairs forgotten unconfirmed (their ties dropped)
        # Pairs between two offset families, held until enough images vote on how the families
        # relate (MatchConfig.family_merge_votes), oldest first.
        self._votes: list[MergeVote] = []
        self.family_pairs_confirmed = 0  # held pairs that agreed with their families' join
        self.family_pairs_rejected = 0  # held pairs that disagreed (ties dropped)
        self.family_pairs_expired = 0  # held pairs forgotten before a join (ties dropped)
        # The local surface (ENU up, m) the last image was matched on: above the ground passed
        # in when it was over a rooftop array (``_neighbour_surface``); None before the first.
        self.last_surface_m: float | None = None
        # The last image's tie height (ENU up, m; ``_tie_height``), None without short-gap ties.
        self.last_tie_height_m: float | None = None

    def held_counts(self) -> dict[str, int]:
        """What became of the held pairs so far: turn pairs (``turn_loop_closure``) and pairs
        between offset families (``family_merge_votes``)."""
        return {'turn_confirmed': self.held_pairs_confirmed,
                'turn_expired': self.held_pairs_expired,
                'family_confirmed': self.family_pairs_confirmed,
                'family_rejected': self.family_pairs_rejected,
                'family_expired': self.family_pairs_expired}

    def _ms(self, t0: float) -> float:
        return (self._clock() - t0) * 1e3

    @property
    def config(self) -> FrontendConfig:
        return self._config

    @property
    def window_stamps(self) -> tuple[int, ...]:
        return tuple(self._window)

    def forget(self, stamp_ns: int) -> None:
        """Drop an image from the window (its tracks keep their ids; it gets no new matches)."""
        self._window.pop(stamp_ns, None)
        self._tracks.forget(stamp_ns)
        self._offsets.forget(stamp_ns)
        for key in [k for k in self._held if stamp_ns in k]:
            del self._held[key]
            self.held_pairs_expired += 1
        for vote in list(self._votes):
            kept = [] if vote.stamp_ns == stamp_ns else \
                [p for p in vote.pairs if p[0] != stamp_ns]
            self.family_pairs_expired += len(vote.pairs) - len(kept)
            vote.pairs = kept
            if vote.stamp_ns == stamp_ns:  # its evidence leaves with it
                self._votes.remove(vote)

    def release(self) -> None:
        """Forget every window image (the survey is over: nothing more will be matched); the
        tracks keep their ids. Frees the stored features before the global refinement."""
        for stamp in list(self._window):
            self.forget(stamp)

    def describe(self, frame: Frame, *, turn: bool = False,
                 points_per_megapixel: float = 0.0) -> _Stored:
        """An image's features as the window stores them, outside the window (the guided second
        pass, core.densify). ``turn``: it is a strip-end turn image (the slope criterion is
        skipped for its pairs and its alignment must be unambiguous by the turn margin).
        ``points_per_megapixel`` > 0: at least this many points, the strongest weaker SIFT
        points making up the count whatever the lines (``PointConfig.contrast_threshold_min``).
        """
        return self.describe_variants(frame, turn=turn,
                                      points_per_megapixel=(points_per_megapixel,))[0]

    def describe_variants(self, frame: Frame, *, turn: bool = False,
                          points_per_megapixel: Sequence[float]) -> list[_Stored]:
        """:meth:`describe` once per ``points_per_megapixel`` entry, from one extraction: the
        descriptions share all but the points."""
        stats = FrameStats(stamp_ns=int(frame.stamp_ns))
        gray, point_sets, lines = self._extract(frame, stats, points_per_megapixel)
        small = align_image(gray, self._config.matching.align_scale)
        return [_Stored(int(frame.stamp_ns), frame.intrinsics, frame.prior, small, points, lines,
                        -1, turn) for points in point_sets]

    def match_stored(self, old: _Stored, new: _Stored, pose_a: CameraPose, pose_b: CameraPose,
                     *, ground_height_m: float, surface_m: float) -> tuple[_Ties, FrameStats]:
        """Match two described images predicted from the given poses with every criterion of a
        window pair (no offset chain: the poses are the prediction). Returns the accepted ties
        (none when the pair is ambiguous) and the pair's counts."""
        stats = FrameStats(stamp_ns=new.stamp_ns)
        nstats = NeighbourStats(old.stamp_ns, 0.0, matched=True)
        stats.neighbours.append(nstats)
        ties = self._pair(old, new, pose_a, pose_b, ground_height_m, surface_m, stats, nstats)
        return (ties if nstats.matched else ties.drop()), stats

    def process(self, frame: Frame, *, ground_height_m: float,
                refined_poses: Mapping[int, CameraPose] | None = None) -> FrontendOutput:
        """Classify, extract, select neighbours, match, apply criteria, extend tracks.

        frame: image + intrinsics + GNSS/attitude prior. ground_height_m: mean ground height (ENU
        up, m). refined_poses: current estimates of earlier images by stamp_ns, used instead of
        their priors for prediction and the reprojection criterion. Never raises for bad images:
        they give no observations, counted stats and ``stats.error`` set when a stage failed.
        """
        stats = FrameStats(stamp_ns=int(frame.stamp_ns))
        t_start = self._clock()
        self.last_tie_height_m = None
        try:
            observations = self._process(frame, stats, float(ground_height_m),
                                         refined_poses or {})
        except Exception as exc:  # the contract: a bad frame is a counted drop, never a raise
            stats.error = f'{type(exc).__name__}: {exc}'
            observations = []
            if stats.stamp_ns not in self._window:
                self._tracks.forget(stats.stamp_ns)
        stats.tie_observations = sum(1 for o in observations if o.stamp_ns == stats.stamp_ns)
        stats.time_total_ms = self._ms(t_start)
        return FrontendOutput(stats.stamp_ns, stats, tuple(observations))

    # ------------------------------------------------------------------------------------------

    def _extract(self, frame: Frame, stats: FrameStats,
                 points_per_megapixel: Sequence[float] = (0.0,)
                 ) -> tuple[np.ndarray, list[PointFeatures], LineFeatures]:
        """The grey image, one point set per ``points_per_megapixel`` entry (0: the configured
        detection; > 0: made up to that many whatever the lines) and the lines; ``stats`` count
        the first point set."""
        cfg = self._config

        def point_sets(mask: np.ndarray | None, lines: int) -> list[PointFeatures]:
            return [detect_points(gray, mask, cfg.points, lines=lines) if upm <= 0 else
                    detect_points(gray, mask, dataclasses.replace(
                        cfg.points, min_features_per_megapixel=upm))
                    for upm in points_per_megapixel]

        t0 = self._clock()
        gray = feature_image(frame.image, frame.encoding, cfg.blocks)
        if cfg.mode == 'sift_baseline':
            stats.time_blocks_ms = self._ms(t0)
            t0 = self._clock()
            points = point_sets(None, 0)
            stats.time_points_ms = self._ms(t0)
            stats.points_detected = len(points[0])
            return gray, points, LineFeatures.empty()
        blocks = classify_blocks(frame.image, frame.encoding, gray, cfg.blocks)
        stats.pv_blocks, stats.background_blocks = blocks.pv_blocks, blocks.background_blocks
        stats.time_blocks_ms = self._ms(t0)
        t0 = self._clock()
        lines = detect_lines(gray, blocks.line_mask, cfg.lines)
        stats.time_lines_ms = self._ms(t0)
        t0 = self._clock()
        point_mask = blocks.point_mask
        if blocks.pv_blocks and len(lines) < cfg.blocks.lineless_lines_per_pv_block * \
                blocks.pv_blocks:
            point_mask = None  # no panels in view, whatever the palette says: points everywhere
        points = point_sets(point_mask, len(lines))
        stats.time_points_ms = self._ms(t0)
        stats.lines_detected, stats.points_detected = len(lines), len(points[0])
        return gray, points, lines

    def _pose_of(self, stored: _Stored, refined: Mapping[int, CameraPose]) -> CameraPose:
        return refined.get(stored.stamp_ns, stored.prior.pose)

    def _predicted_pose(self, prior: CameraPose, refined: Mapping[int, CameraPose]
                        ) -> CameraPose:
        """The new image's pose for prediction: with ``bias_images`` > 0, its prior moved by the
        recent refined images' prior error (GNSS offset, attitude bias: slow, so the neighbours'
        error is the new image's too), for refined poses in another datum than the GNSS (ground
        control, truth). Otherwise the prior itself."""
        if self._config.neighbours.bias_images == 0:
            return prior
        recent = [s for s in reversed(self._window.values()) if s.stamp_ns in refined]
        recent = recent[:self._config.neighbours.bias_images]
        if not recent:
            return prior
        offset = np.mean([refined[s.stamp_ns].position_enu_m - s.prior.pose.position_enu_m
                          for s in recent], axis=0)
        last = recent[0]
        r_off = refined[last.stamp_ns].enu_from_optical @ last.prior.pose.enu_from_optical.T
        return CameraPose(prior.position_enu_m + offset, r_off @ prior.enu_from_optical)

    def _process(self, frame: Frame, stats: FrameStats, ground_height_m: float,
                 refined: Mapping[int, CameraPose]) -> list[TrackObservation]:
        cfg = self._config
        gray, (points,), lines = self._extract(frame, stats)
        pose_b = self._predicted_pose(frame.prior.pose, refined)
        strip_id, turn = self._strips.update(frame.prior.pose.yaw_deg())
        stats.strip_end_turn = turn
        small = align_image(gray, cfg.matching.align_scale)
        new = _Stored(int(frame.stamp_ns), frame.intrinsics, frame.prior, small, points, lines,
                      strip_id, turn)
        footprint = predicted_footprint(pose_b, frame.intrinsics, ground_height_m)
        candidates = [(s.stamp_ns, predicted_footprint(self._pose_of(s, refined), s.intrinsics,
                                                       ground_height_m), s.strip_id)
                      for s in self._window.values() if s.stamp_ns != new.stamp_ns]
        choices, rejected = select_neighbours(footprint, strip_id, candidates, cfg.neighbours,
                                              cfg.criteria)
        stats.rejected_footprint_overlap = rejected
        self._tracks.add_image(new.stamp_ns)
        chain = cfg.mode != 'sift_baseline' and cfg.matching.chain_offsets and not refined
        if chain:
            # Nearest in time first: the best predicted pairs fix the offset the later ones
            # (the adjacent strip, minutes apart) are predicted with.
            choices = _nearest_in_time(choices, new.stamp_ns)
        surface_m = self._surface_height(new, choices, pose_b, refined, ground_height_m, stats)
        start = self._start_offset() if chain else None
        before = _counters(stats)
        match = self._match_neighbours(new, choices, pose_b, refined, ground_height_m, surface_m,
                                       start, stats)
        own = self._own_surface(new, match.pair_ties, surface_m, ground_height_m) if chain \
            else None
        if own is not None:
            # Flown onto or off a rooftop array: match again on the surface the ties found and
            # keep the pass with more ties.
            first, first_counts = match, _counters(stats)
            _restore(stats, before)
            match = self._match_neighbours(new, choices, pose_b, refined, ground_height_m, own,
                                           start, stats)
            if match.tie_count() < first.tie_count():
                match = first
                _restore(stats, first_counts)
            else:
                surface_m = own
        self.last_surface_m = surface_m
        pair_ties, held, edges = match.pair_ties, match.held, match.edges
        joined: list = []  # held pairs between families that a join released
        voted: set[int] = set()  # stored images whose pairs with this one wait for a join
        if chain:
            t0 = self._clock()
            joined, voted = self._settle_offsets(new.stamp_ns, match.offset_b, match.measured,
                                                 pair_ties, stats)
            stats.time_criteria_ms += self._ms(t0)
        if cfg.mode != 'sift_baseline' and cfg.criteria.use_coordinate_difference:
            t0 = self._clock()
            pair_ties = self._consistent_pairs(pair_ties, stats)
            stats.time_criteria_ms += self._ms(t0)
        observations: list[TrackObservation] = []
        for old, ties, _ in pair_ties:
            for ka, kb, ua, ub, kind, aa, ab in ties.links():
                observations.extend(self._tracks.link(old.stamp_ns, ka, ua, new.stamp_ns, kb, ub,
                                                      kind, aa, ab))
        for a, b, ties in joined:
            observations.extend(self._link_held(a, b, ties))
        if chain:
            accepted = {old.stamp_ns for old, ties, _ in pair_ties if ties.keys_b} | voted
            observations.extend(self._close_loops(new.stamp_ns, edges, accepted, held))
        new.tie_height_m = self.last_tie_height_m = self._tie_height(new, pair_ties)
        self._window[new.stamp_ns] = new
        self._evict()
        return observations

    def _match_neighbours(self, new: _Stored, choices: list, pose_b: CameraPose,
                          refined: Mapping[int, CameraPose], ground_height_m: float,
                          surface_m: float, start: Offset | None, stats: FrameStats) -> _Pass:
        """One matching pass of the new image against its chosen neighbours on the local
        surface ``surface_m``; ``start``: its offset guess (None: no offset chain)."""
        cfg = self._config
        chain = start is not None
        offset_b = None if start is None else Offset(start.en_m.copy(), start.family)
        measured: list[tuple[int, int, np.ndarray]] = []  # see _Pass.measured
        pair_ties: list[tuple[_Stored, _Ties, NeighbourStats]] = []
        edges: dict[int, np.ndarray] = {}  # stored stamp -> offset of b minus a's, this image
        held: list[tuple[int, _Ties, np.ndarray]] = []  # (stored stamp, ties, offset difference)
        for choice in choices:
            old = self._window[choice.stamp_ns]
            nstats = NeighbourStats(choice.stamp_ns, choice.overlap, matched=True)
            stats.neighbours.append(nstats)
            pose_a = self._pose_of(old, refined)
            if cfg.mode == 'sift_baseline':
                ties = self._baseline_pair(old, new, stats, nstats)
            elif chain:
                offset_a = self._offsets.get(old.stamp_ns)
                # Corrected only within one family; otherwise the raw priors (no offsets).
                same = cfg.matching.offset_predictions and offset_a is not None and \
                    offset_a.measured and offset_a.family == offset_b.family
                used_a = offset_a.en_m if same else np.zeros(2)
                used_b = offset_b.en_m if same else np.zeros(2)
                pose_a, pose_bc = corrected_pose(pose_a, used_a), corrected_pose(pose_b, used_b)
                ties = self._pair(old, new, pose_a, pose_bc, ground_height_m, surface_m, stats,
                                  nstats, hold=cfg.matching.turn_loop_closure)
                delta = self._measured_shift(ties, nstats, pose_a, pose_bc, old, new, surface_m)
                if delta is not None:
                    edges[old.stamp_ns] = delta + used_b - used_a
                if ties.held:
                    if delta is not None:
                        held.append((old.stamp_ns, ties, edges[old.stamp_ns]))
                    ties = ties.drop()
                elif delta is not None and offset_a is not None and offset_a.measured:
                    cand = offset_a.en_m + edges[old.stamp_ns]
                    measured.append((len(pair_ties), offset_a.family, cand))
                    offset_b = self._updated_offset(offset_b, measured)
            else:
                ties = self._pair(old, new, pose_a, pose_b, ground_height_m, surface_m, stats,
                                  nstats)
            pair_ties.append((old, ties, nstats))
        return _Pass(pair_ties, measured, edges, held, offset_b)

    def _evict(self) -> None:
        """Forget the oldest images beyond ``window_images``, except those of the previous
        ``window_strips`` strips (the next strip is tied to them), up to ``window_images_max``."""
        nc = self._config.neighbours
        most = max(nc.window_images, nc.window_images_max)
        while len(self._window) > nc.window_images:
            oldest = self._window[next(iter(self._window))]
            if self._strips.strips_flown_since(oldest.strip_id) <= nc.window_strips and \
                    len(self._window) <= most:
                break
            self.forget(oldest.stamp_ns)

    def _surface_height(self, new: _Stored, choices: list, pose_b: CameraPose,
                        refined: Mapping[int, CameraPose], ground_height_m: float,
                        stats: FrameStats) -> float:
        """The local ground (ENU up, m) of the new image's line plane: with the plane sweep,
        the mean ground unless the coarse alignment of its nearest-in-time pairs is clearly
        better with the plane higher (see ``MatchConfig.plane_sweep_heights_m``); otherwise the
        surface of the image before it (``_neighbour_surface``; rooftop arrays)."""
        mc = self._config.matching
        if self._config.mode == 'sift_baseline' or not choices:
            return ground_height_m
        if not mc.plane_sweep_heights_m:
            return self._neighbour_surface(new, ground_height_m)
        t0 = self._clock()
        near = [self._window[c.stamp_ns]
                for c in _nearest_in_time(choices, new.stamp_ns)[:mc.plane_sweep_pairs]]

        def score(above_m: float) -> float:
            total = 0.0
            for old in near:
                pose_a = self._pose_of(old, refined)
                plane = ground_height_m + above_m + mc.feature_height_m
                h = predicted_mapping(pose_a, pose_b, old.intrinsics, new.intrinsics, plane)
                if h is None:
                    return float('-inf')
                sigma = prior_sigma_px(pose_a, pose_b, new.intrinsics, plane,
                                       mc.relative_position_sigma_m,
                                       mc.relative_attitude_sigma_deg)
                total += alignment_score(old.small, new.small, h, sigma, mc,
                                         mc.plane_sweep_radius_px)
            return total / len(near)

        ground = score(0.0)
        best_above, best = 0.0, ground
        for above in mc.plane_sweep_heights_m:
            value = score(float(above))
            if value > best:
                best_above, best = float(above), value
        stats.time_matching_ms += self._ms(t0)
        if not best >= ground + mc.plane_sweep_margin:
            return ground_height_m
        return ground_height_m + best_above

    # -- footprint offsets (core.offsets) ----------------------------------------------------

    def _start_offset(self) -> Offset:
        """A new image's guess: the newest window image's offset, in its family (the errors
        are correlated in time); a family of its own for the first image."""
        newest = self._offsets.get(next(reversed(self._window))) if self._window else None
        if newest is not None:
            return Offset(newest.en_m.copy(), newest.family)
        return Offset(np.zeros(2), self._offsets.new_family())

    def _measured_shift(self, ties: _Ties, nstats: NeighbourStats, pose_a: CameraPose,
                        pose_b: CameraPose, old: _Stored, new: _Stored,
                        surface_m: float) -> np.ndarray | None:
        """The ground correction an accepted (or held) pair measured, or None (not matched, too
        few ties)."""
        mc = self._config.matching
        if not (nstats.matched or ties.held) or ties.h_ab is None or \
                len(ties.keys_b) < mc.min_line_ties_for_points:
            return None
        plane = surface_m + mc.feature_height_m
        h_pred = predicted_mapping(pose_a, pose_b, old.intrinsics, new.intrinsics, plane)
        if h_pred is None:
            return None
        if not mc.offset_at_ties:
            return ground_shift_m(h_pred, ties.h_ab, pose_b, new.intrinsics, plane)
        # Line endpoints lie on the line plane; points on the surface below it, whose parallax
        # against the plane a short baseline keeps to centimetres.
        on_plane = np.array([k != TieKind.POINT for k in ties.kinds], dtype=bool)
        use = on_plane if on_plane.sum() >= mc.min_line_ties_for_points else slice(None)
        return tie_shift_m(h_pred, ties.uv_a[use], ties.uv_b[use], pose_b, new.intrinsics, plane)

    def _updated_offset(self, offset_b: Offset, measured: list) -> Offset:
        """The new image's offset after one more accepted pair: the consensus of its family's
        measurements; the first measurement decides the family."""
        if not any(f == offset_b.family for _, f, _ in measured):
            _, family, first = measured[0]
            return Offset(first, family, measured=True)
        mine = [c for _, f, c in measured if f == offset_b.family]
        agreed, _ = consensus(mine, self._config.matching.offset_tolerance_m)
        return Offset(agreed, offset_b.family, measured=True)

    def _settle_offsets(self, stamp_ns: int, offset_b: Offset, measured: list,
                        pair_ties: list, stats: FrameStats) -> tuple[list, set[int]]:
        """Reject the pairs whose offset disagrees with their family's consensus (misaligned
        by a repetition), store the new image's offset and vote on (or, with
        ``family_merge_votes`` 1, make) the joins of the families it ties.

        Returns the held pairs (stored stamp, new stamp, ties) a join released, and the stored
        images whose pairs with this one are held for a vote."""
        mc = self._config.matching
        tol, votes_min = mc.offset_tolerance_m, mc.family_merge_votes
        agreed: dict[int, np.ndarray] = {}
        for family in dict.fromkeys(f for _, f, _ in measured):
            rows = [(i, c) for i, f, c in measured if f == family]
            value, ok = consensus([c for _, c in rows], tol)
            if sum(ok) >= (1 if votes_min > 1 else 2) or family == offset_b.family:
                agreed[family] = value
            for (i, _), good in zip(rows, ok):
                if not good:
                    old, ties, nstats = pair_ties[i]
                    stats.rejected_coordinate_difference += len(ties.keys_b)
                    nstats.matched = False
                    nstats.accepted_line_matches = nstats.accepted_point_matches = 0
                    pair_ties[i] = (old, ties.drop(), nstats)
        if offset_b.family in agreed:
            offset_b = Offset(agreed[offset_b.family], offset_b.family, measured=True)
        else:  # tied to no family: the root of a new one, its reference by definition
            offset_b = Offset(np.zeros(2), self._offsets.new_family(), measured=True)
        self._offsets.set(stamp_ns, offset_b)
        voted: set[int] = set()
        for family, value in agreed.items():
            if family == offset_b.family:
                continue
            if votes_min <= 1:
                self._offsets.merge(offset_b.family, family, offset_b.en_m - value)
                continue
            pairs = []
            for i, f, _ in measured:
                old, ties, nstats = pair_ties[i]
                if f == family and ties.keys_b:
                    pairs.append((old.stamp_ns, ties))
                    voted.add(old.stamp_ns)
                    pair_ties[i] = (old, ties.drop(), nstats)
            self._votes.append(MergeVote(stamp_ns, family, offset_b.family,
                                         offset_b.en_m - value, pairs))
        return self._join_families(stats), voted

    def _join_families(self, stats: FrameStats) -> list:
        """Join every two families whose votes agree (offsets.merge_decision): re-express one
        in the other's reference, release the held pairs of the agreeing votes and drop the
        others' (counted). Returns the released pairs (stored stamp, new stamp, ties)."""
        mc = self._config.matching
        released: list = []
        while True:
            decided = None
            for f1, f2 in dict.fromkeys((min(v.family_from, v.family_to),
                                         max(v.family_from, v.family_to)) for v in self._votes):
                mine = [v for v in self._votes if v.between(f1, f2) is not None]
                result = merge_decision([v.between(f1, f2) for v in mine],
                                        mc.offset_tolerance_m, mc.family_merge_votes)
                if result is not None:
                    decided = f1, f2, mine, result
                    break
            if decided is None:
                return released
            f1, f2, mine, (d, ok) = decided
            self._offsets.merge(f2, f1, d)  # off_f2 = off_f1 + d
            for vote, good in zip(mine, ok):
                self._votes.remove(vote)
                count = sum(len(ties.keys_b) for _, ties in vote.pairs)
                if good:
                    released.extend((a, vote.stamp_ns, ties) for a, ties in vote.pairs)
                    self.family_pairs_confirmed += len(vote.pairs)
                else:
                    self.family_pairs_rejected += len(vote.pairs)
                    stats.rejected_coordinate_difference += count
            for vote in self._votes:
                vote.remap(f2, f1, d)

    def _pair(self, old: _Stored, new: _Stored, pose_a: CameraPose, pose_b: CameraPose,
              ground_height_m: float, surface_m: float, stats: FrameStats,
              nstats: NeighbourStats, hold: bool = False) -> _Ties:
        """Match, apply the criteria and cut endpoints for one pair. ``surface_m``: the local
        ground of the line plane (the mean ground, or higher over a rooftop array); points
        are cut at the mean ground. ``hold``: a new turn image's pair aligned by a margin
        between the normal and the turn minimum comes back ``held`` (see ``_close_loops``)."""
        cfg, cc = self._config, self._config.criteria
        t0 = self._clock()
        mc = cfg.matching
        sigma = prior_sigma_px(pose_a, pose_b, new.intrinsics, ground_height_m,
                               mc.relative_position_sigma_m, mc.relative_attitude_sigma_deg)
        # A new turn image has the least reliable attitude prior (heading changes fast; a
        # trigger delay becomes a rotation): its alignment must be unambiguous by a wider
        # margin. Later straight-flight images tie it at the normal margin.
        margin_min = mc.turn_align_margin_min if new.turn else mc.align_margin_min
        hold = hold and new.turn and mc.align_margin_min < margin_min
        m = match_pair(old.points, old.lines, old.small, new.points, new.lines, new.small,
                       pose_a=pose_a, pose_b=pose_b, intrinsics_a=old.intrinsics,
                       intrinsics_b=new.intrinsics, ground_height_m=surface_m,
                       sigma_px=sigma, config=cfg.matching,
                       margin_min=mc.align_margin_min if hold else margin_min)
        stats.time_matching_ms += self._ms(t0)
        t0 = self._clock()
        nstats.matched = not m.align_margin < margin_min  # ambiguous: not matched
        nstats.candidate_line_matches = len(m.lines)
        nstats.candidate_point_matches = len(m.points)
        stats.candidate_matches += len(m.lines) + len(m.points)
        lp = self._line_criteria(old, new, m, stats)
        li, end, uva_l, uvb_l = crit.endpoint_ties(
            old.lines, new.lines, lp, m.h_ab, old.intrinsics, new.intrinsics,
            mc.endpoint_tolerance_px, mc.border_margin_px)
        line_height = surface_m + mc.feature_height_m
        keep_l = np.ones(len(li), bool)
        pose_ref = None
        if cc.use_reprojection and len(li):
            keep_l, pose_ref = crit.reprojection_ok(
                pose_a, pose_b, old.intrinsics, new.intrinsics, uva_l, uvb_l,
                np.full(len(li), line_height), refine=cc.refine_pose,
                **self._band(ground_height_m, surface_m=surface_m))
            stats.rejected_reprojection += int((~keep_l).sum())
        h_points = m.h_ab_points
        if pose_ref is not None and keep_l.sum() >= mc.min_line_ties_for_points:
            # Height-aware point prediction: the pose refined from the panel corners, cut at
            # the ground (points live on the ground, lines on the panels).
            h_ground = predicted_mapping(pose_a, pose_ref, old.intrinsics, new.intrinsics,
                                         ground_height_m)
            if h_ground is not None:
                h_points = h_ground
                m = dataclasses.replace(m, points=match_points(
                    old.points, new.points, h_ground, mc.refined_point_gate_px, mc))
        pp = self._point_criteria(old, new, m.points, h_points, stats)
        uva_p, uvb_p = old.points.uv_px[pp[:, 0]], new.points.uv_px[pp[:, 1]]
        keep_p = np.ones(len(pp), bool)
        if cc.use_reprojection and len(pp):
            band = self._band(ground_height_m, cc.point_reprojection_error_max_px)
            if pose_ref is not None and keep_l.sum() >= mc.min_line_ties_for_points:
                keep_p = crit.reprojection_check(pose_a, pose_ref, old.intrinsics,
                                                 new.intrinsics, uva_p, uvb_p, **band)
            else:
                keep_p, _ = crit.reprojection_ok(
                    pose_a, pose_b, old.intrinsics, new.intrinsics, uva_p, uvb_p,
                    np.full(len(pp), ground_height_m), refine=cc.refine_pose, **band)
            stats.rejected_reprojection += int((~keep_p).sum())
        uv_a = np.vstack([uva_l, uva_p])
        uv_b = np.vstack([uvb_l, uvb_p])
        keep = np.concatenate([keep_l, keep_p])
        keys_a = [('l', int(lp[i, 0]), int(e)) for i, e in zip(li, end)] + \
            [('p', int(i)) for i in pp[:, 0]]
        keys_b = [('l', int(lp[i, 1]), int(e)) for i, e in zip(li, end)] + \
            [('p', int(j)) for j in pp[:, 1]]
        kinds = [TieKind.LINE_START if e == 0 else TieKind.LINE_END for e in end] + \
            [TieKind.POINT] * len(pp)
        no_angle = np.full(len(pp), np.nan)
        angles_a = np.concatenate([old.lines.angles_rad()[lp[li, 0]], no_angle])
        angles_b = np.concatenate([new.lines.angles_rad()[lp[li, 1]], no_angle])
        raw_height = crit.raw_tie_height_m(old.prior.pose, new.prior.pose, old.intrinsics,
                                           new.intrinsics, uv_a[keep], uv_b[keep]) \
            if self._short_gap(old, new) else None
        if self._below_plane(old, new, raw_height, ground_height_m):
            stats.rejected_reprojection += int(keep.sum())
            nstats.matched = False
            keep[:] = False
        idx = np.nonzero(keep)[0]
        nstats.accepted_line_matches = int(len(np.unique(li[keep[:len(li)]])))
        nstats.accepted_point_matches = int(keep[len(li):].sum())
        stats.time_criteria_ms += self._ms(t0)
        held = hold and not nstats.matched and len(idx) > 0
        return _Ties([keys_a[i] for i in idx], [keys_b[i] for i in idx], uv_a[idx], uv_b[idx],
                     [kinds[i] for i in idx], angles_a[idx], angles_b[idx], m.h_ab, held,
                     raw_height)

    def _short_gap(self, old: _Stored, new: _Stored) -> bool:
        """Are the two images close enough in time for their raw priors' relative error to be
        decimetres (``CriteriaConfig.pair_parallax_max_gap_s``)? Never with a strip-end turn
        image: its attitude prior is the worst of the flight."""
        gap_s = self._config.criteria.pair_parallax_max_gap_s
        return abs(new.stamp_ns - old.stamp_ns) <= gap_s * 1e9 and not (old.turn or new.turn)

    def _below_plane(self, old: _Stored, new: _Stored, raw_height_m: float | None,
                     ground_height_m: float) -> bool:
        """Is the pair aligned on a repetition that its ties, intersected with the raw priors
        (their median height ``raw_height_m``), put below the ground
        (``CriteriaConfig.pair_below_plane_shift_max_m``)?"""
        cc = self._config.criteria
        if not (cc.use_reprojection and cc.pair_below_plane_shift_max_m > 0.0) or \
                raw_height_m is None:
            return False
        below = crit.parallax_below_plane_m(old.prior.pose, new.prior.pose, raw_height_m,
                                            ground_height_m)
        return below is not None and below > cc.pair_below_plane_shift_max_m

    def _tie_height(self, new: _Stored, pair_ties: list) -> float | None:
        """The new image's tie height: per accepted short-gap pair the median height of its
        ties intersected with the two raw priors, then the median of those weighted by the
        squared baseline (the height's error falls with the baseline)."""
        heights, weights = [], []
        for old, ties, _ in pair_ties:
            if not ties.keys_b or ties.raw_height_m is None:
                continue
            base = np.linalg.norm((new.prior.pose.position_enu_m
                                   - old.prior.pose.position_enu_m)[:2])
            if base > 0.0:
                heights.append(ties.raw_height_m)
                weights.append(float(base) ** 2)
        if not heights:
            return None
        order = np.argsort(heights)
        cum = np.cumsum(np.asarray(weights)[order])
        return heights[int(order[np.searchsorted(cum, 0.5 * cum[-1])])]

    def _own_surface(self, new: _Stored, pair_ties: list, surface_m: float,
                     ground_height_m: float) -> float | None:
        """The local surface the new image's own ties found, when it differs from the one it
        was matched on by ``surface_raised_min_m`` or more (it flew onto or off a rooftop
        array); else None."""
        mc = self._config.matching
        if not mc.surface_from_neighbours or mc.plane_sweep_heights_m:
            return None
        height = self._tie_height(new, pair_ties)
        if height is None:
            return None
        own = self._raised_or_ground(height, ground_height_m)
        return own if abs(own - surface_m) >= mc.surface_raised_min_m else None

    def _neighbour_surface(self, new: _Stored, ground_height_m: float) -> float:
        """The local surface of a new image from the image before it: its tie height less the
        features' height when that stands ``surface_raised_min_m`` or more above the ground (a
        rooftop array the flight is over), else the ground (``MatchConfig.surface_from_
        neighbours``)."""
        mc = self._config.matching
        if not mc.surface_from_neighbours or not self._window:
            return ground_height_m
        last = self._window[next(reversed(self._window))]
        if last.tie_height_m is None or not self._short_gap(last, new):
            return ground_height_m
        return self._raised_or_ground(last.tie_height_m, ground_height_m)

    def _raised_or_ground(self, tie_height_m: float, ground_height_m: float) -> float:
        """The surface under ties at this height: the tie height less the features' height
        when that stands ``surface_raised_min_m`` or more above the ground, else the ground."""
        mc = self._config.matching
        surface = tie_height_m - mc.feature_height_m
        return surface if surface - ground_height_m >= mc.surface_raised_min_m else \
            ground_height_m

    def _line_criteria(self, old: _Stored, new: _Stored, m: PairMatches,
                       stats: FrameStats) -> np.ndarray:
        cc = self._config.criteria
        pairs = m.lines
        if len(pairs) == 0:
            return pairs
        if cc.use_length:
            ok = crit.length_ok(old.lines, new.lines, pairs, cc.length_ratio_max)
            stats.rejected_length += int((~ok).sum())
            pairs = pairs[ok]
        if cc.use_slope and crit.slope_applies(old.prior.pose.yaw_deg(), new.prior.pose.yaw_deg(),
                                               old.turn or new.turn, cc.slope_difference_max):
            ok = crit.slope_ok(old.lines, new.lines, pairs, cc.slope_difference_max)
            stats.rejected_slope += int((~ok).sum())
            pairs = pairs[ok]
        if cc.use_coordinate_difference and len(pairs):
            sa = old.lines.segments_px[pairs[:, 0]]
            mapped = apply_homography(m.h_ab, sa.reshape(-1, 2)).reshape(-1, 4)
            sb = new.lines.segments_px[pairs[:, 1]]
            d = sb[:, 2:] - sb[:, :2]
            n = np.stack([-d[:, 1], d[:, 0]], axis=1) / np.maximum(
                np.linalg.norm(d, axis=1, keepdims=True), 1e-9)
            mid = 0.5 * (mapped[:, :2] + mapped[:, 2:])
            resid = np.einsum('ij,ij->i', mid - sb[:, :2], n)
            ok = crit.coordinate_difference_ok(resid, cc.coordinate_difference_sigmas,
                                               cc.coordinate_difference_floor_px)
            stats.rejected_coordinate_difference += int((~ok).sum())
            pairs = pairs[ok]
        return pairs

    def _close_loops(self, stamp_ns: int, edges: dict[int, np.ndarray], accepted: set[int],
                     held: list[tuple[int, _Ties, np.ndarray]]) -> list[TrackObservation]:
        """Accept the held turn pairs that the new image closes a loop with, hold this image's
        own, and return the observations the accepted held pairs add.

        A held pair (a, b) measured b's ground offset minus a's; the new image c measured its
        own against both. When d_ac - d_bc equals d_ab within ``offset_tolerance_m``, the
        three agree: c's own alignment error cancels in that difference, while a held pair
        aligned one module or row off leaves the repetition's shift in it.
        """
        tol = self._config.matching.offset_tolerance_m
        observations: list[TrackObservation] = []
        kept = accepted | {a for a, _, _ in held}
        mine = {a: d for a, d in edges.items() if a in kept}
        for (a, b), (ties, d_ab) in list(self._held.items()):
            if a not in mine or b not in mine:
                continue
            if not float(np.linalg.norm(mine[a] - mine[b] - d_ab)) <= tol:
                continue
            del self._held[(a, b)]
            self.held_pairs_confirmed += 1
            observations.extend(self._link_held(a, b, ties))
        for a, ties, d in held:
            self._held[(a, stamp_ns)] = (ties, d)
        return observations

    def _link_held(self, a: int, b: int, ties: _Ties) -> list[TrackObservation]:
        """The observations a held pair of two stored images adds once accepted."""
        observations: list[TrackObservation] = []
        for ka, kb, ua, ub, kind, aa, ab in ties.links():
            observations.extend(self._tracks.link_stored(a, ka, ua, b, kb, ub, kind, aa, ab))
        return observations

    def _consistent_pairs(self, pair_ties: list, stats: FrameStats) -> list:
        """Coordinate difference across pairs: drop a pair whose ties contradict the image's
        other pairs.

        A pair aligned one module or row off passes every per-pair test (its displacement is
        consistent, its rays intersect), but its ties then claim existing tracks for the wrong
        features of the new image: a stored feature's track is proposed for a different new
        feature than another pair proposes, or the same new feature gets two tracks that are
        observed together in some image (two different points). Two tracks that never share
        an image are no contradiction: they are the same point reached from two parts of the
        survey that meet in this image (a strip-end turn chain and the next strip). A pair
        with at least ``pair_conflicts_min`` contradictions and more of them than
        confirmations is rejected whole.
        """
        proposals = []
        for old, ties, _ in pair_ties:
            mine = []
            for ka, kb in zip(ties.keys_a, ties.keys_b):
                track = self._tracks.track_of(old.stamp_ns, ka)
                if track is not None:
                    mine.append((kb, track))
            proposals.append(mine)
        alive = set(range(len(pair_ties)))
        floor = self._config.matching.pair_conflicts_min
        distinct: dict[tuple[int, int], bool] = {}

        def two_points(t1: int, t2: int) -> bool:
            key = (min(t1, t2), max(t1, t2))
            if key not in distinct:
                distinct[key] = self._tracks.share_an_image(t1, t2)
            return distinct[key]

        # Remove the most contradicted pair first and count again: a misaligned pair
        # contradicts every good pair, the good pairs contradict only it.
        while True:
            by_key: dict = defaultdict(lambda: defaultdict(set))
            by_track: dict = defaultdict(lambda: defaultdict(set))
            for p in alive:
                for kb, track in proposals[p]:
                    by_key[kb][track].add(p)
                    by_track[track][kb].add(p)
            worst, worst_margin = None, 0
            for p in alive:
                agree = conflict = 0
                for kb, track in proposals[p]:
                    if by_key[kb][track] - {p}:
                        agree += 1
                    if any(q - {p} and two_points(t, track) for t, q in by_key[kb].items()
                           if t != track) or any(
                            q - {p} for k, q in by_track[track].items() if k != kb):
                        conflict += 1
                if conflict >= floor and conflict - agree > worst_margin:
                    worst, worst_margin = p, conflict - agree
            if worst is None:
                break
            alive.discard(worst)
            _, ties, nstats = pair_ties[worst]
            stats.rejected_coordinate_difference += len(ties.keys_b)
            nstats.matched = False
            nstats.accepted_line_matches = nstats.accepted_point_matches = 0
        return [pair_ties[p] for p in sorted(alive)]

    def _band(self, ground_height_m: float, error_max_px: float | None = None, *,
              surface_m: float | None = None) -> dict:
        """The reprojection criterion's arguments; the height band spans from below the mean
        ground to above the local surface (``surface_m``, a rooftop) when one is given."""
        cc = self._config.criteria
        error = cc.reprojection_error_max_px if error_max_px is None else error_max_px
        raised = 0.0 if surface_m is None else max(0.0, surface_m - ground_height_m)
        return {'error_max_px': error, 'ground_height_m': ground_height_m,
                'below_m': cc.height_below_ground_max_m,
                'above_m': cc.height_above_ground_max_m + raised}

    def _point_criteria(self, old: _Stored, new: _Stored, pairs: np.ndarray, h_ab: np.ndarray,
                        stats: FrameStats) -> np.ndarray:
        cc = self._config.criteria
        if cc.use_coordinate_difference and len(pairs):
            resid = new.points.uv_px[pairs[:, 1]] - apply_homography(
                h_ab, old.points.uv_px[pairs[:, 0]])
            ok = crit.coordinate_difference_ok(resid, cc.coordinate_difference_sigmas,
                                               cc.coordinate_difference_floor_px)
            stats.rejected_coordinate_difference += int((~ok).sum())
            pairs = pairs[ok]
        return pairs

    def _baseline_pair(self, old: _Stored, new: _Stored, stats: FrameStats,
                       nstats: NeighbourStats) -> _Ties:
        cfg = self._config
        t0 = self._clock()
        pairs = np.zeros((0, 2), int)
        if len(old.points) >= 2 and len(new.points) >= 2:
            knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(new.points.descriptors.astype(np.float32),
                                                      old.points.descriptors.astype(np.float32),
                                                      k=2)
            good = [(m[0].trainIdx, m[0].queryIdx) for m in knn
                    if len(m) == 2 and m[0].distance < cfg.baseline_ratio * m[1].distance]
            pairs = np.array(good, dtype=int).reshape(-1, 2)
        stats.candidate_matches += len(pairs)
        nstats.candidate_point_matches = len(pairs)
        if len(pairs) >= 8:
            _, inl = cv2.findFundamentalMat(old.points.uv_px[pairs[:, 0]],
                                            new.points.uv_px[pairs[:, 1]], cv2.USAC_MAGSAC,
                                            cfg.baseline_magsac_px, 0.999, 2000)
            pairs = pairs[inl.ravel() > 0] if inl is not None else pairs[:0]
        else:
            pairs = pairs[:0]
        nstats.accepted_point_matches = len(pairs)
        stats.time_matching_ms += self._ms(t0)
        return _Ties([('p', int(i)) for i in pairs[:, 0]], [('p', int(j)) for j in pairs[:, 1]],
                     old.points.uv_px[pairs[:, 0]], new.points.uv_px[pairs[:, 1]],
                     [TieKind.POINT] * len(pairs), np.full(len(pairs), np.nan),
                     np.full(len(pairs), np.nan))

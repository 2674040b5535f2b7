"""The guided second pass: the pairs the sliding window never saw, predicted from the refined
block (``DensifyConfig``).

The first pass matches each new image against a window of recent images, so two images of
adjacent strips are paired only where the strips meet (their ends, flown seconds apart); the
middle of a strip was flown minutes before its neighbour's and has left the window. The block
is then held together across strips by its ends and the GNSS alone: on a 1000-image survey 19 %
of the observations were in tracks spanning strips, and the cameras settled at 0.2-0.3 m after
the similarity while tracks merged across strips by the truth gave 0.08 m.

After the global refinement the poses predict a pair to decimetres (the GNSS predicted to
metres, more than a panel module), so those pairs can be matched now with a search that stays
inside one module. This pass:

0. cuts loose the detached runs (:func:`detached_runs`, ``detach_*``): runs of images the
   first pass aligned one module off against the block, their tracks with the block split
   (``Smoother.detach``) and the run moved back onto the GNSS; the caller refines again even
   when nothing is linked below. The detector is local (a running median), so it runs on any
   block; the matching below runs only when the block then follows the GNSS track
   (``block_gnss_deviation_max_m``, east/north by default): a block bent or broken sideways
   by a metre predicts no better than the repetition it must resolve;
1. plans the pairs: aligned images whose footprints (refined poses, each image's own tie
   height) overlap by delta_3 and that share at most ``shared_tracks_max`` tracks (not matched
   before), best overlap first, at most ``pairs_per_image_max`` new pairs per image;
2. reads the images again in flight order (``frames``), describes each image that has a pair,
   keeps it until its last partner has been read, and matches each pair with the refined poses
   through the front end's own pair matcher and criteria (``Frontend.match_stored``), the
   later image moved by the block difference of the pairs matched around it when
   ``track_images`` is on (off by default); a strip's free end (no tie with another strip)
   whose attitude bias steps off its tied side's is predicted with the tied side's bias
   (:func:`free_end_poses`, ``free_end_*``);
3. drops a pair with fewer than ``min_ties`` ties, and one whose two sides the block puts
   apart by a different amount than around it (``consensus_images``,
   ``consensus_tolerance_m``, and over ``consensus_wide_images``: the block's error between
   two strips is smooth along them, a pair or a stretch of pairs aligned one module off
   differs by the module);
4. links the rest into the tracks (``Smoother.link_pair``: extend, merge, or start tracks),
   checked against the block: a pair whose two sides the block puts more than
   ``shift_max_m`` apart (median) is aligned on a repetition and not linked, a tie off that
   median by more than ``tie_deviation_max_m`` is skipped (rooftop arrays: one plane cannot
   predict both the roof and the ground, and the other surface matches one module off), and
   a pair contradicting the tracks is not linked.

With ``pass_rounds`` n > 1 the caller runs steps 1-4 n times, refining between them: round k
takes the planned pairs flown closest in time (:func:`closest_in_time`, the shortest
1/(n-k+1) of the gaps), so adjacent strips are tied from their shared turn outward, each
round predicted from the block the last one left (:class:`PassRounds`: what they share).

The caller refines the block again afterwards (``Pipeline.finish``), then cuts loose for good
the runs the refined block puts off the GNSS now (:func:`detach_after_pass`, the same detector),
in rounds each followed by a refinement until one cuts nothing, and then matches the pairs of
the images left unaligned once more from that block (``unaligned_only``,
``rematch_after_cut``).
"""

from __future__ import annotations

import bisect
import itertools
import math
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from .config import DensifyConfig, FrontendConfig
from .frontend import Frontend
from .geometry import CameraPose, footprint_overlap
from .neighbours import predicted_footprint
from .smoother import Smoother
from .types import Frame


@dataclass
class DensifyStats:
    """What the second pass did (process_bag's summary.json, ``densify``)."""

    detached_runs: int = 0  # runs of images cut loose from the block (detach_runs)
    detached_images: int = 0
    detached_tracks_split: int = 0  # tracks split between a detached run and the block
    detached_dropped: int = 0  # observations left alone by a split (dropped)
    unaligned_predicted: int = 0  # unaligned images given a pose from the block (match_unaligned)
    detached_after_runs: int = 0  # runs cut loose after the pass (detach_after_pass_rounds)
    detached_after_images: int = 0
    detached_after_rounds: int = 0  # rounds of it that cut something
    detach_limit_m: float = 0.0  # the deviation that started a run (the last time it looked)
    free_end_runs: int = 0  # strip ends predicted with their tied side's attitude bias
    free_end_images: int = 0
    free_end_pairs: int = 0  # pairs of a free end matched from both predictions
    rejected_free_end: int = 0  # ... whose two matches disagree (free_end_agreement): dropped
    split_pairs: int = 0  # image pairs tied against the GNSS, their tracks split (split_pairs)
    split_tracks: int = 0
    split_dropped: int = 0  # observations left alone by those splits (dropped)
    split_limit_m: float = 0.0  # the disagreement above which a pair was split (last round)
    candidate_pairs: int = 0  # planned: overlapping aligned pairs not matched before
    matched_pairs: int = 0  # matched with at least min_ties ties
    rejected_consensus: int = 0  # the block's difference disagrees with the pairs around it
    tracked_pairs: int = 0  # pairs tried with the prediction tracked from the pairs around them
    rejected_turn: int = 0  # pairs of a predicted turn image its other pairs do not confirm
    rejected_shift: int = 0  # the block puts the two sides more than shift_max_m apart
    rejected_conflicts: int = 0  # pairs contradicting the tracks, not linked
    linked_pairs: int = 0
    linked_ties: int = 0  # ties of the linked pairs
    new_tracks: int = 0
    extended: int = 0
    merged: int = 0
    conflicts: int = 0  # single ties of linked pairs skipped: they contradict the tracks
    inconsistent: int = 0  # ... skipped: off the pair's median 3D difference
    raised: int = 0  # ... skipped: on a raised structure (raised_above_ground_m)
    images_described: int = 0
    errors: int = 0  # images or pairs that failed (counted, skipped)
    rematch_predicted: int = 0  # unaligned images predicted again after the cut
    rematch_linked_pairs: int = 0  # ... and their pairs linked (rematch_after_cut)
    time_s: float = 0.0
    rounds: int = 0  # rounds of the pass that ran (pass_rounds)
    skipped: str = ''  # why the pass did not run (the block too far from the GNSS)

    @property
    def changed_block(self) -> bool:
        """Did the pass change the tracks (cut images loose, linked pairs)? Then the block is
        refined again."""
        return bool(self.linked_pairs or self.detached_images or self.unaligned_predicted)

    def as_dict(self) -> dict[str, float | str]:
        return dict(self.__dict__)

    def add_round(self, other: DensifyStats) -> None:
        """Add a later round's counts (``DensifyConfig.pass_rounds``) to these (a round cuts
        and splits nothing: those fields stay the first's)."""
        for name, value in other.__dict__.items():
            if name != 'skipped':
                setattr(self, name, getattr(self, name) + value)
            elif value:
                self.skipped = f'{self.skipped}; {value}' if self.skipped else value


@dataclass
class PassRounds:
    """What the rounds of one pass share (``DensifyConfig.pass_rounds``): the pairs new before
    the pass (sharing at most ``shared_tracks_max`` tracks then: a pair tied by an earlier
    round's merges is still new) and the pairs the rounds linked so far (not planned again,
    and counted in their images' ``pairs_per_image_max``)."""

    fresh: set[tuple[int, int]] | None = None  # None until a round planned
    linked: set[tuple[int, int]] = field(default_factory=set)
    done: int = 0  # rounds started


@dataclass(frozen=True)
class _Surface:
    ground_m: float  # the ground around the image (ENU up, m)
    surface_m: float  # the plane under its line ties (their median less the features' height)


def _surfaces(smoother: Smoother, poses: Mapping[int, CameraPose], feature_height_m: float,
              fallback_m: float, cell_m: float) -> dict[int, _Surface]:
    """Per image: the ground (the lowest 10th-percentile tie height of the grid cells around
    the image: an image over a rooftop array sees only the roof, its neighbours the ground)
    and the plane under its line ties (their median less the features' height)."""
    pts = smoother.points_enu_m()
    cells: dict[tuple[int, int], float] = {}
    if len(pts):
        keys = np.floor(pts[:, :2] / cell_m).astype(np.int64)
        order = np.lexsort((keys[:, 1], keys[:, 0]))
        keys, heights = keys[order], pts[order, 2]
        bounds = np.nonzero(np.any(np.diff(keys, axis=0) != 0, axis=1))[0] + 1
        for ks, hs in zip(np.split(keys, bounds), np.split(heights, bounds)):
            cells[(int(ks[0, 0]), int(ks[0, 1]))] = float(np.percentile(hs, 10))
    out = {}
    for stamp, pose in poses.items():
        ends = smoother.line_tie_heights_m(stamp)
        cx, cy = (int(v) for v in np.floor(pose.position_enu_m[:2] / cell_m))
        around = [cells[(cx + i, cy + j)] for i in (-1, 0, 1) for j in (-1, 0, 1)
                  if (cx + i, cy + j) in cells]
        ground = min(around) if around else fallback_m
        surface = float(np.median(ends)) - feature_height_m if len(ends) >= 10 else ground
        out[stamp] = _Surface(ground, max(ground, surface))
    return out


def detached_runs(smoother: Smoother, config: DensifyConfig) -> list[dict[int, CameraPose]]:
    """The runs of aligned images the block puts off the GNSS against their neighbours
    (``DensifyConfig.detach_*``): per run, image stamp -> its new pose (the run moved by its
    median deviation back onto the GNSS)."""
    return _detached_runs(smoother, config)[0]


def _detached_runs(smoother: Smoother, config: DensifyConfig
                   ) -> tuple[list[dict[int, CameraPose]], float]:
    """:func:`detached_runs` and the seed's limit it used (m, :func:`detach_limit_m`)."""
    cams, dev, scale = _run_deviations(smoother, config)
    limit_m = scale * config.detach_deviation_min_m
    if len(cams) < 3:
        return [], limit_m
    size = np.linalg.norm(dev, axis=1)
    seed = size >= limit_m
    # A break between two consecutive images: their deviations differ by
    # ``detach_step_min_m`` (the GNSS increment of a second is good to a decimetre or two; a
    # drag of the block by the run is smooth, a module is a step).
    step = np.linalg.norm(np.diff(dev, axis=0), axis=1) >= scale * config.detach_step_min_m
    half = size >= 0.5 * limit_m
    runs: list[dict[int, CameraPose]] = []
    i = floor = 0
    while i < len(cams):
        if not seed[i]:
            i += 1
            continue
        lo, hi = i, i
        # Out from the seeds over the images at least half as far off, up to the breaks: a
        # run is bounded by a break on both sides, else it is a drag (the flight's first
        # images are pulled along by a run near them, smoothly).
        while lo > floor and not step[lo - 1] and half[lo - 1]:
            lo -= 1
        while hi + 1 < len(cams) and not step[hi] and (half[hi + 1] or seed[hi + 1]):
            hi += 1
        before, after = lo > 0 and step[lo - 1], hi < len(cams) - 1 and step[hi]
        # At the flight's first or last image a run has no break on that side: it counts as
        # bounded when its inner side is a break and every image of it is a seed (a module off
        # is flat; a drag fades towards the flight's end).
        at_edge = (lo == 0 and after or hi == len(cams) - 1 and before) \
            and bool(seed[lo:hi + 1].all())
        bounded = before and after or at_edge
        i = floor = hi + 1
        if not bounded or hi - lo + 1 > 2 * config.detach_window_images:
            continue
        # The run moves as one body by its median deviation (its own ties hold it together;
        # poses predicted image by image from the priors lost that: 1000-image utility
        # survey 0.49 m after the final refinement instead of 0.23 m). A single image, held
        # by nothing of its own, also takes its attitude prior turned by the bias of the
        # image before it (the median bias around it: 0.31 m instead of 0.24 m on the dense
        # survey's checkpoint, images near two detached singles pulled off by metres).
        shift = np.array([*-np.median(dev[lo:hi + 1], axis=0), 0.0])
        bias = _attitude_bias(smoother, [cams[lo - 1]]) if lo == hi else None
        runs.append({cams[k].stamp_ns: CameraPose(
            cams[k].pose.position_enu_m + shift, cams[k].pose.enu_from_optical if bias is None
            else bias @ smoother.prior(cams[k].stamp_ns).pose.enu_from_optical)
            for k in range(lo, hi + 1)})
    return runs, limit_m


def _run_deviations(smoother: Smoother, config: DensifyConfig
                    ) -> tuple[list, np.ndarray, float]:
    """The aligned cameras in flight order, each one's block-minus-GNSS offset (east/north)
    less its running median over ``detach_window_images`` each way, and the factor the run
    detector's limits are raised by (``detach_deviation_factor`` times the median deviation
    over the limit, at least 1)."""
    cams, offset = _block_offsets(smoother)
    if len(cams) < 3:
        return cams, np.zeros((len(cams), 2)), 1.0
    offset = offset[:, :2]
    w = config.detach_window_images
    median = np.array([np.median(offset[max(0, i - w):i + w + 1], axis=0)
                       for i in range(len(cams))])
    dev = offset - median
    noise_m = float(np.median(np.linalg.norm(dev, axis=1)))
    return cams, dev, max(1.0, config.detach_deviation_factor * noise_m
                          / config.detach_deviation_min_m)


def detach_limit_m(smoother: Smoother, config: DensifyConfig) -> float:
    """The deviation from which the run detector starts a run on this block (m)."""
    return _run_deviations(smoother, config)[2] * config.detach_deviation_min_m


def disagreeing_pairs(smoother: Smoother, config: DensifyConfig
                      ) -> tuple[list[tuple[int, int]], float]:
    """The image pairs more than ``split_pair_gap_s`` apart (two passes over the ground:
    adjacent strips) that the block ties together (shared tracks) but puts apart, relative to
    each other, differently from the GNSS (east/north) by more than the limit: the larger of
    ``split_pair_min_m`` and ``split_pair_factor`` times the median of that disagreement over
    all of them (the GNSS's wander between strips). Pairs closer in time are the run
    detector's: where a run broke off its strip, the right ties across the break disagree too.
    Returns the pairs (stamps) and the limit."""
    gap_ns = config.split_pair_gap_s * 1e9
    tied = sorted(p for p in smoother.tied_pairs() if p[1] - p[0] > gap_ns)
    if not tied:
        return [], config.split_pair_min_m
    # Block minus GNSS per image; a pair's disagreement is the difference of its two.
    cams, offset = _block_offsets(smoother)
    off = {c.stamp_ns: o for c, o in zip(cams, offset)}
    disagreement = np.linalg.norm(np.array([off[b] - off[a] for a, b in tied])[:, :2], axis=1)
    limit = max(config.split_pair_min_m, config.split_pair_factor * float(np.median(disagreement)))
    return [tied[k] for k in np.nonzero(disagreement > limit)[0]], limit


def split_disagreeing(smoother: Smoother, config: DensifyConfig, stats: DensifyStats) -> bool:
    """Split the tracks of the pairs :func:`disagreeing_pairs` finds (``split_pairs``),
    counted in ``stats`` (added up over rounds); True when a track was split (the caller
    refines again)."""
    if not config.split_pairs:
        return False
    pairs, stats.split_limit_m = disagreeing_pairs(smoother, config)
    if not pairs:
        return False
    counts = smoother.split_pairs(pairs)
    stats.split_pairs += len(pairs)
    stats.split_tracks += counts.split
    stats.split_dropped += counts.dropped
    return counts.split > 0


def deviation_after_cut(smoother: Smoother, config: DensifyConfig) -> float:
    """The block's deviation from the GNSS track (``Smoother.gnss_deviation_rms_m`` on
    ``block_gnss_deviation_axes``) as it will be once the detached runs are moved back onto the
    GNSS (:func:`detached_runs`): what the pass's gate judges. Computed before anything else
    changes the block."""
    runs = detached_runs(smoother, config) if config.detach_runs else []
    return _gate_deviation_m(smoother, config,
                             {s: p.position_enu_m for run in runs for s, p in run.items()})


def _gate_deviation_m(smoother: Smoother, config: DensifyConfig,
                      moved_m: Mapping[int, np.ndarray] | None = None) -> float:
    """The block's deviation from the GNSS on the gate's axes."""
    return smoother.gnss_deviation_rms_m(
        moved_m, horizontal=config.block_gnss_deviation_axes == 'horizontal')


def _block_offsets(smoother: Smoother) -> tuple[list, np.ndarray]:
    """The aligned camera estimates in flight order and the block's offset from the GNSS at
    each (estimate minus prior position, (N, 3) ENU m)."""
    cams = sorted((c for c in smoother.camera_estimates() if c.aligned),
                  key=lambda c: c.stamp_ns)
    offset = np.array([c.pose.position_enu_m - smoother.prior(c.stamp_ns).pose.position_enu_m
                       for c in cams]).reshape(-1, 3)
    return cams, offset


def _bias_rad(smoother: Smoother, cam) -> np.ndarray:
    """A camera estimate's attitude bias: the rotation vector (rad, ENU) of its attitude times
    its prior's transposed."""
    rot = cam.pose.enu_from_optical @ smoother.prior(cam.stamp_ns).pose.enu_from_optical.T
    return cv2.Rodrigues(rot)[0].ravel()


def _attitude_bias(smoother: Smoother, cams: Sequence) -> np.ndarray:
    """The block's rotation of the attitude priors over these aligned camera estimates: the
    component-wise median of their biases (:func:`_bias_rad`); the bias is slow, the median
    drops each image's own noise."""
    vecs = [_bias_rad(smoother, c) for c in cams]
    return cv2.Rodrigues(np.median(np.array(vecs), axis=0))[0] if vecs else np.eye(3)


def _strips(smoother: Smoother, turns: Mapping[int, bool]) -> list[list]:
    """The aligned camera estimates in flight order, cut into strips at the strip-end turn
    images (``turns``; the turn images themselves belong to none)."""
    strips: list[list] = [[]]
    for cam in sorted(smoother.camera_estimates(), key=lambda c: c.stamp_ns):
        if turns.get(cam.stamp_ns, False):
            if strips[-1]:
                strips.append([])
        elif cam.aligned:
            strips[-1].append(cam)
    return [s for s in strips if s]


def _median_step_noise_deg(strips: list[list], biases: Mapping[int, np.ndarray],
                           k: int) -> float:
    """The noise (one sigma, deg) of the difference of two medians of ``k`` attitude biases
    about east and north: from the image-to-image scatter within the strips (robust: the
    median absolute difference of consecutive images, as a sigma of one image)."""
    steps = [biases[b.stamp_ns][:2] - biases[a.stamp_ns][:2]
             for strip in strips for a, b in itertools.pairwise(strip)]
    if not steps:
        return 0.0
    one = 1.4826 * float(np.median(np.abs(np.array(steps)))) / math.sqrt(2.0)
    # A median of k is ~1.25 / sqrt(k) of one image; two of them differ by sqrt(2) of that,
    # and on the two axes together (a norm) by sqrt(2) more.
    return 2.0 * 1.25 * one / math.sqrt(k)


def free_end_poses(smoother: Smoother, config: DensifyConfig,
                   turns: Mapping[int, bool]) -> list[dict[int, CameraPose]]:
    """The strips' free ends whose attitude the pass should not trust
    (``DensifyConfig.free_end_*``), per end: image stamp -> the pose to predict it from.

    A free end: the images of a strip before its first or after its last image tied to
    another strip (a shared track; strips cut at the turn images of ``turns``). Where the
    median attitude bias (:func:`_bias_rad`, about east and north) of its
    ``free_end_window_images`` images next to the tied side differs from that of as many tied
    side images by ``free_end_step_min_deg`` or more and by ``free_end_noise_factor`` times
    the noise of that difference (an attitude sensor's bias drifts over minutes, it does not
    step in seconds), each image of the end keeps its position and has the slow part of its
    bias (the running median over the window each way) replaced by the tied side's median."""
    k, step_min = config.free_end_window_images, config.free_end_step_min_deg
    if step_min <= 0.0:
        return []
    strips = _strips(smoother, turns)
    strip_of = {c.stamp_ns: i for i, strip in enumerate(strips) for c in strip}
    tied = set()
    for stamps in smoother.track_stamps():
        inside = [s for s in stamps if s in strip_of]
        if len({strip_of[s] for s in inside}) > 1:
            tied.update(inside)
    biases = {c.stamp_ns: np.degrees(_bias_rad(smoother, c)) for strip in strips for c in strip}
    limit = max(step_min, config.free_end_noise_factor * _median_step_noise_deg(strips, biases, k))
    out = []
    for strip in strips:
        at = [j for j, c in enumerate(strip) if c.stamp_ns in tied]
        if not at:
            continue
        # (free end, tied side next to it), both from the junction outward.
        ends = ((strip[at[-1] + 1:], strip[at[-1]::-1][:k]),
                (strip[:at[0]][::-1], strip[at[0]:at[0] + k]))
        for free, side in ends:
            if len(free) < k or len(side) < k:
                continue
            bias = np.array([biases[c.stamp_ns] for c in free])
            ref = np.median([biases[c.stamp_ns] for c in side], axis=0)
            if float(np.linalg.norm((np.median(bias[:k], axis=0) - ref)[:2])) < limit:
                continue
            poses = {}
            for j, cam in enumerate(free):
                fix = ref - np.median(bias[max(0, j - k):j + k + 1], axis=0)
                fix[2] = 0.0  # about east and north only (the roll a free end rides on)
                poses[cam.stamp_ns] = CameraPose(
                    cam.pose.position_enu_m,
                    cv2.Rodrigues(np.radians(fix))[0] @ cam.pose.enu_from_optical)
            out.append(poses)
    return out


def unaligned_predictions(smoother: Smoother, config: DensifyConfig) -> dict[int, CameraPose]:
    """The images the first pass left unaligned (no pair matched, or every tie rejected),
    each with a pose from its priors and the aligned images nearest in flight order (its GNSS
    position moved by the block's offset from the GNSS, the median over
    ``detach_window_images`` each way or the mean of the aligned images just before and after
    it, whichever the images around it agree with more; its attitude prior turned by the
    median attitude bias over the window), so the second pass can try their pairs from the
    block (``DensifyConfig.match_unaligned``)."""
    aligned, offset = _block_offsets(smoother)
    lost = sorted(c.stamp_ns for c in smoother.camera_estimates() if not c.aligned)
    if not aligned or not lost:
        return {}
    stamps = np.array([c.stamp_ns for c in aligned], dtype=np.int64)
    w = config.detach_window_images
    out = {}
    for stamp in lost:
        k = int(np.searchsorted(stamps, stamp))
        near = min((j for j in (k - 1, k) if 0 <= j < len(aligned)),
                   key=lambda j: abs(int(stamps[j]) - stamp))
        window = slice(max(0, near - w), near + w + 1)
        prior = smoother.prior(stamp).pose
        # The position: the block's offset from the GNSS, either the median around it or the
        # mean of the aligned images just before and after it, whichever more of the six
        # aligned images around it agree with (east/north within gnss_relative_max_m, the
        # pairs' GNSS agreement). The offset bends locally: at a strip end 0.35 m off the
        # median, which failed that agreement for all of a turn image's pairs but one; where
        # the two images around it disagree the mean fails it instead.
        candidates = [np.median(offset[window], axis=0),
                      offset[max(0, k - 1):k + 1].mean(axis=0)]
        around = offset[max(0, k - 3):k + 3, :2]
        agree = [int(np.sum(np.linalg.norm(around - c[:2], axis=1)
                            <= config.gnss_relative_max_m)) for c in candidates]
        shift = candidates[1] if agree[1] > agree[0] else candidates[0]
        out[stamp] = CameraPose(prior.position_enu_m + shift,
                                _attitude_bias(smoother, aligned[window])
                                @ prior.enu_from_optical)
    return out


def _agrees_with_gnss(smoother: Smoother, poses: Mapping[int, CameraPose], a: int, b: int,
                      config: DensifyConfig) -> bool:
    """Does the block put image b where the GNSS puts it relative to a (east/north, within
    ``gnss_relative_max_m``)? The first pass can leave a break in the block: a run of images
    aligned one module off against its neighbours, glued to them only by the GNSS. A pair
    across the break predicted from the block matches the break's module (its ties agree
    with the block perfectly and are all wrong): 81 such pairs of 1291 on the 1000-image
    utility survey, their block and GNSS differences 0.66 m median against 0.24 m for the
    right pairs."""
    d_block = poses[b].position_enu_m - poses[a].position_enu_m
    d_gnss = smoother.prior(b).pose.position_enu_m - smoother.prior(a).pose.position_enu_m
    return float(np.linalg.norm((d_block - d_gnss)[:2])) <= config.gnss_relative_max_m


def plan_pairs(smoother: Smoother, poses: Mapping[int, CameraPose],
               surfaces: Mapping[int, _Surface], config: DensifyConfig,
               overlap_min: float, rounds: PassRounds | None = None
               ) -> list[tuple[int, int, float]]:
    """The pairs to match: (earlier stamp, later stamp, overlap), in the later image's order;
    ``rounds``: the pass's rounds so far (:class:`PassRounds`, updated in the first)."""
    first = rounds is None or rounds.fresh is None
    fresh: set[tuple[int, int]] = set()
    stamps = sorted(poses)
    prints, centres, radii, keep = [], [], [], []
    for s in stamps:
        fp = predicted_footprint(poses[s], smoother.intrinsics(s), surfaces[s].ground_m)
        if fp is None:
            continue
        c = fp.mean(axis=0)
        prints.append(fp)
        centres.append(c)
        radii.append(float(np.max(np.linalg.norm(fp - c, axis=1))))
        keep.append(s)
    centres_m, radii_m = np.array(centres), np.array(radii)
    scored = []
    for i in range(len(keep)):
        d = np.linalg.norm(centres_m[i + 1:] - centres_m[i], axis=1)
        for j in np.nonzero(d < radii_m[i + 1:] + radii_m[i])[0] + i + 1:
            overlap = footprint_overlap(prints[i], prints[j])
            if overlap < overlap_min:
                continue
            pair = (keep[i], keep[j])
            if first:
                if smoother.shared_tracks(*pair) > config.shared_tracks_max:
                    continue
                fresh.add(pair)
            elif pair not in rounds.fresh or pair in rounds.linked:
                continue
            if _agrees_with_gnss(smoother, poses, keep[i], keep[j], config):
                scored.append((keep[i], keep[j], overlap))
    if rounds is not None and first:
        rounds.fresh = fresh
    scored.sort(key=lambda p: (-p[2], p[0], p[1]))
    per_image: dict[int, int] = {}
    for pair in () if rounds is None else rounds.linked:
        for s in pair:
            per_image[s] = per_image.get(s, 0) + 1
    chosen = []
    for a, b, overlap in scored:
        if per_image.get(a, 0) < config.pairs_per_image_max and \
                per_image.get(b, 0) < config.pairs_per_image_max:
            chosen.append((a, b, overlap))
            per_image[a] = per_image.get(a, 0) + 1
            per_image[b] = per_image.get(b, 0) + 1
    chosen.sort(key=lambda p: (p[1], p[0]))
    return chosen


def closest_in_time(pairs: list[tuple[int, int, float]], share: float,
                    always: Iterable[int] = ()) -> list[tuple[int, int, float]]:
    """The ``share`` of the planned ``pairs`` (earlier stamp, later stamp, overlap) whose two
    images were flown closest in time, in their order (ties at the limit all kept), and every
    pair with an image of ``always``."""
    if share >= 1.0 or not pairs:
        return pairs
    gaps = np.sort([b - a for a, b, _ in pairs])
    limit = gaps[max(0, int(np.ceil(share * len(gaps))) - 1)]
    keep = set(always)
    return [p for p in pairs if p[1] - p[0] <= limit or p[0] in keep or p[1] in keep]


def pass_frontend_config(frontend: FrontendConfig, config: DensifyConfig) -> FrontendConfig:
    """The first pass's front end predicting from refined poses: the matching sigmas and
    search radii of ``config``."""
    matching = replace(frontend.matching,
                       relative_position_sigma_m=config.relative_position_sigma_m,
                       relative_attitude_sigma_deg=config.relative_attitude_sigma_deg,
                       search_radius_min_px=config.search_radius_min_px,
                       search_radius_max_px=config.search_radius_max_px)
    return replace(frontend, matching=matching)


def densify(smoother: Smoother, frontend: Frontend, frames: Iterable[Frame],
            config: DensifyConfig, *, turns: Mapping[int, bool], overlap_min: float,
            ground_height_m: float, clock: Callable[[], float] = time.perf_counter,
            stats: DensifyStats | None = None, deviation_m: float | None = None,
            share: float = 1.0, rounds: PassRounds | None = None,
            unaligned_only: bool = False) -> DensifyStats:
    """Run the second pass (module doc) on a refined ``smoother``; ``frontend`` is configured
    for refined predictions (its matching sigmas and search radii from ``config``), ``frames``
    are the survey's images again (other stamps are skipped), ``turns`` the strip-end turn
    flags of the first pass; ``stats``: the counts so far (a split before the pass);
    ``deviation_m``: the block's deviation from the GNSS to gate the matching on (default:
    the block's now). A round of the pass in rounds (``DensifyConfig.pass_rounds``, run by
    the caller, which refines between them, ``rounds`` shared by them): ``share`` of the
    planned pairs, those whose two images were flown closest in time; the runs are cut and
    the unaligned images predicted in the first round only. ``unaligned_only``: nothing is
    cut and only the pairs of the images unaligned now are matched, whatever the gate (after
    the cut for good: ``DensifyConfig.rematch_after_cut``). Never raises for a bad image or
    pair: counted in ``errors``."""
    if not 0.0 < share <= 1.0:
        raise ValueError(f'share must be in (0, 1], not {share}')
    t0 = clock()
    stats = DensifyStats() if stats is None else stats
    stats.rounds += 1
    first_round = rounds is None or rounds.done == 0
    if rounds is not None:
        rounds.done += 1
    runs: list[dict[int, CameraPose]] = []
    if config.detach_runs and first_round and not unaligned_only:
        runs, stats.detach_limit_m = _detached_runs(smoother, config)
    moved = {stamp: pose for run in runs for stamp, pose in run.items()}
    lost = unaligned_predictions(smoother, config) \
        if (config.match_unaligned or unaligned_only) and first_round else {}
    if unaligned_only and not lost:
        stats.time_s = clock() - t0
        return stats
    if moved or lost:
        # An unaligned image's own observations were all rejected or never triangulated:
        # cut too, so the next refinement does not judge them again.
        counts = smoother.detach({**lost, **moved})
        stats.detached_runs, stats.detached_images = len(runs), len(moved)
        stats.unaligned_predicted = len(lost)
        stats.detached_tracks_split, stats.detached_dropped = counts.split, counts.dropped
        moved.update(lost)
    # The block the first pass left, its runs cut (before the split of pairs tied against the
    # GNSS, when the caller made one: :func:`deviation_after_cut`): a block that had to be
    # pulled back onto the GNSS predicted pairs a row off (3758-image survey, gated on the
    # split block: pair precision 99.1 -> 86.0 %).
    deviation = _gate_deviation_m(smoother, config) if deviation_m is None else deviation_m
    gated = deviation > config.block_gnss_deviation_max_m and not unaligned_only
    if gated:
        stats.skipped = (f'the refined block strays {deviation:.2f} m from the GNSS track '
                         f'(> block_gnss_deviation_max_m {config.block_gnss_deviation_max_m})')
        if not (lost and config.unaligned_when_gated):
            return stats
        stats.skipped += f'; only the pairs of the {len(lost)} unaligned images tried'
    poses = {c.stamp_ns: c.pose for c in smoother.camera_estimates() if c.aligned}
    # The block's own poses (a free end's second prediction, free_end_agreement).
    block_poses = {**poses, **moved} if config.free_end_agreement else {}
    ends = free_end_poses(smoother, config, turns) if first_round and not unaligned_only else []
    stats.free_end_runs = len(ends)
    stats.free_end_images = sum(len(end) for end in ends)
    poses.update({s: p for end in ends for s, p in end.items()})
    poses.update(moved)  # a detached image left with no track of its own is matched too
    twice = {s for end in ends for s in end} - moved.keys() if block_poses else set()
    fh = frontend.config.matching.feature_height_m
    surfaces = _surfaces(smoother, poses, fh, ground_height_m, config.ground_cell_m)
    pairs = plan_pairs(smoother, poses, surfaces, config, overlap_min, rounds)
    if gated or unaligned_only:
        pairs = [p for p in pairs if p[0] in lost or p[1] in lost]
    # The cut and predicted images are in this round only: all of their pairs are tried now.
    pairs = closest_in_time(pairs, share, always=moved.keys())
    stats.candidate_pairs = len(pairs)
    partners: dict[int, list[int]] = {}
    last_use: dict[int, int] = {}
    for a, b, _ in pairs:
        partners.setdefault(b, []).append(a)
        last_use[a] = max(last_use.get(a, 0), b)
    # The unaligned images (mostly background over faint ground) and the images they pair
    # with are described with made-up points as well; those pairs match on them.
    poor = set(lost) if config.unaligned_points_per_megapixel > 0 else set()
    poor_partners = {s for a, b, _ in pairs if a in poor or b in poor for s in (a, b)}
    stored: dict = {}
    stored_poor: dict = {}
    matched: list[_Matched] = []
    order = {s: i for i, s in enumerate(sorted(poses))}
    tracked = _Tracked(order, config)
    last_needed = max((b for _, b, _ in pairs), default=0)
    for frame in frames:
        stamp = int(frame.stamp_ns)
        if not pairs or stamp > last_needed:  # every image a pair needs was read
            break
        if stamp not in partners and stamp not in last_use:
            continue
        # Plain and made-up descriptions as its pairs need them (one extraction).
        kinds = [upm for upm, wanted in ((0.0, stamp not in poor),
                                         (config.unaligned_points_per_megapixel,
                                          stamp in poor_partners)) if wanted]
        try:
            described = frontend.describe_variants(frame, turn=bool(turns.get(stamp, False)),
                                                   points_per_megapixel=kinds)
            stats.images_described += 1
        except Exception:  # a bad image is a counted skip, never a stop
            stats.errors += 1
            continue
        new = described[0] if stamp not in poor else None
        new_poor = described[-1] if stamp in poor_partners else None
        for a in partners.get(stamp, ()):
            poor_pair = a in poor or stamp in poor
            old = (stored_poor if poor_pair else stored).get(a)
            if old is None:
                continue
            described_b = new_poor if poor_pair else new
            try:
                shift = tracked.shift_m(a, stamp)
                m = _match(smoother, frontend, old, described_b, poses, surfaces, config,
                           shift_b_m=shift)
                if m is not None and (a in twice or stamp in twice):
                    stats.free_end_pairs += 1
                    other = _match(smoother, frontend, old, described_b, block_poses,
                                   surfaces, config, shift_b_m=shift)
                    if not _same_place(m, other, config.consensus_tolerance_m):
                        stats.rejected_free_end += 1
                        m = None
            except Exception:  # a degenerate pair is a counted skip
                stats.errors += 1
                continue
            if m is not None:
                matched.append(m)
                tracked.add(m)
        if last_use.get(stamp, 0) > stamp:
            if new is not None:
                stored[stamp] = new
            if new_poor is not None:
                stored_poor[stamp] = new_poor
        else:
            smoother.release_pixel_index(stamp)  # rebuilt when its pairs are linked
        for a in [s for s in {*stored, *stored_poor} if last_use[s] <= stamp]:
            stored.pop(a, None)
            stored_poor.pop(a, None)
            smoother.release_pixel_index(a)
    stored.clear()
    stored_poor.clear()
    stats.matched_pairs = len(matched)
    lost_turns = {s for s in lost if turns.get(s, False)}
    unconfirmed = _unconfirmed_turns(matched, lost_turns, config)
    kept = [m for m in matched if m.stamp_a not in unconfirmed and m.stamp_b not in unconfirmed]
    stats.rejected_turn = len(matched) - len(kept)
    matched = kept
    stats.tracked_pairs = tracked.used
    last_pair = {}  # stamp -> index of the last matched pair it is in
    for i, m in enumerate(matched):
        last_pair[m.stamp_a] = last_pair[m.stamp_b] = i
    for i, (m, agrees) in enumerate(zip(matched, _agree_with_neighbours(matched, order,
                                                                       config))):
        if agrees:
            if _link(smoother, m, config, stats) and rounds is not None:
                rounds.linked.add((m.stamp_a, m.stamp_b))
        else:
            stats.rejected_consensus += 1
        for stamp in (m.stamp_a, m.stamp_b):
            if last_pair[stamp] == i:  # its pixel lookup is not needed again
                smoother.release_pixel_index(stamp)
    smoother.release_pixel_index()
    stats.time_s = clock() - t0
    return stats


def detach_after_pass(smoother: Smoother, config: DensifyConfig, stats: DensifyStats,
                      cut: set[int] | None = None) -> bool:
    """After the pass and the refinement that follows it: cut loose the runs the block now puts
    off the GNSS against their neighbours (:func:`detached_runs`), for good (no pass follows).
    Counted in ``stats`` (added up over rounds); True when something was cut (the caller
    refines again and may ask again: a cut can leave a run hanging on one wrong pair).
    ``cut``: the stamps cut in earlier rounds (updated); a run made of them only is an island
    already, which its own GNSS priors may hold off the block's offset again (dense 1000-image
    survey: images 699-705 found in every round, two refinements that changed nothing)."""
    cut = set() if cut is None else cut
    found, stats.detach_limit_m = _detached_runs(smoother, config)
    runs = [run for run in found if not set(run) <= cut]
    moved = {stamp: pose for run in runs for stamp, pose in run.items()}
    if moved:
        cut.update(moved)
        smoother.detach(moved)
        stats.detached_after_runs += len(runs)
        stats.detached_after_images += len(moved)
        stats.detached_after_rounds += 1
    split = split_disagreeing(smoother, config, stats)
    return bool(moved) or split


@dataclass(frozen=True)
class _Matched:
    """A matched pair waiting for the consensus: its ties and the block's difference."""

    stamp_a: int
    stamp_b: int
    uv_a: np.ndarray
    uv_b: np.ndarray
    kinds: list
    angles_a_rad: np.ndarray  # line endpoints' segment directions (NaN: a point)
    angles_b_rad: np.ndarray
    difference_m: np.ndarray | None  # Smoother.pair_difference_m before any pair is linked
    ground_m: float  # the pair's ground height (ENU up, m)


def _around(ia: np.ndarray, ib: np.ndarray, at_a: int, at_b: int, images: int) -> np.ndarray:
    """Which pairs (flight indices of their two images) lie around the pair at (at_a, at_b):
    both images within ``images`` of its own."""
    return (np.abs(ia - at_a) <= images) & (np.abs(ib - at_b) <= images)


class _Tracked:
    """The block's east/north difference along the strips, from the pairs matched so far
    (``track_*`` of DensifyConfig): the prediction of the next pair around them."""

    def __init__(self, order: Mapping[int, int], config: DensifyConfig) -> None:
        self._order, self._config = order, config
        self._ia: list[int] = []
        self._ib: list[int] = []
        self._diff: list[np.ndarray] = []
        self.used = 0  # pairs given a tracked prediction

    def add(self, m: _Matched) -> None:
        if m.difference_m is not None:
            self._ia.append(self._order[m.stamp_a])
            self._ib.append(self._order[m.stamp_b])
            self._diff.append(np.asarray(m.difference_m[:2], dtype=np.float64))

    def shift_m(self, stamp_a: int, stamp_b: int) -> np.ndarray | None:
        """The east/north move of ``stamp_b``'s pose, or None (too few pairs around, or
        their median beyond ``track_max_m``)."""
        w = self._config.track_images
        at_b = self._order[stamp_b]
        # Pairs come in flight order of their later image: those near this one are the last.
        first = bisect.bisect_left(self._ib, at_b - w)
        if w == 0 or first == len(self._ib):
            return None
        near = _around(np.asarray(self._ia[first:]), np.asarray(self._ib[first:]),
                       self._order[stamp_a], at_b, w)
        if near.sum() < self._config.track_min_pairs:
            return None
        median = np.median(np.asarray(self._diff[first:])[near], axis=0)
        if float(np.linalg.norm(median)) > self._config.track_max_m:
            return None
        self.used += 1
        return median


def _match(smoother: Smoother, frontend: Frontend, old, new, poses: Mapping[int, CameraPose],
           surfaces: Mapping[int, _Surface], config: DensifyConfig,
           shift_b_m: np.ndarray | None = None) -> _Matched | None:
    """Match a planned pair from the refined poses, the later image's moved by
    ``shift_b_m`` (east/north, m: where the pairs around it put the block's difference)."""
    sa, sb = surfaces[old.stamp_ns], surfaces[new.stamp_ns]
    ground = 0.5 * (sa.ground_m + sb.ground_m)
    pose_b = poses[new.stamp_ns]
    if shift_b_m is not None:
        pose_b = replace(pose_b, position_enu_m=pose_b.position_enu_m
                         - np.array([shift_b_m[0], shift_b_m[1], 0.0]))
    ties, _ = frontend.match_stored(old, new, poses[old.stamp_ns], pose_b,
                                    ground_height_m=ground,
                                    surface_m=0.5 * (sa.surface_m + sb.surface_m))
    if len(ties.keys_b) < config.min_ties:
        return None
    diff, count = smoother.pair_difference_m(old.stamp_ns, new.stamp_ns, ties.uv_a, ties.uv_b)
    return _Matched(old.stamp_ns, new.stamp_ns, ties.uv_a, ties.uv_b, list(ties.kinds),
                    ties.angles_a_rad, ties.angles_b_rad, diff if count >= 3 else None, ground)


def _same_place(m: _Matched, other: _Matched | None, tolerance_m: float) -> bool:
    """Do two matches of one pair (from two predictions) put its two images in the same
    place: both with a block difference, within ``tolerance_m`` of each other?"""
    if other is None or m.difference_m is None or other.difference_m is None:
        return False
    gap = np.asarray(m.difference_m) - np.asarray(other.difference_m)
    return float(np.linalg.norm(gap)) <= tolerance_m


def _unconfirmed_turns(matched: list[_Matched], lost_turns: set[int],
                       config: DensifyConfig) -> set[int]:
    """The predicted (unaligned) strip-end turn images whose pairs with aligned images do not
    confirm each other: fewer than two such pairs, or their block differences (oriented from
    the aligned partner to the turn image) off their median by more than
    ``consensus_tolerance_m``. A turn image's prediction is the flight's worst (its attitude
    prior), and one pair alone matched the lattice one module off: on a 64-image utility
    survey (rows at 160 deg, mono8) a single pair with the strip's last image tied two turn
    images wrongly into 13 image pairs (pair precision 99.9 -> 98.5 %). Two pairs, one into
    each strip the turn joins, must put the image in the same place."""
    seen: dict[int, list[np.ndarray]] = {s: [] for s in lost_turns}
    for m in matched:
        if m.difference_m is None:
            continue
        if m.stamp_b in lost_turns and m.stamp_a not in lost_turns:
            seen[m.stamp_b].append(np.asarray(m.difference_m))
        elif m.stamp_a in lost_turns and m.stamp_b not in lost_turns:
            seen[m.stamp_a].append(-np.asarray(m.difference_m))
    out = set()
    for stamp, diffs in seen.items():
        if len(diffs) < 2:
            out.add(stamp)
            continue
        d = np.array(diffs)
        if np.linalg.norm(d - np.median(d, axis=0), axis=1).max() > config.consensus_tolerance_m:
            out.add(stamp)
    return out


def _agree_with_neighbours(matched: list[_Matched], order: Mapping[int, int],
                           config: DensifyConfig) -> list[bool]:
    """Per pair: does the block's difference between its two images agree, within
    ``consensus_tolerance_m``, with the median of the pairs around it (both images within
    ``consensus_images`` of its own in flight order), and within ``consensus_wide_tolerance_m``
    with the median of those within ``consensus_wide_images``? The block's error between two
    strips is smooth along them; a pair aligned one module off stands out by the module, and a
    stretch of such pairs (which agree with each other) against the wider strip. A pair with
    fewer than two such neighbours is judged by ``shift_max_m`` alone (in link_pair)."""
    ia = np.array([order[m.stamp_a] for m in matched], dtype=np.int64)
    ib = np.array([order[m.stamp_b] for m in matched], dtype=np.int64)
    known = np.array([m.difference_m is not None for m in matched], dtype=bool)
    diff = np.array([np.zeros(3) if m.difference_m is None else m.difference_m
                     for m in matched]).reshape(-1, 3)
    def agrees(p: int, w: int, tolerance_m: float) -> bool:
        near = known & _around(ia, ib, ia[p], ib[p], w)
        if not known[p] or near.sum() < 3:
            return True
        centre = np.median(diff[near], axis=0)
        return float(np.linalg.norm(diff[p] - centre)) <= tolerance_m

    wide = config.consensus_wide_images
    return [agrees(p, config.consensus_images, config.consensus_tolerance_m)
            and (wide == 0 or agrees(p, wide, config.consensus_wide_tolerance_m))
            for p in range(len(matched))]


def _link(smoother: Smoother, m: _Matched, config: DensifyConfig, stats: DensifyStats) -> bool:
    """Link a pair that passed the consensus; True when it was linked."""
    counts = smoother.link_pair(m.stamp_a, m.stamp_b, m.uv_a, m.uv_b, m.kinds,
                                angles_a_rad=m.angles_a_rad, angles_b_rad=m.angles_b_rad,
                                conflict_fraction_max=config.conflict_fraction_max,
                                pair_shift_max_m=config.shift_max_m,
                                tie_deviation_max_m=config.tie_deviation_max_m,
                                height_max_m=m.ground_m + config.raised_above_ground_m)
    if counts.rejected:
        if counts.shift_m > config.shift_max_m:
            stats.rejected_shift += 1
        else:
            stats.rejected_conflicts += 1
        return False
    stats.linked_pairs += 1
    stats.linked_ties += len(m.kinds)
    stats.new_tracks += counts.new
    stats.extended += counts.extended
    stats.merged += counts.merged
    stats.conflicts += counts.conflicts
    stats.inconsistent += counts.inconsistent
    stats.raised += counts.raised
    return True

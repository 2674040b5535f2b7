"""The guided second pass on a small simulated survey whose window forgets the adjacent strip.

With a 4-image window the middle of each strip is never paired with the strip beside it (as in
the middle of the 165-image strips of a 1000-image survey under the default 120-image window).
The second pass must pair those images from the refined poses, with the truth saying its ties
are right, and tie the strips together.
"""

import dataclasses
import itertools
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from pv_thermal_matcher.core.config import DensifyConfig, FrontendConfig, SmootherConfig, replace
from pv_thermal_matcher.core.densify import (
    DensifyStats,
    _Matched,
    _same_place,
    _unconfirmed_turns,
    closest_in_time,
    densify,
    detach_after_pass,
    detach_limit_m,
    detached_runs,
    deviation_after_cut,
    disagreeing_pairs,
    free_end_poses,
    pass_frontend_config,
    split_disagreeing,
    unaligned_predictions,
)
from pv_thermal_matcher.core.errors import ConfigError
from pv_thermal_matcher.core.frontend import Frontend
from pv_thermal_matcher.core.geometry import CameraPose, rotation_angle_deg
from pv_thermal_matcher.core.pipeline import Pipeline, PipelineConfig
from pv_thermal_matcher.core.smoother import Smoother
from pv_thermal_matcher.io.exports import tie_rows
from pv_thermal_matcher.sim.evaluate import camera_errors, pair_correctness, tie_point_metrics
from pv_thermal_matcher.sim.flight import FlightConfig
from pv_thermal_matcher.sim.scene import scene_preset
from pv_thermal_matcher.sim.survey import SurveyConfig, simulate

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / 'bench'))
from synthetic_ties import make_survey  # noqa: E402

SURVEY = SurveyConfig(seed=3, flight=FlightConfig(strips=3, images_per_strip=9, turn_images=1))


@pytest.fixture(scope='module')
def survey():
    return simulate(SURVEY)


@pytest.fixture(scope='module')
def frames(survey):
    return [f.as_frame() for f in survey.frames()]  # rendered once, read twice by each run


def _pipeline(window_images, **densify):
    base = PipelineConfig()
    neighbours = replace(base.frontend.neighbours, window_images=window_images)
    return Pipeline(replace(base, frontend=replace(base.frontend, neighbours=neighbours),
                            densify=DensifyConfig(**densify)))


def _run(frames, enabled, **densify):
    pipe = _pipeline(4, enabled=enabled, **densify)
    for f in frames:
        pipe.process(f)
    return pipe, pipe.finish(revisit=lambda: iter(frames))


@pytest.fixture(scope='module')
def runs(frames):
    return {enabled: _run(frames, enabled) for enabled in (False, True)}


def _cross_strip_pairs(truth, tie_points):
    """Image pairs of different (straight) strips that share a track."""
    pairs = set()
    for tp in tie_points:
        stamps = sorted({o.stamp_ns for o in tp.observations})
        for a, b in itertools.combinations(stamps, 2):
            sa, sb = truth.strips.get(a, -1), truth.strips.get(b, -1)
            if sa >= 0 and sb >= 0 and sa != sb:
                pairs.add((a, b))
    return pairs


def test_second_pass_ties_the_strips_the_window_never_paired(runs, survey):
    (_, off), (pipe, on) = runs[False], runs[True]
    stats = pipe.densify_stats
    assert runs[False][0].densify_stats.linked_pairs == 0  # off: the cut of runs only
    assert stats.candidate_pairs >= 6 and stats.linked_pairs >= 6 and stats.errors == 0
    assert stats.detached_runs == 0  # nothing aligned on a repetition to cut loose here
    assert stats.detached_after_runs == 0  # ... nor after the pass
    assert stats.merged > 0  # the same ground point reached from two strips is one track
    before = _cross_strip_pairs(survey.truth, off.tie_points)
    after = _cross_strip_pairs(survey.truth, on.tie_points)
    assert len(after) >= len(before) + stats.linked_pairs
    # The truth judges every pair of observations in the merged tracks.
    metrics = tie_point_metrics(survey.truth, tie_rows(on.tie_points))
    assert metrics['pair_precision_across_strips'] >= 0.995
    assert metrics['pairs_across_strips'] > tie_point_metrics(
        survey.truth, tie_rows(off.tie_points))['pairs_across_strips']


def test_second_pass_keeps_every_image_aligned_and_the_block_as_good(runs, survey):
    errors = {}
    for enabled, (_, final) in runs.items():
        assert all(c.aligned for c in final.cameras)
        errors[enabled] = camera_errors(survey.truth, [c.stamp_ns for c in final.cameras],
                                        [c.pose for c in final.cameras])
    on, off = ([errors[e]['position_rmse_helmert'][k] for k in ('x_m', 'y_m', 'z_m')]
               for e in (True, False))
    on, off = np.array(on), np.array(off)
    assert np.all(on <= off + 0.01), (on, off)


@pytest.mark.parametrize('rounds', [1, 2])
def test_a_block_straying_from_the_gnss_guides_nothing(frames, runs, rounds):
    # The same run with the block judged against a limit it cannot meet: counted, skipped
    # (in every round), and the result is the first pass's.
    pipe, final = _run(frames, True, block_gnss_deviation_max_m=1e-6, pass_rounds=rounds)
    assert 'strays' in pipe.densify_stats.skipped and pipe.densify_stats.linked_pairs == 0
    assert pipe.densify_stats.rounds == rounds
    off = runs[False][1]
    assert len(final.tie_points) == len(off.tie_points)


def test_a_bad_image_in_the_second_reading_is_counted_not_raised(frames, runs):
    # The bag read again gives broken images for a third of the survey (a failing disk): the
    # pass counts them, links what it can and the run finishes.
    broken = [dataclasses.replace(f, image=np.zeros((0, 0, 3), np.uint8)) if i % 3 == 0 else f
              for i, f in enumerate(frames)]
    pipe = _pipeline(4)
    for f in frames:
        pipe.process(f)
    final = pipe.finish(revisit=lambda: iter(broken))
    stats = pipe.densify_stats
    assert stats.errors > 0 and stats.linked_pairs < runs[True][0].densify_stats.linked_pairs
    assert all(c.aligned for c in final.cameras)


def test_the_pass_in_rounds_takes_the_pairs_flown_closest_first():
    pairs = [(0, 300, 0.6), (10, 40, 0.7), (20, 120, 0.5), (30, 60, 0.9), (50, 250, 0.8),
             (70, 90, 0.6)]
    # Gaps 300, 30, 100, 30, 200, 20: the shortest third is two pairs, and a tie at the limit
    # is kept (the 30 s pairs).
    assert closest_in_time(pairs, 1 / 3) == [(10, 40, 0.7), (30, 60, 0.9), (70, 90, 0.6)]
    assert closest_in_time(pairs, 2 / 3) == [(10, 40, 0.7), (20, 120, 0.5), (30, 60, 0.9),
                                           (70, 90, 0.6)]
    assert closest_in_time(pairs, 1.0) == pairs and closest_in_time([], 0.5) == []
    assert closest_in_time(pairs, 1e-9) == [(70, 90, 0.6)]  # at least one pair
    # The images cut or predicted in the first round are in it only: all of their pairs.
    assert closest_in_time(pairs, 1e-9, always={50}) == [(50, 250, 0.8), (70, 90, 0.6)]


def test_a_pass_in_rounds_refines_between_them_and_ties_the_strips_as_well(frames, runs, survey):
    pipe, final = _run(frames, True, pass_rounds=3)
    stats, one = pipe.densify_stats, runs[True][0].densify_stats
    assert stats.rounds == 3 and one.rounds == 1 and stats.errors == 0
    # Each round plans again from the block the last one left; what one pass links, the
    # rounds link too, and the truth says it is right.
    assert stats.linked_pairs >= one.linked_pairs - 1 and stats.merged > 0
    assert all(c.aligned for c in final.cameras)
    metrics = tie_point_metrics(survey.truth, tie_rows(final.tie_points))
    assert metrics['pair_precision_across_strips'] >= 0.995
    errors = camera_errors(survey.truth, [c.stamp_ns for c in final.cameras],
                           [c.pose for c in final.cameras])['position_rmse_helmert']
    assert max(errors[k] for k in ('x_m', 'y_m', 'z_m')) < 0.05, errors


def test_a_round_takes_a_share_in_0_to_1(frames, runs):
    pipe = runs[True][0]
    with pytest.raises(ValueError, match='share'):
        densify(pipe.smoother, Frontend(FrontendConfig()), iter(frames), DensifyConfig(),
                turns={}, overlap_min=0.5, ground_height_m=0.0, share=0.0)


def test_without_the_images_again_there_is_no_second_pass(frames):
    pipe = Pipeline()
    for f in frames[:6]:
        pipe.process(f)
    pipe.finish()
    stats = pipe.densify_stats  # the detector's cut only (detach_rounds_without_pass)
    assert 'no second pass' in stats.skipped
    assert stats.images_described == stats.candidate_pairs == stats.linked_pairs == 0
    assert stats.detached_after_runs == 0  # a clean block: nothing cut


def _relative_errors_m(smoother, survey, run, around):
    """Per (run image, image around it): east/north error of their relative position."""
    est = {e.stamp_ns: e.pose.position_enu_m for e in smoother.camera_estimates()}
    out = []
    for i in run:
        for j in around:
            a, b = survey.images[i], survey.images[j]
            d = (est[a.stamp_ns] - est[b.stamp_ns]) - (a.truth.position_enu_m
                                                        - b.truth.position_enu_m)
            out.append(float(np.linalg.norm(d[:2])))
    return np.array(out)


RUN = range(8, 13)


@pytest.fixture(scope='module')
def shifted_run_survey():
    return make_survey(strips=2, per_strip=25, turn_images=0, outlier_fraction=0.0, seed=5)


def _shifted_run_block(survey, shift_px: float, run: range = RUN, *,
                       refined: bool = True) -> Smoother:
    """Synthetic tie points from known geometry, refined (unless ``refined`` is false); five
    consecutive images in the middle of the first strip (``run``) see every tie ``shift_px``
    off (28 px: a module at 40 m), as when the first pass aligned them one module off against
    everything around them: right among themselves, wrong with every other image."""
    stamps = {survey.images[i].stamp_ns for i in run}
    sm = Smoother(SmootherConfig(pixel_sigma_px=0.5, refine_relative_attitude_sigma_deg=1.5))
    for im in survey.images:
        sm.add_image(im.stamp_ns, im.prior, survey.intrinsics,
                     [dataclasses.replace(o, u_px=o.u_px + shift_px)
                      if o.stamp_ns in stamps else o for o in im.observations])
    if refined:
        sm.refine(gnss_increments=False)  # as the pipeline refines a block it searches for runs
    return sm


def _mixed_tracks(sm, stamps):
    """Tracks seen both by images of ``stamps`` and by others."""
    return [tp for tp in sm.tie_points()
            if 0 < len({o.stamp_ns for o in tp.observations} & stamps)
            < len({o.stamp_ns for o in tp.observations})]


def test_a_run_aligned_one_module_off_is_found_cut_loose_and_put_back_on_the_gnss(
        shifted_run_survey):
    survey, run = shifted_run_survey, RUN
    order = {im.stamp_ns: i for i, im in enumerate(survey.images)}
    stamps = {survey.images[i].stamp_ns for i in run}
    for shift_px, expected in ((0.0, []), (28.0, [list(run)])):
        sm = _shifted_run_block(survey, shift_px)
        found = detached_runs(sm, DensifyConfig())
        assert [sorted(order[s] for s in r) for r in found] == expected
    before = _relative_errors_m(sm, survey, run, (7, 13))
    assert before.min() > 0.5  # the block holds the run a module off its neighbours
    assert sm.detach({12345: survey.images[0].prior.pose}).images == 0  # unknown: ignored
    counts = sm.detach(found[0])
    assert counts.images == len(run) and counts.split > 100 and counts.dropped > 0
    # No track is seen both by the run and by the rest any more; the run keeps its own.
    assert not _mixed_tracks(sm, stamps)
    assert all(c.aligned for c in sm.camera_estimates())
    sm.refine()
    after = _relative_errors_m(sm, survey, run, (7, 13))
    assert np.median(after) < 0.3 and np.median(after) < 0.5 * np.median(before), (before, after)
    assert all(c.aligned for c in sm.camera_estimates())


def test_the_run_detector_rises_above_a_block_as_noisy_against_the_gnss_as_a_module():
    # Every tie right, but fixes with 0.3 m white noise (a block at 120 m was as noisy against
    # its GNSS at the detector: median 0.30 m): the fixed 0.6 m cuts right images loose.
    survey = make_survey(strips=2, per_strip=25, turn_images=0, outlier_fraction=0.0, seed=5,
                         gnss_noise_m=0.3)
    sm = _shifted_run_block(survey, 0.0)
    fixed = DensifyConfig(detach_deviation_factor=0.0)
    assert detach_limit_m(sm, fixed) == pytest.approx(fixed.detach_deviation_min_m)
    assert len(detached_runs(sm, fixed)) >= 3
    assert detach_limit_m(sm, DensifyConfig()) > 2 * fixed.detach_deviation_min_m
    assert detached_runs(sm, DensifyConfig()) == []
    # A block as quiet as the GNSS (0.05 m) keeps the limit where a module is found.
    quiet = _shifted_run_block(make_survey(strips=2, per_strip=25, turn_images=0,
                                           outlier_fraction=0.0, seed=5), 0.0)
    assert detach_limit_m(quiet, DensifyConfig()) == pytest.approx(fixed.detach_deviation_min_m)


def test_the_gate_judges_the_block_as_the_cut_of_its_runs_leaves_it(shifted_run_survey):
    sm = _shifted_run_block(shifted_run_survey, 28.0)
    before, predicted = sm.gnss_deviation_rms_m(), deviation_after_cut(sm, DensifyConfig())
    assert predicted != pytest.approx(before)  # the run moved onto the GNSS counts
    assert deviation_after_cut(sm, DensifyConfig(detach_runs=False)) == pytest.approx(before)
    sm.detach(detached_runs(sm, DensifyConfig())[0])
    assert sm.gnss_deviation_rms_m() == pytest.approx(predicted)


def test_a_run_at_the_end_of_the_flight_needs_a_break_on_its_inner_side_only(
        shifted_run_survey):
    survey = shifted_run_survey
    order = {im.stamp_ns: i for i, im in enumerate(survey.images)}
    last = range(len(survey.images) - 5, len(survey.images))
    # 42 px: at the flight's end the block gives way to the run more than in the middle (28 px
    # there leaves the run's images 0.5 m off, under the seed threshold).
    found = detached_runs(_shifted_run_block(survey, 42.0, last), DensifyConfig())
    assert [sorted(order[s] for s in r) for r in found] == [list(last)]


def test_after_the_pass_a_run_still_off_the_gnss_is_cut_loose_for_good(shifted_run_survey):
    survey = shifted_run_survey
    stamps = {survey.images[i].stamp_ns for i in RUN}
    clean, stats = _shifted_run_block(survey, 0.0), DensifyStats()
    assert not detach_after_pass(clean, DensifyConfig(), stats)
    assert (stats.detached_after_runs, stats.detached_after_images) == (0, 0)
    sm = _shifted_run_block(survey, 28.0)
    assert _mixed_tracks(sm, stamps)
    assert detach_after_pass(sm, DensifyConfig(), stats)
    assert (stats.detached_after_runs, stats.detached_after_images) == (1, len(RUN))
    assert not _mixed_tracks(sm, stamps)
    sm.refine(gnss_increments=False)
    after = _relative_errors_m(sm, survey, RUN, (7, 13))
    assert np.median(after) < 0.3, after
    assert all(c.aligned for c in sm.camera_estimates())  # the run keeps its own ties
    # The next round (the pipeline asks until one cuts nothing) finds nothing more.
    assert not detach_after_pass(sm, DensifyConfig(), stats)
    assert (stats.detached_after_rounds, stats.detached_after_images) == (1, len(RUN))


def test_a_run_cut_for_good_in_an_earlier_round_is_not_cut_again(shifted_run_survey):
    survey = shifted_run_survey
    stamps = {survey.images[i].stamp_ns for i in RUN}
    sm, stats, cut = _shifted_run_block(survey, 28.0), DensifyStats(), set()
    assert detach_after_pass(sm, DensifyConfig(), stats, cut)
    assert cut == stamps
    # The island drifts off the block's offset again (its own priors may hold it there).
    est = {e.stamp_ns: e.pose for e in sm.camera_estimates()}
    sm.detach({s: CameraPose(est[s].position_enu_m + np.array([1.0, 0.0, 0.0]),
                             est[s].enu_from_optical) for s in stamps})
    assert [set(r) for r in detached_runs(sm, DensifyConfig())] == [stamps]
    assert not detach_after_pass(sm, DensifyConfig(), stats, cut)  # nothing new: no round
    assert (stats.detached_after_rounds, stats.detached_after_images) == (1, len(RUN))
    assert detach_after_pass(sm, DensifyConfig(), stats)  # without the record it would cut


def test_without_the_images_again_runs_can_still_be_cut_for_good(shifted_run_survey):
    # The live node's finish: no second pass, but the detector's rounds when asked.
    survey = shifted_run_survey
    stamps = {survey.images[i].stamp_ns for i in RUN}
    for rounds in (0, 3):
        pipe = Pipeline(replace(PipelineConfig(),
                                densify=DensifyConfig(detach_rounds_without_pass=rounds)))
        pipe.smoother = _shifted_run_block(survey, 28.0, refined=False)
        final = pipe.finish()
        after = _relative_errors_m(pipe.smoother, survey, RUN, (7, 13))
        if rounds == 0:
            assert pipe.densify_stats is None and _mixed_tracks(pipe.smoother, stamps)
            assert np.median(after) > 0.5  # held a module off its neighbours
            continue
        stats = pipe.densify_stats
        assert (stats.detached_after_runs, stats.detached_after_images) == (1, len(RUN))
        assert stats.linked_pairs == 0 and not _mixed_tracks(pipe.smoother, stamps)
        assert np.median(after) < 0.3, after
        assert all(c.aligned for c in final.cameras)


PER_STRIP = 60
STRETCH = range(82, 94)  # strip 1 (images 60-119, flown back), beside strip 0's 26-37


@pytest.fixture(scope='module')
def long_strips_survey():
    # 45 s strips: the images beside each other in the middle are 20-40 s apart.
    return make_survey(strips=2, per_strip=PER_STRIP, turn_images=0, outlier_fraction=0.0,
                       seed=5)


def _rowed_strips_block(survey, shift_px: float, *, refined: bool = True) -> Smoother:
    """Synthetic tie points from known geometry, refined (unless ``refined`` is false);
    where strip 1's stretch ``STRETCH`` sees a track that strip 0 sees too, strip 0's
    observations of it are ``shift_px`` off along the strips (84 px: 3 m at 40 m), as when
    the first pass tied the two strips there a row off: every tie within a strip right, the
    stretch's ties with the other strip wrong."""
    stretch = {survey.images[i].stamp_ns for i in STRETCH}
    strip0 = {im.stamp_ns for im in survey.images[:PER_STRIP]}
    crossed = {o.track_id for im in survey.images for o in im.observations
               if o.stamp_ns in stretch}
    sm = Smoother(SmootherConfig(pixel_sigma_px=0.5, refine_relative_attitude_sigma_deg=1.5))
    for im in survey.images:
        sm.add_image(im.stamp_ns, im.prior, survey.intrinsics,
                     [dataclasses.replace(o, v_px=o.v_px + shift_px)
                      if o.stamp_ns in strip0 and o.track_id in crossed else o
                      for o in im.observations])
    if refined:
        sm.refine(gnss_increments=False)
    return sm


def _stretch_errors_m(smoother, survey):
    """East/north error of each stretch image's position relative to its strip-0 partner
    (image 2 PER_STRIP - 1 - i flies beside image i)."""
    return np.array([_relative_errors_m(smoother, survey, [i], [2 * PER_STRIP - 1 - i])[0]
                     for i in STRETCH])


def test_strips_tied_a_row_off_are_split_apart_and_follow_the_gnss_again(long_strips_survey):
    survey = long_strips_survey
    order = {im.stamp_ns: i for i, im in enumerate(survey.images)}
    clean = _rowed_strips_block(survey, 0.0)
    assert disagreeing_pairs(clean, DensifyConfig())[0] == []  # a right block: nothing
    sm = _rowed_strips_block(survey, 84.0)
    before = _stretch_errors_m(sm, survey)
    assert np.median(before) > 1.0, before  # pulled off by the wrong ties
    pairs, limit = disagreeing_pairs(sm, DensifyConfig())
    found = [tuple(sorted((order[a], order[b]))) for a, b in pairs]
    assert limit >= DensifyConfig().split_pair_min_m
    # Pairs across the strips only (the pairs within one are closer in time than 20 s).
    assert found and all(a < PER_STRIP <= b for a, b in found), found
    stats = DensifyStats()
    assert split_disagreeing(sm, DensifyConfig(), stats)
    assert stats.split_pairs == len(pairs) and stats.split_tracks > 50
    sm.refine(gnss_increments=False)
    for _ in range(2):  # the pipeline's rounds: each split refined, until one splits nothing
        if split_disagreeing(sm, DensifyConfig(), stats):
            sm.refine(gnss_increments=False)
    after = _stretch_errors_m(sm, survey)
    assert np.median(after) < 0.3 and after.max() < 0.5, (before, after)
    assert all(c.aligned for c in sm.camera_estimates())  # each strip keeps its own ties
    assert not split_disagreeing(sm, DensifyConfig(split_pairs=False), stats)


def test_the_live_finish_splits_strips_tied_a_row_off(long_strips_survey):
    # No second pass (the live node): the split runs after the first refinement and in the
    # cut's rounds, then the last refinement with the GNSS increments.
    survey = long_strips_survey
    pipe = Pipeline(PipelineConfig())
    pipe.smoother = _rowed_strips_block(survey, 84.0, refined=False)
    final = pipe.finish()
    stats = pipe.densify_stats
    assert stats.split_pairs > 0 and stats.split_tracks > 50, stats
    after = _stretch_errors_m(pipe.smoother, survey)
    assert np.median(after) < 0.3, after  # 1.6 m before (the test above)
    assert all(c.aligned for c in final.cameras)


def test_the_pass_is_gated_on_the_block_the_first_pass_left(long_strips_survey):
    # The pipeline hands the deviation of the block before its split: a block that had to be
    # pulled back onto the GNSS is not trusted to predict pairs.
    sm, frontend = _rowed_strips_block(long_strips_survey, 0.0), Frontend(FrontendConfig())
    kwargs = dict(turns={}, overlap_min=0.5, ground_height_m=0.0)
    gated = densify(sm, frontend, [], DensifyConfig(), deviation_m=0.9, **kwargs)
    assert gated.skipped.startswith('the refined block strays 0.90 m'), gated.skipped
    assert gated.candidate_pairs == 0
    now = densify(sm, frontend, [], DensifyConfig(), **kwargs)  # the block's own: 0.1-0.2 m
    assert now.skipped == ''  # (every pair is tied already: nothing planned)


def test_the_gate_judges_east_and_north_unless_told_3d(long_strips_survey):
    # A block bent in height (every third image 2 m up) mis-scales a prediction only; the
    # default gate does not see it, the '3d' one does.
    sm, frontend = _rowed_strips_block(long_strips_survey, 0.0), Frontend(FrontendConfig())
    cams = [c for c in sm.camera_estimates() if c.aligned]
    raised = {c.stamp_ns: CameraPose(c.pose.position_enu_m + np.array([0.0, 0.0, 2.0]),
                                     c.pose.enu_from_optical) for c in cams[::3]}
    moved = {s: p.position_enu_m for s, p in raised.items()}
    level = sm.gnss_deviation_rms_m(horizontal=True)
    assert level < 0.5
    assert sm.gnss_deviation_rms_m(moved, horizontal=True) == pytest.approx(level, abs=1e-9)
    assert sm.gnss_deviation_rms_m(moved) > 0.9
    sm.detach(raised)
    kwargs = dict(turns={}, overlap_min=0.5, ground_height_m=0.0)
    assert densify(sm, frontend, [], DensifyConfig(), **kwargs).skipped == ''
    told = densify(sm, frontend, [], DensifyConfig(block_gnss_deviation_axes='3d'), **kwargs)
    assert told.skipped.startswith('the refined block strays'), told.skipped
    with pytest.raises(ConfigError, match='block_gnss_deviation_axes'):
        DensifyConfig(block_gnss_deviation_axes='up')


def test_split_pairs_groups_each_track_without_a_split_pair_inside():
    from pv_thermal_matcher.core.smoother import _conflict_free_groups as groups
    # Cameras 0, 1 (one strip) and 5, 6 (the other); 0-5, 0-6, 1-5, 1-6 split.
    cut = {0: {5, 6}, 1: {5, 6}, 5: {0, 1}, 6: {0, 1}}
    assert sorted(groups([0, 1, 5, 6], cut)) == [[0, 1], [2, 3]]
    # Camera 3 is tied to both sides: it stays with the first group, the other side leaves.
    assert groups([0, 3, 5], {0: {5}, 5: {0}}) == [[1, 2], [0]]
    assert groups([0, 5], {}) == [[0, 1]]


def test_an_unaligned_image_is_predicted_from_its_priors_and_the_block_around_it():
    # One image of the synthetic survey has no tie points: it keeps its prior, whose GNSS
    # carries the survey's common offset (metres), and is not aligned. Its predicted pose
    # takes the block's local offset from the GNSS and attitude bias instead (the attitude
    # priors carry a common 2 deg bias beside their 1 deg of white noise).
    survey = make_survey(strips=2, per_strip=25, turn_images=0, outlier_fraction=0.0,
                         attitude_bias_deg=2.0, seed=5)
    config = SmootherConfig(pixel_sigma_px=0.5, refine_relative_attitude_sigma_deg=1.5)
    lost = survey.images[10].stamp_ns
    sm = Smoother(config)
    for im in survey.images:
        sm.add_image(im.stamp_ns, im.prior, survey.intrinsics,
                     [o for o in im.observations if o.stamp_ns != lost])
    sm.refine()
    predicted = unaligned_predictions(sm, DensifyConfig())
    assert list(predicted) == [lost]
    est = {e.stamp_ns: e.pose for e in sm.camera_estimates()}
    im, near = survey.images[10], survey.images[9]
    true_rel = im.truth.position_enu_m - near.truth.position_enu_m
    prior_err = np.linalg.norm(im.prior.pose.position_enu_m - est[near.stamp_ns].position_enu_m
                               - true_rel)
    pred_err = np.linalg.norm(predicted[lost].position_enu_m - est[near.stamp_ns].position_enu_m
                              - true_rel)
    # The attitude: the block removed the priors' slow bias; the prediction takes it off too.
    rot = {name: rotation_angle_deg(pose.enu_from_optical, im.truth.enu_from_optical)
           for name, pose in (('prior', im.prior.pose), ('predicted', predicted[lost]))}
    # The block's datum is the fixes' mean (the GNSS walk), so the prior already sits at the
    # block's offset here: the prediction must not move it off (the attitude it must fix).
    assert pred_err < prior_err + 0.01 and pred_err < 0.3, (prior_err, pred_err)
    assert rot['predicted'] < rot['prior'], rot


def _free_end_block(survey, per_strip: int, free: set[int], turn_deg: float) -> Smoother:
    """Synthetic tie points from known geometry, refined; the images ``free`` keep no tie with
    the other strip (as beyond the first pass's window), then are turned ``turn_deg`` about
    north against the block (their poses set so: the roll such a free end rode off)."""
    strip0 = {im.stamp_ns for im in survey.images[:per_strip]}
    seen0 = {o.track_id for im in survey.images for o in im.observations if o.stamp_ns in strip0}
    sm = Smoother(SmootherConfig(pixel_sigma_px=0.5, refine_relative_attitude_sigma_deg=1.5))
    for im in survey.images:
        sm.add_image(im.stamp_ns, im.prior, survey.intrinsics,
                     [o for o in im.observations
                      if not (o.stamp_ns in free and o.track_id in seen0)])
    sm.refine(gnss_increments=False)
    if turn_deg:
        turn = cv2.Rodrigues(np.array([0.0, np.radians(turn_deg), 0.0]))[0]
        sm.detach({e.stamp_ns: CameraPose(e.pose.position_enu_m, turn @ e.pose.enu_from_optical)
                   for e in sm.camera_estimates() if e.stamp_ns in free})
    return sm


def test_a_free_strip_end_stepped_in_attitude_is_predicted_from_its_tied_side():
    # Utility seed 2: the last strip's last 108 images, tied to no other strip, stood
    # 0.6-0.8 deg about north off before the pass (the rest of the strip -0.2), and the pass
    # matched all their pairs a module off. Here strip 1's last 13 images are such an end,
    # turned -1 deg; image 24 is the turn between the strips. The attitude priors' white noise
    # is the simulator's 0.3 deg (the step must stand out of the bias's own scatter).
    per = 25
    survey = make_survey(strips=2, per_strip=per, turn_images=0, outlier_fraction=0.0,
                         attitude_sigma_deg=0.3, seed=5)
    free = {im.stamp_ns for im in survey.images[2 * per - 13:]}
    turns = {survey.images[per - 1].stamp_ns: True}
    config = DensifyConfig()
    # Every image tied across (the strips overlap by 70 %): no free end.
    assert free_end_poses(_free_end_block(survey, per, set(), 0.0), config, turns) == []
    sm = _free_end_block(survey, per, free, -1.0)
    est = {e.stamp_ns: e.pose for e in sm.camera_estimates()}
    truth = {im.stamp_ns: im.truth for im in survey.images}
    ends = free_end_poses(sm, config, turns)
    assert [set(end) for end in ends] == [free]
    before, after = (np.array([rotation_angle_deg(p.enu_from_optical,
                                                  truth[s].enu_from_optical)
                               for s, p in poses.items()]) for poses in (
        {s: est[s] for s in ends[0]}, ends[0]))
    assert np.median(after) < 0.5 < 1.0 < np.median(before), (before.round(2), after.round(2))
    assert (after < before).mean() > 0.9, (before.round(2), after.round(2))
    for stamp, pose in ends[0].items():
        np.testing.assert_array_equal(pose.position_enu_m, est[stamp].position_enu_m)
    off = dataclasses.replace(config, free_end_step_min_deg=0.0)
    assert free_end_poses(sm, off, turns) == []


def test_a_free_end_pair_is_linked_only_where_both_predictions_agree(frames, survey):
    # The rule cannot tell which side of a step drifted; with free_end_agreement (off by
    # default) a free end's pairs are matched from its tied side's bias and from the block's
    # own pose, and linked only where both put the two images in the same place. Here (3 x 9
    # images, a 4-image window) the first strip's start and the last strip's end are free
    # ends; the rule is made to re-predict both, and
    # the first is turned 1.5 deg about north in the block (as utility seed 2's end rode off;
    # a module at this height): its pairs disagree and are dropped, the untouched end's agree.
    pipe, _ = _run(frames, False)
    sm = pipe.smoother
    turns = {s: st.strip_end_turn for s, st in pipe._stats.items()}
    config = DensifyConfig(free_end_window_images=3, free_end_step_min_deg=1e-3,
                           free_end_noise_factor=0.0, free_end_agreement=True)
    ends = free_end_poses(sm, config, turns)
    assert [{survey.truth.strips[s] for s in end} for end in ends] == [{0}, {2}]
    turn = cv2.Rodrigues(np.array([0.0, np.radians(1.5), 0.0]))[0]
    sm.detach({e.stamp_ns: CameraPose(e.pose.position_enu_m, turn @ e.pose.enu_from_optical)
               for e in sm.camera_estimates() if e.stamp_ns in ends[0]})
    fc = pipe.config.frontend
    stats = densify(sm, Frontend(pass_frontend_config(fc, config)), iter(frames), config,
                    turns=turns, overlap_min=fc.criteria.footprint_overlap_min,
                    ground_height_m=pipe._ground_height_m or 0.0)
    assert stats.free_end_runs == 2 and stats.errors == 0
    assert 0 < stats.rejected_free_end < stats.free_end_pairs, stats
    assert stats.linked_pairs > 0
    sm.refine(gnss_increments=False)
    metrics = tie_point_metrics(survey.truth, tie_rows(sm.tie_points()))
    assert metrics['pair_precision_across_strips'] >= 0.995, metrics


def test_two_matches_of_a_pair_agree_when_they_put_its_images_in_the_same_place():
    def matched(difference_m):
        empty = np.zeros((0, 2))
        return _Matched(1, 2, empty, empty, [], np.zeros(0), np.zeros(0),
                        None if difference_m is None else np.array(difference_m), 0.0)

    tolerance = DensifyConfig().consensus_tolerance_m
    right, near = matched([0.1, 0.0, 0.0]), matched([0.3, 0.1, 0.0])
    assert _same_place(right, near, tolerance) and _same_place(near, right, tolerance)
    assert not _same_place(right, matched([1.12, 0.0, 0.0]), tolerance)  # a module apart
    assert not _same_place(right, None, tolerance)  # the other prediction matched nothing
    assert not _same_place(right, matched(None), tolerance)  # too few ties to place it


def _pair(a: int, b: int, diff) -> _Matched:
    empty = np.zeros((0, 2))
    return _Matched(a, b, empty, empty, [], empty[:, 0], empty[:, 0],
                    None if diff is None else np.array(diff), 0.0)


def test_a_predicted_turn_image_needs_two_pairs_that_put_it_in_one_place():
    # Turn image 5 (unaligned, predicted) between strip images 4 and 6; turn image 9 with one
    # pair only; turn image 12 pulled two ways (the strips around it disagree by a module).
    config = DensifyConfig()
    matched = [
        _pair(4, 5, [0.05, -0.17, 0.0]), _pair(5, 6, [-0.06, 0.19, 0.0]),  # agree (oriented)
        _pair(8, 9, [0.33, 0.17, 0.0]),
        _pair(11, 12, [0.4, 0.0, 0.0]), _pair(12, 13, [0.5, 0.0, 0.0]),  # 0.4 vs -0.5
        _pair(20, 21, [0.9, 0.0, 0.0]),  # not a turn image: not judged here
    ]
    assert _unconfirmed_turns(matched, {5, 9, 12}, config) == {9, 12}
    # A pair between two predicted turn images confirms neither; an unknown difference
    # (too few ties on tracks) is no evidence.
    assert _unconfirmed_turns([_pair(4, 5, [0.0, 0.0, 0.0]), _pair(5, 7, [0.0, 0.0, 0.0]),
                               _pair(5, 6, None)], {5, 7}, config) == {5, 7}


def test_a_stretch_of_pairs_a_module_off_stands_out_against_the_wider_strip():
    # Two strips flown in opposite directions, a pair per image (a, 199 - a); the block's
    # difference wanders slowly (0.1 m over the strip) and a stretch of 8 pairs is a module
    # (1.02 m) off: they agree with each other within 5 images, not with the 30 around.
    from pv_thermal_matcher.core.densify import _agree_with_neighbours
    stretch = range(40, 48)
    matched = [_pair(a, 199 - a, [0.1 * a / 80 + (1.02 if a in stretch else 0.0), 0.0, 0.0])
               for a in range(80)]
    order = {i: i for i in range(200)}
    near_only = _agree_with_neighbours(matched, order, DensifyConfig(consensus_wide_images=0))
    assert all(near_only[a] for a in range(42, 46))  # the stretch's middle agrees with itself
    agree = _agree_with_neighbours(matched, order, DensifyConfig())
    assert [a for a in range(80) if not agree[a]] == list(stretch)


def test_a_pair_is_predicted_from_the_block_difference_of_the_pairs_matched_around_it():
    # Two strips tied at one end (pair 0) and flown in opposite directions, a pair per image
    # (a, 199 - a), matched in flight order of the later image; the block's east difference
    # between them grows from 0 at the tied end to 0.5 m at the far end (the GNSS's wander
    # between the strips). The next pair is predicted from the median of those around it.
    from pv_thermal_matcher.core.densify import _Tracked
    order = {i: i for i in range(200)}
    def diff(a):
        return [0.5 * a / 80, -0.1, 0.3]  # east grows; up is not used (across the ray)
    on = DensifyConfig(track_images=30)  # off by default
    tracked = _Tracked(order, on)
    assert tracked.shift_m(0, 199) is None  # nothing matched yet
    for a in range(80):
        tracked.add(_pair(a, 199 - a, diff(a)))
    tracked.add(_pair(10, 189, None))  # no difference measured: no evidence
    shift = tracked.shift_m(80, 119)
    assert shift is not None and shift.shape == (2,)
    # The 30 pairs up to it have the median of a in 50..79 (64.5): east 0.403 m.
    np.testing.assert_allclose(shift, [0.5 * 64.5 / 80, -0.1], atol=1e-9)
    assert tracked.used == 1
    # Pairs far away in flight order (the same strips' other end) are not used.
    assert tracked.shift_m(150, 170) is None
    # Too few around, a median beyond track_max_m, or off: no tracked prediction.
    few = _Tracked(order, replace(on, track_min_pairs=40))
    far = _Tracked(order, replace(on, track_max_m=0.3))
    off = _Tracked(order, DensifyConfig())
    for t in (few, far, off):
        for a in range(80):
            t.add(_pair(a, 199 - a, diff(a)))
        assert t.shift_m(80, 119) is None and t.used == 0


@pytest.mark.parametrize(('field', 'value'), [('detach_window_images', 0),
                                              ('detach_deviation_min_m', 0.0),
                                              ('detach_step_min_m', -1.0),
                                              ('detach_deviation_factor', -1.0),
                                              ('free_end_window_images', 0),
                                              ('free_end_step_min_deg', -0.1),
                                              ('free_end_noise_factor', -1.0),
                                              ('free_end_agreement', 'yes'),
                                              ('detach_runs', 'yes'), ('match_unaligned', 1),
                                              ('detach_after_pass_rounds', -1),
                                              ('detach_rounds_without_pass', 101),
                                              ('split_pair_min_m', 0.0),
                                              ('split_pair_factor', -1.0),
                                              ('split_pairs', 'no'),
                                              ('consensus_wide_images', -1),
                                              ('consensus_wide_tolerance_m', 0.0),
                                              ('track_images', -1), ('track_min_pairs', 0),
                                              ('track_max_m', 0.0), ('pass_rounds', 0)])
def test_detach_settings_out_of_range_name_the_field(field, value):
    with pytest.raises(ConfigError, match=field):
        DensifyConfig(**{field: value})


def test_faint_background_images_are_tied_on_made_up_points():
    # A strip leaving the station over vegetation (every block but the station's): faint
    # ground, 26-134 SIFT points passing the threshold, 22-55 segments on the trees. The pass
    # predicts a pair from the refined poses (here the truth) and describes the unaligned
    # images and their partners with made-up points (unaligned_points_per_megapixel).
    veg = simulate(SurveyConfig(seed=0, scene=scene_preset('dense', block_weights=(0, 0, 1, 0)),
                                flight=FlightConfig(strips=2, images_per_strip=26,
                                                    turn_images=1)))
    frames = [f.as_frame() for f in itertools.islice(veg.frames(), 20, 31)]
    config = DensifyConfig()
    frontend = Frontend(pass_frontend_config(FrontendConfig(), config))
    totals = {}
    for upm in (0.0, config.unaligned_points_per_megapixel):
        described = [frontend.describe(f, points_per_megapixel=upm) for f in frames]
        right = wrong = 0
        for (fa, da), (fb, db) in itertools.pairwise(zip(frames, described, strict=True)):
            ties, _ = frontend.match_stored(
                da, db, veg.truth.poses[fa.stamp_ns], veg.truth.poses[fb.stamp_ns],
                ground_height_m=0.0, surface_m=0.0)
            n = len(ties.keys_a)
            if n:
                ok, _ = pair_correctness(veg.truth, np.full(n, fa.stamp_ns), ties.uv_a,
                                         np.full(n, fb.stamp_ns), ties.uv_b)
                right, wrong = right + int(ok.sum()), wrong + int((~ok).sum())
        totals[upm] = right, wrong
        if upm > 0:  # every image has the floor's points at least
            floor = round(upm * frames[0].image.shape[0] * frames[0].image.shape[1] * 1e-6)
            assert min(len(d.points) for d in described) >= floor
    (right0, wrong0), (right1, wrong1) = totals.values()
    assert right1 >= 1.5 * right0, totals
    # ... and no worse ones: fewer wrong ties, a higher share right.
    assert wrong1 <= wrong0, totals
    assert right1 / (right1 + wrong1) >= max(0.9, right0 / (right0 + wrong0)), totals


@pytest.mark.parametrize('when_gated', [True, False])
def test_a_gated_pass_still_tries_the_unaligned_images(frames, survey, when_gated):
    # Image 13 is blank in the first reading (no tie: unaligned) and whole in the second; the
    # block is judged against a limit it cannot meet, so only that image's pairs are tried.
    k = 13
    first = [dataclasses.replace(f, image=np.zeros_like(f.image)) if i == k else f
             for i, f in enumerate(frames)]
    pipe = _pipeline(4, block_gnss_deviation_max_m=1e-6, unaligned_when_gated=when_gated)
    for f in first:
        pipe.process(f)
    final = pipe.finish(revisit=lambda: iter(frames))
    stats = pipe.densify_stats
    assert 'strays' in stats.skipped and stats.unaligned_predicted == 1
    cam = {c.stamp_ns: c for c in final.cameras}[frames[k].stamp_ns]
    if not when_gated:
        assert stats.linked_pairs == 0 and not cam.aligned
        return
    assert 'unaligned' in stats.skipped
    assert 1 <= stats.linked_pairs <= DensifyConfig().pairs_per_image_max and cam.aligned
    # On the block (its error from the truth that of the other images), not a module off.
    err = {c.stamp_ns: c.pose.position_enu_m - survey.truth.poses[c.stamp_ns].position_enu_m
           for c in final.cameras if c.aligned}
    block = np.median([e for s, e in err.items() if s != cam.stamp_ns], axis=0)
    assert np.linalg.norm(err[cam.stamp_ns] - block) < 0.3, err[cam.stamp_ns] - block
    metrics = tie_point_metrics(survey.truth, tie_rows(final.tie_points))
    assert metrics['pair_precision'] >= 0.995


def test_an_image_left_unaligned_is_matched_again_from_the_block_alone(frames, survey):
    # After the cut for good (DensifyConfig.rematch_after_cut): image 13 cut loose as a
    # single image keeps no tie point; only its pairs are matched again, nothing is cut.
    pipe, _ = _run(frames, True)
    sm, stamp = pipe.smoother, frames[13].stamp_ns
    sm.detach({stamp: sm.prior(stamp).pose})
    assert not {c.stamp_ns: c for c in sm.camera_estimates()}[stamp].aligned
    frontend = Frontend(pass_frontend_config(FrontendConfig(), DensifyConfig()))
    stats = densify(sm, frontend, iter(frames), DensifyConfig(), turns={}, overlap_min=0.5,
                    ground_height_m=pipe.ground_height_m or 0.0, unaligned_only=True)
    assert (stats.detached_runs, stats.unaligned_predicted, stats.split_pairs) == (0, 1, 0)
    assert 1 <= stats.linked_pairs <= stats.candidate_pairs <= DensifyConfig().pairs_per_image_max
    assert stats.images_described <= stats.candidate_pairs + 1  # its pairs' images only
    sm.refine()
    cams = {c.stamp_ns: c for c in sm.camera_estimates()}
    assert cams[stamp].aligned
    err = {s: c.pose.position_enu_m - survey.truth.poses[s].position_enu_m
           for s, c in cams.items() if c.aligned}
    block = np.median([e for s, e in err.items() if s != stamp], axis=0)
    assert np.linalg.norm(err[stamp] - block) < 0.3, err[stamp] - block
    # With nothing unaligned there is nothing to match (and no image is read).
    again = densify(sm, frontend, iter(()), DensifyConfig(), turns={}, overlap_min=0.5,
                    ground_height_m=0.0, unaligned_only=True)
    assert (again.candidate_pairs, again.images_described) == (0, 0)

"""Incremental aerial triangulation on synthetic tie points from known geometry (seeded)."""

import dataclasses
import math
import sys
from pathlib import Path

import gtsam
import numpy as np
import pytest

from pv_thermal_matcher.core.config import SmootherConfig
from pv_thermal_matcher.core.errors import ConfigError, InputError
from pv_thermal_matcher.core.smoother import Smoother, post_adjustment_inliers
from pv_thermal_matcher.core.types import TieKind

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / 'bench'))
from synthetic_ties import (  # noqa: E402
    SyntheticObservation,
    fit_similarity,
    make_survey,
    similarity_errors,
)

# The synthetic priors' attitude noise is white, 1 deg per image: their consecutive images'
# relative rotation is good to ~1.4 deg, not to the 0.5 deg of a gimbal IMU's.
CONFIG = SmootherConfig(pixel_sigma_px=0.5, refine_relative_attitude_sigma_deg=1.5)


def _run(survey, smoother, skip=()):
    updates = []
    for im in survey.images:
        obs = [o for o in im.observations if o.stamp_ns not in skip]
        updates.append(smoother.add_image(im.stamp_ns, im.prior, survey.intrinsics, obs))
    return updates


def _errors(survey, smoother):
    est = smoother.camera_estimates()
    return similarity_errors(np.array([e.pose.position_enu_m for e in est]),
                             np.array([im.truth.position_enu_m for im in survey.images]),
                             [e.pose.enu_from_optical for e in est],
                             [im.truth.enu_from_optical for im in survey.images])


@pytest.fixture(scope='module')
def survey():
    return make_survey(strips=2, per_strip=9, points_per_m2=1.5, outlier_fraction=0.15, seed=4)


@pytest.fixture(scope='module')
def run(survey):
    """The survey through the smoother image by image, then the global refinement."""
    sm = Smoother(CONFIG)
    updates = _run(survey, sm)
    return sm, updates, sm.refine()


@pytest.fixture(scope='module')
def solved(run):
    return run[0]


def test_smoother_aligns_every_image_and_recovers_block_geometry_with_outliers(run, survey):
    sm, updates, up = run
    assert all(u.aligned for u in updates[1:])
    assert max(u.time_ms for u in updates) < 1000.0
    assert up.rejected_post_adjustment > 0
    rmse, rot = _errors(survey, sm)
    prior_rmse, _ = similarity_errors(
        np.array([im.prior.pose.position_enu_m for im in survey.images]),
        np.array([im.truth.position_enu_m for im in survey.images]),
        [im.prior.pose.enu_from_optical for im in survey.images],
        [im.truth.enu_from_optical for im in survey.images])
    assert all(c.aligned for c in sm.camera_estimates())
    assert np.all(rmse < 0.1), rmse
    assert np.all(rmse < prior_rmse + 0.02), (rmse, prior_rmse)
    assert np.median(rot) < 0.2, np.median(rot)
    total, used = sm.observation_counts()
    # Most wrong observations go, most right ones stay.
    assert used < total - 0.7 * survey.outlier_observations
    assert used > total - 1.5 * survey.outlier_observations


def test_tie_points_are_triangulated_on_the_ground_truth(solved, survey):
    tps = [t for t in solved.tie_points()
           if t.position_enu_m is not None and len(t.observations) >= 3]
    assert len(tps) > 500
    # The block's datum comes from the biased GNSS: compare after the cameras' similarity.
    cams = solved.camera_estimates()
    apply, _ = fit_similarity(np.array([c.pose.position_enu_m for c in cams]),
                              np.array([im.truth.position_enu_m for im in survey.images]))
    d = apply(np.array([t.position_enu_m for t in tps])) \
        - survey.landmarks_enu_m[[t.track_id for t in tps]]
    assert np.median(np.linalg.norm(d, axis=1)) < 0.1
    assert np.nanmedian([t.reprojection_rms_px for t in tps]) < 1.0


def test_image_without_tie_points_keeps_its_prior_and_is_not_aligned(survey):
    lonely = survey.images[5].stamp_ns
    sm = Smoother(CONFIG)
    updates = _run(survey, sm, skip={lonely})
    assert not updates[5].aligned
    sm.refine()
    est = {e.stamp_ns: e for e in sm.camera_estimates()}
    assert not est[lonely].aligned
    np.testing.assert_allclose(est[lonely].pose.position_enu_m,
                               survey.images[5].prior.pose.position_enu_m, atol=1e-9)
    assert sum(e.aligned for e in est.values()) == len(survey.images) - 1


def test_degenerate_observations_are_dropped_and_counted_never_raised(survey):
    sm = Smoother(CONFIG)
    for im in survey.images[:6]:
        sm.add_image(im.stamp_ns, im.prior, survey.intrinsics, im.observations)
    im = survey.images[0]
    bad = [SyntheticObservation(10**9, TieKind.POINT, 12345, 10.0, 10.0),  # unknown image
           SyntheticObservation(10**9 + 1, TieKind.POINT, im.stamp_ns, float('nan'), 3.0),
           # a two-view track with zero parallax (the same camera twice is a duplicate)
           SyntheticObservation(10**9 + 2, TieKind.POINT, im.stamp_ns, 100.0, 100.0),
           SyntheticObservation(10**9 + 2, TieKind.POINT, im.stamp_ns, 100.0, 100.0)]
    stamp = im.stamp_ns + 10**12
    up = sm.add_image(stamp, im.prior, survey.intrinsics, bad)
    assert up.dropped_observations == 3
    assert not up.aligned
    sm.refine()
    assert sm.image_count == 7


def test_repeated_image_stamp_is_an_input_error(survey):
    sm = Smoother(CONFIG)
    im = survey.images[0]
    sm.add_image(im.stamp_ns, im.prior, survey.intrinsics, ())
    with pytest.raises(InputError, match='already added'):
        sm.add_image(im.stamp_ns, im.prior, survey.intrinsics, ())


def test_post_adjustment_criterion_rejects_gross_errors_iteratively():
    rng = np.random.default_rng(0)
    res = np.abs(rng.normal(0.0, 0.5, 1000))
    res[:50] = rng.uniform(20.0, 60.0, 50)
    keep = post_adjustment_inliers(res, factor=3.0, min_px=1.5, max_rounds=10)
    assert not keep[:50].any()
    assert keep[50:].mean() > 0.99
    # A single pass would keep the smaller gross errors: the first RMSE is inflated by them.
    once = post_adjustment_inliers(res, factor=3.0, min_px=1.5, max_rounds=1)
    assert once[:50].any()


def test_a_further_refinement_round_keeps_the_rejected_out_and_rejudge_brings_them_back(survey):
    # last_refinement_rounds: a round after the first solves on what the one before kept
    # (rejudge=False) and may reject more at its smaller RMSE, never take one back; a plain
    # refine() gives every observation its chance again against the solution.
    sm = Smoother(CONFIG)
    _run(survey, sm)
    first = sm.refine()
    total, used = sm.observation_counts()
    assert sum(first.rejected_by_stamp.values()) > 0 and used < total
    again = sm.refine(rejudge=False)
    total2, used2 = sm.observation_counts()
    assert total2 == total
    assert used2 == used - sum(again.rejected_by_stamp.values()) <= used
    sm.refine()
    # judged again against the solution, some of the first round's rejections are back
    assert sm.observation_counts()[1] > used2


def test_smoother_config_names_the_bad_field():
    with pytest.raises(ConfigError, match='window_images'):
        SmootherConfig(window_images=0)
    with pytest.raises(ConfigError, match='pixel_sigma_px'):
        SmootherConfig(pixel_sigma_px=-1.0)
    with pytest.raises(ConfigError, match='refine_gnss_model'):
        SmootherConfig(refine_gnss_model='kalman')
    with pytest.raises(ConfigError, match='refine_gnss_walk_m_per_sqrt_s'):
        SmootherConfig(refine_gnss_walk_m_per_sqrt_s=0.0)
    with pytest.raises(ConfigError, match='refine_attitude_model'):
        SmootherConfig(refine_attitude_model='kalman')
    with pytest.raises(ConfigError, match='refine_attitude_bias_tau_s'):
        SmootherConfig(refine_attitude_bias_tau_s=0.0)
    with pytest.raises(ConfigError, match='last_refinement_rounds'):
        SmootherConfig(last_refinement_rounds=0)
    with pytest.raises(ConfigError, match='last_refinement_rounds'):
        SmootherConfig(last_refinement_rounds=1.5)


def test_the_global_lm_stops_at_its_relative_tolerance(run, survey):
    """``global_relative_error_tol``: the block's soft modes lower the cost by little per LM
    iteration, so the stopping rule decides how near the optimum the refinement ends: at 1e-8
    within a millimetre of LM run to 1e-12, at the default (1e-4) measurably off (0.4 mm here
    with the GNSS walk and the attitude bias states, which hold the soft modes; 3.6 mm with
    the walk and per-image attitude priors, 1.7 mm with the increments across the turn, 4 mm
    without; with the walk 1e-6 stops as far off as 1e-4, with the increments 0.2 mm off; the
    default stays until the pipeline's cuts are judged on converged blocks, see config)."""
    def refined(tol):
        sm = Smoother(dataclasses.replace(CONFIG, global_relative_error_tol=tol,
                                          global_max_iterations=500))
        _run(survey, sm)
        sm.refine()
        return np.array([e.pose.position_enu_m for e in sm.camera_estimates()])

    converged, tight = refined(1e-12), refined(1e-8)
    default = np.array([e.pose.position_enu_m for e in run[0].camera_estimates()])
    assert np.abs(tight - converged).max() < 1e-3, np.abs(tight - converged).max()
    assert np.abs(default - converged).max() > 2e-4, np.abs(default - converged).max()


def test_global_refinement_matches_batch_lm_on_the_same_tie_points(run, survey):
    # Last in the module: batch_adjust() restarts the shared smoother from the priors.
    sm = run[0]
    refined, _ = _errors(survey, sm)
    sm.batch_adjust()
    batch, _ = _errors(survey, sm)
    assert np.all(np.abs(refined - batch) < 0.02), (refined, batch)


def test_a_solution_bent_by_metres_is_refined_from_the_priors(survey):
    """A window-by-window solution that strayed metres from the GNSS track is a worse start than
    the priors: refine() starts from them and still recovers the block geometry."""
    sm = Smoother(CONFIG)
    _run(survey, sm)
    # Bend the incremental solution: a 12 m bow along the survey, as long strips drift.
    n = len(sm._cams)
    for i, cam in enumerate(sm._cams):
        bow = 12.0 * math.sin(math.pi * i / max(1, n - 1))
        t = cam.pose.translation() + np.array([bow, 0.0, 0.5 * bow])
        cam.pose = gtsam.Pose3(cam.pose.rotation(), t)
    assert sm.gnss_deviation_rms_m() > CONFIG.refine_from_priors_above_m
    up = sm.refine()
    assert up.restarted
    pos, _ = _errors(survey, sm)
    assert np.all(pos < 0.15), pos


def test_a_solution_rolled_off_its_attitude_priors_is_refined_from_the_priors(survey):
    """Over flat ground a common roll of every camera with a sideways shift of the points is
    a soft mode: on a 1000-image survey LM refined from a solution rolled 8 deg stayed rolled.
    This small survey's points are not flat enough to hold it there, so the first global solve
    is made a no-op (the LM that stays put); refine() must see the attitudes far from their
    priors, restart from the priors and recover the attitudes."""
    sm = Smoother(CONFIG)
    _run(survey, sm)
    roll = gtsam.Rot3.Rx(math.radians(8.0))  # about east: across this survey's strips
    for cam in sm._cams:
        cam.pose = gtsam.Pose3(roll.compose(cam.pose.rotation()), cam.pose.translation())
    assert sm.attitude_deviation_deg() > CONFIG.refine_restart_attitude_deg
    assert sm.gnss_deviation_rms_m() < CONFIG.refine_restart_gnss_rms_m  # positions untouched
    solve = sm._global
    calls = []

    def stays_put_once(up, wide, gnss_increments, tiles):
        calls.append(wide)
        if len(calls) > 1:
            solve(up, wide=wide, gnss_increments=gnss_increments, tiles=tiles)

    sm._global = stays_put_once
    up = sm.refine()
    assert calls == [False, True]  # the refinement, then the batch from the priors
    assert up.restarted
    _, rot = _errors(survey, sm)
    assert np.median(rot) < 0.5, rot


def test_distorted_pixels_are_adjusted_undistorted_and_exported_as_observed(survey):
    """A lens with distortion: the tracks hold the undistorted pixels for the adjustment and
    the pixels as observed for the exports."""
    import dataclasses

    import cv2

    lens = dataclasses.replace(survey.intrinsics, distortion=(-0.08, 0.02, 0.0005, -0.0003))
    k = lens.matrix
    observed = {}
    sm = Smoother(CONFIG)
    for im in survey.images:
        uv = np.array([[o.u_px, o.v_px] for o in im.observations],
                      dtype=np.float64).reshape(-1, 2)
        rays = np.linalg.solve(k, np.vstack([uv.T, np.ones(len(uv))])).T
        raw, _ = cv2.projectPoints(rays.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), k,
                                   np.array(lens.distortion)) if len(uv) else (np.zeros((0, 2)), 0)
        obs = [SyntheticObservation(o.track_id, o.kind, o.stamp_ns, float(r[0]), float(r[1]))
               for o, r in zip(im.observations, raw.reshape(-1, 2))]
        observed.update({(o.track_id, o.stamp_ns): (o.u_px, o.v_px) for o in obs})
        sm.add_image(im.stamp_ns, im.prior, lens, obs)
    sm.refine()
    tps = [t for t in sm.tie_points() if t.position_enu_m is not None]
    shifted = [math.dist(observed[(t.track_id, o.stamp_ns)], (o.u_px, o.v_px))
               for t in tps for o in t.observations]
    assert max(shifted) == 0.0  # exported as observed, bit for bit
    assert np.nanmedian([t.reprojection_rms_px for t in tps]) < 1.0  # adjusted undistorted
    assert sum(e.aligned for e in sm.camera_estimates()) == len(survey.images)


def test_line_endpoints_are_weighed_along_and_across_their_segment():
    """A line endpoint's error lies along its segment (where LSD ends it), barely across: with
    each observation's segment direction the last refinement weighs the two apart, and the
    cameras come out closer to the truth than from the same pixels weighed alike (no
    direction, or ``line_directions: none``, which is the same solve)."""
    sv = make_survey(strips=2, per_strip=9, points_per_m2=1.5, outlier_fraction=0.05,
                     line_noise_px=(1.5, 0.1), seed=6)
    config = dataclasses.replace(CONFIG, line_along_sigma_px=1.5, line_across_sigma_px=0.15)
    errors, poses = {}, {}
    for label, strip, where in (('direction', False, 'last'), ('everywhere', False, 'all'),
                                ('alike', True, 'last'), ('none', False, 'none')):
        images = [dataclasses.replace(im, observations=tuple(
            dataclasses.replace(o, line_angle_rad=math.nan) for o in im.observations))
            for im in sv.images] if strip else sv.images
        sm = Smoother(dataclasses.replace(config, line_directions=where))
        _run(dataclasses.replace(sv, images=tuple(images)), sm)
        sm.refine()
        rmse, rot = _errors(sv, sm)
        errors[label] = (float(np.linalg.norm(rmse)), float(np.median(rot)))
        poses[label] = np.array([e.pose.position_enu_m for e in sm.camera_estimates()])
    for label in ('direction', 'everywhere'):
        assert errors[label][0] < 0.8 * errors['alike'][0], errors
        assert errors[label][1] < 0.8 * errors['alike'][1], errors
    assert np.abs(poses['none'] - poses['alike']).max() < 1e-9
    with pytest.raises(ConfigError, match='line_directions'):
        SmootherConfig(line_directions='some')


def test_a_line_endpoints_noise_whitens_along_and_across_its_segment():
    """The noise model of a line endpoint at 30 deg: an error along the segment counts by the
    along sigma, across it by the across one; a point's (and a direction unknown) by the
    points' sigma."""
    from pv_thermal_matcher.core.smoother import _PixelNoise

    noise = _PixelNoise(SmootherConfig(pixel_sigma_px=0.8, line_along_sigma_px=2.0,
                                       line_across_sigma_px=0.25), 2.0)
    a = math.radians(30.0)
    along, across = np.array([math.cos(a), math.sin(a)]), np.array([-math.sin(a), math.cos(a)])
    line = noise.of(TieKind.LINE_START, a).noise()
    assert np.linalg.norm(line.whiten(along)) == pytest.approx(1 / 2.0, rel=1e-3)
    assert np.linalg.norm(line.whiten(across)) == pytest.approx(1 / 0.25, rel=1e-3)
    assert noise.of(TieKind.LINE_END, a + math.pi) is noise.of(TieKind.LINE_START, a)
    for kind, angle in ((TieKind.POINT, a), (TieKind.LINE_END, math.nan)):
        point = noise.of(kind, angle).noise()
        assert np.linalg.norm(point.whiten(along)) == pytest.approx(1 / 0.8)


def test_release_freed_memory_hands_fragmented_heap_back():
    """What finish() does after the global LM: freed heap stays mapped until trimmed."""
    import resource

    from pv_thermal_matcher.core.smoother import release_freed_memory

    def rss_mb() -> float:
        with open('/proc/self/statm') as f:
            return int(f.read().split()[1]) * resource.getpagesize() / 1e6

    chunks = [np.ones(8000) for _ in range(2000)]  # 64 kB each: heap, not mmap
    keep = chunks[::20]  # pins the heap: freeing the rest cannot shrink it from the top
    del chunks
    before = rss_mb()
    assert release_freed_memory()
    assert rss_mb() < before - 60.0  # ~120 MB were freed
    assert len(keep) == 100


def _split_survey(survey, second):
    """The survey's observations with every track cut in two where the flight passes from the
    images before ``second`` to the rest: two strips that were never matched."""
    stamps = {im.stamp_ns for im in survey.images[second:]}
    return [[dataclasses.replace(o, track_id=o.track_id + 10 ** 6) if o.stamp_ns in stamps
             else o for o in im.observations] for im in survey.images]


def test_link_pair_merges_extends_and_refuses_contradicting_ties():
    survey = make_survey(strips=2, per_strip=9, turn_images=0, outlier_fraction=0.0, seed=1)
    half = len(survey.images) // 2
    obs = _split_survey(survey, half)
    # Two strips tied by nothing: their relative roll is unobservable, and the relative
    # attitude term would pin it to the one noisy link between the strips' end images (the
    # strips then sit 1.2 m apart at this pair instead of the GNSS's decimetres).
    sm = Smoother(dataclasses.replace(CONFIG, refine_relative_attitude_sigma_deg=0.0))
    for im, o in zip(survey.images, obs):
        sm.add_image(im.stamp_ns, im.prior, survey.intrinsics, o)
    sm.refine()
    by_image = [{o.track_id % 10 ** 6: o for o in group if o.stamp_ns == im.stamp_ns}
                for im, group in zip(survey.images, obs)]
    # The image of the second strip that sees most of the first strip's last image's points.
    a = half - 1
    b = max(range(half, len(survey.images)),
            key=lambda j: len(by_image[a].keys() & by_image[j].keys()))
    common = sorted(by_image[a].keys() & by_image[b].keys())
    assert len(common) >= 20
    sa, sb = survey.images[a].stamp_ns, survey.images[b].stamp_ns
    assert sm.shared_tracks(sa, sb) == 0

    def uv(i, ids):
        return np.array([[by_image[i][j].u_px, by_image[i][j].v_px] for j in ids])

    kinds = [by_image[a][j].kind for j in common]
    checks = {'conflict_fraction_max': 0.2, 'pair_shift_max_m': 1.5, 'tie_deviation_max_m': 0.4}
    tracks_before = sm.track_count
    # Matched three modules off (84 px ~ 3 m at 40 m): the block puts the new pixels' rays
    # metres from the tracks' points; the pair is refused whole.
    off = sm.link_pair(sa, sb, uv(a, common), uv(b, common) + [84.0, 0.0], kinds, **checks)
    assert off.rejected and 2.0 < off.shift_m < 4.0
    assert sm.shared_tracks(sa, sb) == 0 and sm.track_count == tracks_before
    counts = sm.link_pair(sa, sb, uv(a, common), uv(b, common), kinds, **checks)
    # The two strips, joined by nothing, float apart by their GNSS errors (decimetres): that
    # is the pair's median, and every tie agrees with it.
    assert not counts.rejected and counts.conflicts == 0 and counts.shift_m < 1.0
    # Every tie had a track in each image: one merge each, the survivor is in both strips.
    assert counts.merged + counts.inconsistent == len(common) and counts.inconsistent <= 2
    assert counts.new == counts.extended == 0
    assert sm.shared_tracks(sa, sb) == counts.merged
    assert sm.track_count == tracks_before - counts.merged
    # The same features paired one off (a repetition shift): every tie pairs two merged tracks
    # that share images, a contradiction; the pair is refused whole.
    shifted = common[1:] + common[:1]
    again = sm.link_pair(sa, sb, uv(a, common), uv(b, shifted), kinds, **checks)
    assert again.rejected and again.conflicts >= len(common) - 2
    assert sm.shared_tracks(sa, sb) == counts.merged
    # The merged block refines: the tracks that span both strips are triangulated again.
    sm.refine()
    merged = [tp for tp in sm.tie_points() if {o.stamp_ns for o in tp.observations} >= {sa, sb}]
    assert len(merged) >= len(common) // 2 and all(tp.position_enu_m is not None
                                                    for tp in merged)


def test_refinement_ties_consecutive_rotations_by_their_priors_difference(solved):
    """``refine_relative_attitude_sigma_deg``: the global solve holds each pair of consecutive
    images (at most ``relative_attitude_max_gap_s`` apart) to the relative rotation of their
    attitude priors: one between factor per such pair, no error at the priors, an error that
    grows with a tilt of one image against the other and is blind to a common rotation."""
    sm = solved
    free = list(range(len(sm._cams)))
    gap_ns = sm.config.relative_attitude_max_gap_s * 1e9
    expected = sum(sm._cams[i + 1].stamp_ns - sm._cams[i].stamp_ns <= gap_ns
                   for i in range(len(free) - 1))
    assert expected >= len(free) - 3
    graph = gtsam.NonlinearFactorGraph()
    sm._add_relative_attitudes(graph, free, set(free), 0.5)
    assert graph.size() == expected
    priors = gtsam.Values()
    for i, cam in enumerate(sm._cams):
        prior = cam.prior.pose
        priors.insert(gtsam.symbol('x', i), gtsam.Pose3(gtsam.Rot3(prior.enu_from_optical),
                                                        prior.position_enu_m))
    assert graph.error(priors) < 0.01  # the translation is held by a 1 km sigma only
    common, tilted = gtsam.Values(), gtsam.Values()
    turn = gtsam.Rot3.Rz(math.radians(3.0))
    for i in range(len(sm._cams)):
        p = priors.atPose3(gtsam.symbol('x', i))
        common.insert(gtsam.symbol('x', i),
                      gtsam.Pose3(turn.compose(p.rotation()), p.translation()))
        tilt = gtsam.Rot3.Rx(math.radians(2.0)) if i == 4 else gtsam.Rot3()
        tilted.insert(gtsam.symbol('x', i), gtsam.Pose3(p.rotation().compose(tilt),
                                                        p.translation() + 3.0))
    assert graph.error(common) < 0.01
    assert graph.error(tilted) > 1.0


def test_the_refinements_gnss_increments_cross_the_turns_unless_limited(solved):
    """``refine_gnss_increment_max_turn_deg``: by default (180) every pair of consecutive images
    within ``gnss_increment_max_gap_s`` gets a GNSS-difference factor, the strip-end turns too;
    a limit drops exactly the pairs whose attitude priors differ by more."""
    from pv_thermal_matcher.core.geometry import rotation_angle_deg
    from pv_thermal_matcher.core.smoother import _Priors

    sm = solved
    assert sm.config.refine_gnss_increment_max_turn_deg == 180.0
    free = list(range(len(sm._cams)))
    gap_ns = sm.config.gnss_increment_max_gap_s * 1e9
    consecutive = [i for i in range(len(free) - 1)
                   if sm._cams[i + 1].stamp_ns - sm._cams[i].stamp_ns <= gap_ns]
    turning = [i for i in consecutive if rotation_angle_deg(
        sm._cams[i].prior.pose.enu_from_optical,
        sm._cams[i + 1].prior.pose.enu_from_optical) > 10.0]
    assert turning  # the survey has a strip-end turn

    def factors(max_turn_deg):
        graph = gtsam.NonlinearFactorGraph()
        sm._add_gnss_increments(graph, free, set(free), _Priors(
            increments=True, increment_sigma_m=(0.2, 0.3), increment_max_turn_deg=max_turn_deg,
            attitude_scale=20.0))
        return graph.size()

    assert factors(sm.config.refine_gnss_increment_max_turn_deg) == len(consecutive)
    assert factors(10.0) == len(consecutive) - len(turning)


def test_the_refinements_gnss_walk_holds_the_shape_as_far_as_the_error_is_correlated(solved):
    """``refine_gnss_model`` 'walk': one bias state per image (the fix minus the bias, its
    rotation pinned, compared with the position), a random-walk step between consecutive
    biases, and their mean held to zero at the fix's sigma (a share on each: the datum is the
    fixes' mean). A common shift with the biases following it costs only that datum; a strip
    moved against the fixes, or a bias jump
    between two images, costs the white sigma or the step; a tile's runs start at their fixed
    neighbours' biases."""
    sm = solved
    assert sm.config.refine_gnss_model == 'walk'
    assert all(cam.gnss_bias is not None for cam in sm._cams)  # written back by refine()
    biases = np.array([cam.gnss_bias for cam in sm._cams])
    assert np.abs(biases.mean(axis=0)).max() < 0.005 < 0.01 < np.abs(biases).max()
    n = len(sm._cams)
    free = list(range(n))
    walk = (0.15, 0.25, 0.05, 0.08)

    def build(free, values):
        return _factors(sm._add_gnss_walk, free, values, walk)

    def state(shift_m, bias_m):
        v = gtsam.Values()
        for i, cam in enumerate(sm._cams):
            prior = cam.prior.pose
            v.insert(gtsam.symbol('x', i), gtsam.Pose3(gtsam.Rot3(prior.enu_from_optical),
                                                       prior.position_enu_m + shift_m(i)))
            v.insert(gtsam.symbol('g', i), gtsam.Pose3(gtsam.Rot3(),
                                                       prior.position_enu_m - bias_m(i)))
        return v

    graph = build(free, _cameras_at_priors(sm, free))
    assert graph.size() == 4 * n - 1  # pin, fix and datum share per image, n - 1 steps
    zero = np.zeros(3)
    assert graph.error(state(lambda i: zero, lambda i: zero)) < 1e-4  # rotations: 100 rad
    common = np.array([1.0, -0.8, 0.5])
    assert graph.error(state(lambda i: common, lambda i: -common)) < 0.5  # the datum alone
    half = n // 2
    side = np.array([0.3, 0.0, 0.0])
    moved = graph.error(state(lambda i: side * (i >= half), lambda i: zero))
    jumped = graph.error(state(lambda i: side * (i >= half), lambda i: -side * (i >= half)))
    drifted = graph.error(state(lambda i: side * i / n, lambda i: -side * i / n))
    assert moved > 10.0 and jumped > 5.0 and drifted < 0.2 * jumped

    lo, hi = 3, n - 3
    tile = list(range(lo, hi))
    graph = build(tile, _cameras_at_priors(sm, tile))
    priors = [graph.at(k) for k in range(graph.size())
              if isinstance(graph.at(k), gtsam.PriorFactorPose3)]
    anchors = [f for f in priors if not np.allclose(
        f.prior().translation(), sm._cams[gtsam.Symbol(f.keys()[0]).index()].prior.pose
        .position_enu_m)]
    assert len(priors) == len(tile) + 2  # the datum's shares, and at images lo - 1 and hi
    fixes = {gtsam.symbol('g', i): sm._cams[i].prior.pose.position_enu_m for i in tile}
    anchored = np.sort([sm._cams[lo - 1].gnss_bias, sm._cams[hi].gnss_bias], axis=0)
    got = np.sort([fixes[f.keys()[0]] - f.prior().translation() for f in anchors], axis=0)
    assert np.allclose(got, anchored, atol=1e-9)


def test_the_refinements_attitude_bias_states_hold_the_tilt_to_the_bias_not_each_image(survey):
    """``refine_attitude_model`` 'bias': one attitude state per image (the prior without its
    bias), white noise against the camera, a Gauss-Markov bias between consecutive states. A
    common rotation with the states following it costs only the bias's size; one image tilted
    against its state costs the white sigma; half the block tilted with a bias jump between two
    images costs the step, the same tilt drifting in slowly much less. Refined, every image
    gets its bias written back; a tile's runs start at their fixed neighbours' biases."""
    cfg = dataclasses.replace(CONFIG, refine_attitude_model='bias',
                              refine_attitude_white_sigma_deg=1.0)
    sm = Smoother(cfg)
    _run(survey, sm)
    sm.refine()
    assert all(cam.attitude_bias is not None for cam in sm._cams)
    n = len(sm._cams)
    free = list(range(n))
    attitude = (1.0, 0.6, 1.6, 300.0)

    def build(free, values):
        return _factors(sm._add_attitude_bias, free, values, attitude)

    def state(turn_cam, turn_state):
        """Cameras at their priors turned by turn_cam(i), states at the priors by turn_state(i)
        (both in the world frame)."""
        v = gtsam.Values()
        for i, cam in enumerate(sm._cams):
            m = gtsam.Rot3(cam.prior.pose.enu_from_optical)
            t = cam.prior.pose.position_enu_m
            v.insert(gtsam.symbol('x', i), gtsam.Pose3(turn_cam(i).compose(m), t))
            v.insert(gtsam.symbol('a', i), gtsam.Pose3(turn_state(i).compose(m), t))
        return v

    graph = build(free, _cameras_at_priors(sm, free))
    assert graph.size() == n + 3 * (n - 1) + 2  # white per image, step and 2 pulls, the ends
    same = gtsam.Rot3()
    assert graph.error(state(lambda i: same, lambda i: same)) < 1e-6
    tilt = gtsam.Rot3.Rx(math.radians(0.5))
    common = graph.error(state(lambda i: tilt, lambda i: tilt))
    assert 0.1 < common < 1.0  # (0.5 / 0.6)^2 / 2 from the two ends, the pulls weak
    turn = gtsam.Rot3.Rz(math.radians(0.5))  # yaw: 1.6 deg (the camera's z is down)
    assert 0.02 < graph.error(state(lambda i: turn, lambda i: turn)) < 0.1
    single = graph.error(state(lambda i: tilt if i == 4 else same, lambda i: same))
    assert 0.1 < single < 0.2  # (0.5 / 1.0)^2 / 2: the white sigma
    half = n // 2
    jumped = graph.error(state(lambda i: tilt if i >= half else same,
                               lambda i: tilt if i >= half else same))
    drifted = graph.error(state(
        lambda i: gtsam.Rot3.Rx(math.radians(0.25 * i / n)),
        lambda i: gtsam.Rot3.Rx(math.radians(0.25 * i / n))))
    # the jump 12 step sigmas (Huber: linear), half the tilt drifting in at 0.3 of one a step
    assert jumped > 5.0 and drifted < 0.1 * jumped

    lo, hi = 3, n - 3
    tile = list(range(lo, hi))
    graph = build(tile, _cameras_at_priors(sm, tile))
    rot_priors = [graph.at(k) for k in range(graph.size())
                  if isinstance(graph.at(k), gtsam.PoseRotationPrior3D)]
    assert len(rot_priors) == 2 * (len(tile) - 1) + 2  # the pulls, the anchors at lo - 1, hi
    for ci, cj in ((lo, lo - 1), (hi - 1, hi)):
        want = sm._cams[cj].attitude_bias.inverse().compose(
            gtsam.Rot3(sm._cams[ci].prior.pose.enu_from_optical))
        key = gtsam.symbol('a', ci)
        assert any(f.keys()[0] == key and _rotation_angle(f, want) < 1e-9 for f in rot_priors)


def _factors(add, free, values, params):
    """The graph one of the smoother's ``_add_*`` builders makes for the free image indices."""
    graph = gtsam.NonlinearFactorGraph()
    add(graph, values, free, set(free), params)
    return graph


def _cameras_at_priors(sm, indices):
    """Values with each camera X(i) of ``indices`` at its prior pose."""
    v = gtsam.Values()
    for i in indices:
        prior = sm._cams[i].prior.pose
        v.insert(gtsam.symbol('x', i), gtsam.Pose3(gtsam.Rot3(prior.enu_from_optical),
                                                   prior.position_enu_m))
    return v


def _rotation_angle(factor, rot):
    """Angle (rad) between a PoseRotationPrior3D's measured rotation and rot."""
    probe = gtsam.Values()
    probe.insert(factor.keys()[0], gtsam.Pose3(rot, np.zeros(3)))
    return float(np.linalg.norm(factor.unwhitenedError(probe)))


def test_global_solve_keeps_to_its_observation_budget_with_a_share_for_every_image(survey):
    """Beyond ``refine_max_observations`` the global LM takes each image's longest tracks up to
    the largest equal share that keeps the whole within the budget; the other tie points are
    triangulated again at the adjusted poses. Every image keeps a share and is aligned, and
    the block stays as good as with every tie point in."""
    full = Smoother(CONFIG)
    _run(survey, full)
    full.refine()
    total, _ = full.observation_counts()
    budget = total // 4
    sm = Smoother(dataclasses.replace(CONFIG, refine_max_observations=budget,
                                      refine_min_share=5))
    _run(survey, sm)
    tids = sorted(tid for tid, t in sm._tracks.items() if t.point is not None)
    chosen = sm._select_within(tids, budget)
    observations = sum(sum(sm._tracks[t].active) for t in chosen)
    assert 0.5 * budget < observations <= budget
    per_image = np.zeros(len(sm._cams), dtype=int)
    for t in chosen:
        per_image[sm._tracks[t].active_cams()] += 1
    assert per_image.min() >= 5
    sm.refine()
    assert all(c.aligned for c in sm.camera_estimates())
    pos, _ = _errors(survey, sm)
    pos_full, _ = _errors(survey, full)
    assert np.median(pos) < 1.5 * np.median(pos_full) + 0.01, (pos, pos_full)


def _tie_rms_px(sm):
    """RMS reprojection residual (px) of every active observation on a triangulated tie point
    in an aligned image: what the tie points say of the poses, all of them."""
    pairs = [(tid, k) for tid, t in sm._tracks.items() if t.point is not None
             for k, (ci, a) in enumerate(zip(t.cams, t.active)) if a and sm._cams[ci].aligned]
    res = sm._residual_norms(pairs)
    res = res[np.isfinite(res)]
    return float(np.sqrt(np.mean(np.minimum(res, 3.0) ** 2)))


def test_a_capped_refinement_spreads_each_share_over_the_image_and_tiles_every_tie_point(
        survey):
    """Beyond the budget the last refinement splits each image's share over a 3 x 3 grid of the
    image (every cell with tie points gets its part: the points far from the centre hold roll
    and pitch), and then solves the block again in overlapping tiles with all their tie
    points: its poses fit all the tie points nearly as well as a solve with all of them in,
    better than the capped solve's alone."""
    full = Smoother(CONFIG)
    _run(survey, full)
    full.refine()
    budget = full.observation_counts()[0] // 4
    capped = dataclasses.replace(CONFIG, refine_max_observations=budget, refine_min_share=5)
    sm = Smoother(capped)
    _run(survey, sm)
    tids = sorted(tid for tid, t in sm._tracks.items() if t.point is not None)
    chosen = set(sm._select_within(tids, budget, cells=3))
    cells = np.zeros((len(sm._cams), 9, 2), dtype=int)  # [image, cell, (available, chosen)]
    for tid in tids:
        for slot in sm._share_slots(tid, 3):
            cells[slot // 9, slot % 9, 0] += 1
            cells[slot // 9, slot % 9, 1] += tid in chosen
    have = cells[:, :, 0] > 0
    assert np.all(cells[:, :, 1][have] > 0)
    assert have.sum() > 5 * len(sm._cams)  # the survey's images have tie points in most cells
    untiled = Smoother(dataclasses.replace(capped, refine_tile_sweeps=0))
    _run(survey, untiled)
    untiled.refine()
    up = sm.refine()
    assert up.tiles >= 3
    assert all(c.aligned for c in sm.camera_estimates())
    rms, rms_untiled, rms_full = _tie_rms_px(sm), _tie_rms_px(untiled), _tie_rms_px(full)
    # measured: 0.548 px tiled, 0.560 px untiled, 0.546 px with every tie point in the LM
    assert rms < rms_untiled - 0.005, (rms, rms_untiled)
    assert rms - rms_full < 0.3 * (rms_untiled - rms_full), (rms, rms_untiled, rms_full)


def test_batched_triangulation_equals_one_track_at_a_time(solved):
    """_dlt_batch (the first try of every track, in chunks by view count) gives _dlt's point,
    error and worst view, and its None where the rays are too parallel or behind a camera."""
    from pv_thermal_matcher.core import smoother as smoother_module

    sm = solved
    todo = []
    for tid, t in sm._tracks.items():
        ks = [k for k, a in enumerate(t.active) if a]
        for sub in (ks, ks[:2], ks[1:]):  # every view count from 2 up, several per track
            if len(sub) >= 2:
                todo.append((tid, list(sub)))
    # Rays too parallel: a track's view taken twice, once moved by a pixel.
    twin = next(tid for tid, ks in todo if len(ks) == 2)
    t = sm._tracks[twin]
    close = smoother_module._Track(t.kind)
    u, v = t.uv_at(0)
    close.add(t.cams[0], (u, v), (u, v))
    close.add(t.cams[0], (u + 1.0, v), (u + 1.0, v))
    # Behind the cameras: two rays through the pixels of a point 50 m above them (a pinhole
    # maps it too, mirrored) meet there.
    behind = smoother_module._Track(t.kind)
    above = np.mean([sm._cams[ci].pose.translation() for ci in t.cams[:2]], axis=0)
    above = above + np.array([0.0, 0.0, 50.0])
    for ci in t.cams[:2]:
        cam = sm._cams[ci]
        x = cam.pose.rotation().matrix().T @ (above - cam.pose.translation())
        uv = (cam.intrinsics.fx_px * x[0] / x[2] + cam.intrinsics.cx_px,
              cam.intrinsics.fy_px * x[1] / x[2] + cam.intrinsics.cy_px)
        behind.add(ci, uv, uv)
    extra = {-1: close, -2: behind}
    sm._tracks.update(extra)
    try:
        todo += [(-1, [0, 1]), (-2, [0, 1])]
        old = smoother_module._DLT_CHUNK_OBSERVATIONS
        smoother_module._DLT_CHUNK_OBSERVATIONS = 64  # several chunks per view count
        try:
            batch = sm._dlt_batch(todo)
        finally:
            smoother_module._DLT_CHUNK_OBSERVATIONS = old
        alone = [sm._dlt(sm._tracks[tid], ks) for tid, ks in todo]
    finally:
        for tid in extra:
            del sm._tracks[tid]
    assert len({len(ks) for _, ks in todo}) >= 4
    assert batch[-2][0] is None and batch[-1][0] is None
    solved_count = 0
    for (p, err, worst), (q, err_q, worst_q) in zip(batch, alone):
        assert (p is None) == (q is None)
        if p is None:
            assert (err, worst) == (math.inf, -1)
            continue
        solved_count += 1
        assert np.abs(p - q).max() < 1e-8
        assert abs(err - err_q) < 1e-8
        assert worst == worst_q
    assert solved_count > 0.9 * len(todo)

"""The pipeline (frontend + smoother) on a tiny simulated survey with known truth."""

import dataclasses

import numpy as np
import pytest

from pv_thermal_matcher.core.config import ConfigError, flatten, unflatten
from pv_thermal_matcher.core.geometry import CameraPose
from pv_thermal_matcher.core.pipeline import Pipeline, PipelineConfig, probe_height_choice
from pv_thermal_matcher.core.types import Frame, PosePrior
from pv_thermal_matcher.sim.evaluate import helmert
from pv_thermal_matcher.sim.flight import FlightConfig
from pv_thermal_matcher.sim.survey import SurveyConfig, simulate


@pytest.fixture(scope='module')
def survey():
    return simulate(SurveyConfig(seed=5, flight=FlightConfig(strips=2, images_per_strip=3,
                                                             turn_images=1)))


@pytest.fixture(scope='module')
def frames(survey):
    return [f.as_frame() for f in survey.frames()]


@pytest.fixture(scope='module')
def processed(frames):
    pipe = Pipeline()
    results = []
    for i, f in enumerate(frames):
        results.append(pipe.process(f))
        if i == 2:
            # A bad frame in the middle: counted, the run goes on.
            bad = dataclasses.replace(f, stamp_ns=f.stamp_ns + 1, prior=PosePrior(
                CameraPose(np.array([np.nan, 0.0, 40.0]), np.eye(3)), np.ones(3), 1.0))
            results.append(pipe.process(bad))
    return pipe, results, pipe.finish()


def test_pipeline_aligns_every_image_and_keeps_the_block_shape(processed, survey):
    pipe, results, final = processed
    assert all(c.aligned for c in final.cameras)
    assert len(final.cameras) == len(survey)
    est = np.array([c.pose.position_enu_m for c in final.cameras])
    true = np.array([p.position_enu_m for p in survey.true_poses])
    s, r, t = helmert(est, true)
    err = (s * (r @ est.T)).T + t - true
    assert np.all(np.sqrt((err ** 2).mean(0)) < 0.1)
    prior = np.array([survey.prior(i).pose.position_enu_m for i in range(len(survey))])
    # Absolute error no worse than the raw GNSS (the tie points cannot see its offset).
    assert np.sqrt(((est - true) ** 2).mean()) < np.sqrt(((prior - true) ** 2).mean()) + 0.1
    assert sum(len(tp.observations) for tp in final.tie_points) > 100 * len(survey)


def test_per_frame_results_carry_stats_tie_points_and_changed_cameras(processed):
    _, results, final = processed
    good = [r for r in results if not r.stats.error]
    assert all(r.stats.time_total_ms >= r.stats.time_smoother_ms > 0 for r in good[1:])
    # A strip-end turn image may find no match of its own; most images publish tie points and
    # the cameras their window moved, their own among them.
    with_ties = [r for r in good[1:] if r.tie_points]
    assert len(with_ties) >= len(good) - 2
    assert all(any(c.stamp_ns == r.stamp_ns for c in r.cameras) for r in with_ties)
    assert len(final.frame_stats) == len(results)


def test_finish_releases_the_matching_window(processed):
    pipe, _, final = processed
    assert pipe.frontend.window_stamps == ()  # the stored features are freed for the refinement
    # Tie points and tracks are untouched by the release.
    assert {tp.track_id for tp in final.tie_points} == {tp.track_id for tp in
                                                        pipe.smoother.tie_points()}


def test_release_after_finish_keeps_the_survey_and_forgets_the_block(frames):
    pipe = Pipeline()
    for f in frames:
        pipe.process(f)
    final = pipe.finish()
    ids = [tp.track_id for tp in final.tie_points]
    pipe.release()
    assert pipe.smoother.image_count == 0 and pipe.smoother.track_count == 0
    assert [tp.track_id for tp in final.tie_points] == ids and len(ids) > 0
    # A frame after it starts a new block: no crash, one image, its prior.
    late = dataclasses.replace(frames[0], stamp_ns=frames[-1].stamp_ns + 10**9)
    assert pipe.process(late).stats.error == ''
    assert pipe.smoother.image_count == 1


def test_a_bad_frame_is_counted_never_raised(processed):
    pipe, results, _ = processed
    bad = [r for r in results if r.stats.error]
    assert len(bad) == 1 and 'not finite' in bad[0].stats.error
    assert pipe.errors == 1
    assert bad[0].tie_points == () and bad[0].cameras == ()


def test_a_repeated_frame_is_an_error_in_its_stats(frames):
    pipe = Pipeline()
    pipe.process(frames[0])
    again = pipe.process(frames[0])
    assert 'already processed' in again.stats.error
    assert pipe.errors == 1


def test_ground_height_starts_from_the_flight_height_and_follows_the_tie_points(processed,
                                                                                  survey):
    pipe, _, _ = processed
    # The estimate lives in the frame of the priors (it carries the GNSS height offset) and
    # follows the low part of the surfaces the tie points lie on (ground and panel edges).
    offset = np.mean([survey.prior(i).pose.position_enu_m[2] - p.position_enu_m[2]
                      for i, p in enumerate(survey.true_poses)])
    assert -1.0 < pipe.ground_height_m - (survey.mean_ground_height_m + offset) < 3.0
    fresh = Pipeline(PipelineConfig(flight_height_m=35.0))
    frame: Frame = survey.frame(0).as_frame()
    fresh.process(frame)
    assert fresh.ground_height_m == pytest.approx(frame.prior.pose.position_enu_m[2] - 35.0)


def test_ground_height_is_a_low_percentile_and_moves_in_bounded_steps(processed, survey):
    pipe, _, _ = processed
    low = pipe.smoother.ground_height_m(prior_frame=True, percentile=20.0)
    assert low <= pipe.smoother.ground_height_m(prior_frame=True)
    # Past the free images a far-off estimate moves the ground by at most the step per image.
    config = PipelineConfig(ground_height_free_images=0, ground_height_max_step_m=0.05)
    bounded = Pipeline(config)
    frames = [survey.frame(i).as_frame() for i in range(3)]
    start = frames[0].prior.pose.position_enu_m[2] - config.flight_height_m
    for frame in frames:
        bounded.process(frame)
    assert abs(bounded.ground_height_m - start) <= 0.05 * len(frames) + 1e-9
    with pytest.raises(ConfigError):
        PipelineConfig(ground_height_percentile=120.0)


def test_pipeline_config_flattens_to_parameter_names_and_back():
    flat = flatten(PipelineConfig())
    assert 'smoother.window_images' in flat and 'frontend.criteria.length_ratio_max' in flat
    cfg = unflatten(PipelineConfig, {'smoother.window_images': 2, 'flight_height_m': 60})
    assert cfg.smoother.window_images == 2 and cfg.flight_height_m == 60.0
    with pytest.raises(ConfigError, match='flight_height_m'):
        PipelineConfig(flight_height_m=-1.0)


def test_a_flight_that_starts_over_a_rooftop_array_keeps_the_ground_at_the_ground():
    """Images 0-12 of the dense benchmark survey (seed 0) look at a rooftop array 6.5 m up. Its
    ties must not lift the ground estimate, or the ground images after it would intersect below
    that ground and be rejected (six images of that survey were not aligned)."""
    sv = simulate(SurveyConfig(layout='dense', seed=0,
                               flight=FlightConfig(strips=6, images_per_strip=165)))
    pipe = Pipeline()
    heights, own = [], []
    for i in range(20):
        result = pipe.process(sv.frame(i).as_frame())
        heights.append(pipe.ground_height_m)
        own.append(result.stats.tie_observations)
    start = float(sv.prior(0).pose.position_enu_m[2] - PipelineConfig().flight_height_m)
    assert max(heights) - start < 1.0  # the roof stands 6.5 m up
    assert all(n > 0 for n in own[14:20])  # the ground images after the roof are tied


def test_an_unknown_flight_height_is_measured_from_the_first_pairs():
    """A 60 m flight read with the default 40 m: every predicted shift is off by half the
    baseline and the lattice matches nothing; the probe measures the height from the first
    images' pairs (their ties intersected through the priors, the median over the pairs) and
    the images after it are tied."""
    sv = simulate(SurveyConfig(layout='dense', seed=21, flight=FlightConfig(
        strips=1, images_per_strip=11, turn_images=0, altitude_m=60.0, heading_deg=45.0)))
    frames = [sv.frame(i).as_frame() for i in range(11)]
    true_height = float(np.mean([p.position_enu_m[2] for p in sv.true_poses[:11]])
                        - sv.mean_ground_height_m)
    probed, blind = Pipeline(), Pipeline(PipelineConfig(flight_height_candidates_m=()))
    own = {'probed': [], 'blind': []}
    for frame in frames:
        own['probed'].append(probed.process(frame).stats.tie_observations)
        own['blind'].append(blind.process(frame).stats.tie_observations)
    probe = probed.flight_height_probe
    assert probe is not None and blind.flight_height_probe is None
    assert abs(probe.measured_m - true_height) < 0.1 * true_height and probe.applied
    assert probe.pairs >= PipelineConfig().flight_height_probe_pairs_min
    # Decided at the last probed image; the images after it are matched at the measured
    # height, the blind pipeline's at 40 m match nothing.
    decided = PipelineConfig().flight_height_probe_images
    assert min(own['probed'][decided:]) > 100 and sum(own['blind']) == 0


def test_a_flight_height_within_the_tolerance_keeps_the_configured_ground():
    """A 40 m flight (the default): the probe measures it and leaves the ground alone."""
    sv = simulate(SurveyConfig(layout='dense', seed=5, flight=FlightConfig(
        strips=1, images_per_strip=10, turn_images=0)))
    pipe = Pipeline()
    for frame in sv.frames():
        pipe.process(frame.as_frame())
    assert abs(pipe.flight_height_probe.measured_m - 40.0) < 4.0
    assert not pipe.flight_height_probe.applied
    with pytest.raises(ConfigError, match='flight_height_candidates_m'):
        PipelineConfig(flight_height_candidates_m=(0.0, 40.0))


def test_the_probe_measures_at_the_densest_height_not_at_a_row_alias():
    """Recorded candidates (height m, ties, predicted footprint overlap) of two probed pairs
    of simulated surveys read with the default 40 m. A 120 m flight: its 70 m row alias (a
    longer predicted shift, one row too far) gives more than half the most ties, nearest 40 m
    (the rule before: its surveys agreed on 72 m), but fewer per overlap. A 40 m flight: its
    90 m alias (one row short) gives more ties at the same density; 40 m is kept."""
    flight_120 = [(50.0, 42, 0.519), (55.0, 42, 0.563), (70.0, 69, 0.656), (80.0, 69, 0.700),
                  (130.0, 102, 0.816), (150.0, 102, 0.840)]
    flight_40 = [(25.0, 238, 0.66), (30.0, 352, 0.72), (40.0, 482, 0.78), (45.0, 482, 0.81),
                 (55.0, 520, 0.84), (60.0, 520, 0.85), (90.0, 537, 0.90), (100.0, 536, 0.91),
                 (115.0, 525, 0.92), (130.0, 519, 0.92)]
    tolerance = PipelineConfig().flight_height_probe_density_tolerance
    assert flight_120[probe_height_choice(flight_120, 40.0, tolerance)][0] == 130.0
    assert flight_40[probe_height_choice(flight_40, 40.0, tolerance)][0] == 40.0
    assert flight_120[probe_height_choice(flight_120, 40.0, 1.0)][0] == 50.0  # density off


@pytest.mark.parametrize(('field', 'value'), [('flight_height_probe_images', -1),
                                              ('flight_height_probe_min_ties', 0),
                                              ('flight_height_probe_pairs_min', 0),
                                              ('flight_height_tolerance', -0.1),
                                              ('flight_height_probe_density_tolerance', 1.5),
                                              ('flight_height_candidates_m',
                                               (40.0, float('nan')))])
def test_flight_height_probe_settings_out_of_range_name_the_field(field, value):
    with pytest.raises(ConfigError, match=field):
        PipelineConfig(**{field: value})


def test_a_blank_image_while_probing_is_no_measurement_and_no_error(frames):
    """A uniform image among the first ones: the probe measures nothing from its pairs, the
    frame is processed (no ties) and the run goes on."""
    pipe = Pipeline()
    blank = dataclasses.replace(frames[1], image=np.zeros_like(frames[1].image))
    results = [pipe.process(f) for f in (frames[0], blank, *frames[2:4])]
    assert pipe.errors == 0 and results[1].stats.tie_observations == 0
    assert all(r.stamp_ns == f.stamp_ns for r, f in zip(results, (frames[0], blank, *frames[2:4]),
                                                        strict=True))


def test_the_ground_estimate_follows_the_raw_tie_heights_not_the_incremental_solution():
    """Each image's short-gap ties intersected through the raw priors measure the ground to a
    metre or so without drifting; their running median (less the features' nominal height)
    keeps the estimate within a metre of the true ground (in the priors' datum) and steady
    along a strip, whatever the incremental solution's heights do. Measured: +0.57 m at the
    end (the utility tables' edges stand higher than the nominal 1 m), steady over the last
    five images."""
    sv = simulate(SurveyConfig(layout='utility', seed=4, flight=FlightConfig(
        strips=1, images_per_strip=14, turn_images=0)))
    datum = float(np.mean([sv.prior(i).pose.position_enu_m[2] - p.position_enu_m[2]
                           for i, p in enumerate(sv.true_poses)]))
    truth = sv.mean_ground_height_m + datum
    pipe = Pipeline()
    errors, measured = [], 0
    for i in range(len(sv)):
        pipe.process(sv.frame(i).as_frame())
        errors.append(pipe.ground_height_m - truth)
        measured += pipe.frontend.last_tie_height_m is not None
    assert measured >= len(sv) - 2
    assert max(abs(e) for e in errors) < 1.0, errors
    assert max(errors[-5:]) - min(errors[-5:]) < 0.15, errors
    assert len(pipe._raw_grounds) == min(measured, PipelineConfig().ground_height_raw_images)
    with pytest.raises(ConfigError, match='ground_height_source'):
        PipelineConfig(ground_height_source='median')
    with pytest.raises(ConfigError, match='ground_height_raw_images'):
        PipelineConfig(ground_height_raw_images=0)

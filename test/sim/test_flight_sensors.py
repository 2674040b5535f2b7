"""Flight plan and sensor streams: overlaps, yaw flips, turns, clocks and GNSS/attitude errors."""

import numpy as np

from pv_thermal_matcher.core.geometry import (
    CameraIntrinsics,
    footprint_en,
    footprint_overlap,
    rotation_angle_deg,
)
from pv_thermal_matcher.sim.flight import FlightConfig, plan_flight
from pv_thermal_matcher.sim.sensors import SensorConfig, prior_at, simulate_sensors
from pv_thermal_matcher.sim.survey import SurveyConfig, simulate


def test_strips_have_the_planned_overlap_and_flip_yaw():
    k = CameraIntrinsics()
    plan = plan_flight(FlightConfig(strips=3, images_per_strip=6), k, 1)
    poses = plan.true_poses()
    strip = plan.strip
    fp = [footprint_en(p, k, 0.0) for p in poses]
    same = [footprint_overlap(fp[i], fp[i + 1]) for i in range(len(poses) - 1)
            if strip[i] == strip[i + 1] >= 0]
    assert 0.75 < np.median(same) < 0.85  # 80 % front overlap
    # side overlap: the middle image of strip 0 against the nearest image of strip 1
    mid0 = [i for i in range(len(poses)) if strip[i] == 0][3]
    side = max(footprint_overlap(fp[mid0], fp[j]) for j in range(len(poses)) if strip[j] == 1)
    assert 0.6 < side < 0.8  # 70 % side overlap
    yaw = np.array([p.yaw_deg() for p in poses])
    flip = (yaw[strip == 1][:, None] - yaw[strip == 0][None, :]) % 360
    assert np.all(np.abs(flip - 180) < 5)
    turns = np.nonzero(strip < 0)[0]
    assert len(turns) == 2 * 2
    # yaw changes fast on the turns: the paper's strip-end images
    assert all(40 < abs((yaw[i] - yaw[i - 1] + 180) % 360 - 180) < 80 for i in turns)


def test_image_stamps_are_integer_ns_at_the_interval_with_jitter():
    plan = plan_flight(FlightConfig(strips=2, images_per_strip=5, capture_interval_s=2.0),
                       CameraIntrinsics(), 2)
    st = plan.stamps_ns
    assert st.dtype == np.int64
    dt = np.diff(st) * 1e-9
    assert np.all(np.abs(dt - 2.0) < 0.05) and np.std(dt) > 1e-4


def test_gnss_error_is_metres_but_decimetres_after_the_common_offset():
    cfg = SurveyConfig(seed=3, flight=FlightConfig(strips=6, images_per_strip=40))
    survey = simulate(cfg)
    s = survey.sensors
    rate = 1e9 / np.median(np.diff(s.gnss_stamps_ns))
    assert 4.5 < rate < 10.5
    assert 10 <= 1e9 / np.median(np.diff(s.attitude_stamps_ns)) <= 50
    # the streams run on their own clocks, not at the image stamps
    assert not set(s.gnss_stamps_ns.tolist()) & set(survey.stamps_ns.tolist())
    err = np.array([survey.prior(i).pose.position_enu_m - p.position_enu_m
                    for i, p in enumerate(survey.true_poses)])
    residual = err - err.mean(axis=0)
    horizontal = np.sqrt(np.mean(np.sum(residual[:, :2] ** 2, axis=1)))
    assert 0.1 < horizontal < 0.6
    rot = [rotation_angle_deg(survey.prior(i).pose.enu_from_optical, p.enu_from_optical)
           for i, p in enumerate(survey.true_poses)]
    assert 0.2 < np.median(rot) < 2.0


def test_prior_interpolates_the_streams_at_the_stamp():
    plan = plan_flight(FlightConfig(strips=1, images_per_strip=4), CameraIntrinsics(), 4)
    from pv_thermal_matcher.core.geometry import EnuFrame
    exact = SensorConfig(gnss_offset_sigma_m=(0, 0, 0), gnss_wander_sigma_m=(0, 0, 0),
                         gnss_noise_sigma_m=(0, 0, 0), attitude_bias_sigma_deg=(0, 0, 0),
                         attitude_noise_sigma_deg=0.0, gnss_rate_hz=10.0, attitude_rate_hz=50)
    streams = simulate_sensors(plan.trajectory, plan.stamps_ns, EnuFrame(23.0, 113.0, 10.0),
                               exact, 4)
    for st, pose in zip(plan.stamps_ns, plan.true_poses(), strict=True):
        prior = prior_at(streams, int(st))
        # linear interpolation of a smooth path between 10 Hz fixes: millimetres
        assert np.linalg.norm(prior.pose.position_enu_m - pose.position_enu_m) < 0.02
        assert rotation_angle_deg(prior.pose.enu_from_optical, pose.enu_from_optical) < 0.1


def test_the_path_is_smooth_so_the_turn_images_priors_are_as_good_as_the_strips():
    # Noiseless 5 Hz fixes, linearly interpolated to each image: on a path kinked at every
    # capture knot the fixes either side of a turn image lay on chords cutting its corner
    # (0.34 m off, 0.75 deg at the strips' last images); a drone's path is smooth.
    exact = SensorConfig(gnss_offset_sigma_m=(0, 0, 0), gnss_wander_sigma_m=(0, 0, 0),
                         gnss_noise_sigma_m=(0, 0, 0), attitude_bias_sigma_deg=(0, 0, 0),
                         attitude_noise_sigma_deg=0.0, clock_jitter_s=0.0)
    survey = simulate(SurveyConfig(flight=FlightConfig(strips=3, images_per_strip=8),
                                   sensors=exact))
    turn = survey.plan.strip < 0
    assert turn.sum() == 4
    off_m = np.array([np.linalg.norm(survey.prior(i).pose.position_enu_m - p.position_enu_m)
                      for i, p in enumerate(survey.true_poses)])
    off_deg = np.array([rotation_angle_deg(survey.prior(i).pose.enu_from_optical,
                                           p.enu_from_optical)
                        for i, p in enumerate(survey.true_poses)])
    assert off_m[turn].max() < 0.1 and off_m.max() < 0.1
    assert off_deg.max() < 0.1
    # the strips stay straight lines flown at constant speed between their knots
    plan = survey.plan
    mid = plan.stamps_ns[2:6]
    half = (mid[:-1] + mid[1:]) // 2
    pos, _ = plan.trajectory.poses_at(half)
    knots, _ = plan.trajectory.poses_at(mid)
    wander = plan.trajectory._interp((half - plan.trajectory.t0_ns) * 1e-9,
                                     plan.trajectory.wander)
    wander_k = plan.trajectory._interp((mid - plan.trajectory.t0_ns) * 1e-9,
                                       plan.trajectory.wander)
    straight = (knots[:-1] - wander_k[:-1] + knots[1:] - wander_k[1:]) / 2
    assert np.abs(pos - wander - straight).max() < 0.01


def test_invalid_configs_name_the_field():
    import pytest

    from pv_thermal_matcher.core.errors import ConfigError
    from pv_thermal_matcher.sim.render import RenderConfig

    with pytest.raises(ConfigError, match='front_overlap'):
        FlightConfig(front_overlap=1.2)
    with pytest.raises(ConfigError, match='gnss_noise_sigma_m'):
        SensorConfig(gnss_noise_sigma_m=(0.1, -1.0, 0.2))
    with pytest.raises(ConfigError, match='palette'):
        RenderConfig(palette='rainbow')

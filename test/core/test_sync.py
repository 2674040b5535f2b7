"""FrameAssembler interpolates GNSS/attitude to image stamps and counts what it must drop."""

import numpy as np
import pytest

from pv_thermal_matcher.core.config import SyncConfig
from pv_thermal_matcher.core.errors import ConfigError
from pv_thermal_matcher.core.geometry import (
    CameraIntrinsics,
    EnuFrame,
    axis_angle_matrix,
    enu_from_optical_dji,
    rotation_angle_deg,
)
from pv_thermal_matcher.core.sync import FrameAssembler, slerp_xyzw
from pv_thermal_matcher.core.types import Attitude, GnssFix

ORIGIN = EnuFrame(47.0, 8.0, 500.0)
S = 1_000_000_000
T0 = 1_700_000_000 * S


def _truth_position(t_ns):
    """Straight flight east at 5 m/s, 40 m up, 10 m north of the origin."""
    dt = (t_ns - T0) / S
    return np.array([5.0 * dt, 10.0, 40.0])


def _truth_rotation(t_ns):
    """Nadir camera whose yaw turns at 3 deg/s (a constant-rate rotation: slerp is exact)."""
    return enu_from_optical_dji(0.0, -90.0, 20.0 + 3.0 * (t_ns - T0) / S)


def _fix(t_ns, cov=None):
    lat, lon, alt = ORIGIN.geodetic_from_enu(_truth_position(t_ns))[0]
    return GnssFix(t_ns, lat, lon, alt, cov)


def _att(t_ns):
    return Attitude(t_ns, _truth_rotation(t_ns))


def _image():
    return np.zeros((512, 640), np.uint8)


def _stream(n_images=5, fix_hz=10, att_hz=20, fix_offset_ms=37, att_offset_ms=11):
    """Events (kind, t_ns) on their own clocks, in stamp order (arrival = stamp)."""
    end = T0 + (n_images + 1) * S
    events = [('image', T0 + S // 2 + k * S) for k in range(n_images)]
    events += [('fix', t) for t in range(T0 + fix_offset_ms * 1_000_000, end, S // fix_hz)]
    events += [('att', t) for t in range(T0 + att_offset_ms * 1_000_000, end, S // att_hz)]
    return sorted(events, key=lambda e: (e[1], e[0]))


def _feed(asm, events):
    frames = []
    for kind, t in events:
        frames += _feed_one(asm, kind, t)
    return frames + asm.flush()


def test_frames_get_interpolated_truth_at_image_stamps():
    asm = FrameAssembler(SyncConfig(), origin=ORIGIN)
    frames = _feed(asm, _stream())
    assert [f.stamp_ns for f in frames] == [T0 + S // 2 + k * S for k in range(5)]
    for f in frames:
        np.testing.assert_allclose(f.prior.pose.position_enu_m, _truth_position(f.stamp_ns),
                                   atol=1e-3)
        assert rotation_angle_deg(f.prior.pose.enu_from_optical,
                                  _truth_rotation(f.stamp_ns)) < 1e-6
        np.testing.assert_array_equal(f.prior.position_sigma_m, [2.0, 2.0, 3.0])
        assert f.intrinsics == CameraIntrinsics()
    assert asm.dropped == 0 and asm.frames_out == 5


def test_image_arriving_before_its_gnss_waits_then_is_emitted():
    asm = FrameAssembler(SyncConfig(), origin=ORIGIN)
    # Everything up to 1.0 s arrives, then the image at 0.5 s, then the rest: the image at 1.5 s
    # arrives before the fixes after it (GNSS latency) and must wait.
    events = _stream(n_images=2)
    images = [e for e in events if e[0] == 'image']
    others = [e for e in events if e[0] != 'image']
    frames = []
    for kind, t in others[:30]:
        frames += _feed_one(asm, kind, t)
    for kind, t in images:
        frames += _feed_one(asm, kind, t)
    assert asm.pending >= 1
    for kind, t in others[30:]:
        frames += _feed_one(asm, kind, t)
    assert [f.stamp_ns for f in frames] == [t for _, t in images]


def _feed_one(asm, kind, t):
    if kind == 'image':
        return asm.add_image(t, _image(), 'mono8')
    return asm.add_fix(_fix(t)) if kind == 'fix' else asm.add_attitude(_att(t))


def test_origin_is_first_fix_and_sigma_comes_from_covariance():
    asm = FrameAssembler(SyncConfig())
    cov = np.diag([0.25, 0.25, 1.0])
    frames = []
    for kind, t in _stream(n_images=2):
        if kind == 'fix':
            frames += asm.add_fix(_fix(t, cov))
        else:
            frames += _feed_one(asm, kind, t)
    first = _fix(T0 + 37_000_000)
    assert asm.origin == EnuFrame(first.latitude_deg, first.longitude_deg, first.altitude_m)
    np.testing.assert_allclose(frames[0].prior.position_sigma_m, [0.5, 0.5, 1.0])
    expected = _truth_position(frames[0].stamp_ns) - _truth_position(first.stamp_ns)
    np.testing.assert_allclose(frames[0].prior.pose.position_enu_m, expected, atol=1e-3)


def test_out_of_order_and_duplicate_stamps_are_dropped_and_counted():
    asm = FrameAssembler(SyncConfig(), origin=ORIGIN)
    events = _stream(n_images=4)
    t_img = [t for k, t in events if k == 'image']
    # Duplicate image, an image from the past, a duplicate fix and an old attitude.
    events.insert(events.index(('image', t_img[1])) + 1, ('image', t_img[1]))
    events.insert(events.index(('image', t_img[2])) + 1, ('image', t_img[0]))
    t_fix = [t for k, t in events if k == 'fix']
    events.insert(events.index(('fix', t_fix[5])) + 1, ('fix', t_fix[5]))
    events.insert(events.index(('fix', t_fix[8])) + 1, ('att', T0))
    frames = _feed(asm, events)
    assert [f.stamp_ns for f in frames] == t_img
    assert asm.drops == {'image_duplicate': 1, 'image_out_of_order': 1, 'gnss_duplicate': 1,
                         'attitude_out_of_order': 1}
    reasons = [e.reason for e in asm.pop_drop_events()]
    assert sorted(reasons) == sorted(asm.drops.elements())
    assert asm.pop_drop_events() == []


def test_missing_attitude_drops_images_after_max_wait():
    asm = FrameAssembler(SyncConfig(max_wait_s=1.0), origin=ORIGIN)
    # Attitude stops at 1.2 s: later images never get a bracketing attitude.
    events = [e for e in _stream(n_images=5) if not (e[0] == 'att' and e[1] > T0 + 1.2 * S)]
    frames = _feed(asm, events)
    assert [f.stamp_ns for f in frames] == [T0 + S // 2]
    assert asm.drops == {'attitude_missing': 4}


def test_gap_in_gnss_beyond_tolerance_is_dropped():
    asm = FrameAssembler(SyncConfig(gnss_tolerance_s=0.3), origin=ORIGIN)
    # No fix between 1.0 s and 2.0 s: the image at 1.5 s is 0.5 s from its fixes.
    events = [e for e in _stream(n_images=3)
              if not (e[0] == 'fix' and T0 + 1.0 * S < e[1] < T0 + 2.0 * S)]
    frames = _feed(asm, events)
    assert [f.stamp_ns for f in frames] == [T0 + S // 2, T0 + 5 * S // 2]
    assert asm.drops == {'gnss_out_of_tolerance': 1}


def test_pending_buffer_is_bounded():
    asm = FrameAssembler(SyncConfig(max_pending_images=2, max_wait_s=100.0), origin=ORIGIN)
    for k in range(5):
        asm.add_image(T0 + k * S, _image(), 'mono8')
    assert asm.pending == 2
    assert asm.drops == {'gnss_missing': 3}
    asm.flush()
    assert asm.pending == 0 and asm.drops == {'gnss_missing': 5}


def test_camera_info_intrinsics_are_used_and_size_checked():
    asm = FrameAssembler(SyncConfig(require_camera_info=True, max_wait_s=100.0), origin=ORIGIN)
    intr = CameraIntrinsics(width_px=640, height_px=512, fx_px=1000.0, fy_px=1000.0,
                            cx_px=320.0, cy_px=256.0)
    events = _stream(n_images=2)
    frames = []
    for kind, t in events:
        frames += _feed_one(asm, kind, t)
    assert frames == [] and asm.pending == 2
    frames = asm.set_intrinsics(intr)
    assert len(frames) == 2 and all(f.intrinsics == intr for f in frames)
    asm.set_intrinsics(CameraIntrinsics(width_px=320, height_px=256))
    asm.add_fix(_fix(T0 + 10 * S))
    asm.add_attitude(_att(T0 + 10 * S))
    asm.add_attitude(_att(T0 + 11 * S))  # past the image's attitude fit window
    assert asm.add_image(T0 + 10 * S, _image(), 'mono8') == []
    assert asm.drops == {'image_size_mismatch': 1}



def _noisy_attitudes(events, sigma_deg, seed=0):
    """The stream's attitudes, each off the truth by its own random rotation (white noise)."""
    rng = np.random.default_rng(seed)
    out = []
    for kind, t in events:
        if kind == 'att':
            turn = axis_angle_matrix(rng.normal(size=3), np.radians(rng.normal(0.0, sigma_deg)))
            out.append(('noisy', t, _truth_rotation(t) @ turn))
        else:
            out.append((kind, t, None))
    return out


def _feed_noisy(asm, events):
    frames = []
    for kind, t, rot in events:
        frames += asm.add_attitude(Attitude(t, rot)) if kind == 'noisy' else \
            _feed_one(asm, kind, t)
    return frames + asm.flush()


def test_the_attitude_fit_averages_the_samples_white_noise():
    events = _noisy_attitudes(_stream(n_images=20), 0.3)
    errors = {}
    for window_s in (0.0, 0.3):
        frames = _feed_noisy(FrameAssembler(SyncConfig(attitude_fit_half_window_s=window_s),
                                            origin=ORIGIN), events)
        assert len(frames) == 20
        errors[window_s] = np.sqrt(np.mean([rotation_angle_deg(
            f.prior.pose.enu_from_optical, _truth_rotation(f.stamp_ns)) ** 2 for f in frames]))
    # 12 samples in the window against the two around the stamp
    assert errors[0.3] < 0.7 * errors[0.0], errors


def test_the_attitude_fit_keeps_a_turns_steady_acceleration():
    def accelerating(t_ns):  # yaw rate 3 deg/s growing by 20 deg/s^2
        dt = (t_ns - T0) / S
        return enu_from_optical_dji(0.0, -90.0, 20.0 + 3.0 * dt + 10.0 * dt * dt)

    worst = {}
    for window_s in (0.3, 0.0):
        asm = FrameAssembler(SyncConfig(attitude_fit_half_window_s=window_s), origin=ORIGIN)
        frames = []
        for kind, t in _stream(n_images=3):
            frames += asm.add_attitude(Attitude(t, accelerating(t))) if kind == 'att' else \
                _feed_one(asm, kind, t)
        frames += asm.flush()
        assert len(frames) == 3
        worst[window_s] = max(rotation_angle_deg(f.prior.pose.enu_from_optical,
                                                 accelerating(f.stamp_ns)) for f in frames)
    assert worst[0.3] < 1e-6 < 1e-3 < worst[0.0], worst  # the slerp misses the curvature


def test_an_image_waits_for_its_fit_window_but_is_never_dropped_for_it():
    fit = {'attitude_fit_half_window_s': 0.3}
    asm = FrameAssembler(SyncConfig(max_wait_s=100.0, **fit), origin=ORIGIN)
    # The attitude stream stops 0.1 s after the only image: its bracket is complete, its
    # 0.3 s window is not. It waits, then is assembled from the samples it has.
    events = [e for e in _stream(n_images=1) if not (e[0] == 'att' and e[1] > T0 + 0.6 * S)]
    frames = []
    for kind, t in events:
        frames += _feed_one(asm, kind, t)
    assert frames == [] and asm.pending == 1
    frames = asm.flush()
    assert [f.stamp_ns for f in frames] == [T0 + S // 2] and asm.dropped == 0
    assert rotation_angle_deg(frames[0].prior.pose.enu_from_optical,
                              _truth_rotation(T0 + S // 2)) < 1e-6
    # ... and after max_wait_s of the other streams without the flush
    asm = FrameAssembler(SyncConfig(max_wait_s=1.0, **fit), origin=ORIGIN)
    late = [e for e in _stream(n_images=3) if not (e[0] == 'att' and e[1] > T0 + 0.6 * S)]
    frames = []
    for kind, t in late:
        frames += _feed_one(asm, kind, t)
    assert [f.stamp_ns for f in frames] == [T0 + S // 2]
    assert asm.drops == {'attitude_missing': 2}  # the later ones have no attitude at all

def test_slerp_midpoint_and_sign_flip():
    qa = np.array([0.0, 0.0, 0.0, 1.0])
    qb = np.array([0.0, 0.0, np.sin(np.pi / 4), np.cos(np.pi / 4)])  # 90 deg about z
    mid = slerp_xyzw(qa, -qb, 0.5)
    np.testing.assert_allclose(np.abs(mid), [0, 0, np.sin(np.pi / 8), np.cos(np.pi / 8)],
                               atol=1e-12)


def test_sync_config_refuses_bad_values():
    with pytest.raises(ConfigError, match='gnss_tolerance_s'):
        SyncConfig(gnss_tolerance_s=0.0)
    with pytest.raises(ConfigError, match='origin_mode'):
        SyncConfig(origin_mode='somewhere')
    with pytest.raises(ConfigError, match='attitude_fit_half_window_s'):
        SyncConfig(attitude_fit_half_window_s=-0.1)
    asm = FrameAssembler(SyncConfig(origin_mode='configured', origin_latitude_deg=47.0,
                                    origin_longitude_deg=8.0, origin_altitude_m=500.0))
    assert asm.origin == ORIGIN

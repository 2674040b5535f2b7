"""Footprint offsets: the measured correction of a pair, the consensus, families, and the
front end's offsets against the simulator's true prior errors."""

import cv2
import numpy as np
import pytest

from pv_thermal_matcher.core.frontend import Frontend
from pv_thermal_matcher.core.geometry import (
    CameraIntrinsics,
    CameraPose,
    apply_homography,
    enu_from_optical_dji,
    intersect_plane,
)
from pv_thermal_matcher.core.matching import predicted_mapping
from pv_thermal_matcher.core.offsets import (
    MergeVote,
    Offset,
    OffsetBook,
    consensus,
    corrected_pose,
    ground_shift_m,
    merge_decision,
    tie_shift_m,
)
from pv_thermal_matcher.sim.flight import FlightConfig
from pv_thermal_matcher.sim.survey import SurveyConfig, simulate

K = CameraIntrinsics()  # the H20T


def _nadir(east: float, north: float, yaw_deg: float = 0.0) -> CameraPose:
    return CameraPose(np.array([east, north, 40.0]), enu_from_optical_dji(0.0, -90.0, yaw_deg))


@pytest.mark.parametrize('error_en', [(0.6, 0.0), (-0.3, 0.8), (0.0, -1.2)])
def test_ground_shift_recovers_the_prior_error_of_the_new_image(error_en):
    a, b_true = _nadir(0.0, 0.0), _nadir(2.0, 3.0, yaw_deg=20.0)
    error = np.array([*error_en, 0.0])
    b_prior = CameraPose(b_true.position_enu_m + error, b_true.enu_from_optical)
    h_pred = predicted_mapping(a, b_prior, K, K, 1.0)  # what the priors predict
    h_true = predicted_mapping(a, b_true, K, K, 1.0)  # what the alignment measures
    shift = ground_shift_m(h_pred, h_true, b_prior, K, 1.0)
    np.testing.assert_allclose(shift, error[:2], atol=1e-6)
    # Corrected by its offset, the prior predicts the true mapping.
    h_fixed = predicted_mapping(a, corrected_pose(b_prior, shift), K, K, 1.0)
    np.testing.assert_allclose(h_fixed / h_fixed[2, 2], h_true / h_true[2, 2], atol=1e-9)


def test_tie_shift_measures_the_prior_error_where_the_ties_are():
    """A feature-poor pair: 14 ties in one corner of b, 0.3 px noise. The homography fitted to
    them extrapolates to b's centre; the ties' own median displacement does not."""
    rng = np.random.default_rng(3)
    a, b_true = _nadir(0.0, 0.0), _nadir(0.5, 3.7, yaw_deg=1.0)
    error = np.array([0.4, -0.7, 0.0])
    b_prior = CameraPose(b_true.position_enu_m + error, b_true.enu_from_optical)
    h_pred = predicted_mapping(a, b_prior, K, K, 1.0)
    h_true = predicted_mapping(a, b_true, K, K, 1.0)
    uv_b = rng.uniform([500.0, 400.0], [630.0, 500.0], (14, 2))  # one corner
    uv_a = apply_homography(np.linalg.inv(h_true), uv_b)
    uv_b_seen = uv_b + rng.normal(0.0, 0.3, uv_b.shape)
    shift = tie_shift_m(h_pred, uv_a, uv_b_seen, b_prior, K, 1.0)
    np.testing.assert_allclose(shift, error[:2], atol=0.02)
    h_fit, _ = cv2.findHomography(uv_a, uv_b_seen, 0)
    centre = ground_shift_m(h_pred, h_fit / h_fit[2, 2], b_prior, K, 1.0)
    assert np.linalg.norm(centre - error[:2]) > 2 * np.linalg.norm(shift - error[:2])
    assert tie_shift_m(h_pred, uv_a[:0], uv_b[:0], b_prior, K, 1.0) is None


def test_ground_shift_is_none_when_the_ray_misses_the_plane():
    a = _nadir(0.0, 0.0)
    up = CameraPose(np.array([0.0, 0.0, 40.0]), enu_from_optical_dji(0.0, 30.0, 0.0))
    h = np.eye(3)
    assert ground_shift_m(h, h, up, K, 1.0) is None
    assert intersect_plane(a, K, np.array([[320.0, 256.0]]), 1.0).shape == (1, 3)


def test_consensus_rejects_the_repetition_shift_and_trusts_the_first_of_two():
    good = [np.array([0.10, 0.20]), np.array([0.15, 0.18]), np.array([0.05, 0.25])]
    module_off = np.array([1.12, 0.20])  # one 1 m module east
    value, ok = consensus([*good, module_off], 0.4)
    assert ok == [True, True, True, False]
    np.testing.assert_allclose(value, np.mean(good, axis=0))
    value, ok = consensus([good[0], module_off], 0.4)
    assert ok == [True, False]
    np.testing.assert_allclose(value, good[0])


def test_a_family_merge_moves_only_that_family():
    book = OffsetBook()
    f0, f1 = book.new_family(), book.new_family()
    book.set(1, Offset(np.array([0.0, 0.0]), f0, True))
    book.set(2, Offset(np.array([1.0, 1.0]), f1, True))
    book.set(3, Offset(np.array([2.0, 0.0]), f1, True))
    book.merge(f0, f1, np.array([-1.0, 0.5]))
    assert {book.get(s).family for s in (1, 2, 3)} == {f0}
    np.testing.assert_allclose(book.get(1).en_m, [0.0, 0.0])
    np.testing.assert_allclose(book.get(2).en_m, [0.0, 1.5])
    np.testing.assert_allclose(book.get(3).en_m, [1.0, 0.5])
    book.forget(2)
    assert book.get(2) is None


def test_frontend_offsets_follow_the_true_prior_errors():
    """On a simulated survey the chained offsets are the priors' real footprint errors (relative
    to the family's first image), to a fraction of a 1 m module."""
    sv = simulate(SurveyConfig(layout='dense', seed=11,
                               flight=FlightConfig(strips=2, images_per_strip=5)))
    height = sv.mean_ground_height_m + float(np.mean(
        [sv.prior(i).pose.position_enu_m[2] - p.position_enu_m[2]
         for i, p in enumerate(sv.true_poses)]))  # the priors' datum
    centre = np.array([[(K.width_px - 1) / 2.0, (K.height_px - 1) / 2.0]])
    frontend = Frontend()
    estimated, true = {}, {}
    for i, sim_frame in enumerate(sv.frames()):
        frontend.process(sim_frame.as_frame(), ground_height_m=height)
        offset = frontend._offsets.get(sim_frame.stamp_ns)
        estimated[i] = offset
        true[i] = (intersect_plane(sv.prior(i).pose, K, centre, height + 1.0)
                   - intersect_plane(sv.true_poses[i], K, centre,
                                     sv.mean_ground_height_m + 1.0))[0, :2]
    families = {o.family for o in estimated.values()}
    main = max(families, key=lambda f: sum(o.family == f for o in estimated.values()))
    members = [i for i, o in estimated.items() if o.family == main]
    assert len(members) >= len(sv) - 2
    ref = members[0]
    errors = [np.linalg.norm((estimated[i].en_m - estimated[ref].en_m) - (true[i] - true[ref]))
              for i in members]
    assert np.median(errors) < 0.25
    assert max(errors) < 0.5


def test_two_families_join_only_when_several_images_agree_on_how_they_relate():
    right, module_off = np.array([0.30, -0.10]), np.array([1.32, -0.10])
    # One image (or two) is no decision: each vote carries one image's prior error.
    assert merge_decision([module_off], 0.4, 3) is None
    assert merge_decision([right, right + 0.05], 0.4, 3) is None
    # Three agreeing images decide; a dissenting fourth is outvoted and named.
    value, ok = merge_decision([module_off, right, right + 0.05, right - 0.05], 0.4, 3)
    assert ok == [False, True, True, True]
    np.testing.assert_allclose(value, right)
    # Three against two is no majority yet (twice as many are needed).
    assert merge_decision([right] * 3 + [module_off] * 2, 0.4, 3) is None
    assert merge_decision([module_off], 0.4, 1)[1] == [True]


def test_a_vote_follows_the_merges_of_its_families():
    # off_f1 = off_f0 + d (vote); then family f2 is merged into f1: off_f1 = off_f2 + delta.
    vote = MergeVote(7, family_from=0, family_to=2, d_en_m=np.array([1.0, 0.0]), pairs=[])
    np.testing.assert_allclose(vote.between(2, 0), [-1.0, 0.0])
    assert vote.between(0, 1) is None
    vote.remap(keep=1, other=2, delta_en_m=np.array([0.5, 0.5]))
    # off_f2 = off_f0 + (1, 0) and off_f1 = off_f2 + (0.5, 0.5): off_f1 = off_f0 + (1.5, 0.5).
    assert (vote.family_from, vote.family_to) == (0, 1)
    np.testing.assert_allclose(vote.between(0, 1), [1.5, 0.5])
    vote.remap(keep=1, other=0, delta_en_m=np.array([1.5, 0.5]))
    np.testing.assert_allclose(vote.between(1, 1), [0.0, 0.0])

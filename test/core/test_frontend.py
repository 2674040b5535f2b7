"""The front end on a tiny simulated survey and on bad input (never an exception)."""

from collections import Counter

import numpy as np
import pytest

from pv_thermal_matcher.core.config import FrontendConfig, NeighbourConfig
from pv_thermal_matcher.core.frontend import Frontend
from pv_thermal_matcher.core.types import Frame, TieKind
from pv_thermal_matcher.io.exports import TieRow
from pv_thermal_matcher.sim.evaluate import tie_point_metrics
from pv_thermal_matcher.sim.flight import FlightConfig
from pv_thermal_matcher.sim.survey import SurveyConfig, simulate


@pytest.fixture(scope='module')
def survey():
    sv = simulate(SurveyConfig(layout='dense', seed=5,
                               flight=FlightConfig(strips=2, images_per_strip=2, turn_images=0)))
    return sv, [f.as_frame() for f in sv.frames()]


def _run(frontend, sv, frames, refined=None):
    outs = [frontend.process(f, ground_height_m=sv.mean_ground_height_m, refined_poses=refined)
            for f in frames]
    return outs, [o for out in outs for o in out.observations]


def test_simulated_images_get_precise_line_and_point_tracks(survey):
    sv, frames = survey
    outs, obs = _run(Frontend(), sv, frames)
    assert not any(o.stats.error for o in outs)
    assert outs[0].stats.neighbours == [] and outs[0].observations == ()
    assert len(obs) / len(frames) > 150  # 4 images: the first gets ties only from later ones
    assert {o.kind for o in obs} >= {TieKind.LINE_START, TieKind.LINE_END}
    metrics = tie_point_metrics(sv.truth, [TieRow(o.track_id, o.stamp_ns, o.u_px, o.v_px)
                                           for o in obs])
    assert metrics['pair_precision'] > 0.99
    assert metrics['pairs_across_strips'] > 0
    # Each (track, image) once; stats count the frame's own observations.
    assert max(Counter((o.track_id, o.stamp_ns) for o in obs).values()) == 1
    for out in outs:
        assert out.stats.tie_observations == sum(o.stamp_ns == out.stamp_ns
                                                 for o in out.observations)
        assert out.stats.pv_blocks + out.stats.background_blocks == 6 * 7


def test_line_endpoints_carry_their_segments_direction_and_points_none(survey):
    """Each line endpoint's observation says its segment's direction in its image (the
    adjustment weighs its error along and across the segment apart): the matched segments of
    one track point the same way in every image (nadir, yaw 0 or 180: modulo pi)."""
    sv, frames = survey
    _, obs = _run(Frontend(), sv, frames)
    lines = [o for o in obs if o.kind != TieKind.POINT]
    assert lines and all(np.isfinite(o.line_angle_rad) for o in lines)
    assert all(np.isnan(o.line_angle_rad) for o in obs if o.kind == TieKind.POINT)
    by_track = {}
    for o in lines:
        by_track.setdefault(o.track_id, []).append(o.line_angle_rad)
    spread = [np.degrees(np.ptp(np.angle(np.exp(2j * (np.array(a) - a[0]))) / 2))
              for a in by_track.values() if len(a) > 1]
    assert spread and np.percentile(spread, 95) < 5.0, np.percentile(spread, 95)
    # Both panel edge directions are there: rows and the modules' short edges.
    folded = np.degrees(np.array([o.line_angle_rad for o in lines])) % 180.0
    assert ((folded < 20) | (folded > 160)).sum() > 50 and (abs(folded - 90) < 20).sum() > 50


def test_refined_poses_are_used_for_earlier_images(survey):
    sv, frames = survey
    # The true poses: metres away from the GNSS priors (common offset), which the front end
    # must absorb when it predicts the new image from its prior.
    refined = {f.stamp_ns: sv.truth.pose(f.stamp_ns) for f in frames}
    config = FrontendConfig(neighbours=NeighbourConfig(bias_images=5))
    _, obs = _run(Frontend(config), sv, frames, refined)
    assert len(obs) / len(frames) > 150


def test_sift_baseline_keeps_the_output_contract(survey):
    sv, frames = survey
    outs, obs = _run(Frontend(FrontendConfig(mode='sift_baseline')), sv, frames)
    assert obs and {o.kind for o in obs} == {TieKind.POINT}
    assert all(o.stats.lines_detected == 0 for o in outs)


def test_forget_drops_an_image_from_the_window(survey):
    sv, frames = survey
    fe = Frontend()
    fe.process(frames[0], ground_height_m=sv.mean_ground_height_m)
    fe.forget(frames[0].stamp_ns)
    out = fe.process(frames[1], ground_height_m=sv.mean_ground_height_m)
    assert fe.window_stamps == (frames[1].stamp_ns,)
    assert out.observations == () and out.stats.neighbours == []


@pytest.fixture(scope='module')
def two_strips():
    sv = simulate(SurveyConfig(layout='dense', seed=5,
                               flight=FlightConfig(strips=2, images_per_strip=3, turn_images=0)))
    return sv, [f.as_frame() for f in sv.frames()]


@pytest.mark.parametrize(('strips', 'most', 'kept'), [
    (1, 6, slice(0, 6)),  # the previous strip stays beyond window_images, up to the cap
    (1, 4, slice(2, 6)),  # the cap wins
    (0, 6, slice(3, 6)),  # only the current strip stays
])
def test_window_keeps_the_previous_strip_up_to_its_cap(two_strips, strips, most, kept):
    sv, frames = two_strips
    fe = Frontend(FrontendConfig(neighbours=NeighbourConfig(
        window_images=1, window_strips=strips, window_images_max=most)))
    _run(fe, sv, frames)
    assert fe.window_stamps == tuple(f.stamp_ns for f in frames[kept])


def _like(frame: Frame, image: np.ndarray, encoding: str, stamp_ns: int) -> Frame:
    return Frame(stamp_ns, image, encoding, frame.intrinsics, frame.prior)


@pytest.mark.parametrize(('image', 'encoding'), [
    (np.zeros((512, 640, 3), np.uint8), 'rgb8'),  # blank
    (np.full((512, 640), 33000, np.uint16), 'mono16'),  # uniform
    (np.full((512, 640), 62.0, np.float32), '32FC1'),  # all PV temperature, no texture
    (np.full((512, 640), np.nan, np.float32), '32FC1'),
    (np.zeros((512, 640), np.float64), 'mono8'),  # malformed: wrong dtype
    (np.zeros((3, 3), np.uint8), 'mono8'),  # malformed: too small
])
def test_bad_images_give_no_observations_and_never_raise(survey, image, encoding):
    sv, frames = survey
    fe = Frontend()
    fe.process(frames[0], ground_height_m=sv.mean_ground_height_m)
    out = fe.process(_like(frames[1], image, encoding, frames[1].stamp_ns),
                     ground_height_m=sv.mean_ground_height_m)
    assert out.observations == ()
    assert out.stats.tie_observations == 0


def test_striped_all_pv_and_no_pv_images_do_not_raise(survey):
    sv, frames = survey
    rng = np.random.default_rng(0)
    no_pv = (rng.normal(30.0, 0.5, (512, 640))).astype(np.float32)
    all_pv = np.full((512, 640), 60.0, np.float32)
    all_pv[:, ::40] = 45.0  # module gaps only: pure repetition
    fe = Frontend()
    for i, img in enumerate((no_pv, all_pv, all_pv)):
        out = fe.process(_like(frames[0], img, '32FC1', 1000 + i), ground_height_m=0.0)
        assert out.stats.error == ''
    # A frame whose prior looks at the horizon has no footprint, hence no neighbours.
    assert out.stats.time_total_ms >= 0.0


def test_a_rooftop_array_the_ground_plane_aliases_is_matched_on_its_own_surface():
    """Images 3-9 of this survey look at a rooftop array 6.5 m up: predicted at the ground the
    alignment lands a module off (most pairs wrong). By default the pairs that intersect
    below the ground through the priors are rejected and the images are matched on the
    surface their ties found; the optional plane sweep finds the raised plane too."""
    import dataclasses

    sv = simulate(SurveyConfig(layout='dense', seed=0,
                               flight=FlightConfig(strips=6, images_per_strip=165)))
    frames = [sv.frame(i).as_frame() for i in range(3, 10)]
    ground = float(sv.prior(0).pose.position_enu_m[2] - 40.0)  # the pipeline's start
    base = FrontendConfig()
    configs = {
        'ground plane': dataclasses.replace(
            base, criteria=dataclasses.replace(base.criteria, pair_below_plane_shift_max_m=0.0),
            matching=dataclasses.replace(base.matching, surface_from_neighbours=False)),
        'default': base,
        'sweep': dataclasses.replace(base, matching=dataclasses.replace(
            base.matching, plane_sweep_heights_m=(2.5, 5.0, 7.5, 10.0)))}
    precision, pairs = {}, {}
    for name, config in configs.items():
        frontend = Frontend(config)
        obs = [o for f in frames for o in frontend.process(f, ground_height_m=ground).observations]
        metrics = tie_point_metrics(sv.truth, [TieRow(o.track_id, o.stamp_ns, o.u_px, o.v_px)
                                               for o in obs])
        assert metrics['pairs_on_elevated_structures'] > 0.5 * metrics['pairs']
        precision[name], pairs[name] = metrics['pair_precision'], metrics['pairs']
    # Measured: 23.7 % of 7481 pairs; 99.65 % of 6292; 99.63 % of 6299.
    assert precision['ground plane'] < 0.5
    assert precision['default'] > 0.98 and precision['sweep'] > 0.98
    assert pairs['default'] > 0.8 * pairs['ground plane']  # matched right, not just dropped


def test_a_held_turn_pair_is_accepted_when_a_later_image_closes_the_loop():
    """The first strip-end turn of the utility benchmark survey (seed 0): the first turn image
    aligns to the strip's last image by less than the turn margin. Held, that pair is accepted
    when the second turn image's pairs to both agree with its ground offset."""
    import dataclasses
    from collections import defaultdict

    from pv_thermal_matcher.core.pipeline import PipelineConfig
    from pv_thermal_matcher.sim.scene import scene_preset

    sv = simulate(SurveyConfig(layout='utility', seed=0, flight=FlightConfig(),
                               scene=scene_preset('utility', row_azimuth_deg=215.0)))
    frames = [sv.frame(i).as_frame() for i in range(9, 15)]
    turn = frames[3].stamp_ns  # image 12, the first one on the turn
    assert sv.truth.strips[turn] == -1
    ground = float(sv.prior(0).pose.position_enu_m[2] - PipelineConfig().flight_height_m)
    partners, confirmed = {}, {}
    for loop in (False, True):
        base = FrontendConfig()
        frontend = Frontend(dataclasses.replace(base, matching=dataclasses.replace(
            base.matching, turn_loop_closure=loop)))
        obs = [o for f in frames for o in frontend.process(f, ground_height_m=ground).observations]
        images = defaultdict(set)
        for o in obs:
            images[o.track_id].add(o.stamp_ns)
        partners[loop] = set().union(*(s for s in images.values() if turn in s)) - {turn}
        confirmed[loop] = frontend.held_pairs_confirmed
        metrics = tie_point_metrics(sv.truth, [TieRow(o.track_id, o.stamp_ns, o.u_px, o.v_px)
                                               for o in obs])
        assert metrics['pair_precision'] > 0.995  # 0.9976 / 0.9974 (out of 1697 / 1957 pairs)
    assert confirmed == {False: 0, True: confirmed[True]} and confirmed[True] >= 1
    assert len(partners[True]) >= 2 > len(partners[False])
    assert frames[2].stamp_ns in partners[True]  # the strip's last image


@pytest.mark.parametrize('field, value', [('plane_sweep_heights_m', ('high',)),
                                          ('plane_sweep_heights_m', (500.0,)),
                                          ('align_rotations_deg', ()),
                                          ('chain_offsets', 1),
                                          ('turn_loop_closure', 'no'),
                                          ('offset_predictions', 'yes'),
                                          ('family_merge_votes', 0)])
def test_matching_config_names_a_bad_sweep_or_offset_field(field, value):
    from pv_thermal_matcher.core.config import ConfigError, MatchConfig
    with pytest.raises(ConfigError, match=f'MatchConfig.{field}'):
        MatchConfig(**{field: value})


@pytest.mark.parametrize(('field', 'value'), [
    ('window_images_max', 50),  # below window_images (120)
    ('window_strips', -1),
])
def test_neighbour_config_names_a_bad_window_field(field, value):
    from pv_thermal_matcher.core.config import ConfigError
    with pytest.raises(ConfigError, match=f'NeighbourConfig.{field}'):
        NeighbourConfig(**{field: value})


def test_an_image_without_panels_takes_its_points_from_every_block(survey):
    """Warm soil that the auto-ranged palette renders orange passes the blue rule as PV, but
    has no straight edges: its points come from every block, not from none."""
    import dataclasses

    from synthetic_scenes import ironbow_like, textured

    sv, frames = survey
    soil = ironbow_like((150 + 0.4 * textured(seed=3).astype(np.float32)).astype(np.uint8))
    frame = dataclasses.replace(frames[0], image=soil, encoding='rgb8')
    base = FrontendConfig()
    found = {}
    for lines_min in (0.0, 3.0):
        config = dataclasses.replace(base, blocks=dataclasses.replace(
            base.blocks, lineless_lines_per_pv_block=lines_min))
        stats = Frontend(config).process(frame, ground_height_m=sv.mean_ground_height_m).stats
        assert stats.pv_blocks > 30 and stats.lines_detected < 3 * stats.pv_blocks
        found[lines_min] = stats.points_detected
    assert found[0.0] < 20 < found[3.0]  # measured: 0 and 1500 (max_points)


def test_pairs_between_two_offset_families_wait_until_three_images_agree_on_the_join():
    """Strip 1 (family A) and the images after a broken chain (family B) meet image by image.
    Each new image's pair with A is held with its vote on how B's offsets relate to A's; the
    fourth image makes three agreeing votes against one a module off: the families join, the
    three agreeing pairs' ties enter the tracks and the dissenting one is dropped, counted."""
    import dataclasses
    from types import SimpleNamespace

    from pv_thermal_matcher.core.frontend import _Ties
    from pv_thermal_matcher.core.offsets import Offset
    from pv_thermal_matcher.core.types import FrameStats, NeighbourStats

    base = FrontendConfig()
    frontend = Frontend(dataclasses.replace(base, matching=dataclasses.replace(
        base.matching, family_merge_votes=3)))
    book, tracks = frontend._offsets, frontend._tracks
    fam_a, fam_b = book.new_family(), book.new_family()
    book.set(1, Offset(np.zeros(2), fam_a, measured=True))
    book.set(10, Offset(np.zeros(2), fam_b, measured=True))
    tracks.add_image(1)
    tracks.add_image(10)
    d_true = np.array([0.3, -0.2])  # off_B = off_A + d
    released, votes_seen = {}, []
    for stamp, d_seen in ((11, d_true), (12, d_true + [1.02, 0.0]), (13, d_true + 0.05),
                          (14, d_true - 0.05)):
        tracks.add_image(stamp)
        own = np.array([0.1 * stamp, 0.0])  # the image's offset in B's reference

        def ties(key, stamp=stamp):
            return _Ties([('p', key)], [('p', stamp)], np.zeros((1, 2)), np.ones((1, 2)),
                         [TieKind.POINT], np.full(1, np.nan), np.full(1, np.nan))

        pair_ties = [(SimpleNamespace(stamp_ns=10), ties(10), NeighbourStats(10, 0.8, True)),
                     (SimpleNamespace(stamp_ns=1), ties(1), NeighbourStats(1, 0.5, True))]
        measured = [(0, fam_b, own), (1, fam_a, own - d_seen)]
        joined, voted = frontend._settle_offsets(
            stamp, Offset(own, fam_b, measured=True), measured, pair_ties, FrameStats(stamp))
        assert voted == {1} and not pair_ties[1][1].keys_b  # held, not linked now
        released[stamp] = joined
        votes_seen.append(len(frontend._votes))
        for a, b, t in joined:
            frontend._link_held(a, b, t)
    assert votes_seen == [1, 2, 3, 0]
    assert [len(released[s]) for s in (11, 12, 13, 14)] == [0, 0, 0, 3]
    assert frontend.held_counts()['family_confirmed'] == 3
    assert frontend.held_counts()['family_rejected'] == 1
    assert book.get(1).family == book.get(14).family
    np.testing.assert_allclose(book.get(1).en_m, d_true, atol=0.03)  # now in B's reference
    track = tracks.track_of(1, ('p', 1))
    assert track is not None
    assert all(tracks.track_of(s, ('p', s)) == track for s in (11, 13, 14))
    assert tracks.track_of(12, ('p', 12)) is None

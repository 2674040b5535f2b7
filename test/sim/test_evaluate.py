"""The evaluator: exact correspondences score 1.0, injected whole-module shifts are caught, and
the camera metrics separate a common GNSS offset from internal block geometry."""

import json

import numpy as np
import pytest

from pv_thermal_matcher.cli.evaluate import main as evaluate_main
from pv_thermal_matcher.core.geometry import CameraPose, axis_angle_matrix
from pv_thermal_matcher.io.exports import (
    TieRow,
    camera_rows,
    write_cameras_csv,
    write_tie_points_csv,
)
from pv_thermal_matcher.sim.evaluate import camera_errors, evaluate_run, helmert, pair_correctness
from pv_thermal_matcher.sim.scene import KIND_PANEL


def _exact_pairs(truth, n=200, seed=0):
    """Pairs (stamp_a, uv_a, stamp_b, uv_b, point) of consecutive images seeing one point."""
    rng = np.random.default_rng(seed)
    out = []
    stamps = truth.stamps_ns
    for a, b in zip(stamps[:-1], stamps[1:], strict=True):
        uv = rng.uniform([0, 0], [639, 511], (n, 2))
        pts = truth.raycast(a, uv)
        vis = truth.visible(b, pts)
        uv_b, _ = truth.project(b, pts[vis])
        out += [(a, ua, b, ub, p) for ua, ub, p in zip(uv[vis], uv_b, pts[vis], strict=True)]
    return out


@pytest.fixture(scope='module')
def truth_dir(dense_survey, tmp_path_factory):
    d = tmp_path_factory.mktemp('truth')
    dense_survey.save_truth(d)
    return d


def test_exact_correspondences_score_precision_one(dense_survey, truth_dir, tmp_path):
    pairs = _exact_pairs(dense_survey.truth)
    rows = []
    for k, (a, ua, b, ub, _) in enumerate(pairs):
        rows += [TieRow(k, a, *ua), TieRow(k, b, *ub)]
    write_tie_points_csv(tmp_path / 'tie_points.csv', rows)
    truth = dense_survey.truth
    write_cameras_csv(tmp_path / 'cameras.csv',
                      camera_rows(truth.stamps_ns, [truth.poses[s] for s in truth.stamps_ns],
                                  truth.enu))
    result = evaluate_run(tmp_path, truth_dir, pairs_csv=tmp_path / 'pairs.csv')
    tp = result['tie_points']
    assert len((tmp_path / 'pairs.csv').read_text().splitlines()) == len(pairs) + 1
    assert tp['pair_precision_by_track_length']['2'] == 1.0
    assert tp['pairs'] == len(pairs) > 500
    assert tp['pair_precision'] == 1.0
    assert tp['images_with_tie_points'] == len(truth.poses)
    cam = result['cameras']
    assert cam['position_rmse_absolute']['xyz_m'] < 1e-3
    assert cam['rotation_error_deg']['median'] < 1e-3
    # the baseline carries the GNSS offset of metres, decimetres once it is removed
    base = result['baseline']
    assert base['position_rmse_absolute']['xyz_m'] > 1.0
    assert base['position_rmse_offset_removed']['xyz_m'] < 0.6


def test_one_module_shift_is_caught(dense_survey):
    truth = dense_survey.truth
    pairs = _exact_pairs(truth, seed=1)
    on_panel = [p for p in pairs
                if (truth.surface_id(p[0], p[1][None]) >> 56)[0] == KIND_PANEL]
    a = np.array([p[0] for p in on_panel])
    b = np.array([p[2] for p in on_panel])
    ua = np.array([p[1] for p in on_panel])
    pts = np.array([p[4] for p in on_panel])
    arr = dense_survey.scene.arrays[0]
    pitch = arr.geometry.module_width_m + arr.geometry.module_gap_m
    x_ax, y_ax = arr.axes
    wrong = np.zeros(len(on_panel), dtype=bool)
    wrong[::4] = True  # a quarter shifted by one module along the row, the way repetition fools
    shifted = pts + np.where(wrong[:, None], pitch * x_ax, 0.0)
    ub = np.array([truth.project(s, p[None])[0][0] for s, p in zip(b, shifted, strict=True)])
    correct, err = pair_correctness(truth, a, ua, b, ub)
    assert not correct[wrong].any()
    assert correct[~wrong].all()
    # a whole row pitch across the rows is caught as well
    ub_row = np.array([truth.project(s, (p + arr.geometry.row_pitch_m * y_ax)[None])[0][0]
                       for s, p in zip(b, pts, strict=True)])
    assert not pair_correctness(truth, a, ua, b, ub_row)[0].any()


def test_helmert_recovers_a_similarity():
    rng = np.random.default_rng(3)
    src = rng.normal(0, 50, (30, 3))
    rot = axis_angle_matrix(np.array([0.2, -0.3, 1.0]), 0.4)
    dst = (1.7 * (rot @ src.T)).T + np.array([10.0, -4.0, 2.0])
    s, r, t = helmert(src, dst)
    assert s == pytest.approx(1.7)
    assert np.allclose(r, rot) and np.allclose(t, [10.0, -4.0, 2.0])


def test_common_offset_is_separated_from_internal_geometry(dense_survey):
    truth = dense_survey.truth
    stamps = truth.stamps_ns
    offset = np.array([2.0, -1.0, 3.0])
    noisy = [CameraPose(truth.poses[s].position_enu_m + offset, truth.poses[s].enu_from_optical)
             for s in stamps]
    res = camera_errors(truth, stamps, noisy)
    assert res['position_rmse_absolute']['x_m'] == pytest.approx(2.0)
    assert res['position_rmse_offset_removed']['xyz_m'] < 1e-9
    assert res['position_rmse_helmert']['xyz_m'] < 1e-6


def test_evaluate_cli_writes_json_and_a_table(dense_survey, truth_dir, tmp_path, capsys):
    truth = dense_survey.truth
    write_cameras_csv(tmp_path / 'cameras.csv',
                      camera_rows(truth.stamps_ns, [dense_survey.prior(i).pose
                                                    for i in range(len(dense_survey))],
                                  truth.enu))
    assert evaluate_main([str(tmp_path), '--truth', str(truth_dir), '--json',
                          str(tmp_path / 'eval.json')]) == 0
    out = capsys.readouterr().out
    assert 'after 7-param similarity' in out and 'baseline' in out
    doc = json.loads((tmp_path / 'eval.json').read_text())
    assert doc['cameras']['cameras'] == len(truth.poses)
    assert evaluate_main([str(tmp_path / 'nowhere'), '--truth', str(truth_dir)]) == 2


def test_truth_rebuilt_differently_is_refused(dense_survey, truth_dir, tmp_path):
    import shutil

    from pv_thermal_matcher.core.errors import InputError
    from pv_thermal_matcher.sim.truth import load_truth

    loaded = load_truth(truth_dir)
    assert len(loaded.poses) == len(dense_survey)
    assert loaded.mean_ground_height_m == pytest.approx(dense_survey.mean_ground_height_m)
    bad = tmp_path / 'truth'
    shutil.copytree(truth_dir, bad)
    doc = json.loads((bad / 'scene.json').read_text())
    doc['scene']['terrain_sigma_m'] = 0.0  # what older simulator code would rebuild
    (bad / 'scene.json').write_text(json.dumps(doc))
    with pytest.raises(InputError, match='check points'):
        load_truth(bad)



def test_pairs_on_rooftop_arrays_are_reported_apart():
    """Rooftop arrays stand metres above the terrain, where a plane prediction at the mean ground
    height is off by whole modules: the evaluator reports them apart from ground-level pairs.
    Images 6-7 of this survey look at a building with a rooftop array, 100-101 at ground rows."""
    from pv_thermal_matcher.sim.evaluate import tie_point_metrics
    from pv_thermal_matcher.sim.flight import FlightConfig
    from pv_thermal_matcher.sim.survey import SurveyConfig, simulate
    sv = simulate(SurveyConfig(layout='dense', seed=0,
                               flight=FlightConfig(strips=6, images_per_strip=165)))
    truth, stamps = sv.truth, sv.stamps_ns
    rng = np.random.default_rng(0)
    for i, elevated in ((6, True), (100, False)):
        a, b = int(stamps[i]), int(stamps[i + 1])
        uv = rng.uniform([0, 0], [639, 511], (300, 2))
        pts = truth.raycast(a, uv)
        vis = truth.visible(b, pts)
        uv_b, _ = truth.project(b, pts[vis])
        rows = []
        for k, (ua, ub) in enumerate(zip(uv[vis], uv_b, strict=True)):
            rows += [TieRow(k, a, *ua), TieRow(k, b, *ub)]
        tp = tie_point_metrics(truth, rows)
        assert tp['pair_precision'] == 1.0
        if elevated:
            assert tp['pairs_on_elevated_structures'] > 0.5 * tp['pairs']
            assert tp['pair_precision_on_elevated_structures'] == 1.0
        else:
            assert tp['pairs_on_elevated_structures'] == 0
            assert tp['pair_precision_at_ground_level'] == 1.0

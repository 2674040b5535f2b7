"""process_bag on the committed sample bag: every output written and readable, clear errors."""

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from pv_thermal_matcher.cli.process_bag import main, process_bag
from pv_thermal_matcher.core.errors import BagError
from pv_thermal_matcher.io.exports import read_cameras_csv, read_tie_points_csv
from pv_thermal_matcher.io.mcap_log import read_mcap_log

SAMPLE = Path(__file__).resolve().parents[2] / 'bags' / 'sample'
IMAGES = 6  # enough for tracks, triangulation and the refinement; keeps the test fast


@pytest.fixture(scope='module')
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp('run') / 'out'
    result = process_bag(SAMPLE / 'survey', out, max_images=IMAGES, progress=False)
    return out, result


def test_process_bag_writes_every_output_and_aligns_the_images(run):
    out, result = run
    assert result['images'] == IMAGES
    assert result['aligned'] == IMAGES
    assert not result['truncated']
    for name in ('tie_points.mcap', 'cameras.csv', 'tie_points.csv', 'metashape_reference.csv',
                 'summary.md', 'summary.json', 'frame_stats.csv', 'colmap/cameras.txt',
                 'colmap/images.txt', 'colmap/points3D.txt'):
        assert (out / name).is_file(), name
    cams = read_cameras_csv(out / 'cameras.csv')
    ties = read_tie_points_csv(out / 'tie_points.csv')
    assert len(cams) == IMAGES
    assert len(ties) == result['tie_points_csv_rows'] > 100 * IMAGES
    stamps = {c.stamp_ns for c in cams}
    assert {t.stamp_ns for t in ties} <= stamps
    summary = json.loads((out / 'summary.json').read_text())
    assert summary['images_aligned'] == IMAGES
    assert 0 < summary['observations_used'] <= summary['observations_total']
    # Adjustments stay within the GNSS error (metres would mean a block off its GNSS).
    assert max(summary['adjustment_rms_m']) < 1.0
    assert 'Aligned images' in (out / 'summary.md').read_text()
    priors = read_cameras_csv(out / 'priors.csv')
    assert {p.stamp_ns for p in priors} == stamps
    html = (out / 'report.html').read_text()
    assert html.count('data:image/png;base64,') >= 4 and str(IMAGES) in html


def test_cameras_are_close_to_the_truth_after_a_similarity(run):
    from pv_thermal_matcher.sim.evaluate import evaluate_run

    out, _ = run
    report = evaluate_run(out, SAMPLE / 'truth')
    cams = report['cameras']
    assert cams['cameras'] == IMAGES
    helmert = cams['position_rmse_helmert']
    assert max(helmert['x_m'], helmert['y_m'], helmert['z_m']) < 0.1, helmert
    # The block stays on its GNSS: the absolute error is the GNSS's, not worse.
    assert cams['position_rmse_absolute']['z_m'] < 1.2 * report['baseline'][
        'position_rmse_absolute']['z_m'] + 0.1
    assert report['tie_points']['pair_precision'] > 0.9


def test_refine_ties_from_the_run_stays_and_exact_ties_from_the_truth_stay_true(run):
    # bench/refine_ties.py on the run's CSVs: the last refinement again from the run's own
    # cameras on its kept observations ends where the run did, and exact ties refined from the
    # truth poses stay at the truth (the cost's minimum is there when the ties are).
    import sys

    from pv_thermal_matcher.sim.evaluate import evaluate_run
    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / 'bench'))
    import refine_ties

    out, _ = run
    own = evaluate_run(out, SAMPLE / 'truth')['cameras']['position_rmse_helmert']
    common = dict(images=0, noise_px=0.01, wrong_m=0.25, smoother={}, seed=1)
    again = refine_ties.run(out, SAMPLE / 'truth', 'raw', start='run', **common)
    assert again['start'] == 'run' and not again['restarted']
    assert again['aligned'] == IMAGES
    for axis in ('x_m', 'y_m', 'z_m'):
        assert abs(again['position_rmse_helmert'][axis] - own[axis]) < 0.005, (again, own)
    exact = refine_ties.run(out, SAMPLE / 'truth', 'perfect', start='truth', **common)
    assert exact['position_rmse_helmert']['xyz_m'] < 0.02, exact
    assert exact['residual_rms_px'] < 0.1 and exact['truth_residual_rms_px'] < 0.1, exact


def test_tie_points_mcap_holds_the_frame_outputs_and_the_final_survey(run):
    out, _ = run
    messages, complete = read_mcap_log(out / 'tie_points.mcap')
    assert complete
    types = {m.typename for m in messages}
    assert 'pv_thermal_msgs/msg/TiePointArray' in types
    assert 'pv_thermal_msgs/msg/FrameStats' in types
    stats = [m for m in messages if m.typename == 'pv_thermal_msgs/msg/FrameStats']
    assert len(stats) >= IMAGES


def test_line_endpoints_carry_their_segment_direction_in_the_csv_and_the_mcap(run):
    from pv_thermal_matcher.io import encode

    out, _ = run
    messages, _ = read_mcap_log(out / 'tie_points.mcap')
    topic = encode.DEFAULT_OUTPUT_TOPICS['final_tie_points'][0]
    (final,) = [encode.deserialize(m.data, encode.TIE_POINT_ARRAY) for m in messages
                if m.topic == topic]
    kinds = {tp.track_id: tp.kind for tp in final.tie_points}
    angles = {(tp.track_id, o.stamp.sec * 10**9 + o.stamp.nanosec): o.line_angle_rad
              for tp in final.tie_points for o in tp.observations}
    rows = read_tie_points_csv(out / 'tie_points.csv')
    line = np.array([kinds[r.track_id] != 0 for r in rows])
    csv_angle = np.array([r.line_angle_rad for r in rows])
    assert line.mean() > 0.5  # the sample's first images see PV only: endpoints, no points
    assert np.isnan(csv_angle[~line]).all()
    assert np.isfinite(csv_angle[line]).all()
    assert (csv_angle[line] >= 0).all() and (csv_angle[line] < np.pi).all()
    # The message's float32 carries the CSV's value (written to 1e-5 rad).
    msg_angle = np.array([angles[(r.track_id, r.stamp_ns)] for r in rows])
    np.testing.assert_allclose(msg_angle[line], csv_angle[line], atol=1e-5)
    assert np.isnan(msg_angle[~line]).all()


def test_colmap_model_loads_in_colmap_with_the_right_poses(run):
    pycolmap = pytest.importorskip('pycolmap')
    out, result = run
    rec = pycolmap.Reconstruction(str(out / 'colmap'))
    assert rec.num_reg_images() == result['colmap_images'] == IMAGES
    assert rec.num_points3D() == result['colmap_points'] > 100
    # Mean reprojection error computed by COLMAP itself from our poses, points and pixels.
    assert rec.compute_mean_reprojection_error() < 2.0
    cams = {c.stamp_ns: c for c in read_cameras_csv(out / 'cameras.csv')}
    for image in rec.images.values():
        centre = image.projection_center()
        assert np.all(np.isfinite(centre))
        assert int(image.name.split('.')[0]) in cams


def test_metashape_reference_has_nadir_pitch_and_geodetic_positions(run):
    out, _ = run
    with open(out / 'metashape_reference.csv') as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ['label', 'latitude', 'longitude', 'altitude', 'yaw', 'pitch', 'roll']
    assert len(rows) == IMAGES
    for r in rows:
        assert abs(float(r['pitch'])) < 5.0  # nadir is pitch 0 in Metashape's convention
        assert abs(float(r['latitude']) - 23.25) < 0.01


def test_a_bag_without_the_needed_topics_names_them(tmp_path):
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    t = store.types
    bag = tmp_path / 'gnss_only'
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection('/gnss/fix', 'sensor_msgs/msg/NavSatFix', typestore=store)
        msg = t['sensor_msgs/msg/NavSatFix'](
            header=t['std_msgs/msg/Header'](stamp=t['builtin_interfaces/msg/Time'](sec=1,
                                                                                  nanosec=0),
                                            frame_id='gnss'),
            status=t['sensor_msgs/msg/NavSatStatus'](status=0, service=1), latitude=23.25,
            longitude=113.27, altitude=50.0, position_covariance=np.eye(3).reshape(9),
            position_covariance_type=2)
        w.write(conn, 1_000_000_000, store.serialize_cdr(msg, 'sensor_msgs/msg/NavSatFix'))
    with pytest.raises(BagError, match='/thermal/camera_info') as err:
        process_bag(bag, tmp_path / 'out', progress=False)
    assert '/thermal/attitude' in str(err.value) and '/thermal/image_raw' in str(err.value)


def test_unreadable_and_missing_bags_are_clear_errors(tmp_path, capsys):
    assert main([str(tmp_path / 'nope.mcap'), '-o', str(tmp_path / 'o1'), '--no-progress']) == 2
    assert 'no such bag' in capsys.readouterr().err
    junk = tmp_path / 'junk.mcap'
    junk.write_bytes(b'not an mcap file at all' * 10)
    assert main([str(junk), '-o', str(tmp_path / 'o2'), '--no-progress']) == 2
    assert 'process_bag:' in capsys.readouterr().err


def test_a_truncated_bag_is_processed_up_to_the_break_and_says_so(tmp_path):
    src = SAMPLE / 'survey' / 'survey.mcap'
    cut = tmp_path / 'cut.mcap'
    data = src.read_bytes()
    cut.write_bytes(data[: int(len(data) * 0.9)])  # the first 1 MiB chunk survives
    result = process_bag(cut, tmp_path / 'out', progress=False)
    assert result['truncated']
    assert 'truncated' in result['truncation']
    assert 2 <= result['images'] < 14
    summary = json.loads((tmp_path / 'out' / 'summary.json').read_text())
    assert summary['truncated'] and 'truncated' in summary['note']


def test_existing_outputs_are_never_overwritten(tmp_path, run):
    out, _ = run
    copy = tmp_path / 'copy'
    shutil.copytree(out, copy)
    with pytest.raises(BagError, match='not overwriting'):
        process_bag(SAMPLE / 'survey', copy, max_images=2, progress=False)


def test_the_node_parameter_file_configures_the_bag_processor(tmp_path):
    from pv_thermal_matcher.cli.process_bag import _configs, load_params
    from pv_thermal_matcher.core.errors import ConfigError

    repo = Path(__file__).resolve().parents[2]
    values = load_params(repo / 'config' / 'matcher.yaml')
    pipeline, sync = _configs({**values, 'smoother.window_images': 2, 'sync.max_wait_s': 1.5})
    assert pipeline.smoother.window_images == 2 and sync.max_wait_s == 1.5
    bad = tmp_path / 'bad.yaml'
    bad.write_text('matcher_node:\n  ros__parameters:\n    smoother.no_such_field: 1\n')
    with pytest.raises(ConfigError, match='no_such_field'):
        _configs(load_params(bad))


def test_the_second_pass_reads_the_bag_again_and_links_the_pairs_the_window_missed(tmp_path):
    # The whole sample (two strips of 6 and a turn) through a 3-image window: the second
    # strip's later images never meet the first strip's beside them.
    out = tmp_path / 'out'
    result = process_bag(SAMPLE / 'survey', out, progress=False,
                         params={'frontend.neighbours.window_images': 3})
    d = result['densify']
    assert d['candidate_pairs'] >= 2 and d['linked_pairs'] >= 2 and d['errors'] == 0
    # The bag read again gives the same features: the ties find the first pass's tracks.
    assert d['merged'] + d['extended'] > 0
    assert result['aligned'] == result['images'] == 14
    held = result['held_pairs']  # what became of the held turn and family pairs
    assert set(held) == {'turn_confirmed', 'turn_expired', 'family_confirmed',
                         'family_rejected', 'family_expired'}
    assert all(isinstance(n, int) and n >= 0 for n in held.values())
    summary = json.loads((out / 'summary.json').read_text())
    assert 'second pass' in summary['note']

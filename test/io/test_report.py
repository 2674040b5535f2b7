"""The HTML report: written from a tiny exact run, it holds its pictures and its numbers."""

import base64
import re

import numpy as np
import pytest

from pv_thermal_matcher.core.errors import InputError
from pv_thermal_matcher.core.geometry import (
    CameraIntrinsics,
    CameraPose,
    EnuFrame,
    enu_from_optical_dji,
)
from pv_thermal_matcher.core.types import FrameStats
from pv_thermal_matcher.io import exports
from pv_thermal_matcher.io.frame_stats_csv import write_frame_stats_csv
from pv_thermal_matcher.io.report import load_run, triangulate_tracks, write_report

ENU = EnuFrame(23.25, 113.27, 10.0)
T0_NS = 1_781_492_400_000_000_000


def _tiny_run(run_dir, *, n_strips=2, per_strip=5, seed=0):
    """Nadir cameras at 40 m over flat ground, exact tie points; priors offset by ~1 m."""
    rng = np.random.default_rng(seed)
    intr = CameraIntrinsics()
    stamps, poses = [], []
    for s in range(n_strips):
        for k in range(per_strip):
            north = 4.0 * k if s % 2 == 0 else 4.0 * (per_strip - 1 - k)
            stamps.append(T0_NS + len(stamps) * 1_000_000_000)
            poses.append(CameraPose([12.0 * s, north, 40.0],
                                    enu_from_optical_dji(0.0, -90.0, 180.0 * (s % 2))))
    ground = np.column_stack([rng.uniform(-8, 20, 400), rng.uniform(-8, 24, 400),
                              rng.uniform(0.0, 2.0, 400)])
    ties = []
    for track_id, point in enumerate(ground):
        for stamp, pose in zip(stamps, poses, strict=True):
            uv, _ = pose.project(point[None], intr)
            if intr.contains(uv)[0]:
                ties.append(exports.TieRow(track_id, stamp, float(uv[0, 0]), float(uv[0, 1])))
    run_dir.mkdir(parents=True, exist_ok=True)
    exports.write_cameras_csv(run_dir / 'cameras.csv', exports.camera_rows(stamps, poses, ENU))
    exports.write_tie_points_csv(run_dir / 'tie_points.csv', ties)
    offset = np.array([0.8, -0.5, 1.2])
    priors = [CameraPose(p.position_enu_m + offset + rng.normal(0, 0.05, 3), p.enu_from_optical)
              for p in poses]
    exports.write_cameras_csv(run_dir / 'priors.csv', exports.camera_rows(stamps, priors, ENU))
    stats = [FrameStats(stamp_ns=s, tie_observations=sum(t.stamp_ns == s for t in ties),
                        rejected_length=3, rejected_slope=i, aligned=True, time_lines_ms=30.0,
                        time_points_ms=80.0, time_total_ms=150.0 + i)
             for i, s in enumerate(stamps)]
    write_frame_stats_csv(run_dir / 'frame_stats.csv', stats)
    return stamps, ground, ties


def test_triangulation_of_exact_ties_recovers_the_points(tmp_path):
    _, ground, _ = _tiny_run(tmp_path / 'run')
    tri = triangulate_tracks(load_run(tmp_path / 'run'))
    assert len(tri.track_ids) > 300
    # The run's ENU origin is its first prior, not the simulation's: compare up to that shift.
    shift = np.median(tri.points_enu_m - ground[tri.track_ids], axis=0)
    err = np.linalg.norm(tri.points_enu_m - ground[tri.track_ids] - shift, axis=1)
    assert np.percentile(err, 99) < 0.01
    assert np.abs(tri.residual_uv_px).max() < 0.01  # exports keep 1e-3 px


def test_report_holds_pictures_numbers_and_comparison(tmp_path):
    stamps, _, ties = _tiny_run(tmp_path / 'run')
    comparison = [{'method': 'ours', 'pair precision': '99.9 %', 'peak MB': 812},
                  {'method': 'COLMAP', 'pair precision': '21.0 %', 'peak MB': 1650}]
    out = tmp_path / 'report' / 'report.html'
    numbers = write_report(tmp_path / 'run', out, comparison=comparison,
                           png_dir=tmp_path / 'png', title='tiny run')
    text = out.read_text()
    images = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', text)
    assert len(images) == 6  # trajectory, adjustment, cloud, residuals, per image, timings
    assert all(base64.b64decode(i)[:8] == b'\x89PNG\r\n\x1a\n' for i in images)
    assert sorted(p.name for p in (tmp_path / 'png').iterdir()) == [
        'adjustment.png', 'cloud.png', 'per_image.png', 'residuals.png', 'timings.png',
        'trajectory.png']
    assert numbers['images aligned'] == len(stamps) and numbers['observations'] == len(ties)
    x, y, z = map(float, numbers['RMS adjustment vs GNSS X/Y/Z (cm)'].split('/'))
    assert 70 < x < 90 and 40 < y < 60 and 110 < z < 130  # the 0.8/-0.5/1.2 m prior offset
    assert numbers['time per image p50/p95 (ms)'] == '154/159'
    for needle in ('tiny run', f'{len(ties):,}', '21.0 %', '1,650', 'COLMAP',
                   'length ratio', 'RMS adjustment vs GNSS'):
        assert needle in text, needle
    assert 'http' not in text.replace('http-equiv', '')  # self-contained: nothing fetched


def test_report_of_a_run_without_cameras_says_so(tmp_path):
    (tmp_path / 'empty').mkdir()
    with pytest.raises(InputError, match='no cameras.csv'):
        write_report(tmp_path / 'empty', tmp_path / 'r.html')


def test_report_with_truth_adds_camera_errors(tmp_path):
    stamps, _, _ = _tiny_run(tmp_path / 'run')
    truth = tmp_path / 'truth'
    truth.mkdir()
    (truth / 'cameras.csv').write_text((tmp_path / 'run' / 'cameras.csv').read_text())
    numbers = write_report(tmp_path / 'run', tmp_path / 'r.html', truth_dir=truth)
    assert numbers['camera error vs truth X/Y/Z (m)'] == '0.000/0.000/0.000'


def test_linked_report_and_markdown_twin_point_at_the_pngs(tmp_path):
    _tiny_run(tmp_path / 'run')
    docs = tmp_path / 'docs'
    write_report(tmp_path / 'run', docs / 'report.html', png_dir=docs, embed=False,
                 markdown=docs / 'README.md', comparison=[{'method': 'ours', 'aligned': '10/10'}])
    text = (docs / 'report.html').read_text()
    assert 'base64' not in text and 'src="trajectory.png"' in text
    md = (docs / 'README.md').read_text()
    assert '![cloud](cloud.png)' in md and '| ours | 10/10 |' in md
    with pytest.raises(InputError, match='need png_dir'):
        write_report(tmp_path / 'run', docs / 'r.html', embed=False)

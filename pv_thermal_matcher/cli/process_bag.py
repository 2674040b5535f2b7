"""process_bag BAG -o OUT: the node's pipeline, offline and deterministic, on a recorded bag.

Reads the survey topics of :mod:`pv_thermal_matcher.io.bags` (an ``.mcap`` file or a rosbag2
folder; no DDS), decodes them (``io.decode``), assembles frames with the GNSS/attitude
interpolated to the image stamps (``core.sync.FrameAssembler``, which also owns the ENU origin),
runs :class:`~pv_thermal_matcher.core.pipeline.Pipeline` image by
image and its global refinement, and writes into OUT:

* ``tie_points.mcap``: the pv_thermal_msgs outputs per image and the final tie points and camera
  poses, a ROS 2 MCAP (:class:`~pv_thermal_matcher.io.mcap_log.McapLog`);
* ``cameras.csv`` and ``tie_points.csv``: the export contract (``io.exports``);
* ``colmap/``: COLMAP text model (cameras.txt, images.txt, points3D.txt);
* ``metashape_reference.csv``: label, latitude, longitude, altitude, yaw, pitch, roll;
* ``summary.md`` / ``summary.json``: the paper's Table 2 for this run; ``frame_stats.csv``;
* ``priors.csv``: the GNSS/attitude prior of every image (cameras.csv columns), the baseline;
* ``report.html``: a self-contained report with pictures (``io.report``).

A bag it cannot read, or one without the needed topics, is an error naming what is missing
(exit 2). A truncated bag is processed up to the break, the outputs are written, and the summary
and the exit message say so (exit 0).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Any

OUTPUT_FILES = ('tie_points.mcap', 'cameras.csv', 'tie_points.csv', 'metashape_reference.csv',
                'summary.md', 'summary.json', 'frame_stats.csv', 'colmap', 'priors.csv',
                'report.html')


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog='process_bag', description=__doc__.splitlines()[0])
    p.add_argument('bag', type=Path, help='survey bag: .mcap file or rosbag2 folder')
    p.add_argument('-o', '--output', required=True, type=Path, metavar='OUT',
                   help='output folder (created; existing outputs are never overwritten)')
    p.add_argument('--params', type=Path, default=None, metavar='YAML',
                   help='ROS parameter file (config/matcher.yaml layout); the pipeline and '
                        'sync parameters in it are used')
    p.add_argument('--max-images', type=int, default=0, help='stop after N images (0: all)')
    p.add_argument('--no-refinement', action='store_true',
                   help='skip the global refinement (export the incremental solution)')
    p.add_argument('--no-progress', action='store_true', help='no progress bar')
    return p


def load_params(path: Path | None) -> dict[str, Any]:
    """Flat parameter values of a ROS 2 parameter YAML (first node's ``ros__parameters``)."""
    if path is None:
        return {}
    import yaml

    from ..core.errors import ConfigError

    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        msg = f'cannot read parameter file {path}: {exc}'
        raise ConfigError(msg) from None
    if not isinstance(data, dict):
        msg = f'{path}: not a ROS parameter file'
        raise ConfigError(msg)
    for node in data.values():
        if isinstance(node, dict) and isinstance(node.get('ros__parameters'), dict):
            return dict(node['ros__parameters'])
    msg = f'{path}: no <node>: ros__parameters: section'
    raise ConfigError(msg)


def _configs(values: dict[str, Any]) -> tuple[Any, Any]:
    from ..core.config import SyncConfig, unflatten
    from ..core.pipeline import PipelineConfig

    pipeline_names = {k: v for k, v in values.items() if k.split('.')[0] in
                      {f for f in PipelineConfig.__dataclass_fields__}}
    sync_names = {k[len('sync.'):]: v for k, v in values.items() if k.startswith('sync.')}
    return unflatten(PipelineConfig, pipeline_names), unflatten(SyncConfig, sync_names)


def _feed(assembler: Any, m: Any) -> list[Any] | None:
    """One bag message into a FrameAssembler -> the frames it completed; None when the message
    could not be decoded (a drop the assembler counts)."""
    from ..core.errors import InputError
    from ..io import bags, decode

    a = assembler
    try:
        if m.topic in (bags.TOPIC_IMAGE, bags.TOPIC_IMAGE_COMPRESSED):
            image, enc = (decode.image_from_msg(m.message) if m.topic == bags.TOPIC_IMAGE
                          else decode.image_from_compressed_msg(m.message))
            return a.add_image(decode.header_stamp_ns(m.message, 'image'), image, enc,
                               decode.header_frame_id(m.message) or 'thermal_optical')
        if m.topic == bags.TOPIC_CAMERA_INFO:
            return a.set_intrinsics(decode.intrinsics_from_camera_info_msg(m.message))
        if m.topic == bags.TOPIC_GNSS:
            return a.add_fix(decode.gnss_fix_from_msg(m.message))
        if m.topic == bags.TOPIC_ATTITUDE:
            return a.add_attitude(decode.attitude_from_quaternion_msg(m.message))
    except InputError as exc:
        a.count_drop(m.log_time_ns, f'{m.topic} decode', str(exc))
        return None
    return []


class _Run:
    """One bag through decode -> FrameAssembler -> Pipeline, with the MCAP log."""

    def __init__(self, pipeline_config: Any, sync_config: Any, log: Any) -> None:
        from ..core.pipeline import Pipeline
        from ..core.sync import FrameAssembler

        self.pipeline = Pipeline(pipeline_config)
        self.assembler = FrameAssembler(sync_config)
        self.log = log
        self.prior_poses: dict[int, Any] = {}  # stamp_ns -> the image's GNSS/attitude CameraPose
        self.intrinsics: dict[int, Any] = {}
        self.images = 0
        self.decode_errors = 0
        self.last_ns = 0
        self.tie_points_total = 0  # the smoother's counts, kept when finish() has released it
        self.observations_total = 0

    def feed(self, m: Any) -> list[Any]:
        """One bag message -> the frames it completed (decode errors are counted drops)."""
        frames = _feed(self.assembler, m)
        if frames is None:
            self.decode_errors += 1
            return []
        return frames

    def process(self, frame: Any) -> None:
        result = self.pipeline.process(frame)
        self.prior_poses[frame.stamp_ns] = frame.prior.pose
        self.intrinsics[frame.stamp_ns] = frame.intrinsics
        self.images += 1
        self.last_ns = max(self.last_ns, frame.stamp_ns)
        self.log.write_frame_result(result)


def _frames_again(bag: Path, sync_config: Any, max_images: int, progress: bool) -> Any:
    """The bag's frames once more, assembled as in the first pass (the guided second pass)."""
    from tqdm import tqdm

    from ..core.sync import FrameAssembler
    from ..io.bags import BagReader

    assembler = FrameAssembler(sync_config)
    images = 0
    with tqdm(unit='img', disable=not progress, desc='second pass') as bar:
        for m in BagReader(bag):
            for frame in _feed(assembler, m) or ():
                yield frame
                images += 1
                bar.update(1)
            if max_images and images >= max_images:
                return
        yield from assembler.flush()


def _write_exports(out: Path, run: _Run, survey: Any, *, refinement_s: float, truncated: bool,
                   note: str) -> dict[str, Any]:
    from ..io.colmap import write_colmap_text
    from ..io.exports import camera_rows, iter_tie_rows, write_cameras_csv, write_tie_points_csv
    from ..io.frame_stats_csv import write_frame_stats_csv
    from ..io.metashape import write_metashape_reference
    from ..io.report import write_report
    from ..io.report_table import format_table, summarize, write_summary

    enu = run.assembler.origin
    aligned = [c for c in survey.cameras if c.aligned]
    n_cams = n_ties = n_meta = 0
    if enu is not None:
        n_cams = write_cameras_csv(out / 'cameras.csv', camera_rows(
            [c.stamp_ns for c in aligned], [c.pose for c in aligned], enu))
        n_meta = write_metashape_reference(out / 'metashape_reference.csv', survey.cameras, enu)
        stamps = sorted(run.prior_poses)
        write_cameras_csv(out / 'priors.csv', camera_rows(
            stamps, [run.prior_poses[t] for t in stamps], enu))
    n_ties = write_tie_points_csv(out / 'tie_points.csv', iter_tie_rows(survey.tie_points))
    n_img, n_pts = write_colmap_text(out / 'colmap', survey.cameras, survey.tie_points,
                                     run.intrinsics) if run.intrinsics else (0, 0)
    write_frame_stats_csv(out / 'frame_stats.csv', survey.frame_stats)
    prior_positions = {t: pose.position_enu_m for t, pose in run.prior_poses.items()}
    summary = summarize(survey, prior_positions,
                        tie_points_total=run.tie_points_total,
                        observations_total=run.observations_total, refinement_s=refinement_s,
                        truncated=truncated, note=note)
    write_summary(out, summary)
    print(format_table(summary), file=sys.stderr)
    intrinsics = next(iter(run.intrinsics.values()), None)
    write_report(out, out / 'report.html', intrinsics=intrinsics,
                 title=f'pv_thermal_matcher: {out.name}', note=note)
    return {'cameras_csv_rows': n_cams, 'tie_points_csv_rows': n_ties,
            'metashape_rows': n_meta, 'colmap_images': n_img, 'colmap_points': n_pts}


def process_bag(bag: Path, out: Path, *, params: dict[str, Any] | None = None,
                max_images: int = 0, refinement: bool = True, progress: bool = True
                ) -> dict[str, Any]:
    """Process one bag into ``out``; returns the run's numbers. Raises BagError / ConfigError."""
    from tqdm import tqdm

    from ..core.config import replace
    from ..core.errors import BagError
    from ..io.bags import SURVEY_TOPICS, BagReader, missing_topics
    from ..io.mcap_log import McapLog

    if not bag.exists():
        msg = f'{bag}: no such bag (an .mcap file or a rosbag2 folder)'
        raise BagError(msg)
    pipeline_config, sync_config = _configs(params or {})
    if not refinement:
        pipeline_config = replace(pipeline_config, smoother=replace(pipeline_config.smoother,
                                                                    global_refinement=False))
    existing = [n for n in OUTPUT_FILES if (out / n).exists()]
    if existing:
        msg = f'{out} already holds outputs ({", ".join(existing)}), not overwriting'
        raise BagError(msg)
    reader = BagReader(bag)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with McapLog(out / 'tie_points.mcap') as log:
        run = _Run(pipeline_config, sync_config, log)
        checked = False
        with tqdm(unit='img', disable=not progress, desc='process_bag') as bar:
            for m in reader:
                if not checked:
                    # The summary (when the file has one) lists every channel up front.
                    missing = missing_topics(reader.topics, SURVEY_TOPICS) if reader.topics \
                        else []
                    if missing:
                        have = ', '.join(sorted(reader.topics)) or 'none'
                        msg = f'{bag}: missing topic(s) {", ".join(missing)} (the bag has: {have})'
                        raise BagError(msg)
                    checked = True
                for frame in run.feed(m):
                    run.process(frame)
                    bar.update(1)
                if max_images and run.images >= max_images:
                    break
            if not (max_images and run.images >= max_images):
                for frame in run.assembler.flush():
                    run.process(frame)
                    bar.update(1)
        missing = missing_topics(reader.topics, SURVEY_TOPICS)
        if missing and not reader.truncated:
            have = ', '.join(sorted(reader.topics)) or 'none'
            msg = f'{bag}: missing topic(s) {", ".join(missing)} (the bag has: {have})'
            raise BagError(msg)
        if run.images == 0:
            why = reader.error or 'no image could be matched with GNSS and attitude'
            msg = f'{bag}: no frames to process ({why}; drops: {dict(run.assembler.drops)})'
            raise BagError(msg)
        incremental_s = time.perf_counter() - t0
        t1 = time.perf_counter()
        survey = run.pipeline.finish(
            revisit=lambda: _frames_again(bag, sync_config, max_images, progress))
        refinement_s = time.perf_counter() - t1
        log.write_survey_result(survey, log_time_ns=run.last_ns)
    run.tie_points_total = run.pipeline.smoother.track_count
    run.observations_total, _ = run.pipeline.smoother.observation_counts()
    run.pipeline.release()  # the exports need only the survey
    notes = [f'bag truncated: {reader.error}'] if reader.truncated else []
    ds = run.pipeline.densify_stats
    if ds is not None and ds.skipped:
        notes.append(f'second pass skipped: {ds.skipped}')
    elif ds is not None:
        notes.append(f'second pass (guided by the refined block): {ds.linked_pairs} of '
                     f'{ds.candidate_pairs} unmatched overlapping pairs linked, '
                     f'{ds.linked_ties} ties ({ds.merged} track merges), {ds.time_s:.0f} s')
    if ds is not None and ds.detached_after_runs:
        notes.append(f'cut loose for good: {ds.detached_after_runs} runs of images off the GNSS '
                     f'against their neighbours ({ds.detached_after_images} images)')
    if ds is not None and ds.free_end_runs:
        note = (f'predicted with their tied side\'s attitude bias: {ds.free_end_runs} free '
                f'strip ends ({ds.free_end_images} images)')
        if ds.free_end_pairs:
            note += (f', {ds.rejected_free_end} of their {ds.free_end_pairs} matched pairs '
                     f'dropped (the block\'s own poses matched them elsewhere)')
        notes.append(note)
    if ds is not None and ds.rematch_predicted:
        notes.append(f'matched again after the cut: {ds.rematch_linked_pairs} pairs of '
                     f'{ds.rematch_predicted} unaligned images linked')
    dcfg = run.pipeline.config.densify
    if ds is not None and ds.detach_limit_m > dcfg.detach_deviation_min_m:
        notes.append(f'run detector\'s limit raised to {ds.detach_limit_m:.2f} m '
                     f'({dcfg.detach_deviation_factor:g} x the block\'s median deviation from '
                     f'the GNSS)')
    if ds is not None and ds.split_tracks:
        notes.append(f'split: {ds.split_tracks} tracks of {ds.split_pairs} image pairs tied '
                     f'against the GNSS (> {ds.split_limit_m:.2f} m)')
    probe = run.pipeline.flight_height_probe
    if probe is not None and probe.applied:
        notes.append(f'flight height measured from the first pairs: {probe.measured_m:.1f} m '
                     f'(flight_height_m {run.pipeline.config.flight_height_m:g} m not used)')
    held = run.pipeline.frontend.held_counts()
    lost = held['turn_expired'] + held['family_rejected'] + held['family_expired']
    if lost:
        notes.append(f'held pairs dropped: {held["turn_expired"]} turn pairs no loop confirmed, '
                     f'{held["family_rejected"]} pairs against their families\' join and '
                     f'{held["family_expired"]} left the window before a join')
    note = '; '.join(notes)
    exports = _write_exports(out, run, survey, refinement_s=refinement_s,
                             truncated=reader.truncated, note=note)
    return {'bag': str(bag), 'output': str(out), 'images': run.images,
            'aligned': sum(c.aligned for c in survey.cameras), 'truncated': reader.truncated,
            'truncation': reader.error, 'drops': dict(run.assembler.drops),
            'frame_errors': run.pipeline.errors, 'incremental_s': round(incremental_s, 2),
            'refinement_s': round(refinement_s, 2),
            'densify': None if ds is None else ds.as_dict(),
            'flight_height_probe': None if probe is None else dataclasses.asdict(probe),
            'held_pairs': held, **exports}


def main(args: list[str] | None = None) -> int:
    from ..core.errors import PvThermalError

    ns = _parser().parse_args(args)
    try:
        result = process_bag(ns.bag, ns.output, params=load_params(ns.params),
                             max_images=ns.max_images, refinement=not ns.no_refinement,
                             progress=not ns.no_progress)
    except PvThermalError as exc:
        print(f'process_bag: {exc}', file=sys.stderr)
        return 2
    if result['truncated']:
        print(f'process_bag: {result["truncation"]}; processed {result["images"]} images up to '
              'the break', file=sys.stderr)
    print(json.dumps(result))
    return 0


if __name__ == '__main__':
    sys.exit(main())

"""Matching front end on simulated surveys: the numbers of issue 4, ours beside the SIFT baseline.

For each survey (``default``: the simulator's default dense station; ``utility``: utility-scale
row spacing with the rows rotated against the flight lines) and each mode (``ours``: points +
lines + criteria; ``sift``: ``FrontendConfig(mode='sift_baseline')``, the paper's SIFT row;
``pipeline``: the whole Pipeline that process_bag runs, the ``ours`` front end plus the
smoother's rejections, the global refinement and the guided second pass, scored on its final
tie points: the product's ties) the frontend runs frame by frame on the simulator's images
with the simulator's PRIOR poses (noisy GNSS/attitude; the true poses are used only by the
evaluator) and the ground height the pipeline starts from (first prior altitude minus the
flight height, in the priors' datum). Each run writes
``tie_points.csv`` and ``cameras.csv`` (prior poses) into ``OUT/<survey>/<mode>/``, the truth into
``OUT/<survey>/truth/``, and is scored by ``sim.evaluate.evaluate_run``.

The table: pair precision (all, across strips), observations per image, images tied to >= 2
other images (by shared tracks) and to an image of another strip, feature time median per image
and matching time median per neighbour (single core: OpenCV at one thread, stage times in thread
CPU time, so other processes on the machine do not inflate them), and the process RSS over the
run. ``--memory-images N`` adds a long run of N images of ``ours`` that only records RSS (memory
flat over a long survey: the window forgets old images).

    nice -n 10 .venv/bin/python bench/bench_matching.py -o /tmp/bench_matching
    nice -n 10 .venv/bin/python bench/bench_matching.py --surveys utility --modes ours \\
        --strips 2 --images-per-strip 6 -o /tmp/bm_small
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import resource
import sys
import time
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np

from pv_thermal_matcher.core.config import FrontendConfig, unflatten
from pv_thermal_matcher.core.frontend import Frontend
from pv_thermal_matcher.core.pipeline import Pipeline, PipelineConfig
from pv_thermal_matcher.io.exports import (
    TieRow,
    camera_rows,
    write_cameras_csv,
    write_tie_points_csv,
)
from pv_thermal_matcher.sim.evaluate import evaluate_run
from pv_thermal_matcher.sim.flight import FlightConfig
from pv_thermal_matcher.sim.scene import scene_preset
from pv_thermal_matcher.sim.survey import SurveyConfig, simulate
from pv_thermal_matcher.sim.truth import save_truth

MODES = {'ours': FrontendConfig(), 'sift': FrontendConfig(mode='sift_baseline'),
         'pipeline': FrontendConfig()}


def survey_config(name: str, seed: int, flight: FlightConfig) -> SurveyConfig:
    """The named benchmark surveys."""
    if name == 'default':
        return SurveyConfig(layout='dense', seed=seed, flight=flight)
    if name == 'utility':
        # Utility-scale spacing, rows rotated 35 deg against the (north-south) flight lines.
        return SurveyConfig(layout='utility', seed=seed, flight=flight,
                            scene=scene_preset('utility', row_azimuth_deg=215.0))
    if name == 'rooftop':
        # Mostly buildings carrying dense rooftop arrays (the simulator's third layout).
        return SurveyConfig(layout='rooftop', seed=seed, flight=flight)
    msg = f'unknown survey {name!r}'
    raise SystemExit(msg)


def rss_mb() -> float:
    """Current resident set size of this process in MB (Linux /proc)."""
    with open('/proc/self/statm') as f:
        pages = int(f.read().split()[1])
    return pages * resource.getpagesize() / 1e6


def run_frontend(survey, config: FrontendConfig, limit: int | None = None,
                 rss_every: int = 10, keep_observations: bool = True) -> dict:
    """Feed the survey's frames to a Frontend; collect observations (only counted when not
    kept, so a long run measures the front end's memory, not this list), stage times, RSS."""
    frontend = Frontend(config, clock=time.thread_time)
    observations, feature_ms, match_ms, rss = [], [], [], []
    errors = n_obs = 0
    n = len(survey) if limit is None else min(limit, len(survey))
    # The ground where the pipeline starts it: the first prior's altitude minus the flight
    # height (the priors' datum, GNSS height offset included; not the truth's).
    ground_m = float(survey.prior(0).pose.position_enu_m[2] - PipelineConfig().flight_height_m)
    for i, frame in enumerate(survey.frames(range(n))):
        out = frontend.process(frame.as_frame(), ground_height_m=ground_m)
        s = out.stats
        errors += bool(s.error)
        if keep_observations:
            observations.extend(out.observations)
        n_obs += len(out.observations)
        feature_ms.append(s.time_blocks_ms + s.time_lines_ms + s.time_points_ms)
        if s.neighbours:
            match_ms.append((s.time_matching_ms + s.time_criteria_ms) / len(s.neighbours))
        if i % rss_every == 0 or i == n - 1:
            rss.append((i, rss_mb()))
    return {'observations': observations, 'feature_ms': feature_ms, 'match_ms': match_ms,
            'rss': rss, 'errors': errors, 'images': n, 'n_observations': n_obs}


def run_pipeline(survey, config: FrontendConfig) -> dict:
    """The whole Pipeline with the front end ``config`` (what process_bag runs: the smoother's
    post-adjustment rejection, the global refinement and the guided second pass, the frames
    given again), scored on its final tie points. Stage times are not collected here (the
    ``ours`` row has the same front end's)."""
    pipeline = Pipeline(PipelineConfig(frontend=config))
    n = len(survey)
    rss = [(0, rss_mb())]
    for frame in survey.frames(range(n)):
        pipeline.process(frame.as_frame())
    result = pipeline.finish(revisit=lambda: (f.as_frame() for f in survey.frames(range(n))))
    rss.append((n - 1, rss_mb()))
    observations = [TieRow(tp.track_id, o.stamp_ns, o.u_px, o.v_px)
                    for tp in result.tie_points for o in tp.observations]
    return {'observations': observations, 'feature_ms': [], 'match_ms': [], 'rss': rss,
            'errors': pipeline.errors, 'images': n, 'n_observations': len(observations),
            'aligned': sum(c.aligned for c in result.cameras)}


def connectivity(observations, strips: dict[int, int]) -> tuple[int, int, int]:
    """Images tied (sharing a track) to >= 2 other images, and to an image of another strip
    (turn images, strip -1, count as no strip); plus the number of images with any tie."""
    by_track = defaultdict(set)
    for o in observations:
        by_track[o.track_id].add(o.stamp_ns)
    partners = defaultdict(set)
    for stamps in by_track.values():
        for s in stamps:
            partners[s] |= stamps - {s}
    two = sum(1 for p in partners.values() if len(p) >= 2)
    cross = 0
    for s, p in partners.items():
        own = strips.get(s, -1)
        if own >= 0 and any(strips.get(q, -1) not in (-1, own) for q in p):
            cross += 1
    return two, cross, len(partners)


def write_run(run_dir: Path, survey, observations) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    write_tie_points_csv(run_dir / 'tie_points.csv',
                         (TieRow(o.track_id, o.stamp_ns, o.u_px, o.v_px) for o in observations))
    stamps = [int(s) for s in survey.stamps_ns]
    priors = [survey.prior(i).pose for i in range(len(stamps))]
    write_cameras_csv(run_dir / 'cameras.csv', camera_rows(stamps, priors, survey.enu))


def _settings(items: list[str], parser: argparse.ArgumentParser) -> dict:
    """``FIELD=VALUE`` strings -> ``{field: value}``, each value parsed as YAML."""
    import yaml

    out = {}
    for item in items:
        name, sep, text = item.partition('=')
        if not sep:
            parser.error(f'--set takes FIELD=VALUE, got {item!r}')
        out[name.strip()] = yaml.safe_load(text)
    return out


def _median(values) -> float:
    return float(np.median(values)) if len(values) else float('nan')


def _single_threaded() -> None:
    """Re-run this script with numpy's BLAS at one thread: the issue's timings are single core,
    and BLAS threads would do work that ``thread_time`` cannot see (it must be set before numpy
    loads, hence the re-exec)."""
    if os.environ.get('OPENBLAS_NUM_THREADS') != '1':
        env = dict(os.environ, OPENBLAS_NUM_THREADS='1', OMP_NUM_THREADS='1', MKL_NUM_THREADS='1')
        os.execve(sys.executable, [sys.executable, *sys.argv], env)


def main(argv: list[str] | None = None) -> int:
    if argv is None:
        _single_threaded()
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--surveys', nargs='*', default=['default', 'utility'])
    parser.add_argument('--modes', nargs='+', default=['ours', 'pipeline', 'sift'],
                        choices=sorted(MODES))
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--strips', type=int, default=None)
    parser.add_argument('--images-per-strip', type=int, default=None)
    parser.add_argument('--memory-images', type=int, default=0)
    parser.add_argument('--memory-strip-images', type=int, default=60,
                        help='straight images per strip of the memory run (the window holds the '
                        'previous strip: its length sets the plateau)')
    parser.add_argument('--set', nargs='+', default=[], metavar='FIELD=VALUE',
                        help="front-end settings of the 'ours' mode, e.g. "
                        'matching.turn_loop_closure=false (values in YAML)')
    parser.add_argument('-o', '--out', type=Path, default=Path('/tmp/bench_matching'))
    args = parser.parse_args(argv)
    modes = dict(MODES)
    if args.set:
        modes['ours'] = modes['pipeline'] = unflatten(FrontendConfig,
                                                      _settings(args.set, parser))
    cv2.setNumThreads(1)  # the timings are single core
    flight = FlightConfig()
    if args.strips is not None:
        flight = dataclasses.replace(flight, strips=args.strips)
    if args.images_per_strip is not None:
        flight = dataclasses.replace(flight, images_per_strip=args.images_per_strip)
    rows = []
    for name in args.surveys:
        survey = simulate(survey_config(name, args.seed, flight))
        truth_dir = args.out / name / 'truth'
        priors = {int(s): survey.prior(i).pose for i, s in enumerate(survey.stamps_ns)}
        save_truth(truth_dir, survey.truth, seed=args.seed, priors=priors)
        for mode in args.modes:
            t0 = time.perf_counter()
            runner = run_pipeline if mode == 'pipeline' else run_frontend
            run = runner(survey, modes[mode])
            wall = time.perf_counter() - t0
            run_dir = args.out / name / mode
            write_run(run_dir, survey, run['observations'])
            ties = evaluate_run(run_dir, truth_dir)['tie_points']
            two, cross, tied = connectivity(run['observations'], survey.truth.strips)
            rows.append({
                'survey': name, 'mode': mode, 'images': run['images'],
                'precision': ties['pair_precision'],
                'precision_across': ties['pair_precision_across_strips'],
                'pairs': ties['pairs'], 'obs_per_image': len(run['observations']) / run['images'],
                'tied_2': two, 'tied_cross': cross, 'tied_any': tied,
                'feature_ms': _median(run['feature_ms']), 'match_ms': _median(run['match_ms']),
                'rss': run['rss'], 'errors': run['errors'], 'wall_s': wall})
            print(f'{name}/{mode}: done in {wall:.0f} s', file=sys.stderr)
    print()
    head = (f'{"survey":<8} {"mode":<8} {"imgs":>4} {"pair prec":>9} {"across":>7} {"pairs":>7} '
            f'{"obs/img":>8} {">=2 nb":>7} {"x-strip":>7} {"feat ms":>8} {"match ms/nb":>11} '
            f'{"RSS MB start->end":>17} {"errors":>6}')
    print(head)
    print('-' * len(head))
    for r in rows:
        n = r['images']
        print(f'{r["survey"]:<8} {r["mode"]:<8} {n:>4} {100 * r["precision"]:>8.2f}% '
              f'{100 * r["precision_across"]:>6.2f}% {r["pairs"]:>7} {r["obs_per_image"]:>8.0f} '
              f'{r["tied_2"]:>3}/{n:<3} {r["tied_cross"]:>3}/{n:<3} {r["feature_ms"]:>8.1f} '
              f'{r["match_ms"]:>11.1f} {r["rss"][0][1]:>8.0f}->{r["rss"][-1][1]:<8.0f} '
              f'{r["errors"]:>6}')
    if args.memory_images:
        per_strip = args.memory_strip_images
        long_flight = dataclasses.replace(flight,
                                          strips=max(2, -(-args.memory_images // per_strip)),
                                          images_per_strip=per_strip)
        survey = simulate(survey_config('default', args.seed + 1, long_flight))
        run = run_frontend(survey, MODES['ours'], limit=args.memory_images, rss_every=50,
                           keep_observations=False)
        print(f'\nRSS over a {run["images"]}-image run, {run["n_observations"]} observations '
              f'(image: MB): ' + ', '.join(f'{i}: {mb:.0f}' for i, mb in run['rss']))
    return 0


if __name__ == '__main__':
    sys.exit(main())

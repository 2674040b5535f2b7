"""Benchmark of the incremental aerial triangulation (core/smoother.py) on simulated surveys.

Two sources of tie points:

* ``--ties synthetic`` (default): the simulator's flight, GNSS/attitude priors and 3D scene, with
  tie observations made from the truth (pixel noise, a fraction of whole-module mismatches), so
  the smoother is measured on its own, independent of the matching front end.
* ``--ties frontend``: the whole Pipeline (rendered images -> Frontend -> Smoother).

Per survey size it prints: camera position RMSE per axis after a best-fit similarity and rotation
error median/p95 after its rotation (incremental, after the global refinement, and for batch LM
from the priors on the same tie points), the raw GNSS/attitude baseline, per-image update time
p50/p95/max, the global refinement time and the peak RSS. Each size runs in its own process so
the peak RSS is that size's.

    nice -n 10 .venv/bin/python bench/bench_triangulation.py --images 120 1000
    nice -n 10 .venv/bin/python bench/bench_triangulation.py --images 120 --ties frontend

Measured 2026-12-14 (seed 0, synthetic ties: 10 % whole-module mismatches, 0.5 px noise; shared
2-core machine, so CPU times are the comparable ones; position after a similarity, X/Y/Z m):

    118 images, 524 obs/img: refined 0.051/0.056/0.010, rot median 0.083 deg; batch LM from
        the priors 0.052/0.053/0.009, 0.089 deg; GNSS 0.120/0.148/0.137, 1.41 deg; absolute
        error = GNSS's; update CPU p50 83 / p95 96 ms; refine 6.5 s CPU, batch 13.6 s CPU;
        peak RSS 318 MB.
    998 images, 639 obs/img: refined 0.043/0.061/0.048, 0.099 deg; batch LM 0.042/0.056/0.042,
        0.090 deg; GNSS 0.225/0.268/0.289; update CPU p50 88 / p95 127 ms; refine 44 s CPU,
        batch 82 s CPU; peak RSS 1.40 GB (1.32 GB before the batch reference).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_matching import rss_mb  # noqa: E402
from synthetic_ties import sim_survey_ties, similarity_errors  # noqa: E402

# images -> (strips, straight images per strip); two turn images per strip end come on top.
SIZES = {54: (4, 12), 120: (6, 18), 200: (8, 23), 300: (3, 98), 1000: (10, 98),
         3767: (20, 186)}


def _survey(images: int, seed: int):
    from pv_thermal_matcher.sim.flight import FlightConfig
    from pv_thermal_matcher.sim.survey import SurveyConfig, simulate

    strips, per_strip = SIZES[images]
    return simulate(SurveyConfig(seed=seed, flight=FlightConfig(strips=strips,
                                                                images_per_strip=per_strip)))


def _score(est, truth_poses) -> dict:
    pos = np.array([e.position_enu_m for e in est])
    true = np.array([t.position_enu_m for t in truth_poses])
    rmse, rot = similarity_errors(pos, true, [e.enu_from_optical for e in est],
                                  [t.enu_from_optical for t in truth_poses])
    absolute = np.sqrt(((pos - true) ** 2).mean(0))
    return {'sim_rmse_m': rmse.round(4).tolist(), 'abs_rmse_m': absolute.round(3).tolist(),
            'rot_med_deg': round(float(np.median(rot)), 4),
            'rot_p95_deg': round(float(np.percentile(rot, 95)), 4)}


def run_one(images: int, ties: str, seed: int, outliers: float, points: int,
            smoother: dict) -> dict:
    from pv_thermal_matcher.core.config import SmootherConfig
    from pv_thermal_matcher.core.smoother import Smoother

    survey = _survey(images, seed)
    truth = list(survey.true_poses)
    out: dict = {'images': len(survey), 'ties': ties}
    out['gnss'] = _score([survey.prior(i).pose for i in range(len(survey))], truth)
    times: list[float] = []
    cpu: list[float] = []  # CPU ms per update: the machine is shared, wall time is inflated
    t_start = time.perf_counter()
    if ties == 'synthetic':
        data = sim_survey_ties(survey, new_points_per_image=points, outlier_fraction=outliers,
                               pixel_sigma_px=0.5, seed=seed)
        out['obs_per_image'] = round(data.total_observations / len(survey), 1)
        out['outlier_fraction'] = round(data.outlier_observations / data.total_observations, 3)
        # The bench's own share of the peak: the survey and its synthetic ties, held throughout.
        out['rss_mb_bench_data'] = round(rss_mb(), 0)
        sm = Smoother(SmootherConfig(**{'pixel_sigma_px': 0.5, **smoother}))
        t_start = time.perf_counter()
        for im in data.images:
            c0 = time.process_time()
            up = sm.add_image(im.stamp_ns, im.prior, data.intrinsics, im.observations)
            cpu.append((time.process_time() - c0) * 1e3)
            times.append(up.time_ms)
    else:
        from pv_thermal_matcher.core.config import replace
        from pv_thermal_matcher.core.pipeline import Pipeline, PipelineConfig

        base = PipelineConfig()
        pipe = Pipeline(replace(base, smoother=replace(base.smoother, **smoother)))
        sm = pipe.smoother
        frontend_ms = []
        for f in survey.frames():
            r = pipe.process(f.as_frame())
            times.append(r.stats.time_smoother_ms)
            frontend_ms.append(r.stats.time_total_ms - r.stats.time_smoother_ms)
        out['frontend_ms_p50'] = round(float(np.percentile(frontend_ms, 50)), 1)
        out['obs_per_image'] = round(sm.observation_counts()[0] / len(survey), 1)
    out['incremental_s'] = round(time.perf_counter() - t_start, 1)
    est = sm.camera_estimates()
    out['update_ms'] = {'p50': round(float(np.percentile(times, 50)), 1),
                        'p95': round(float(np.percentile(times, 95)), 1),
                        'max': round(float(np.max(times)), 1)}
    if cpu:
        out['update_cpu_ms'] = {'p50': round(float(np.percentile(cpu, 50)), 1),
                                'p95': round(float(np.percentile(cpu, 95)), 1),
                                'max': round(float(np.max(cpu)), 1)}
    out['incremental'] = _score([e.pose for e in est], truth)
    out['incremental']['aligned'] = sum(e.aligned for e in est)
    t0, c0 = time.perf_counter(), time.process_time()
    if ties == 'frontend':
        # The pipeline's own finish: the refinement, the guided second pass over the images
        # rendered again (core.densify) and the refinement after it.
        final = pipe.finish(revisit=lambda: (f.as_frame() for f in survey.frames()))
        rejected = sum(st.rejected_post_adjustment for st in final.frame_stats)
        restarted = None
        if pipe.densify_stats is not None:
            out['densify'] = {k: round(v, 1) if isinstance(v, float) else v
                              for k, v in pipe.densify_stats.as_dict().items()}
    else:
        up = sm.refine()
        rejected, restarted = up.rejected_post_adjustment, up.restarted
    out['refine_s'] = round(time.perf_counter() - t0, 2)
    out['refine_cpu_s'] = round(time.process_time() - c0, 2)
    est = sm.camera_estimates()
    out['refined'] = _score([e.pose for e in est], truth)
    out['refined']['aligned'] = sum(e.aligned for e in est)
    out['refined']['rejected'] = rejected
    out['refined']['restarted_from_priors'] = restarted
    total, used = sm.observation_counts()
    out['observations_total_used'] = [total, used]
    out['peak_rss_mb_before_batch'] = round(
        resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 0)
    t0, c0 = time.perf_counter(), time.process_time()
    sm.batch_adjust()
    out['batch_s'] = round(time.perf_counter() - t0, 2)
    out['batch_cpu_s'] = round(time.process_time() - c0, 2)
    est = sm.camera_estimates()
    out['batch'] = _score([e.pose for e in est], truth)
    out['batch']['aligned'] = sum(e.aligned for e in est)
    out['peak_rss_mb'] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 0)
    return out


def _table(results: list[dict]) -> str:
    rows = ['| images | ties | obs/img | stage | aligned | X/Y/Z m after sim. | abs X/Y/Z m '
            '| rot med/p95 deg | time |',
            '|---|---|---|---|---|---|---|---|---|']
    for r in results:
        cpu = r.get('update_cpu_ms')
        cpu_text = f" (CPU p50 {cpu['p50']} / p95 {cpu['p95']} ms)" if cpu else ''
        for stage, timing in (('gnss prior', ''),
                              ('incremental', f"update p50 {r['update_ms']['p50']} / p95 "
                                              f"{r['update_ms']['p95']} / max "
                                              f"{r['update_ms']['max']} ms{cpu_text}"),
                              ('refined', f"{r['refine_s']} s (CPU {r['refine_cpu_s']} s)"),
                              ('batch LM', f"{r['batch_s']} s (CPU {r['batch_cpu_s']} s)")):
            key = {'gnss prior': 'gnss', 'batch LM': 'batch'}.get(stage, stage)
            s = r[key]
            rows.append(f"| {r['images']} | {r['ties']} | {r['obs_per_image']} | {stage} | "
                        f"{s.get('aligned', '')} | {'/'.join(f'{v:.3f}' for v in s['sim_rmse_m'])}"
                        f" | {'/'.join(f'{v:.2f}' for v in s['abs_rmse_m'])} | "
                        f"{s['rot_med_deg']:.3f}/{s['rot_p95_deg']:.3f} | {timing} |")
        data = r.get('rss_mb_bench_data')
        data_text = f", of which {data:.0f} MB the bench's survey and ties" if data else ''
        rows.append(f"| {r['images']} | | | peak RSS {r['peak_rss_mb']:.0f} MB "
                    f"({r['peak_rss_mb_before_batch']:.0f} before batch{data_text}) | | "
                    f"observations "
                    f"total/used {r['observations_total_used']} | | | |")
        d = r.get('densify')
        if d:
            rows.append(f"| {r['images']} | | | second pass | | {d['linked_pairs']} of "
                        f"{d['candidate_pairs']} pairs linked ({d['merged']} merges, "
                        f"{d['rejected_shift'] + d['rejected_consensus']} refused by the "
                        f"block checks) | | | {d['time_s']} s (rendering again included) |")
    return '\n'.join(rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    ap.add_argument('--images', type=int, nargs='+', default=[120], choices=sorted(SIZES))
    ap.add_argument('--ties', choices=('synthetic', 'frontend'), default='synthetic')
    ap.add_argument('--outliers', type=float, default=0.1, help='synthetic: wrong fraction')
    ap.add_argument('--points', type=int, default=150, help='synthetic: new points per image')
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--smoother', default='{}', metavar='JSON',
                    help='SmootherConfig overrides, e.g. \'{"window_images": 2}\'')
    ap.add_argument('--one', action='store_true', help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.one:
        print(json.dumps(run_one(args.images[0], args.ties, args.seed, args.outliers,
                                 args.points, json.loads(args.smoother))))
        return 0
    results = []
    for n in args.images:
        cmd = [sys.executable, __file__, '--one', '--images', str(n), '--ties', args.ties,
               '--outliers', str(args.outliers), '--points', str(args.points),
               '--seed', str(args.seed), '--smoother', args.smoother]
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            print(proc.stderr, file=sys.stderr)
            return proc.returncode
        results.append(json.loads(proc.stdout.strip().splitlines()[-1]))
        print(json.dumps(results[-1]), flush=True)
    print(_table(results))
    return 0


if __name__ == '__main__':
    sys.exit(main())

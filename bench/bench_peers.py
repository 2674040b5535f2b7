"""Side by side with the peers: the paper's Table 2 on simulated surveys, one command, one machine.

For each survey (simulated here, or a bag given with ``--bag`` and its truth with ``--truth``)
every method runs in its own subprocess, one after the other, so wall time and peak memory
(the child's max RSS from ``wait4``) are its own:

* ``ours``: ``process_bag`` (points + lines + criteria + smoother);
* ``sift``: ``process_bag`` in the SIFT-only baseline mode, through the same smoother (the
  paper's SIFT row);
* ``colmap``: COLMAP 4.2.1 through pycolmap (``bench/peers/colmap_peer.py``): its own SIFT,
  spatial matching with the GNSS pose priors, incremental mapping, similarity to GNSS;
* ``colmap_on_ours``: COLMAP's verification and mapper on ``ours``' tie points.

Each run's ``cameras.csv`` / ``tie_points.csv`` is scored by the same ``evaluate``; the printed
table holds images aligned, tie points total and used, pair precision, camera error vs truth
(absolute, offset removed, after a similarity), RMS adjustment vs GNSS (the paper's metric), wall
wall and CPU time per image and peak memory; the HTML report of ``ours`` (with the table) goes
beside it. A recorded survey with truth is taken with ``--bag BAG --truth DIR --name NAME``.

    nice -n 10 .venv/bin/python bench/bench_peers.py --surveys default utility -o out/bench_peers
    nice -n 10 .venv/bin/python bench/bench_peers.py --surveys large -o out/bench_peers_1000
    # rescore / re-report without running again, or rerun only some methods:
    .venv/bin/python bench/bench_peers.py -o out/bench_peers --reuse --fresh ours sift \
        --docs-example docs/report_example

The 1000-image survey (``large``) takes long (COLMAP alone: hours): it runs only when named.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

HERE = Path(__file__).resolve().parent
VENV_BIN = Path(sys.executable).parent

#: simulate_flight arguments of each named survey.
SURVEYS: dict[str, list[str]] = {
    'default': [],
    # Utility-scale spacing, rows rotated 35 deg against the flight lines (as bench_matching).
    'utility': ['--layout', 'utility', '--row-azimuth-deg', '215'],
    # 6 strips x 165 straight images + 5 turns x 2 images = 1000 images.
    'large': ['--strips', '6', '--images-per-strip', '165'],
}
METHODS = ('ours', 'sift', 'colmap', 'colmap_on_ours')


@dataclass(frozen=True)
class Measured:
    """One subprocess: its exit code, wall time and peak resident memory (itself and the
    descendants it waited for, as the kernel reports to wait4)."""

    returncode: int
    wall_s: float
    max_rss_mb: float
    cpu_s: float = float('nan')  # user + system time of the process and its waited-for children


def run_measured(cmd: Sequence[str], log_path: Path, env: dict[str, str] | None = None
                 ) -> Measured:
    """Run ``cmd`` with output to ``log_path``; wall time and max RSS from ``os.wait4``."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with log_path.open('w') as log:
        log.write('$ ' + ' '.join(map(str, cmd)) + '\n')
        log.flush()
        t0 = time.perf_counter()
        proc = subprocess.Popen(list(map(str, cmd)), stdout=log, stderr=subprocess.STDOUT,
                                env=env)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    # Linux reports ru_maxrss in KiB.
    return Measured(proc.returncode, wall, usage.ru_maxrss / 1024.0,
                    usage.ru_utime + usage.ru_stime)


def single_core_env() -> dict[str, str]:
    """The environment of every method: one thread each for BLAS/OpenMP (COLMAP gets
    ``--threads 1``), so times compare methods, not how many cores each grabbed."""
    env = dict(os.environ)
    for name in ('OMP_NUM_THREADS', 'OPENBLAS_NUM_THREADS', 'MKL_NUM_THREADS'):
        env[name] = '1'
    return env


def _tool(name: str) -> str:
    return str(VENV_BIN / name)


SIFT_PARAMS = """# process_bag parameters of the SIFT-only baseline (the paper's SIFT row)
matcher_node:
  ros__parameters:
    frontend.mode: 'sift_baseline'
"""
NOTES = """- tie points = tracks, obs = observations (the paper's "points": point features and line
  endpoints); used = in the adjusted solution (>= 2 observations in aligned images). For COLMAP,
  total tracks are the connected components of its verified matches, which its mapper may split
  into several 3D points (used can exceed total).
- cam err: camera position RMSE vs truth: absolute; after removing the common offset; after a
  best-fit similarity (the block's own geometry). rot: rotation error median after the similarity.
- RMS adj vs GNSS: adjusted minus GNSS positions of the aligned images (the paper's metric).
- wall/CPU s/image: the whole process (bag reading, matching, adjustment, export) over all
  images, one thread for each method; colmap_on_ours adds its time to ours' (it maps ours' tie
  points). peak MB: the process's max RSS (wait4)."""
PAPER_ROWS = """Paper Table 2 (3767 real images, Metashape adjustment of each method's tie points):
| Method | Aligned | Total points | Used points | RMS adj X/Y/Z (cm) |
| proposed | 3767 | 2,465,068 | 2,465,068 | 26.0/23.4/59.4 |
| SIFT | 3685 | 1,839,516 | 1,834,869 | 85.4/67.4/214.6 |
| Metashape | 3762 | 1,766,141 | 1,086,293 | 221.9/71.4/196.0 |
| COLMAP | 2185 | 5,604,115 | 140,392 | failed |"""


def method_command(method: str, bag: Path, run_dir: Path, survey_dir: Path,
                   colmap_args: Sequence[str]) -> list[str]:
    """The command line that runs ``method`` on ``bag`` into ``run_dir`` (``colmap_args``:
    extra options of ``peers/colmap_peer.py``)."""
    common = ['--no-progress']
    if method == 'ours':
        return [_tool('process_bag'), str(bag), '-o', str(run_dir), *common]
    if method == 'sift':
        params = survey_dir / 'sift_params.yaml'
        params.write_text(SIFT_PARAMS)
        return [_tool('process_bag'), str(bag), '-o', str(run_dir), '--params', str(params),
                *common]
    peer = [sys.executable, str(HERE / 'peers' / 'colmap_peer.py'), str(bag), '-o', str(run_dir),
            *colmap_args]
    if method == 'colmap':
        return peer
    if method == 'colmap_on_ours':
        return peer + ['--tie-points', str(survey_dir / 'runs' / 'ours' / 'tie_points.csv')]
    msg = f'unknown method {method!r}; known: {", ".join(METHODS)}'
    raise SystemExit(msg)


def _load_json(path: Path) -> dict:
    return json.loads(path.read_text()) if path.is_file() else {}


def _xyz(block: dict | list | None, scale: float = 1.0, digits: int = 2) -> str:
    """'x/y/z' of an evaluate RMSE block ({x_m, y_m, z_m}) or a list of three numbers."""
    if isinstance(block, dict):
        block = [block.get('x_m'), block.get('y_m'), block.get('z_m')]
    if not block or any(not _finite(v) for v in block):
        return '-'
    return '/'.join(f'{scale * float(v):.{digits}f}' for v in block)


def _finite(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) \
        and math.isfinite(value)


def _pct(value: object) -> str:
    return f'{100 * float(value):.1f}' if _finite(value) else '-'


def table_row(method: str, measured: Measured | None, images: int, evaluation: dict,
              summary: dict) -> dict[str, object]:
    """One comparison row from the run's measurement, evaluate's JSON and its summary.json."""
    cams = evaluation.get('cameras', {})
    ties = evaluation.get('tie_points', {})
    failed = measured is not None and measured.returncode != 0
    aligned = summary.get('images_aligned', cams.get('cameras', 0))
    return {
        'method': f'{method} (exit {measured.returncode})' if failed else method,
        'aligned': f'{aligned}/{images}',
        'tie points total/used': (f'{summary.get("tie_points_total", "-")}/'
                                  f'{summary.get("tie_points_used", "-")}'),
        'obs total/used': (f'{summary.get("observations_total", "-")}/'
                           f'{summary.get("observations_used", "-")}'),
        'pair prec % (across strips)': (f'{_pct(ties.get("pair_precision"))} '
                                        f'({_pct(ties.get("pair_precision_across_strips"))})'
                                        if ties else '-'),
        'cam err abs X/Y/Z (m)': _xyz(cams.get('position_rmse_absolute')),
        'offset removed (m)': _xyz(cams.get('position_rmse_offset_removed')),
        'after similarity (m)': _xyz(cams.get('position_rmse_helmert'), digits=3),
        'rot p50 after sim (deg)': (f'{cams["rotation_error_helmert_deg"]["median"]:.2f}'
                                    if 'rotation_error_helmert_deg' in cams else '-'),
        'RMS adj vs GNSS X/Y/Z (cm)': _xyz(summary.get('adjustment_rms_m'), 100.0, 1),
        'wall s/image': f'{measured.wall_s / max(images, 1):.2f}' if measured else '-',
        'CPU s/image': (f'{measured.cpu_s / max(images, 1):.2f}'
                        if measured and _finite(measured.cpu_s) else '-'),
        'peak MB': f'{measured.max_rss_mb:.0f}' if measured else '-',
    }


def format_table(rows: Sequence[dict[str, object]]) -> str:
    """A plain-text table (Markdown pipe syntax) of the comparison rows."""
    columns = list(rows[0])
    cells = [[str(r.get(c, '')) for c in columns] for r in rows]
    widths = [max(len(c), *(len(row[i]) for row in cells)) for i, c in enumerate(columns)]
    line = '| ' + ' | '.join(c.ljust(w) for c, w in zip(columns, widths, strict=True)) + ' |'
    rule = '|' + '|'.join('-' * (w + 2) for w in widths) + '|'
    body = ['| ' + ' | '.join(v.ljust(w) for v, w in zip(row, widths, strict=True)) + ' |'
            for row in cells]
    return '\n'.join([line, rule, *body])


def _truth_readable(truth: Path) -> bool:
    from pv_thermal_matcher.core.errors import PvThermalError
    from pv_thermal_matcher.sim.truth import load_truth

    try:
        load_truth(truth)
    except (PvThermalError, OSError):
        return False
    return True


def simulate(name: str, survey_dir: Path, seed: int, log: Path) -> tuple[Path, Path]:
    """The survey's bag and truth folder, simulated unless already there (and readable: a
    survey from an older simulator is made again, and its runs are dropped)."""
    bag, truth = survey_dir / 'survey', survey_dir / 'truth'
    if bag.exists() and (truth / 'scene.json').is_file() and _truth_readable(truth):
        return bag, truth
    for stale in (bag, truth, survey_dir / 'runs'):
        if stale.exists():
            shutil.rmtree(stale)
    cmd = [_tool('simulate_flight'), '--output', str(survey_dir), '--seed', str(seed),
           '--no-progress', *SURVEYS[name]]
    m = run_measured(cmd, log)
    if m.returncode != 0:
        msg = f'simulate_flight failed (exit {m.returncode}), see {log}'
        raise SystemExit(msg)
    print(f'[{name}] simulated in {m.wall_s:.0f} s', flush=True)
    return bag, truth


def run_method(method: str, bag: Path, survey_dir: Path, truth: Path, images: int,
               colmap_args: Sequence[str], reuse: bool) -> dict[str, object]:
    """Run (or reuse) one method, score it, and return its comparison row."""
    from pv_thermal_matcher.sim.evaluate import evaluate_run

    run_dir = survey_dir / 'runs' / method
    record = run_dir / 'measured.json'
    if reuse and record.is_file():
        measured = Measured(**_load_json(record))
    else:
        if run_dir.exists():
            shutil.rmtree(run_dir)  # the bench's own folder; process_bag never overwrites
        cmd = method_command(method, bag, run_dir, survey_dir, colmap_args)
        measured = run_measured(cmd, survey_dir / 'logs' / f'{method}.log', single_core_env())
        run_dir.mkdir(parents=True, exist_ok=True)
        record.write_text(json.dumps(measured.__dict__) + '\n')
    evaluation: dict = {}
    if measured.returncode == 0 and (run_dir / 'cameras.csv').is_file():
        evaluation = evaluate_run(run_dir, truth)
        (run_dir / 'evaluation.json').write_text(json.dumps(evaluation, indent=2) + '\n')
    return table_row(method, measured, images, evaluation, _load_json(run_dir / 'summary.json'))


def gnss_row(truth: Path, survey_dir: Path, images: int) -> dict[str, object]:
    """The raw GNSS/attitude priors (truth/priors.csv) scored by evaluate like a method."""
    from pv_thermal_matcher.sim.evaluate import evaluate_run

    run_dir = survey_dir / 'runs' / 'gnss'
    run_dir.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(truth / 'priors.csv', run_dir / 'cameras.csv')
    row = table_row('raw GNSS/attitude', None, images, evaluate_run(run_dir, truth),
                    {'images_aligned': images, 'adjustment_rms_m': [0.0, 0.0, 0.0]})
    row['tie points total/used'] = row['obs total/used'] = '-'
    row['RMS adj vs GNSS X/Y/Z (cm)'] = '-'
    return row


def bench_survey(name: str, out: Path, methods: Sequence[str], *, seed: int,
                 colmap_args: Sequence[str], reuse: bool, report: bool,
                 fresh: Sequence[str] = (), docs_example: Path | None = None,
                 given: tuple[Path, Path] | None = None, note: str = '') -> list[dict]:
    """Run, score and tabulate every method on one survey (``given``: its bag and truth)."""
    survey_dir = out / name
    survey_dir.mkdir(parents=True, exist_ok=True)
    bag, truth = given or simulate(name, survey_dir, seed, survey_dir / 'logs' / 'simulate.log')
    images = sum(1 for line in (truth / 'cameras.csv').read_text().splitlines()[1:] if line)
    rows = [gnss_row(truth, survey_dir, images)]
    for method in methods:
        print(f'[{name}] {method} ...', flush=True)
        rows.append(run_method(method, bag, survey_dir, truth, images, colmap_args,
                               reuse and method not in fresh))
        print(f'[{name}] {method}: {rows[-1]["wall s/image"]} s/image, '
              f'{rows[-1]["peak MB"]} MB', flush=True)
    origin = (f'bag {bag}' if given else
              f'simulate_flight {" ".join([*SURVEYS[name], "--seed", str(seed)])}')
    how = note or 'every method in its own process, one after the other'
    text = (f'Survey {name!r}: {images} images ({origin}); {how}, on this machine '
            f'({os.cpu_count()} cores)\n\n'
            f'{format_table(rows)}\n\n{NOTES}\n')
    print('\n' + text, flush=True)
    (survey_dir / 'comparison.md').write_text(text + '\n' + PAPER_ROWS + '\n')
    (survey_dir / 'comparison.json').write_text(json.dumps(rows, indent=2) + '\n')
    ours = survey_dir / 'runs' / 'ours'
    if report and (ours / 'cameras.csv').is_file():
        from pv_thermal_matcher.io.report import write_report

        title = f'pv_thermal_matcher on the {name} survey ({images} images)'
        write_report(ours, survey_dir / 'report.html', comparison=rows, truth_dir=truth,
                     title=title, png_dir=survey_dir / 'report_png')
        print(f'[{name}] report: {survey_dir / "report.html"}', flush=True)
        if docs_example is not None:
            # The repository's example: PNGs linked, not embedded, plus a Markdown twin.
            note = (f'Made by `bench/bench_peers.py --docs-example` on '
                    f'{time.strftime("%Y-%m-%d")}. {text.splitlines()[0]}. The table with its '
                    'notes and the paper\'s Table 2 is in comparison.md; report.html is the same '
                    'report as a web page.')
            write_report(ours, docs_example / 'report.html', comparison=rows, truth_dir=truth,
                         title=title, png_dir=docs_example, embed=False,
                         markdown=docs_example / 'README.md', note=note)
            (docs_example / 'comparison.md').write_text(text + '\n' + PAPER_ROWS + '\n')
            print(f'[{name}] example report: {docs_example}', flush=True)
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('-o', '--output', type=Path, default=Path('out/bench_peers'))
    parser.add_argument('--surveys', nargs='+', default=['default', 'utility'],
                        choices=sorted(SURVEYS), help='named surveys (large = 1000 images)')
    parser.add_argument('--bag', type=Path, default=None,
                        help='take this survey bag instead of simulating (needs --truth)')
    parser.add_argument('--truth', type=Path, default=None, help='the bag\'s truth folder')
    parser.add_argument('--name', default='given', help='name of the --bag survey')
    parser.add_argument('--methods', nargs='+', default=list(METHODS), choices=METHODS)
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--colmap-max-runtime-s', type=int, default=-1,
                        help='COLMAP mapper time budget (default: none)')
    parser.add_argument('--colmap-max-neighbors', type=int, default=350,
                        help='COLMAP spatial matching: neighbours per image (default 350, the '
                             'paper\'s setting; COLMAP\'s own default is 50)')
    parser.add_argument('--reuse', action='store_true',
                        help='keep runs that already have measured.json (rescore only)')
    parser.add_argument('--fresh', nargs='+', default=[], choices=METHODS,
                        help='with --reuse: run these methods again anyway')
    parser.add_argument('--no-report', action='store_true', help='no HTML report')
    parser.add_argument('--note', default='', help='how the runs were made, for the table\'s '
                        'heading (default: every method in its own process, one after the '
                        'other)')
    parser.add_argument('--docs-example', type=Path, default=None, metavar='DIR',
                        help='also write the default survey\'s report into DIR with linked '
                             'PNGs and a README.md (docs/report_example)')
    ns = parser.parse_args(argv)
    colmap_args = ['--max-runtime-s', str(ns.colmap_max_runtime_s),
                   '--max-neighbors', str(ns.colmap_max_neighbors)]
    methods = list(ns.methods)
    if 'colmap_on_ours' in methods and 'ours' not in methods and not ns.reuse:
        methods.insert(0, 'ours')
    if ns.bag is not None:
        if ns.truth is None:
            parser.error('--bag needs --truth (the simulator\'s truth folder)')
        bench_survey(ns.name, ns.output, methods, seed=ns.seed,
                     colmap_args=colmap_args, reuse=ns.reuse,
                     report=not ns.no_report, fresh=ns.fresh, given=(ns.bag, ns.truth),
                     note=ns.note)
        return 0
    for name in ns.surveys:
        bench_survey(name, ns.output, methods, seed=ns.seed,
                     colmap_args=colmap_args, reuse=ns.reuse,
                     report=not ns.no_report, fresh=ns.fresh, note=ns.note,
                     docs_example=ns.docs_example if name == 'default' else None)
    return 0


if __name__ == '__main__':
    sys.exit(main())

"""The whole pipeline on surveys it was never tuned on: other heights, headings, palettes,
overlaps, row azimuths and turns, each run as a user would (simulate_flight, process_bag with
the default parameters, evaluate).

Per survey it prints: images aligned, pair precision (all, across strips, with a turn image),
images tied to >= 2 others, camera position RMSE after a best-fit similarity (X/Y/Z, and the raw
GNSS's in 3D beside it), rotation error median after the similarity (ours, raw), the flight
height measured from the first pairs, and seconds per image. Surveys already simulated in OUT
are reused (delete them to render again).

    nice -n 10 .venv/bin/python bench/bench_generalisation.py -o /tmp/bench_generalisation
    nice -n 10 .venv/bin/python bench/bench_generalisation.py --surveys alt60_h45 alt100
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_matching import connectivity  # noqa: E402

# name -> simulate_flight arguments (3 strips of 16-20 unless said; seeds never used in tuning)
SURVEYS: dict[str, list[str]] = {
    'alt60_h45': ['--layout', 'dense', '--strips', '3', '--images-per-strip', '20',
                  '--altitude-m', '60', '--heading-deg', '45', '--seed', '21'],
    'alt100': ['--layout', 'dense', '--strips', '3', '--images-per-strip', '16',
               '--altitude-m', '100', '--seed', '3100'],
    'alt25': ['--layout', 'dense', '--strips', '3', '--images-per-strip', '16',
              '--altitude-m', '25', '--seed', '325'],
    'utility_alt120': ['--layout', 'utility', '--strips', '3', '--images-per-strip', '12',
                       '--altitude-m', '120', '--seed', '3120'],
    'utility_alt80': ['--layout', 'utility', '--strips', '3', '--images-per-strip', '14',
                      '--altitude-m', '80', '--seed', '42'],
    'rooftop_alt60': ['--layout', 'rooftop', '--strips', '3', '--images-per-strip', '14',
                      '--altitude-m', '60', '--seed', '41'],
    'utility_mono8': ['--layout', 'utility', '--strips', '3', '--images-per-strip', '20',
                      '--row-azimuth-deg', '160', '--heading-deg', '90', '--palette',
                      'whitehot', '--seed', '22'],
    'utility_alt30': ['--layout', 'utility', '--strips', '3', '--images-per-strip', '20',
                      '--altitude-m', '30', '--seed', '25'],
    'rooftop_celsius': ['--layout', 'rooftop', '--strips', '3', '--images-per-strip', '20',
                        '--palette', 'celsius', '--seed', '23'],
    'dense_counts_70_60': ['--layout', 'dense', '--strips', '3', '--images-per-strip', '20',
                           '--palette', 'counts', '--front-overlap', '0.7', '--side-overlap',
                           '0.6', '--seed', '24'],
    'dense_jpeg_3turns': ['--layout', 'dense', '--strips', '4', '--images-per-strip', '15',
                          '--turn-images', '3', '--heading-deg', '200', '--compressed',
                          '--seed', '26'],
}


def run_one(name: str, out: Path) -> dict:
    from pv_thermal_matcher.cli import simulate_flight
    from pv_thermal_matcher.cli.process_bag import process_bag
    from pv_thermal_matcher.io.exports import read_tie_points_csv
    from pv_thermal_matcher.sim.evaluate import evaluate_run
    from pv_thermal_matcher.sim.truth import load_truth

    survey_dir, run_dir = out / name, out / f'{name}.out'
    if not (survey_dir / 'truth').is_dir():
        simulate_flight.main(['--output', str(survey_dir), '--no-progress', *SURVEYS[name]])
    t0 = time.perf_counter()
    result = process_bag(survey_dir / 'survey', run_dir, progress=False)
    wall = time.perf_counter() - t0
    ev = evaluate_run(run_dir, survey_dir / 'truth')
    truth = load_truth(survey_dir / 'truth')
    two, _, _ = connectivity(read_tie_points_csv(run_dir / 'tie_points.csv'), truth.strips)
    return {'name': name, 'images': result['images'], 'aligned': result['aligned'],
            'ties': ev['tie_points'], 'cameras': ev['cameras'], 'baseline': ev['baseline'],
            'tied_2': two, 'probe': result.get('flight_height_probe'),
            's_per_image': wall / max(1, result['images'])}


def _row(r: dict) -> str:
    t, c, b = r['ties'], r['cameras'], r['baseline']
    sim, gnss = c['position_rmse_helmert'], b['position_rmse_helmert']
    probe = r['probe']
    height = '-' if probe is None else \
        f'{probe["measured_m"]:.0f}{"*" if probe["applied"] else ""}'
    return (f'{r["name"]:<19} {r["aligned"]:>3}/{r["images"]:<3} '
            f'{100 * t["pair_precision"]:>6.2f} {100 * t["pair_precision_across_strips"]:>6.2f} '
            f'{100 * t["pair_precision_with_turn_image"]:>6.2f} {r["tied_2"]:>3}/{r["images"]:<3} '
            f'{sim["x_m"]:.3f}/{sim["y_m"]:.3f}/{sim["z_m"]:.3f} {gnss["xyz_m"]:>6.3f} '
            f'{c["rotation_error_helmert_deg"]["median"]:>5.2f} '
            f'{b["rotation_error_helmert_deg"]["median"]:>5.2f} {height:>6} '
            f'{r["s_per_image"]:>5.2f}')


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--surveys', nargs='+', default=list(SURVEYS), choices=list(SURVEYS))
    parser.add_argument('-o', '--out', type=Path, default=Path('/tmp/bench_generalisation'))
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for name in args.surveys:
        rows.append(run_one(name, args.out))
        print(f'{name}: done', file=sys.stderr)
    head = (f'{"survey":<19} {"aligned":>7} {"prec %":>6} {"across":>6} {"turn":>6} '
            f'{">=2 nb":>7} {"cameras X/Y/Z m":>17} {"GNSS":>6} {"rot":>5} {"GNSS":>5} '
            f'{"H m":>6} {"s/img":>5}')
    print(head)
    print('-' * len(head))
    for r in rows:
        print(_row(r))
    print('(cameras: RMSE after a best-fit similarity, GNSS: the raw priors\' in 3D; rot: '
          'rotation error median after it, deg; H: flight height measured from the first '
          'pairs, * = used instead of flight_height_m)')
    return 0


if __name__ == '__main__':
    sys.exit(main())

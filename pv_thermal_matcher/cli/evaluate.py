"""evaluate RUN_DIR --truth DIR: score a run's cameras.csv / tie_points.csv against the truth.

Prints a table (pair precision, tracks, observations, camera RMSE absolute / common offset removed
/ after a 7-parameter similarity, rotation errors, and the raw GNSS/attitude baseline) and with
``--json FILE`` writes the same numbers as JSON. See :mod:`pv_thermal_matcher.sim.evaluate`.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog='evaluate', description=__doc__.splitlines()[0])
    p.add_argument('run', type=Path, metavar='RUN_DIR',
                   help='folder with cameras.csv and/or tie_points.csv')
    p.add_argument('--truth', type=Path, default=None, metavar='DIR',
                   help='the simulator\'s truth folder (default: RUN_DIR/truth, RUN_DIR/../truth)')
    p.add_argument('--bag', type=Path, default=None,
                   help='compute the GNSS/attitude baseline from this bag (default: '
                        'truth/priors.csv)')
    p.add_argument('--tolerance-px', type=float, default=3.0,
                   help='pair tolerance in pixels (default 3)')
    p.add_argument('--edge-radius-px', type=float, default=2.0,
                   help='depth-edge tolerance radius in pixels (default 2)')
    p.add_argument('--json', type=Path, default=None, metavar='FILE', help='write JSON here')
    p.add_argument('--pairs-csv', type=Path, default=None, metavar='FILE',
                   help='write every judged tie-point pair (error, correct) here')
    return p


def _find_truth(run: Path) -> Path | None:
    for cand in (run / 'truth', run.parent / 'truth'):
        if (cand / 'scene.json').is_file():
            return cand
    return None


def main(args: list[str] | None = None) -> int:
    from ..core.errors import PvThermalError
    from ..sim.evaluate import EvalConfig, evaluate_run, format_report

    ns = _parser().parse_args(args)
    truth = ns.truth or _find_truth(ns.run)
    if truth is None:
        print(f'evaluate: no truth folder found for {ns.run}; pass --truth', file=sys.stderr)
        return 2
    try:
        config = EvalConfig(tolerance_px=ns.tolerance_px, edge_radius_px=ns.edge_radius_px)
        result = evaluate_run(ns.run, truth, bag=ns.bag, config=config, pairs_csv=ns.pairs_csv)
    except PvThermalError as exc:
        print(f'evaluate: {exc}', file=sys.stderr)
        return 2
    print(format_report(result))
    if ns.json is not None:
        ns.json.write_text(json.dumps(result, indent=2, allow_nan=True) + '\n')
    return 0


if __name__ == '__main__':
    sys.exit(main())

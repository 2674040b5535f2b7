"""Simulator throughput and memory: rendered images/s and peak RSS, with and without the bag.

    nice -n 10 taskset -c 0 .venv/bin/python bench/bench_simulator.py [--strips 3]
        [--images-per-strip 20] [--layout dense] [--compressed] [--paper]

Prints one table row per stage: scene + flight + sensors build, ray casting only, full rendering
(camera realism, palette, JPEG), and rendering + streaming into an MCAP bag; each with wall and
CPU seconds, images per CPU-second (the one-core rate when the machine is otherwise idle) and
the peak resident memory so far. ``--paper`` runs the paper's survey size (3767 images: 19
strips of 197 images + 2 turn images per strip end) for the bag stage and prints the RSS every few
hundred images, to show that memory stays bounded (it takes ~30 min at 2 images/s).
Run it on one core (taskset) to check the issue's >= 2 images/s per core.
"""

from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path


def _rss_mb() -> float:
    # ru_maxrss is in KiB on Linux
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


class _Timer:
    """Wall and CPU time of a stage; CPU time is what one core needs when nobody else runs."""

    def __init__(self) -> None:
        self.wall = time.perf_counter()
        self.cpu = time.process_time()

    def row(self, name: str, n: int) -> str:
        wall = time.perf_counter() - self.wall
        cpu = time.process_time() - self.cpu
        return (f'{name:<34} {n:>6} {wall:>9.2f} {cpu:>9.2f} {n / max(cpu, 1e-9):>13.2f} '
                f'{_rss_mb():>11.0f}')


def main(argv: list[str] | None = None) -> int:
    from pv_thermal_matcher.io.bags import write_survey_bag
    from pv_thermal_matcher.sim.flight import FlightConfig
    from pv_thermal_matcher.sim.survey import SurveyConfig, simulate

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument('--strips', type=int, default=3)
    p.add_argument('--images-per-strip', type=int, default=20)
    p.add_argument('--layout', default='dense')
    p.add_argument('--compressed', action='store_true')
    p.add_argument('--paper', action='store_true',
                   help='bag stage at the paper\'s size (3767 images), RSS every 250 images')
    ns = p.parse_args(argv)

    print(f'{"stage":<34} {"images":>6} {"wall s":>9} {"CPU s":>9} {"images/CPU-s":>13} '
          f'{"peak RSS MB":>11}')
    t = _Timer()
    survey = simulate(SurveyConfig(layout=ns.layout, seed=1, flight=FlightConfig(
        strips=ns.strips, images_per_strip=ns.images_per_strip)))
    print(t.row('build (scene, flight, sensors)', len(survey)))

    t = _Timer()
    for pose in survey.true_poses:
        survey.renderer.raycast(pose)
    print(t.row('ray casting + shading', len(survey)))

    t = _Timer()
    for i in range(len(survey)):
        survey.frame(i)
    print(t.row('full render (realism, palette)', len(survey)))

    with tempfile.TemporaryDirectory() as tmp:
        t = _Timer()
        write_survey_bag(survey, Path(tmp) / 'bag', compressed=ns.compressed)
        label = 'render + bag (' + ('jpeg' if ns.compressed else 'raw') + ')'
        print(t.row(label, len(survey)))

    if ns.paper:
        paper = simulate(SurveyConfig(layout=ns.layout, seed=2, flight=FlightConfig(
            strips=19, images_per_strip=197)))
        print(f'paper-size survey: {len(paper)} images, RSS after build {_rss_mb():.0f} MB')

        class _Progress:
            done = 0
            timer = _Timer()

            def update(self, k: int) -> None:
                self.done += k
                if self.done % 250 == 0:
                    print(self.timer.row('  paper-size render + bag', self.done), flush=True)

        with tempfile.TemporaryDirectory() as tmp:
            write_survey_bag(paper, Path(tmp) / 'bag', compressed=ns.compressed,
                             progress=_Progress())
    return 0


if __name__ == '__main__':
    sys.exit(main())

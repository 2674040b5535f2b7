"""simulate_flight --output DIR: render a synthetic PV-station thermal survey into a bag + truth.

Writes ``DIR/survey/`` (a rosbag2 folder: metadata.yaml + survey.mcap) or with ``--mcap`` the
single file ``DIR/survey.mcap``, and the ground truth ``DIR/truth/`` (cameras.csv with the exact
poses, scene.json to rebuild the scene; see :mod:`pv_thermal_matcher.sim.truth`). Topics and types
are those of :mod:`pv_thermal_matcher.io.bags`.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def _parser() -> argparse.ArgumentParser:
    from ..sim.render import PALETTES
    from ..sim.scene import LAYOUTS

    p = argparse.ArgumentParser(prog='simulate_flight', description=__doc__.splitlines()[0])
    p.add_argument('--output', required=True, type=Path, metavar='DIR',
                   help='output folder (created; an existing bag in it is never overwritten)')
    p.add_argument('--strips', type=int, default=4, help='number of strips (default 4)')
    p.add_argument('--images-per-strip', type=int, default=12, metavar='M',
                   help='straight-flight images per strip (default 12; turn images come on top)')
    p.add_argument('--altitude-m', type=float, default=40.0, help='flight height (default 40)')
    p.add_argument('--layout', choices=LAYOUTS, default='dense', help='station layout preset')
    p.add_argument('--palette', choices=PALETTES, default='ironbow',
                   help='ironbow rgb8 (default), whitehot mono8, celsius 32FC1, counts mono16')
    p.add_argument('--seed', type=int, default=0)
    p.add_argument('--front-overlap', type=float, default=0.8)
    p.add_argument('--side-overlap', type=float, default=0.7)
    p.add_argument('--heading-deg', type=float, default=0.0,
                   help='heading of the first strip, clockwise from north (default 0)')
    p.add_argument('--row-azimuth-deg', type=float, default=None,
                   help='direction the panels face (default: the preset\'s 180 = south)')
    p.add_argument('--capture-interval-s', type=float, default=1.0)
    p.add_argument('--turn-images', type=int, default=2, help='images on each strip-end turn')
    p.add_argument('--compressed', action='store_true',
                   help='JPEG images on /thermal/image_raw/compressed instead of raw Image')
    form = p.add_mutually_exclusive_group()
    form.add_argument('--rosbag2-dir', action='store_true',
                      help='write a rosbag2 folder DIR/survey/ (metadata.yaml + .mcap; default)')
    form.add_argument('--mcap', action='store_true',
                      help='write one .mcap file DIR/survey.mcap instead of a rosbag2 folder')
    p.add_argument('--zstd', action='store_true',
                   help='zstd-compress the MCAP chunks (rosbag2\'s default for MCAP)')
    p.add_argument('--no-progress', action='store_true', help='no progress bar')
    return p


def main(args: list[str] | None = None) -> int:
    from tqdm import tqdm

    from ..core.errors import PvThermalError
    from ..io.bags import write_survey_bag
    from ..sim.flight import FlightConfig
    from ..sim.render import RenderConfig
    from ..sim.scene import scene_preset
    from ..sim.survey import SurveyConfig, simulate

    ns = _parser().parse_args(args)
    try:
        scene = scene_preset(ns.layout) if ns.row_azimuth_deg is None \
            else scene_preset(ns.layout, row_azimuth_deg=ns.row_azimuth_deg)
        config = SurveyConfig(
            layout=ns.layout, seed=ns.seed, scene=scene, render=RenderConfig(palette=ns.palette),
            flight=FlightConfig(strips=ns.strips, images_per_strip=ns.images_per_strip,
                                altitude_m=ns.altitude_m, front_overlap=ns.front_overlap,
                                side_overlap=ns.side_overlap, heading_deg=ns.heading_deg,
                                capture_interval_s=ns.capture_interval_s,
                                turn_images=ns.turn_images))
        if ns.compressed and config.render.encoding not in ('rgb8', 'mono8'):
            msg = f'--compressed needs an 8-bit palette, not {ns.palette}'
            raise PvThermalError(msg)
        out: Path = ns.output
        bag = out / ('survey.mcap' if ns.mcap else 'survey')
        if bag.exists() or (out / 'truth').exists():
            msg = f'{out} already holds a survey, not overwriting'
            raise PvThermalError(msg)
        out.mkdir(parents=True, exist_ok=True)
        t0 = time.perf_counter()
        survey = simulate(config)
        survey.save_truth(out / 'truth')
        with tqdm(total=len(survey), unit='img', disable=ns.no_progress,
                  desc='simulate_flight') as bar:
            counts = write_survey_bag(survey, bag, compressed=ns.compressed, single_file=ns.mcap,
                                      zstd=ns.zstd, progress=bar)
        elapsed = time.perf_counter() - t0
    except PvThermalError as exc:
        print(f'simulate_flight: {exc}', file=sys.stderr)
        return 2
    print(json.dumps({'bag': str(bag), 'truth': str(out / 'truth'), 'images': len(survey),
                      'messages': counts, 'seconds': round(elapsed, 2),
                      'images_per_s': round(len(survey) / elapsed, 2)}))
    return 0


if __name__ == '__main__':
    sys.exit(main())

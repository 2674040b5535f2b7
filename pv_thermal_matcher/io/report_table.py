"""The paper's Table 2 for one run: images aligned, tie points total and used, RMS of the camera
position adjustments against GNSS in X/Y/Z, and time per image (summary.md + summary.json).

"Adjusted values of positions of images" (the paper's last columns) are adjusted minus GNSS
positions of the aligned images, in the local ENU frame (X east, Y north, Z up); small values
mean the tie points agree with the GNSS track. The common GNSS offset cannot be seen by the tie
points, so these values do not measure accuracy against the truth (``evaluate`` does that).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from ..core.types import SurveyResult


@dataclass(frozen=True)
class TriangulationSummary:
    images: int
    images_aligned: int
    images_failed: int  # frames whose processing raised and was counted (stats.error)
    tie_points_total: int  # tracks the frontend produced
    tie_points_used: int  # triangulated tracks with >= 2 observations in aligned images
    observations_total: int
    observations_used: int
    rejected_post_adjustment: int
    adjustment_rms_m: tuple[float, float, float]  # adjusted - GNSS, aligned images, X/Y/Z
    time_per_image_ms: float  # mean of FrameStats.time_total_ms
    time_per_image_p95_ms: float
    smoother_p95_ms: float
    refinement_s: float
    truncated: bool = False
    note: str = ''


def summarize(survey: SurveyResult, prior_positions_enu_m: Mapping[int, np.ndarray], *,
              tie_points_total: int, observations_total: int, refinement_s: float = 0.0,
              truncated: bool = False, note: str = '') -> TriangulationSummary:
    """Table-2 numbers of a run. ``prior_positions_enu_m``: GNSS position (3,) per image stamp."""
    aligned = {c.stamp_ns for c in survey.cameras if c.aligned}
    used_tracks, used_obs = 0, 0
    for tp in survey.tie_points:
        n = sum(1 for o in tp.observations if o.stamp_ns in aligned)
        if tp.position_enu_m is not None and n >= 2:
            used_tracks += 1
            used_obs += n
    d = np.array([c.pose.position_enu_m - np.asarray(prior_positions_enu_m[c.stamp_ns])
                  for c in survey.cameras if c.aligned and c.stamp_ns in prior_positions_enu_m])
    rms = tuple(float(v) for v in np.sqrt((d ** 2).mean(0))) if len(d) else (float('nan'),) * 3
    stats = survey.frame_stats
    total_ms = np.array([s.time_total_ms for s in stats]) if stats else np.zeros(1)
    smoother_ms = np.array([s.time_smoother_ms for s in stats]) if stats else np.zeros(1)
    return TriangulationSummary(
        images=len(survey.cameras), images_aligned=len(aligned),
        images_failed=sum(1 for s in stats if s.error), tie_points_total=tie_points_total,
        tie_points_used=used_tracks, observations_total=observations_total,
        observations_used=used_obs,
        rejected_post_adjustment=sum(s.rejected_post_adjustment for s in stats),
        adjustment_rms_m=rms, time_per_image_ms=float(total_ms.mean()),
        time_per_image_p95_ms=float(np.percentile(total_ms, 95)),
        smoother_p95_ms=float(np.percentile(smoother_ms, 95)), refinement_s=refinement_s,
        truncated=truncated, note=note)


def format_table(s: TriangulationSummary, method: str = 'pv_thermal_matcher') -> str:
    """Markdown in the layout of the paper's Table 2, then the run's details."""
    x, y, z = (100.0 * v for v in s.adjustment_rms_m)
    pct = 100.0 * s.observations_used / s.observations_total if s.observations_total else 0.0
    lines = [
        '| Method | Aligned images | Total points | Used points | RMS adjusted X (cm) '
        '| Y (cm) | Z (cm) | Time per image (s) |',
        '|---|---|---|---|---|---|---|---|',
        f'| {method} | {s.images_aligned}/{s.images} | {s.observations_total} | '
        f'{s.observations_used} ({pct:.1f} %) | {x:.1f} | {y:.1f} | {z:.1f} | '
        f'{s.time_per_image_ms / 1e3:.2f} |',
        '',
        f'- tie points (tracks): {s.tie_points_total} total, {s.tie_points_used} used '
        '(triangulated, >= 2 observations in aligned images)',
        f'- points = observations (point features and line endpoints); rejected after '
        f'adjustment (residual > 3 x RMSE): {s.rejected_post_adjustment}',
        f'- time per image: mean {s.time_per_image_ms:.0f} ms, p95 '
        f'{s.time_per_image_p95_ms:.0f} ms (smoother p95 {s.smoother_p95_ms:.0f} ms); global '
        f'refinement {s.refinement_s:.1f} s',
        f'- images that failed and were counted: {s.images_failed}',
    ]
    if s.truncated:
        lines.append('- the bag is truncated: processed up to the break')
    if s.note:
        lines.append(f'- {s.note}')
    return '\n'.join(lines) + '\n'


def write_summary(directory: str | Path, summary: TriangulationSummary) -> tuple[Path, Path]:
    """Write summary.md and summary.json into ``directory``; returns their paths."""
    out = Path(directory)
    md, js = out / 'summary.md', out / 'summary.json'
    md.write_text('# Aerial triangulation summary (paper Table 2 layout)\n\n'
                  + format_table(summary))
    js.write_text(json.dumps(asdict(summary), indent=2) + '\n')
    return md, js

"""Neighbour selection by predicted ground-footprint overlap and strip bookkeeping (paper 2.3.1).

Each image's coverage is its four corners projected with the collinearity equations onto the mean
ground height (``geometry.footprint_en``). A stored image is a neighbour of the new one when the
overlapping degree (intersection over the larger footprint) reaches delta_3; images of other
strips get reserved slots so that strips are tied to each other, not only along the flight line.

Strips and strip-end turns come from the heading (the paper reads the yaw of the exterior
orientation): a yaw rate above ``turn_yaw_rate_deg`` per image marks a turn image, and a heading
that left the strip's heading by more than ``strip_yaw_change_deg`` starts a new strip.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from .config import CriteriaConfig, NeighbourConfig
from .errors import GeometryError
from .geometry import CameraIntrinsics, CameraPose, footprint_en, footprint_overlap


def yaw_difference_deg(a_deg: float, b_deg: float) -> float:
    """Smallest absolute difference of two headings, degrees in [0, 180]."""
    d = (a_deg - b_deg) % 360.0
    return min(d, 360.0 - d)


def predicted_footprint(pose: CameraPose, intrinsics: CameraIntrinsics,
                        ground_height_m: float) -> np.ndarray | None:
    """Footprint (4, 2) east/north at the mean ground height, or None when a corner misses it."""
    try:
        return footprint_en(pose, intrinsics, ground_height_m)
    except GeometryError:
        return None


class StripTracker:
    """Assigns strip ids and flags strip-end turn images from the sequence of headings."""

    def __init__(self, neighbour_config: NeighbourConfig = NeighbourConfig(),
                 criteria_config: CriteriaConfig = CriteriaConfig()) -> None:
        self._strip_change_deg = neighbour_config.strip_yaw_change_deg
        self._turn_rate_deg = criteria_config.turn_yaw_rate_deg
        self._strip_id = 0
        self._strip_yaw: float | None = None
        self._last_yaw: float | None = None
        self._straight: dict[int, int] = {}  # strip id -> images flown straight in it

    def update(self, yaw_deg: float) -> tuple[int, bool]:
        """Feed the next image's heading; returns (strip id, is a strip-end turn image)."""
        turn = False
        if self._last_yaw is not None:
            turn = yaw_difference_deg(yaw_deg, self._last_yaw) > self._turn_rate_deg
        if self._strip_yaw is None:
            self._strip_yaw = yaw_deg
        elif yaw_difference_deg(yaw_deg, self._strip_yaw) > self._strip_change_deg:
            self._strip_id += 1
            self._strip_yaw = yaw_deg
        elif not turn:
            self._strip_yaw = yaw_deg  # straight flight: follow slow heading drift
        self._last_yaw = yaw_deg
        if not turn:
            self._straight[self._strip_id] = self._straight.get(self._strip_id, 0) + 1
        return self._strip_id, turn

    def strips_flown_since(self, strip_id: int, *, min_images: int = 3) -> int:
        """Strips from ``strip_id`` up to the current one (excluded) with at least
        ``min_images`` straight images: a turn's heading steps can open ids of a turn image
        or two, which are no strips."""
        return sum(1 for sid, n in self._straight.items()
                   if strip_id <= sid < self._strip_id and n >= min_images)


@dataclass(frozen=True)
class NeighbourChoice:
    """A selected neighbour: its stamp, overlapping degree and whether it is in another strip."""

    stamp_ns: int
    overlap: float
    cross_strip: bool


def select_neighbours(footprint: np.ndarray | None, strip_id: int,
                      candidates: Sequence[tuple[int, np.ndarray | None, int]],
                      config: NeighbourConfig = NeighbourConfig(),
                      criteria: CriteriaConfig = CriteriaConfig()
                      ) -> tuple[list[NeighbourChoice], int]:
    """Choose neighbours of a new image among ``candidates`` (stamp_ns, footprint, strip id).

    Returns the choices (best overlap first, cross-strip slots reserved) and the number of
    overlapping candidates rejected by the coverage criterion (0 < overlap < delta_3).
    """
    if footprint is None or len(candidates) == 0:
        return [], 0
    centre = footprint.mean(axis=0)
    radius = float(np.max(np.linalg.norm(footprint - centre, axis=1)))
    scored: list[NeighbourChoice] = []
    rejected = 0
    for stamp, other, other_strip in candidates:
        if other is None:
            continue
        other_centre = other.mean(axis=0)
        other_radius = float(np.max(np.linalg.norm(other - other_centre, axis=1)))
        if np.linalg.norm(other_centre - centre) >= radius + other_radius:
            continue  # cannot overlap: skip the polygon clipping
        overlap = footprint_overlap(footprint, other)
        if overlap <= 0.0:
            continue
        if overlap < criteria.footprint_overlap_min:
            rejected += 1
            continue
        scored.append(NeighbourChoice(int(stamp), overlap, other_strip != strip_id))
    scored.sort(key=lambda c: (-c.overlap, c.stamp_ns))
    cross = [c for c in scored if c.cross_strip][:config.min_cross_strip]
    chosen = list(cross)
    for c in scored:
        if len(chosen) >= config.max_neighbours:
            break
        if c not in chosen:
            chosen.append(c)
    chosen = chosen[:config.max_neighbours]
    chosen.sort(key=lambda c: (-c.overlap, c.stamp_ns))
    return chosen, rejected

"""Chaining pair matches into tracks with stable ids.

A track is one ground point (a SIFT point, or a panel corner cut from matched line endpoints) seen
in several images. A feature is identified in its image by a key: ``('p', index)`` for a point,
``('l', index, end)`` for a line endpoint (end 0 = start, 1 = end of the directed segment).

Rules that keep ids stable and tracks clean (one wrong link spoils a whole track, platform.md):

* a match extends the stored feature's track to the new image, or starts a new track with both
  observations when the stored feature has none;
* a track never gets two observations in one image, and each (track, image) is recorded once;
* tracks are never merged: when the new feature already belongs to another track, the match is
  dropped (counted), so an id once published never changes meaning.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .types import TieKind

FeatureKey = tuple


@dataclass(frozen=True)
class TrackObservation:
    """One observation of a track in one image, pixel in OpenCV convention.

    ``line_angle_rad``: for a line endpoint, the direction of its segment in this image (rad,
    from +u toward +v, modulo pi): the adjustment weighs the endpoint's error along the segment
    and across it apart. NaN for a point, or when unknown."""

    track_id: int
    kind: TieKind
    stamp_ns: int
    u_px: float
    v_px: float
    line_angle_rad: float = math.nan


class TrackBook:
    """Per-image feature -> track assignments for the images in the window."""

    def __init__(self, first_id: int = 0) -> None:
        self._next_id = first_id
        self._by_image: dict[int, dict[FeatureKey, int]] = {}
        self._tracks_in_image: dict[int, set[int]] = {}
        self.conflicts = 0

    def add_image(self, stamp_ns: int) -> None:
        self._by_image.setdefault(stamp_ns, {})
        self._tracks_in_image.setdefault(stamp_ns, set())

    def forget(self, stamp_ns: int) -> None:
        self._by_image.pop(stamp_ns, None)
        self._tracks_in_image.pop(stamp_ns, None)

    def link_stored(self, stamp_a: int, key_a: FeatureKey, uv_a: tuple[float, float],
                    stamp_b: int, key_b: FeatureKey, uv_b: tuple[float, float],
                    kind: TieKind, angle_a_rad: float = math.nan,
                    angle_b_rad: float = math.nan) -> list[TrackObservation]:
        """Record a match between two stored images (a pair accepted after both arrived): the
        track of whichever feature has one is extended to the other; same rules as
        :meth:`link`. Nothing is recorded when either image is unknown (never added, or
        forgotten): :meth:`link` would add it back."""
        if stamp_a not in self._by_image or stamp_b not in self._by_image:
            return []
        if self.track_of(stamp_a, key_a) is None and self.track_of(stamp_b, key_b) is not None:
            return self.link(stamp_b, key_b, uv_b, stamp_a, key_a, uv_a, kind,
                             angle_b_rad, angle_a_rad)
        return self.link(stamp_a, key_a, uv_a, stamp_b, key_b, uv_b, kind,
                         angle_a_rad, angle_b_rad)

    def track_of(self, stamp_ns: int, key: FeatureKey) -> int | None:
        return self._by_image.get(stamp_ns, {}).get(key)

    def __len__(self) -> int:
        return len(self._by_image)

    def share_an_image(self, track_a: int, track_b: int) -> bool:
        """True when both tracks are observed in one window image: then they are two
        different points (a feature belongs to one track per image). Tracks that do not share
        an image may be the same point seen from two parts of the survey that meet here."""
        return any(track_a in tracks and track_b in tracks
                   for tracks in self._tracks_in_image.values())

    def link(self, old_stamp: int, old_key: FeatureKey, old_uv: tuple[float, float],
             new_stamp: int, new_key: FeatureKey, new_uv: tuple[float, float],
             kind: TieKind, old_angle_rad: float = math.nan,
             new_angle_rad: float = math.nan) -> list[TrackObservation]:
        """Record a match between a stored image's feature and the new image's feature
        (the angles: a line endpoint's segment direction in each image, see
        :class:`TrackObservation`).

        Returns the observations this adds (none, one, or two for a new track).
        """
        old_map = self._by_image.get(old_stamp)
        if old_map is None:
            return []
        self.add_image(new_stamp)
        new_map = self._by_image[new_stamp]
        new_tracks = self._tracks_in_image[new_stamp]
        existing_new = new_map.get(new_key)
        track = old_map.get(old_key)
        if existing_new is not None:
            if existing_new != track:
                self.conflicts += 1
            return []
        if track is not None:
            if track in new_tracks:
                self.conflicts += 1
                return []
            new_map[new_key] = track
            new_tracks.add(track)
            return [TrackObservation(track, kind, new_stamp, float(new_uv[0]), float(new_uv[1]),
                                     new_angle_rad)]
        track = self._next_id
        self._next_id += 1
        old_map[old_key] = track
        self._tracks_in_image[old_stamp].add(track)
        new_map[new_key] = track
        new_tracks.add(track)
        return [TrackObservation(track, kind, old_stamp, float(old_uv[0]), float(old_uv[1]),
                                 old_angle_rad),
                TrackObservation(track, kind, new_stamp, float(new_uv[0]), float(new_uv[1]),
                                 new_angle_rad)]

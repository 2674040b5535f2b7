"""Footprint offsets: the priors' horizontal error, measured pair by pair and chained.

Every panel looks like its neighbour, so a pair's coarse alignment is only as good as the
prediction it starts from: a predicted displacement off by more than half a module lands on the
neighbouring module. The priors' relative error between two images grows with the time between
them (GNSS wander, attitude bias): small for the previous image, up to a module or more for an
image of the adjacent strip taken minutes earlier.

Each matched pair measures it. Model: image i's prior footprint sits ``d_i`` (east, north; m) off
the true ground, so a pair (a, b) whose alignment moved the predicted mapping by ``delta`` (on
the ground, in b) says ``d_b = d_a + delta``. A new image

1. starts from the offset of the image before it (the errors are correlated in time),
2. is matched nearest-in-time first, each accepted pair updating its offset, so the later pairs
   (the adjacent strip) are predicted from poses corrected by both images' offsets;
3. gets the consensus of its pairs; a pair whose ``d_b`` disagrees with it by more than
   ``offset_tolerance_m`` is misaligned by a repetition (a module is 1 m, the chain's own error
   decimetres) and rejected: the coordinate-difference criterion across the image's pairs,
   geometric, so it works where the pairs share no tracks yet.

Offsets are relative, so they live in *families*: the images connected by accepted pairs.
Corrected predictions and the consensus are used only within a family; a pair with an image of
another family is predicted from the raw priors, as if no offsets existed. Two families meet in
an image matched to both; one is re-expressed in the other's reference only when at least two
of the image's pairs with it agree (one wrong link would otherwise steer every later prediction
between the two onto the same wrong module).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import CameraIntrinsics, CameraPose, apply_homography, intersect_plane


@dataclass
class Offset:
    """One image's footprint offset (east, north; m) in the reference of its family."""

    en_m: np.ndarray
    family: int
    measured: bool = False  # False: a guess (no accepted pair yet), never used to correct


def corrected_pose(pose: CameraPose, offset_en_m: np.ndarray) -> CameraPose:
    """The prior pose moved so its footprint no longer carries the offset (east, north; m)."""
    shift = np.array([offset_en_m[0], offset_en_m[1], 0.0])
    return CameraPose(pose.position_enu_m - shift, pose.enu_from_optical)


def ground_shift_m(h_predicted: np.ndarray, h_measured: np.ndarray, pose_b: CameraPose,
                   intrinsics_b: CameraIntrinsics, plane_height_m: float) -> np.ndarray | None:
    """The alignment's correction of a pair, on the ground (east, north; m): where b's centre
    really is minus where the predicted mapping put it, both through b's (used) pose at the
    plane. None when a ray misses the plane."""
    centre = np.array([[(intrinsics_b.width_px - 1) / 2.0, (intrinsics_b.height_px - 1) / 2.0]])
    try:
        in_a = apply_homography(np.linalg.inv(h_measured), centre)
    except (np.linalg.LinAlgError, ValueError, ArithmeticError):
        return None
    # The a-point that truly lands at b's centre is one tie.
    return tie_shift_m(h_predicted, in_a, centre, pose_b, intrinsics_b, plane_height_m)


def tie_shift_m(h_predicted: np.ndarray, uv_a_px: np.ndarray, uv_b_px: np.ndarray,
                pose_b: CameraPose, intrinsics_b: CameraIntrinsics,
                plane_height_m: float) -> np.ndarray | None:
    """The same correction measured at the ties themselves (east, north; m): the median over
    the ties of where b sees each one minus where the predicted mapping puts it, on the plane
    through b's (used) pose. Unlike the pair's fitted mapping at b's centre it does not
    extrapolate: a few ties in one corner of the image measure the shift there, not a
    homography's guess at the centre. None without a tie whose rays meet the plane."""
    if len(uv_a_px) == 0:
        return None
    try:
        predicted = apply_homography(h_predicted, np.asarray(uv_a_px, dtype=np.float64))
        seen = intersect_plane(pose_b, intrinsics_b, np.asarray(uv_b_px, dtype=np.float64),
                               plane_height_m)
        put = intersect_plane(pose_b, intrinsics_b, predicted, plane_height_m)
    except (np.linalg.LinAlgError, ValueError, ArithmeticError):
        return None
    d = (seen - put)[:, :2]
    d = d[np.isfinite(d).all(axis=1)]
    if not len(d):
        return None
    return np.median(d, axis=0)


class OffsetBook:
    """Offsets of the window images, by stamp, with their families."""

    def __init__(self) -> None:
        self._by_stamp: dict[int, Offset] = {}
        self._next_family = 0

    def get(self, stamp_ns: int) -> Offset | None:
        return self._by_stamp.get(stamp_ns)

    def forget(self, stamp_ns: int) -> None:
        self._by_stamp.pop(stamp_ns, None)

    def new_family(self) -> int:
        self._next_family += 1
        return self._next_family - 1

    def set(self, stamp_ns: int, offset: Offset) -> None:
        self._by_stamp[stamp_ns] = offset

    def merge(self, keep: int, other: int, delta_en_m: np.ndarray) -> None:
        """Re-express family ``other`` in ``keep``'s reference: its offsets move by delta."""
        for off in self._by_stamp.values():
            if off.family == other:
                off.en_m = off.en_m + delta_en_m
                off.family = keep


def consensus(candidates: list[np.ndarray], tolerance_m: float) -> tuple[np.ndarray, list[bool]]:
    """The agreed offset of several measurements (K, 2) and which agree with it.

    Three or more: the component-wise median. Fewer: the first (the nearest in time, the best
    predicted pair) is the reference.
    """
    c = np.asarray(candidates, dtype=np.float64).reshape(-1, 2)
    ref = np.median(c, axis=0) if len(c) >= 3 else c[0]
    ok = np.linalg.norm(c - ref, axis=1) <= tolerance_m
    return np.mean(c[ok], axis=0) if ok.any() else ref, ok.tolist()


@dataclass
class MergeVote:
    """One image's measurement of how two offset families relate: ``off_to = off_from + d``
    (east, north; m), with the ties of the pairs that measured it, held until the families
    merge (``Frontend``). Pairs: (stored stamp, ties) of the image ``stamp_ns``."""

    stamp_ns: int
    family_from: int
    family_to: int
    d_en_m: np.ndarray
    pairs: list

    def between(self, f1: int, f2: int) -> np.ndarray | None:
        """d re-expressed as ``off_f2 = off_f1 + d``; None when the vote is about other
        families."""
        if (self.family_from, self.family_to) == (f1, f2):
            return self.d_en_m
        if (self.family_from, self.family_to) == (f2, f1):
            return -self.d_en_m
        return None

    def remap(self, keep: int, other: int, delta_en_m: np.ndarray) -> None:
        """Follow ``OffsetBook.merge(keep, other, delta)``: ``off_keep = off_other + delta``."""
        if self.family_from == other:
            self.family_from, self.d_en_m = keep, self.d_en_m - delta_en_m
        if self.family_to == other:
            self.family_to, self.d_en_m = keep, self.d_en_m + delta_en_m


def merge_decision(votes: list[np.ndarray], tolerance_m: float,
                   votes_min: int) -> tuple[np.ndarray, list[bool]] | None:
    """The agreed relation of two families from several images' votes (K, 2), and which
    votes agree with it; None while undecided.

    Every image of a family predicts its pairs with the other family from the raw priors,
    so each vote is an independent draw of the priors' relative error: one image's vote lands
    on the neighbouring module as often as its prior is off by half a module, all of its pairs
    with it (they share its prior). A relation is agreed when the largest group of votes
    within ``tolerance_m`` of one of them has at least ``votes_min`` members and at least
    twice as many as the votes outside it.
    """
    if not votes:
        return None
    v = np.asarray(votes, dtype=np.float64).reshape(-1, 2)
    near = np.linalg.norm(v[:, None, :] - v[None, :, :], axis=2) <= tolerance_m
    counts = near.sum(axis=1)
    best = int(np.argmax(counts))  # the first of the largest groups (the earliest vote)
    n = int(counts[best])
    if n < votes_min or n < 2 * (len(v) - n):
        return None
    ok = near[best]
    return np.mean(v[ok], axis=0), ok.tolist()

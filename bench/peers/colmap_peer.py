"""COLMAP (pycolmap 4.2.1, CPU) as a peer: the paper's COLMAP row, run on the same images.

Two modes, both ending in the project's export contract (``cameras.csv``, ``tie_points.csv``) so
the same ``evaluate`` scores them:

* ``run_colmap``: COLMAP end to end: its own SIFT (``first_octave=0``: about 3x faster on
  640x512 than the default -1, platform.md), spatial matching with the GNSS pose priors written
  through ``Database.write_pose_prior`` (the paper's settings: max 350 neighbours within 100 m,
  ignore z), geometric verification, incremental mapping (optionally with the prior positions in
  its bundle adjustment), then a best-fit similarity to the GNSS positions.
* ``run_colmap_on_tracks``: COLMAP's verification and mapper on tie points from elsewhere (this
  pipeline's ``tie_points.csv``), imported as keypoints and matches through the Database API.

Pixels: COLMAP puts pixel centres at +0.5, OpenCV (this project) at integers; every keypoint and
principal point crosses that boundary here. COLMAP's camera frame (x right, y down, z forward) is
the REP-103 optical frame, so ``enu_from_optical`` is ``R_cam_from_world^T`` in the aligned world.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
import time
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from pv_thermal_matcher.core.errors import InputError, PvThermalError
from pv_thermal_matcher.core.geometry import CameraIntrinsics, CameraPose, EnuFrame
from pv_thermal_matcher.core.sync import FrameAssembler
from pv_thermal_matcher.core.types import CameraEstimate, Frame, Observation

#: COLMAP's pixel origin minus OpenCV's: COLMAP pixel = OpenCV pixel + 0.5.
COLMAP_PIXEL_OFFSET = 0.5


@dataclass(frozen=True)
class ColmapPeerConfig:
    """COLMAP options; defaults follow the paper's COLMAP 3.7 settings where it gives them."""

    first_octave: int = 0  # COLMAP default -1 (upsampled); 0 is ~3x faster on 640x512
    max_num_features: int = 8192  # COLMAP default
    max_ratio: float = 0.8  # COLMAP default SIFT ratio test
    max_num_neighbors: int = 350  # paper: spatial matching, max_num_neighbors 350
    max_distance_m: float = 100.0  # paper: max_distance 100
    ignore_z: bool = True  # paper: ignore_z
    use_prior_position: bool = True  # pose priors in the mapper's bundle adjustment (COLMAP 4)
    min_model_size: int = 3  # smallest model kept (COLMAP default 10)
    num_threads: int = 1  # one core per method keeps the comparison fair on a shared machine
    max_runtime_s: int = -1  # mapper time budget (COLMAP's max_runtime_seconds; -1 = none)
    # The intrinsics are known exactly (camera_info), as this pipeline assumes: keep them fixed.
    refine_intrinsics: bool = False
    seed: int = 0


@dataclass
class ColmapRun:
    """What a COLMAP run produced, in the ENU world frame after the similarity to GNSS."""

    cameras: list[CameraEstimate]  # registered images of the largest model
    tracks: list[list[Observation]]  # one list per 3D point (the tie points used), OpenCV pixels
    images_total: int
    models: int  # reconstructions COLMAP made (the block may fall apart into several)
    total_tracks: int  # tie points matched: tracks of all verified matches before mapping
    total_observations: int
    mean_reprojection_error_px: float
    similarity_scale: float  # scale of the similarity that brought the model onto GNSS
    timings_s: dict[str, float] = field(default_factory=dict)

    @property
    def used_observations(self) -> int:
        return sum(len(t) for t in self.tracks)


def _gray_u8(frame: Frame) -> np.ndarray:
    """The image as 8-bit grey, what COLMAP's SIFT reads; mono16/32FC1 stretched per image."""
    img = frame.image
    if img.ndim == 3:
        code = cv2.COLOR_RGB2GRAY if frame.encoding == 'rgb8' else cv2.COLOR_BGR2GRAY
        return cv2.cvtColor(np.ascontiguousarray(img), code)
    if img.dtype == np.uint8:
        return img
    finite = np.isfinite(img)
    lo, hi = (np.percentile(img[finite], [0.5, 99.5]) if finite.any() else (0.0, 1.0))
    scaled = (np.nan_to_num(img.astype(np.float64), nan=lo) - lo) / max(hi - lo, 1e-9)
    return np.clip(scaled * 255.0 + 0.5, 0, 255).astype(np.uint8)


def _name(stamp_ns: int) -> str:
    return f'{stamp_ns}.png'


def _camera_params(intr: CameraIntrinsics) -> str:
    # PINHOLE fx, fy, cx, cy with COLMAP's pixel origin; the simulator renders undistorted images.
    return (f'{intr.fx_px!r},{intr.fy_px!r},{intr.cx_px + COLMAP_PIXEL_OFFSET!r},'
            f'{intr.cy_px + COLMAP_PIXEL_OFFSET!r}')


def _write_images(frames: Iterable[Frame], image_dir: Path) -> tuple[list[int], dict, dict]:
    """PNG files for COLMAP; returns the stamps, their prior poses and sigmas, and intrinsics."""
    image_dir.mkdir(parents=True, exist_ok=True)
    stamps: list[int] = []
    priors: dict[int, tuple[CameraPose, np.ndarray]] = {}
    intrinsics: dict[int, CameraIntrinsics] = {}
    for frame in frames:
        stamps.append(frame.stamp_ns)
        priors[frame.stamp_ns] = (frame.prior.pose, np.asarray(frame.prior.position_sigma_m))
        intrinsics[frame.stamp_ns] = frame.intrinsics
        cv2.imwrite(str(image_dir / _name(frame.stamp_ns)), _gray_u8(frame))
    return stamps, priors, intrinsics


def _import(database: Path, image_dir: Path, stamps: Sequence[int],
            intrinsics: CameraIntrinsics, priors: dict) -> dict[int, int]:
    """Images with one shared PINHOLE camera and their GNSS pose priors; stamp -> image_id."""
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = 'PINHOLE'
    reader.camera_params = _camera_params(intrinsics)
    pycolmap.Database.open(database).close()  # import_images wants an existing database
    pycolmap.import_images(database, image_dir, pycolmap.CameraMode.SINGLE,
                           [_name(s) for s in stamps], reader)
    ids: dict[int, int] = {}
    with pycolmap.Database.open(database) as db:
        for image in db.read_all_images():
            stamp = int(Path(image.name).stem)
            ids[stamp] = image.image_id
            pose, sigma = priors[stamp]
            db.write_pose_prior(pycolmap.PosePrior(
                corr_data_id=image.data_id, position=pose.position_enu_m,
                position_covariance=np.diag(np.maximum(sigma, 1e-3) ** 2),
                coordinate_system=pycolmap.PosePriorCoordinateSystem.CARTESIAN))
    return ids


def _verified_tracks(database: Path) -> tuple[int, int]:
    """(tracks, observations) of the union of all verified inlier matches (union-find)."""
    parent: dict[tuple[int, int], tuple[int, int]] = {}

    def find(x: tuple[int, int]) -> tuple[int, int]:
        parent.setdefault(x, x)
        while parent[x] != x:
            parent[x] = parent[parent[x]]
            x = parent[x]
        return x

    with pycolmap.Database.open(database) as db:
        pair_ids, geometries = db.read_two_view_geometries()
        for pair_id, geom in zip(pair_ids, geometries, strict=True):
            id1, id2 = pycolmap.pair_id_to_image_pair(pair_id)
            for a, b in np.asarray(geom.inlier_matches).reshape(-1, 2):
                ra, rb = find((id1, int(a))), find((id2, int(b)))
                if ra != rb:
                    parent[ra] = rb
    roots = {find(x) for x in list(parent)}
    return len(roots), len(parent)


def _mapper_options(config: ColmapPeerConfig) -> pycolmap.IncrementalPipelineOptions:
    options = pycolmap.IncrementalPipelineOptions()
    options.num_threads = config.num_threads
    options.random_seed = config.seed
    options.min_model_size = config.min_model_size
    options.extract_colors = False
    options.use_prior_position = config.use_prior_position
    options.max_runtime_seconds = config.max_runtime_s
    options.mapper.num_threads = config.num_threads
    options.ba_refine_focal_length = config.refine_intrinsics
    options.ba_refine_extra_params = config.refine_intrinsics
    options.mapper.abs_pose_refine_focal_length = config.refine_intrinsics
    options.mapper.abs_pose_refine_extra_params = config.refine_intrinsics
    return options


def _align(rec: pycolmap.Reconstruction, id_to_stamp: dict[int, int], priors: dict) -> float:
    """Move the model onto the GNSS positions by the least-squares similarity; returns its scale.

    Least squares over every registered image (not RANSAC): a folded block then lands with its
    error spread over all images instead of a consistent part fitted and the rest far off, which
    is the kinder choice for the peer's absolute errors.
    """
    reg = list(rec.reg_image_ids())
    if len(reg) < 3:
        return float('nan')
    src = np.array([rec.image(i).projection_center() for i in reg])
    tgt = np.array([priors[id_to_stamp[i]][0].position_enu_m for i in reg])
    sim = pycolmap.estimate_sim3d(src, tgt)
    if sim is None:
        return float('nan')
    rec.transform(sim)
    return float(sim.scale)


def _harvest(rec: pycolmap.Reconstruction, id_to_stamp: dict[int, int], priors: dict,
             ) -> tuple[list[CameraEstimate], list[list[Observation]]]:
    cameras = []
    for image_id in sorted(rec.reg_image_ids(), key=lambda i: id_to_stamp[i]):
        image = rec.image(image_id)
        cam_from_world = image.cam_from_world()
        r = np.asarray(cam_from_world.rotation.matrix())
        cameras.append(CameraEstimate(stamp_ns=id_to_stamp[image_id],
                                      pose=CameraPose(image.projection_center(), r.T),
                                      aligned=True))
    tracks = []
    for point in rec.points3D.values():
        obs = []
        for el in point.track.elements:
            xy = rec.image(el.image_id).points2D[el.point2D_idx].xy
            obs.append(Observation(id_to_stamp[el.image_id], float(xy[0]) - COLMAP_PIXEL_OFFSET,
                                   float(xy[1]) - COLMAP_PIXEL_OFFSET))
        tracks.append(obs)
    return cameras, tracks


def _map_and_collect(database: Path, image_dir: Path, work_dir: Path, ids: dict[int, int],
                     priors: dict, config: ColmapPeerConfig, timings: dict[str, float]
                     ) -> ColmapRun:
    total_tracks, total_obs = _verified_tracks(database)
    t0 = time.perf_counter()
    sparse = work_dir / 'sparse'
    sparse.mkdir(parents=True, exist_ok=True)
    models = pycolmap.incremental_mapping(database, image_dir, sparse, _mapper_options(config))
    timings['mapping'] = time.perf_counter() - t0
    id_to_stamp = {v: k for k, v in ids.items()}
    cameras: list[CameraEstimate] = []
    tracks: list[list[Observation]] = []
    reproj, scale = float('nan'), float('nan')
    if models:
        rec = max(models.values(), key=lambda r: r.num_reg_images())
        scale = _align(rec, id_to_stamp, priors)
        if math.isfinite(scale):
            cameras, tracks = _harvest(rec, id_to_stamp, priors)
            reproj = float(rec.compute_mean_reprojection_error())
    return ColmapRun(cameras=cameras, tracks=tracks, images_total=len(ids), models=len(models),
                     total_tracks=total_tracks, total_observations=total_obs,
                     mean_reprojection_error_px=reproj, similarity_scale=scale, timings_s=timings)


def _prepare(frames: Iterable[Frame], work_dir: Path) -> tuple:
    """A fresh database with the frames' images and pose priors: (database, image_dir, stamps,
    priors, intrinsics of the first frame, stamp -> image_id, timings)."""
    database, image_dir = work_dir / 'database.db', work_dir / 'images'
    database.unlink(missing_ok=True)
    t0 = time.perf_counter()
    stamps, priors, intrinsics = _write_images(frames, image_dir)
    if not stamps:
        msg = 'no frames: nothing for COLMAP to reconstruct'
        raise InputError(msg)
    ids = _import(database, image_dir, stamps, intrinsics[stamps[0]], priors)
    return (database, image_dir, stamps, priors, intrinsics[stamps[0]], ids,
            {'import': time.perf_counter() - t0})


def run_colmap(frames: Iterable[Frame], work_dir: str | Path,
               config: ColmapPeerConfig = ColmapPeerConfig()) -> ColmapRun:
    """COLMAP end to end on ``frames`` (its SIFT, spatial matching with priors, mapping).

    ``work_dir`` receives ``images/`` (8-bit PNGs), ``database.db`` and ``sparse/`` (the models).
    All frames must share one camera (the first frame's intrinsics are used).
    """
    work_dir = Path(work_dir)
    database, image_dir, stamps, priors, intrinsics, ids, timings = _prepare(frames, work_dir)
    t0 = time.perf_counter()
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.num_threads = config.num_threads
    extraction.sift.first_octave = config.first_octave
    extraction.sift.max_num_features = config.max_num_features
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = 'PINHOLE'
    reader.camera_params = _camera_params(intrinsics)
    pycolmap.extract_features(database, image_dir, [_name(s) for s in stamps],
                              pycolmap.CameraMode.SINGLE, reader, extraction,
                              pycolmap.Device.cpu)
    timings['features'] = time.perf_counter() - t0

    t0 = time.perf_counter()
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = config.num_threads
    matching.sift.max_ratio = config.max_ratio
    pairing = pycolmap.SpatialPairingOptions()
    pairing.max_num_neighbors = config.max_num_neighbors
    pairing.max_distance = config.max_distance_m
    pairing.ignore_z = config.ignore_z
    pairing.num_threads = config.num_threads
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = config.seed
    pycolmap.match_spatial(database, matching, pairing, verification, pycolmap.Device.cpu)
    timings['matching'] = time.perf_counter() - t0
    return _map_and_collect(database, image_dir, work_dir, ids, priors, config, timings)


def run_colmap_on_tracks(frames: Iterable[Frame], tracks: dict[int, list[Observation]],
                         work_dir: str | Path, config: ColmapPeerConfig = ColmapPeerConfig()
                         ) -> ColmapRun:
    """COLMAP's verification and mapper on external tie points (track_id -> observations).

    Each image's observations become its keypoints; every pair of images sharing tracks gets
    their common observations as matches, which COLMAP verifies geometrically as if it had
    matched them itself (what ``colmap matches_importer`` does).
    """
    work_dir = Path(work_dir)
    database, image_dir, stamps, priors, _, ids, timings = _prepare(frames, work_dir)
    t0 = time.perf_counter()
    # Keypoint index of each (track, image): one keypoint per observation.
    keypoints: dict[int, list[tuple[float, float]]] = {s: [] for s in stamps}
    index: dict[int, dict[int, int]] = {}
    for track_id, observations in tracks.items():
        for obs in observations:
            if obs.stamp_ns not in keypoints or obs.stamp_ns in index.get(track_id, {}):
                continue  # an image outside this run, or a second observation in one image
            index.setdefault(track_id, {})[obs.stamp_ns] = len(keypoints[obs.stamp_ns])
            keypoints[obs.stamp_ns].append((obs.u_px + COLMAP_PIXEL_OFFSET,
                                            obs.v_px + COLMAP_PIXEL_OFFSET))
    pair_matches: dict[tuple[int, int], list[tuple[int, int]]] = {}
    for per_image in index.values():
        members = sorted(per_image.items(), key=lambda kv: ids[kv[0]])
        for i, (sa, ka) in enumerate(members):
            for sb, kb in members[i + 1:]:
                pair_matches.setdefault((ids[sa], ids[sb]), []).append((ka, kb))
    with pycolmap.Database.open(database) as db:
        for stamp, kps in keypoints.items():
            db.write_keypoints(ids[stamp], np.asarray(kps, dtype=np.float32).reshape(-1, 2))
        for (id1, id2), matches in pair_matches.items():
            db.write_matches(id1, id2, np.asarray(matches, dtype=np.uint32))
    timings['import_tie_points'] = time.perf_counter() - t0
    t0 = time.perf_counter()
    verification = pycolmap.TwoViewGeometryOptions()
    verification.ransac.random_seed = config.seed
    pycolmap.geometric_verification(database, two_view_geometry_options=verification)
    timings['matching'] = time.perf_counter() - t0
    return _map_and_collect(database, image_dir, work_dir, ids, priors, config, timings)


# ----------------------------------------------------------------------------------------------
# Bag in, export contract out


def frames_from_bag(bag: str | Path, assembler: FrameAssembler) -> Iterator[Frame]:
    """The bag's images with their GNSS/attitude priors, assembled as the pipeline does.

    Messages that fail to decode are counted in ``assembler`` and skipped; the ENU origin is
    ``assembler.origin`` (the first fix) once the first frame has come out.
    """
    from pv_thermal_matcher.io import decode
    from pv_thermal_matcher.io.bags import (
        TOPIC_ATTITUDE,
        TOPIC_CAMERA_INFO,
        TOPIC_GNSS,
        TOPIC_IMAGE,
        TOPIC_IMAGE_COMPRESSED,
        iter_bag,
        require_topics,
    )

    require_topics(bag)
    for m in iter_bag(bag):
        try:
            if m.topic == TOPIC_GNSS:
                out = assembler.add_fix(decode.gnss_fix_from_msg(m.message))
            elif m.topic == TOPIC_ATTITUDE:
                out = assembler.add_attitude(decode.attitude_from_quaternion_msg(m.message))
            elif m.topic == TOPIC_CAMERA_INFO:
                out = assembler.set_intrinsics(decode.intrinsics_from_camera_info_msg(m.message))
            elif m.topic in (TOPIC_IMAGE, TOPIC_IMAGE_COMPRESSED):
                convert = (decode.image_from_msg if m.topic == TOPIC_IMAGE
                           else decode.image_from_compressed_msg)
                image, encoding = convert(m.message)
                out = assembler.add_image(decode.header_stamp_ns(m.message), image, encoding)
            else:
                continue
        except PvThermalError as exc:
            assembler.count_drop(m.log_time_ns, 'decode_failed', str(exc))
            continue
        yield from out
    yield from assembler.flush()


class _PriorRecorder:
    """Passes frames through, keeping each one's prior (for priors.csv and the adjustments)."""

    def __init__(self, frames: Iterable[Frame]) -> None:
        self._frames = frames
        self.priors: dict[int, CameraPose] = {}

    def __iter__(self) -> Iterator[Frame]:
        for frame in self._frames:
            self.priors[frame.stamp_ns] = frame.prior.pose
            yield frame


def rms_adjustment_vs_gnss_m(cameras: Sequence[CameraEstimate],
                             priors: dict[int, CameraPose]) -> list[float] | None:
    """RMS of adjusted minus GNSS positions per ENU axis (m): the paper's Table 2 metric."""
    delta = np.array([c.pose.position_enu_m - priors[c.stamp_ns].position_enu_m
                      for c in cameras if c.stamp_ns in priors]).reshape(-1, 3)
    return [float(v) for v in np.sqrt(np.mean(delta ** 2, axis=0))] if len(delta) else None


def export_run(run: ColmapRun, out_dir: Path, enu: EnuFrame, priors: dict[int, CameraPose],
               wall_s: float, method: str = 'colmap') -> dict[str, object]:
    """cameras.csv, tie_points.csv, priors.csv and summary.json of a run; returns the summary.

    The summary uses process_bag's summary.json names (io/report_table.py) where they exist:
    tie points are tracks, observations are the paper's "points".
    """
    from pv_thermal_matcher.io import exports

    out_dir.mkdir(parents=True, exist_ok=True)
    exports.write_cameras_csv(out_dir / 'cameras.csv', exports.camera_rows(
        [c.stamp_ns for c in run.cameras], [c.pose for c in run.cameras], enu))
    exports.write_tie_points_csv(out_dir / 'tie_points.csv', (
        exports.TieRow(track_id, o.stamp_ns, o.u_px, o.v_px)
        for track_id, track in enumerate(run.tracks) for o in track))
    stamps = sorted(priors)
    exports.write_cameras_csv(out_dir / 'priors.csv',
                              exports.camera_rows(stamps, [priors[s] for s in stamps], enu))
    summary: dict[str, object] = {
        'method': method, 'images': run.images_total, 'images_aligned': len(run.cameras),
        'tie_points_total': run.total_tracks, 'tie_points_used': len(run.tracks),
        'observations_total': run.total_observations,
        'observations_used': run.used_observations, 'models': run.models,
        'mean_reprojection_error_px': run.mean_reprojection_error_px,
        'similarity_scale': run.similarity_scale,
        'adjustment_rms_m': rms_adjustment_vs_gnss_m(run.cameras, priors),
        'seconds_per_image': wall_s / max(run.images_total, 1),
        'timings_s': run.timings_s,
    }
    (out_dir / 'summary.json').write_text(json.dumps(summary, indent=2) + '\n')
    return summary


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog='colmap_peer', description='COLMAP (pycolmap) on a survey bag, exported through '
        'the cameras.csv / tie_points.csv contract.')
    parser.add_argument('bag', type=Path, help='survey bag (rosbag2 folder or .mcap)')
    parser.add_argument('-o', '--output', type=Path, required=True, help='run folder')
    parser.add_argument('--tie-points', type=Path, default=None, metavar='CSV',
                        help='map these tie points (tie_points.csv) instead of COLMAP\'s own SIFT')
    parser.add_argument('--max-runtime-s', type=int, default=-1,
                        help='mapper time budget in seconds (default: none)')
    parser.add_argument('--threads', type=int, default=1, help='COLMAP threads (default 1)')
    parser.add_argument('--max-neighbors', type=int, default=ColmapPeerConfig.max_num_neighbors,
                        help='spatial matching: neighbours per image (default %(default)s, '
                             'the paper\'s setting)')
    parser.add_argument('--keep-images', action='store_true',
                        help='keep the PNGs COLMAP read (work/images)')
    ns = parser.parse_args(argv)
    from pv_thermal_matcher.io import exports

    config = ColmapPeerConfig(max_runtime_s=ns.max_runtime_s, num_threads=ns.threads,
                              max_num_neighbors=ns.max_neighbors)
    t0 = time.perf_counter()
    assembler = FrameAssembler()
    frames = _PriorRecorder(frames_from_bag(ns.bag, assembler))
    work = ns.output / 'work'
    try:
        if ns.tie_points is None:
            run = run_colmap(frames, work, config)
        else:
            tracks: dict[int, list[Observation]] = {}
            for row in exports.read_tie_points_csv(ns.tie_points):
                tracks.setdefault(row.track_id, []).append(
                    Observation(row.stamp_ns, row.u_px, row.v_px))
            run = run_colmap_on_tracks(frames, tracks, work, config)
    except PvThermalError as exc:
        print(f'colmap_peer: {exc}', file=sys.stderr)
        return 2
    if assembler.origin is None:
        print(f'colmap_peer: {ns.bag}: no GNSS fix, no frame', file=sys.stderr)
        return 2
    summary = export_run(run, ns.output, assembler.origin, frames.priors,
                         time.perf_counter() - t0,
                         'colmap' if ns.tie_points is None else 'colmap_on_tracks')
    if not ns.keep_images:
        shutil.rmtree(work / 'images', ignore_errors=True)
    print(json.dumps({k: v for k, v in summary.items() if k != 'timings_s'}))
    return 0


if __name__ == '__main__':
    sys.exit(main())

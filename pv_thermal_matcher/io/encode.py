"""Core results -> serialized ROS 2 messages (CDR), without rclpy.

The live node publishes these bytes as they are (rclpy publishes serialized messages), the MCAP log
writes the same bytes, and the offline bag processor uses the same code, so what is published,
logged and exported cannot drift apart. Messages are built with a rosbags typestore of ROS 2 Jazzy
extended by pv_thermal_msgs, whose definitions are read from the .msg files (the repository's
msg_defs/msg, or the installed share/pv_thermal_msgs/msg).

Topic names are relative (resolved in the node's namespace); :data:`DEFAULT_OUTPUT_TOPICS` gives
the names both the node and the bag processor use.
"""

from __future__ import annotations

import functools
import math
import os
import struct
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..core.errors import BagError
from ..core.geometry import quaternion_xyzw_from_matrix
from ..core.types import CameraEstimate, FrameResult, FrameStats, SurveyResult, TiePoint

MSG_PACKAGE = 'pv_thermal_msgs'
TIE_POINT_ARRAY = 'pv_thermal_msgs/msg/TiePointArray'
FRAME_STATS = 'pv_thermal_msgs/msg/FrameStats'
POSE_STAMPED = 'geometry_msgs/msg/PoseStamped'
POSE_ARRAY = 'geometry_msgs/msg/PoseArray'
PATH = 'nav_msgs/msg/Path'
POINT_CLOUD2 = 'sensor_msgs/msg/PointCloud2'
DIAGNOSTIC_ARRAY = 'diagnostic_msgs/msg/DiagnosticArray'

#: Output name -> (relative topic, message type). The node publishes each; the log records each.
DEFAULT_OUTPUT_TOPICS: dict[str, tuple[str, str]] = {
    'tie_points': ('matcher/tie_points', TIE_POINT_ARRAY),
    'frame_stats': ('matcher/frame_stats', FRAME_STATS),
    'camera_pose': ('matcher/camera_pose', POSE_STAMPED),
    'camera_poses': ('matcher/camera_poses', POSE_ARRAY),
    'trajectory': ('matcher/trajectory', PATH),
    'tie_point_cloud': ('matcher/tie_point_cloud', POINT_CLOUD2),
    'diagnostics': ('/diagnostics', DIAGNOSTIC_ARRAY),
    'final_tie_points': ('matcher/final/tie_points', TIE_POINT_ARRAY),
    'final_trajectory': ('matcher/final/trajectory', PATH),
}

# diagnostic_msgs/DiagnosticStatus levels.
DIAG_OK, DIAG_WARN, DIAG_ERROR, DIAG_STALE = 0, 1, 2, 3

_NS = 1_000_000_000
# PointCloud2 layout of the tie-point cloud: x, y, z float32, track_id uint32, observations
# uint16, kind uint8, one pad byte (sensor_msgs/PointField datatypes: FLOAT32=7, UINT32=6,
# UINT16=4, UINT8=2).
_CLOUD_DTYPE = np.dtype([('x', '<f4'), ('y', '<f4'), ('z', '<f4'), ('track_id', '<u4'),
                         ('observations', '<u2'), ('kind', 'u1'), ('pad', 'u1')])
_CLOUD_FIELDS = (('x', 0, 7), ('y', 4, 7), ('z', 8, 7), ('track_id', 12, 6),
                 ('observations', 16, 4), ('kind', 18, 2))


def msg_dirs() -> list[Path]:
    """Folders searched, in order, for the pv_thermal_msgs .msg files."""
    dirs = [Path(__file__).resolve().parents[2] / 'msg_defs' / 'msg',
            Path(sys.prefix) / 'share' / MSG_PACKAGE / 'msg']
    for prefix in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        if prefix:
            dirs.append(Path(prefix) / 'share' / MSG_PACKAGE / 'msg')
    return dirs


@functools.lru_cache(maxsize=1)
def typestore() -> Any:
    """The ROS 2 Jazzy rosbags typestore with pv_thermal_msgs registered (built once)."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    for folder in msg_dirs():
        files = sorted(folder.glob('*.msg'))
        if files:
            break
    else:
        searched = ', '.join(str(d) for d in msg_dirs())
        msg = f'no {MSG_PACKAGE} .msg definitions found (searched {searched})'
        raise BagError(msg)
    store = get_typestore(Stores.ROS2_JAZZY)
    types: dict[str, Any] = {}
    for path in files:
        types.update(get_types_from_msg(path.read_text(), f'{MSG_PACKAGE}/msg/{path.stem}'))
    store.register(types)
    return store


def serialize(msg: Any, typename: str) -> bytes:
    """CDR bytes (little endian, with the encapsulation header) of a typestore message."""
    return bytes(typestore().serialize_cdr(msg, typename))


def deserialize(data: bytes | memoryview, typename: str) -> Any:
    """A typestore message from CDR bytes (for raw subscriptions, bag readers and tests)."""
    return typestore().deserialize_cdr(data, typename)


def message_definition(typename: str) -> tuple[str, str]:
    """(ros2msg definition text with dependencies, RIHS01 type hash) of a message type."""
    store = typestore()
    return store.generate_msgdef(typename, ros_version=2)[0], store.hash_rihs01(typename)


def _t(name: str) -> Any:
    return typestore().types[name]


def time_msg(stamp_ns: int) -> Any:
    """builtin_interfaces/Time of integer nanoseconds."""
    return _t('builtin_interfaces/msg/Time')(sec=int(stamp_ns // _NS), nanosec=int(stamp_ns % _NS))


def header_msg(stamp_ns: int, frame_id: str) -> Any:
    return _t('std_msgs/msg/Header')(stamp=time_msg(stamp_ns), frame_id=frame_id)


def _pose_msg(estimate: CameraEstimate) -> Any:
    p = estimate.pose.position_enu_m
    q = quaternion_xyzw_from_matrix(estimate.pose.enu_from_optical)
    return _t('geometry_msgs/msg/Pose')(
        position=_t('geometry_msgs/msg/Point')(x=float(p[0]), y=float(p[1]), z=float(p[2])),
        orientation=_t('geometry_msgs/msg/Quaternion')(x=float(q[0]), y=float(q[1]),
                                                       z=float(q[2]), w=float(q[3])))


def pose_stamped_msg(estimate: CameraEstimate, frame_id: str) -> Any:
    """PoseStamped of one camera (optical frame in the ENU map frame), stamped with its image."""
    return _t(POSE_STAMPED)(header=header_msg(estimate.stamp_ns, frame_id),
                            pose=_pose_msg(estimate))


def pose_array_msg(estimates: Iterable[CameraEstimate], stamp_ns: int, frame_id: str) -> Any:
    """PoseArray of cameras (e.g. those a frame's adjustment moved)."""
    return _t(POSE_ARRAY)(header=header_msg(stamp_ns, frame_id),
                          poses=[_pose_msg(e) for e in estimates])


def path_msg(estimates: Iterable[CameraEstimate], stamp_ns: int, frame_id: str) -> Any:
    """nav_msgs/Path of cameras in stamp order (each pose stamped with its image)."""
    ordered = sorted(estimates, key=lambda e: e.stamp_ns)
    return _t(PATH)(header=header_msg(stamp_ns, frame_id),
                    poses=[pose_stamped_msg(e, frame_id) for e in ordered])


def tie_point_msg(tp: TiePoint) -> Any:
    pos = tp.position_enu_m
    triangulated = pos is not None and bool(np.isfinite(pos).all())
    xyz = [float(v) for v in pos] if triangulated else [math.nan] * 3
    obs_t = _t('pv_thermal_msgs/msg/TiePointObservation')
    return _t('pv_thermal_msgs/msg/TiePoint')(
        track_id=int(tp.track_id), kind=int(tp.kind), triangulated=triangulated,
        position=_t('geometry_msgs/msg/Point')(x=xyz[0], y=xyz[1], z=xyz[2]),
        reprojection_rms_px=float(tp.reprojection_rms_px),
        observations=[obs_t(stamp=time_msg(o.stamp_ns), u_px=float(o.u_px), v_px=float(o.v_px),
                            line_angle_rad=float(o.line_angle_rad)) for o in tp.observations])


def tie_point_array_msg(image_stamp_ns: int, tie_points: Iterable[TiePoint], *, stamp_ns: int,
                        frame_id: str) -> Any:
    """TiePointArray: ``stamp_ns`` is when it was produced, ``image_stamp_ns`` its image's."""
    return _t(TIE_POINT_ARRAY)(header=header_msg(stamp_ns, frame_id),
                               image_stamp=time_msg(image_stamp_ns),
                               tie_points=[tie_point_msg(tp) for tp in tie_points])


def frame_stats_msg(stats: FrameStats, frame_id: str) -> Any:
    """pv_thermal_msgs/FrameStats of a core FrameStats, stamped with the image."""
    nb_t = _t('pv_thermal_msgs/msg/NeighbourStats')
    neighbours = [nb_t(neighbour_stamp=time_msg(n.neighbour_stamp_ns),
                       footprint_overlap=float(n.footprint_overlap), matched=bool(n.matched),
                       candidate_line_matches=int(n.candidate_line_matches),
                       candidate_point_matches=int(n.candidate_point_matches),
                       accepted_line_matches=int(n.accepted_line_matches),
                       accepted_point_matches=int(n.accepted_point_matches))
                  for n in stats.neighbours]
    cls = _t(FRAME_STATS)
    kwargs: dict[str, Any] = {}
    for name, f in cls.__dataclass_fields__.items():
        if name in ('header', 'neighbours') or str(f.type).startswith('ClassVar'):
            continue
        value = getattr(stats, name)
        if f.type == 'bool':
            kwargs[name] = bool(value)
        elif f.type == 'float':
            kwargs[name] = float(value)
        else:  # uint32 counters
            kwargs[name] = min(max(0, int(value)), 0xFFFFFFFF)
    return cls(header=header_msg(stats.stamp_ns, frame_id), neighbours=neighbours, **kwargs)


def point_cloud_msg(positions_enu_m: np.ndarray, track_ids: np.ndarray, observations: np.ndarray,
                    kinds: np.ndarray, *, stamp_ns: int, frame_id: str) -> Any:
    """sensor_msgs/PointCloud2 of tie points: positions (N, 3) float, ids/observations/kinds (N,).

    Fields x, y, z (float32, metres in the map frame), track_id (uint32, the low 32 bits),
    observations (uint16) and kind (uint8, TiePoint.KIND_*), 20 bytes per point, unorganised.
    """
    pos = np.asarray(positions_enu_m, dtype=np.float64).reshape(-1, 3)
    cloud = np.zeros(len(pos), dtype=_CLOUD_DTYPE)
    cloud['x'], cloud['y'], cloud['z'] = pos[:, 0], pos[:, 1], pos[:, 2]
    cloud['track_id'] = np.asarray(track_ids, dtype=np.uint64) & 0xFFFFFFFF
    cloud['observations'] = np.minimum(np.asarray(observations), 65535)
    cloud['kind'] = np.asarray(kinds)
    field_t = _t('sensor_msgs/msg/PointField')
    return _t(POINT_CLOUD2)(
        header=header_msg(stamp_ns, frame_id), height=1, width=len(pos),
        fields=[field_t(name=n, offset=o, datatype=d, count=1) for n, o, d in _CLOUD_FIELDS],
        is_bigendian=False, point_step=_CLOUD_DTYPE.itemsize,
        row_step=_CLOUD_DTYPE.itemsize * len(pos), data=cloud.view(np.uint8).reshape(-1),
        is_dense=True)


def diagnostic_array_msg(stamp_ns: int, *, name: str, hardware_id: str, level: int,
                         message: str, values: Mapping[str, Any]) -> Any:
    """diagnostic_msgs/DiagnosticArray with one status whose key/values are ``values``."""
    kv_t = _t('diagnostic_msgs/msg/KeyValue')
    status = _t('diagnostic_msgs/msg/DiagnosticStatus')(
        level=level, name=name, message=message, hardware_id=hardware_id,
        values=[kv_t(key=str(k), value=str(v)) for k, v in values.items()])
    return _t(DIAGNOSTIC_ARRAY)(header=header_msg(stamp_ns, ''), status=[status])


# ----------------------------------------------------------------------------------------------
# Direct CDR writers for the per-frame hot path. Building one rosbags object per tie point and
# observation cost ~100-400 ms per image at 1500 tie points; these write the same bytes
# (tested byte for byte against the typestore's serializer) in a few milliseconds. CDR (XCDR1,
# little endian): primitives aligned to their size relative to the payload after the 4-byte
# encapsulation header; strings as uint32 length (with NUL) + bytes + NUL.

_TIE_POINT_HEAD = struct.Struct('<QBB6xdddfI')  # track_id .. observation count, 48 bytes
_OBSERVATION = 'iIfff'  # stamp (sec, nanosec), u_px, v_px, line_angle_rad: 20 bytes, 4-aligned
_POSE = struct.Struct('<7d')


class _Cdr:
    def __init__(self) -> None:
        self.buf = bytearray(b'\x00\x01\x00\x00')

    def align(self, n: int) -> None:
        pad = -(len(self.buf) - 4) % n
        if pad:
            self.buf += bytes(pad)

    def u32(self, value: int) -> None:
        self.align(4)
        self.buf += struct.pack('<I', value)

    def time(self, stamp_ns: int) -> None:
        self.align(4)
        self.buf += struct.pack('<iI', int(stamp_ns // _NS), int(stamp_ns % _NS))

    def string(self, text: str) -> None:
        data = text.encode()
        self.u32(len(data) + 1)
        self.buf += data + b'\x00'

    def header(self, stamp_ns: int, frame_id: str) -> None:
        self.time(stamp_ns)
        self.string(frame_id)

    def pose(self, estimate: CameraEstimate) -> None:
        self.align(8)
        q = quaternion_xyzw_from_matrix(estimate.pose.enu_from_optical)
        self.buf += _POSE.pack(*estimate.pose.position_enu_m, *q)


def tie_point_array_cdr(image_stamp_ns: int, tie_points: Iterable[TiePoint], *, stamp_ns: int,
                        frame_id: str) -> bytes:
    """The CDR of :func:`tie_point_array_msg`, written directly (the per-frame hot path)."""
    w = _Cdr()
    w.header(stamp_ns, frame_id)
    w.time(image_stamp_ns)
    tps = list(tie_points)
    w.u32(len(tps))
    nan3 = (math.nan, math.nan, math.nan)
    for tp in tps:
        w.align(8)  # a TiePoint starts 8-aligned (its float64 position)
        pos = tp.position_enu_m
        triangulated = pos is not None and bool(np.isfinite(pos).all())
        obs = tp.observations
        w.buf += _TIE_POINT_HEAD.pack(int(tp.track_id), int(tp.kind), triangulated,
                                      *(pos if triangulated else nan3),
                                      float(tp.reprojection_rms_px), len(obs))
        if obs:
            w.buf += struct.pack('<' + _OBSERVATION * len(obs), *(
                v for o in obs
                for v in (o.stamp_ns // _NS, o.stamp_ns % _NS, o.u_px, o.v_px, o.line_angle_rad)))
    return bytes(w.buf)


def pose_array_cdr(estimates: Iterable[CameraEstimate], stamp_ns: int, frame_id: str) -> bytes:
    """The CDR of :func:`pose_array_msg`."""
    w = _Cdr()
    w.header(stamp_ns, frame_id)
    cams = list(estimates)
    w.u32(len(cams))
    for cam in cams:
        w.pose(cam)
    return bytes(w.buf)


def path_cdr(estimates: Iterable[CameraEstimate], stamp_ns: int, frame_id: str) -> bytes:
    """The CDR of :func:`path_msg` (poses in stamp order)."""
    w = _Cdr()
    w.header(stamp_ns, frame_id)
    cams = sorted(estimates, key=lambda e: e.stamp_ns)
    w.u32(len(cams))
    for cam in cams:
        w.header(cam.stamp_ns, frame_id)
        w.pose(cam)
    return bytes(w.buf)


@dataclass(frozen=True)
class Encoded:
    """One serialized output: its output name (a key of DEFAULT_OUTPUT_TOPICS), type and CDR."""

    name: str
    typename: str
    data: bytes
    stamp_ns: int


class _TiePointCloud:
    """Every triangulated tie point's latest position, in numpy rows (the cumulative cloud)."""

    def __init__(self) -> None:
        self.rows = np.zeros(1024, dtype=_CLOUD_DTYPE)
        self.valid = np.zeros(1024, dtype=bool)
        self.index: dict[int, int] = {}

    def update(self, tie_points: Iterable[TiePoint]) -> None:
        for tp in tie_points:
            row = self.index.get(tp.track_id)
            pos = tp.position_enu_m
            if pos is None or not np.isfinite(pos).all():
                if row is not None:  # rejected by the adjustment: out of the cloud
                    self.valid[row] = False
                continue
            if row is None:
                row = self.index[tp.track_id] = len(self.index)
                if row >= len(self.rows):
                    self.rows = np.concatenate([self.rows, np.zeros_like(self.rows)])
                    self.valid = np.concatenate([self.valid, np.zeros_like(self.valid)])
            self.rows[row] = (pos[0], pos[1], pos[2], tp.track_id & 0xFFFFFFFF,
                              min(len(tp.observations), 65535), int(tp.kind), 0)
            self.valid[row] = True

    def msg(self, stamp_ns: int, frame_id: str) -> Any:
        pts = self.rows[:len(self.index)][self.valid[:len(self.index)]]
        return point_cloud_msg(np.stack([pts['x'], pts['y'], pts['z']], axis=1),
                               pts['track_id'], pts['observations'], pts['kind'],
                               stamp_ns=stamp_ns, frame_id=frame_id)


class OutputEncoder:
    """Encodes frame results into the outputs, keeping the survey state the cumulative outputs
    need (every camera's latest estimate for the trajectory, every triangulated tie point for the
    cloud). ``map_frame`` names the ENU frame; ``camera_frame`` the images' optical frame.

    The cumulative cloud grows with the survey (20 bytes per tie point), so it is encoded with
    every ``cloud_interval_frames``-th frame (and the first), not with each one; counting frames,
    not seconds, keeps the outputs of a replay identical to the bag processor's.
    """

    def __init__(self, *, map_frame: str = 'map', camera_frame: str = 'thermal_optical',
                 cumulative: bool = True, cloud_interval_frames: int = 10) -> None:
        self.map_frame = map_frame
        self.camera_frame = camera_frame
        self.cumulative = cumulative
        self.cloud_interval_frames = max(1, int(cloud_interval_frames))
        self._cameras: dict[int, CameraEstimate] = {}
        self._cloud = _TiePointCloud()
        self._frames = 0

    def encode_frame(self, result: FrameResult, *, stamp_ns: int | None = None) -> list[Encoded]:
        """The per-image outputs; ``stamp_ns`` (production time) defaults to the image stamp."""
        now = result.stamp_ns if stamp_ns is None else stamp_ns
        out = [
            Encoded('tie_points', TIE_POINT_ARRAY, tie_point_array_cdr(
                result.stamp_ns, result.tie_points, stamp_ns=now, frame_id=self.map_frame), now),
            Encoded('frame_stats', FRAME_STATS,
                    serialize(frame_stats_msg(result.stats, self.camera_frame), FRAME_STATS), now),
        ]
        own = [c for c in result.cameras if c.stamp_ns == result.stamp_ns]
        if own:
            out.append(Encoded('camera_pose', POSE_STAMPED,
                               serialize(pose_stamped_msg(own[0], self.map_frame), POSE_STAMPED),
                               now))
        out.append(Encoded('camera_poses', POSE_ARRAY,
                           pose_array_cdr(result.cameras, now, self.map_frame), now))
        if not self.cumulative:
            return out
        for cam in result.cameras:
            self._cameras[cam.stamp_ns] = cam
        self._cloud.update(result.tie_points)
        out.append(Encoded('trajectory', PATH,
                           path_cdr(self._cameras.values(), now, self.map_frame), now))
        if self._frames % self.cloud_interval_frames == 0:
            out.append(Encoded('tie_point_cloud', POINT_CLOUD2, serialize(
                self._cloud.msg(now, self.map_frame), POINT_CLOUD2), now))
        self._frames += 1
        return out

    def encode_survey(self, survey: SurveyResult, *, stamp_ns: int) -> list[Encoded]:
        """The final products after global refinement: all tie points (array and cloud) and
        the trajectory."""
        last = max((c.stamp_ns for c in survey.cameras), default=0)
        cloud = _TiePointCloud()
        cloud.update(survey.tie_points)
        return [
            Encoded('tie_point_cloud', POINT_CLOUD2,
                    serialize(cloud.msg(stamp_ns, self.map_frame), POINT_CLOUD2), stamp_ns),
            Encoded('final_tie_points', TIE_POINT_ARRAY, tie_point_array_cdr(
                last, survey.tie_points, stamp_ns=stamp_ns, frame_id=self.map_frame), stamp_ns),
            Encoded('final_trajectory', PATH,
                    path_cdr(survey.cameras, stamp_ns, self.map_frame), stamp_ns),
        ]

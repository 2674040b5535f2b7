"""Survey bags: a streaming ROS 2 MCAP writer and a reader for MCAP files and rosbag2 folders.

Bag format (what users' bags look like and what the node reads), standard types only:

=================================== ======================================================
``/thermal/image_raw``              sensor_msgs/msg/Image (rgb8, mono8, mono16, 32FC1)
``/thermal/image_raw/compressed``   sensor_msgs/msg/CompressedImage (JPEG), instead of raw
``/thermal/camera_info``            sensor_msgs/msg/CameraInfo, one per image, same stamp
``/gnss/fix``                       sensor_msgs/msg/NavSatFix, ellipsoidal altitude,
                                    covariance ENU m^2 (DIAGONAL_KNOWN)
``/thermal/attitude``               geometry_msgs/msg/QuaternionStamped: rotates optical-frame
                                    vectors (x right, y down, z forward) into local ENU
                                    (header frame_id ``enu``, the frame it is expressed in)
=================================== ======================================================

Header stamps are exposure / measurement times (integer ns). The log (receive) time of each
message is its stamp plus a transport latency (images ~60 ms, fixes ~15 ms, attitude ~5 ms), and
messages are written in log-time order, as a recorder would; so a consumer cannot assume that
stamps are ordered across topics.

Writing (:class:`SurveyBagWriter`, :func:`write_survey_bag`) uses the rosbags rosbag2 writer with
the MCAP storage (the most rosbag2-faithful: metadata.yaml, the rosbag2 metadata record, offered
QoS profiles, RIHS01 type hashes). It streams 1 MiB chunks to disk, so memory stays bounded for
surveys of any length. The result is a rosbag2 folder (``metadata.yaml`` + ``<name>.mcap``) or,
with ``single_file=True``, one ``.mcap`` file.

Reading (:func:`iter_bag`, :class:`BagReader`) takes an ``.mcap`` file or a rosbag2 folder and
yields :class:`BagMessage` (topic, log_time_ns, msgtype, message) in log-time order, messages
decoded with a rosbags typestore (ROS 2 Jazzy types plus any type whose schema the file carries).
A file without its summary (recorder killed) is read sequentially, chunk by chunk, up to the break;
the reader then records the truncation (``BagReader.truncated``, ``.error``), and :func:`iter_bag`
raises :class:`BagError` after the last good message unless ``allow_truncated=True``.
:func:`require_topics` checks that a bag has the topics a consumer needs and names the missing
ones. No rclpy here.
"""

from __future__ import annotations

import shutil
import struct
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from ..core.errors import BagError
from ..core.geometry import CameraIntrinsics, quaternion_xyzw_from_matrix
from ..core.types import Attitude, GnssFix

TOPIC_IMAGE = '/thermal/image_raw'
TOPIC_IMAGE_COMPRESSED = '/thermal/image_raw/compressed'
TOPIC_CAMERA_INFO = '/thermal/camera_info'
TOPIC_GNSS = '/gnss/fix'
TOPIC_ATTITUDE = '/thermal/attitude'

IMAGE = 'sensor_msgs/msg/Image'
COMPRESSED_IMAGE = 'sensor_msgs/msg/CompressedImage'
CAMERA_INFO = 'sensor_msgs/msg/CameraInfo'
NAV_SAT_FIX = 'sensor_msgs/msg/NavSatFix'
QUATERNION_STAMPED = 'geometry_msgs/msg/QuaternionStamped'

#: Topics a survey bag must have; a tuple means one of them.
SURVEY_TOPICS: tuple[str | tuple[str, ...], ...] = (
    (TOPIC_IMAGE, TOPIC_IMAGE_COMPRESSED), TOPIC_CAMERA_INFO, TOPIC_GNSS, TOPIC_ATTITUDE)

# Transport latency added to the stamp to make the log (receive) time, ns.
_LATENCY_NS = {TOPIC_IMAGE: 60_000_000, TOPIC_IMAGE_COMPRESSED: 60_000_000,
               TOPIC_CAMERA_INFO: 60_000_000, TOPIC_GNSS: 15_000_000, TOPIC_ATTITUDE: 5_000_000}
_NS = 1_000_000_000


def _typestore() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


class BagMessage(NamedTuple):
    """One decoded message: topic, log time (ns), type name and the rosbags message object."""

    topic: str
    log_time_ns: int
    msgtype: str
    message: Any


# ----------------------------------------------------------------------------------------------
# Writing


def _qos(reliable: bool) -> Any:
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )

    infinite = QosTime(sec=9223372036, nsec=854775807)
    return Qos(history=QosHistory.KEEP_LAST, depth=10 if reliable else 5,
               reliability=QosReliability.RELIABLE if reliable else QosReliability.BEST_EFFORT,
               durability=QosDurability.VOLATILE, deadline=infinite, lifespan=infinite,
               liveliness=QosLiveliness.AUTOMATIC, liveliness_lease_duration=infinite,
               avoid_ros_namespace_conventions=False)


class SurveyBagWriter:
    """Streams a survey bag. Use as a context manager; messages may come in any order within the
    ``reorder_window_ns`` (they are buffered briefly and written in log-time order).

    ``path``: the rosbag2 folder to create, or with ``single_file`` the ``.mcap`` file. Neither may
    exist. ``compressed``: images go to /thermal/image_raw/compressed as JPEG. ``zstd``: compress
    the MCAP chunks with zstd, as rosbag2's MCAP storage does by default.
    """

    def __init__(self, path: str | Path, *, compressed: bool = False, single_file: bool = False,
                 frame_id: str = 'thermal_optical', gnss_frame_id: str = 'gnss',
                 world_frame_id: str = 'enu', reorder_window_ns: int = 2 * _NS,
                 zstd: bool = False) -> None:
        from rosbags.rosbag2 import CompressionFormat, CompressionMode, StoragePlugin, Writer

        self.path = Path(path)
        if self.path.exists():
            msg = f'{self.path} exists already, not overwriting'
            raise BagError(msg)
        self.single_file = single_file
        self.compressed = compressed
        self.frame_id = frame_id
        self.gnss_frame_id = gnss_frame_id
        self.world_frame_id = world_frame_id
        self._store = _typestore()
        self._dir = self.path.with_name(self.path.stem + '.rosbag2-tmp') if single_file \
            else self.path
        if self._dir.exists():
            msg = f'{self._dir} exists already, not overwriting'
            raise BagError(msg)
        self._writer = Writer(self._dir, version=9, storage_plugin=StoragePlugin.MCAP)
        if zstd:
            self._writer.set_compression(CompressionMode.STORAGE, CompressionFormat.ZSTD)
        self._writer.open()
        image_topic = TOPIC_IMAGE_COMPRESSED if compressed else TOPIC_IMAGE
        spec = [(image_topic, COMPRESSED_IMAGE if compressed else IMAGE, False),
                (TOPIC_CAMERA_INFO, CAMERA_INFO, False), (TOPIC_GNSS, NAV_SAT_FIX, True),
                (TOPIC_ATTITUDE, QUATERNION_STAMPED, True)]
        self._conns = {topic: self._writer.add_connection(topic, msgtype, typestore=self._store,
                                                          offered_qos_profiles=[_qos(rel)])
                       for topic, msgtype, rel in spec}
        self.image_topic = image_topic
        self._pending: list[tuple[int, int, str, bytes]] = []  # (log ns, seq, topic, cdr)
        self._seq = 0
        self._window = int(reorder_window_ns)
        self._last_written_ns = -1
        self.counts = {topic: 0 for topic in self._conns}
        self._closed = False

    # -- message builders ----------------------------------------------------------------------
    def _header(self, stamp_ns: int, frame_id: str) -> Any:
        t = self._store.types
        return t['std_msgs/msg/Header'](
            stamp=t['builtin_interfaces/msg/Time'](sec=int(stamp_ns // _NS),
                                                   nanosec=int(stamp_ns % _NS)),
            frame_id=frame_id)

    def _queue(self, topic: str, stamp_ns: int, msg: Any, msgtype: str) -> None:
        log_ns = int(stamp_ns) + _LATENCY_NS[topic]
        if log_ns < self._last_written_ns:
            msg_text = (f'{topic} message at {stamp_ns} ns comes more than the reorder window '
                        f'({self._window} ns) after later messages already written')
            raise BagError(msg_text)
        cdr = bytes(self._store.serialize_cdr(msg, msgtype))
        self._pending.append((log_ns, self._seq, topic, cdr))
        self._seq += 1
        self._flush(log_ns - self._window)

    def _flush(self, up_to_ns: int | None) -> None:
        if up_to_ns is not None and len(self._pending) < 64:
            return  # write in batches: sorting every message would cost more than it saves
        self._pending.sort()
        keep = []
        for item in self._pending:
            if up_to_ns is None or item[0] <= up_to_ns:
                log_ns, _, topic, cdr = item
                self._writer.write(self._conns[topic], log_ns, cdr)
                self._last_written_ns = max(self._last_written_ns, log_ns)
                self.counts[topic] += 1
            else:
                keep.append(item)
        self._pending = keep

    def write_image(self, stamp_ns: int, image: np.ndarray, encoding: str,
                    jpeg: bytes | None = None) -> None:
        """An image: raw, or JPEG on the compressed topic (``jpeg`` bytes reused when given)."""
        t = self._store.types
        header = self._header(stamp_ns, self.frame_id)
        if self.compressed:
            if jpeg is None:
                jpeg = _encode_jpeg(image, encoding)
            msg = t[COMPRESSED_IMAGE](header=header, format=_compressed_format(encoding),
                                      data=np.frombuffer(jpeg, dtype=np.uint8))
            self._queue(self.image_topic, stamp_ns, msg, COMPRESSED_IMAGE)
            return
        img = np.ascontiguousarray(image)
        h, w = img.shape[:2]
        step = w * img.dtype.itemsize * (img.shape[2] if img.ndim == 3 else 1)
        msg = t[IMAGE](header=header, height=h, width=w, encoding=encoding,
                       is_bigendian=0, step=step, data=img.reshape(-1).view(np.uint8))
        self._queue(self.image_topic, stamp_ns, msg, IMAGE)

    def write_camera_info(self, stamp_ns: int, intrinsics: CameraIntrinsics) -> None:
        k = intrinsics
        t = self._store.types
        dist = list(k.distortion) + [0.0] * (5 - len(k.distortion)) if len(k.distortion) <= 5 \
            else list(k.distortion)
        p = np.array([k.fx_px, 0.0, k.cx_px, 0.0, 0.0, k.fy_px, k.cy_px, 0.0, 0.0, 0.0, 1.0, 0.0])
        msg = t[CAMERA_INFO](
            header=self._header(stamp_ns, self.frame_id), height=k.height_px, width=k.width_px,
            distortion_model='plumb_bob', d=np.array(dist, dtype=np.float64),
            k=k.matrix.reshape(-1), r=np.eye(3).reshape(-1), p=p, binning_x=0, binning_y=0,
            roi=t['sensor_msgs/msg/RegionOfInterest'](x_offset=0, y_offset=0, height=0, width=0,
                                                      do_rectify=False))
        self._queue(TOPIC_CAMERA_INFO, stamp_ns, msg, CAMERA_INFO)

    def write_gnss(self, fix: GnssFix) -> None:
        t = self._store.types
        cov = np.zeros(9) if fix.position_covariance_m2 is None \
            else np.asarray(fix.position_covariance_m2, dtype=np.float64).reshape(9)
        status = t['sensor_msgs/msg/NavSatStatus'](status=0, service=1)  # STATUS_FIX, GPS
        msg = t[NAV_SAT_FIX](header=self._header(fix.stamp_ns, self.gnss_frame_id), status=status,
                             latitude=fix.latitude_deg, longitude=fix.longitude_deg,
                             altitude=fix.altitude_m, position_covariance=cov,
                             position_covariance_type=0 if fix.position_covariance_m2 is None
                             else 2)
        self._queue(TOPIC_GNSS, fix.stamp_ns, msg, NAV_SAT_FIX)

    def write_attitude(self, attitude: Attitude) -> None:
        t = self._store.types
        q = quaternion_xyzw_from_matrix(attitude.enu_from_optical)
        msg = t[QUATERNION_STAMPED](
            header=self._header(attitude.stamp_ns, self.world_frame_id),
            quaternion=t['geometry_msgs/msg/Quaternion'](x=q[0], y=q[1], z=q[2], w=q[3]))
        self._queue(TOPIC_ATTITUDE, attitude.stamp_ns, msg, QUATERNION_STAMPED)

    def close(self) -> None:
        """Write what is buffered, finish the MCAP (summary, metadata) and place the file."""
        if self._closed:
            return
        self._closed = True
        self._flush(None)
        self._writer.close()
        if self.single_file:
            inner = self._dir / f'{self._dir.name}.mcap'
            shutil.move(str(inner), str(self.path))
            shutil.rmtree(self._dir)

    def __enter__(self) -> SurveyBagWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.close()


def _compressed_format(encoding: str) -> str:
    # image_transport's format string "<original encoding>; jpeg compressed <coded order>": colour
    # JPEGs are coded from BGR (as cv_bridge / cv2.imencode do), grey ones as mono8
    return f'{encoding}; jpeg compressed {"mono8" if encoding == "mono8" else "bgr8"}'


def _encode_jpeg(image: np.ndarray, encoding: str, quality: int = 90) -> bytes:
    import cv2

    if encoding not in ('rgb8', 'bgr8', 'mono8'):
        msg = f'cannot JPEG-compress {encoding} images; write them raw'
        raise BagError(msg)
    img = cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if encoding == 'rgb8' else image
    ok, buf = cv2.imencode('.jpg', img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        msg = 'JPEG encoding failed'
        raise BagError(msg)
    return buf.tobytes()


def write_survey_bag(survey: Any, path: str | Path, *, compressed: bool = False,
                     single_file: bool = False, zstd: bool = False,
                     progress: Any = None) -> dict[str, int]:
    """Render a :class:`~pv_thermal_matcher.sim.survey.Survey` into a bag, image by image.

    Sensor messages are interleaved by time; ``progress`` (e.g. a tqdm bar) gets ``update(1)`` per
    image. Returns the message count per topic."""
    sensors = survey.sensors
    fixes = sensors.gnss_fixes()
    attitudes = sensors.attitudes()
    gi = ai = 0
    with SurveyBagWriter(path, compressed=compressed, single_file=single_file, zstd=zstd) as w:
        for frame in survey.frames():
            horizon = frame.stamp_ns + _NS  # keep the sensors a second ahead of the images
            while gi < len(fixes) and fixes[gi].stamp_ns <= horizon:
                w.write_gnss(fixes[gi])
                gi += 1
            while ai < len(attitudes) and attitudes[ai].stamp_ns <= horizon:
                w.write_attitude(attitudes[ai])
                ai += 1
            w.write_image(frame.stamp_ns, frame.image, frame.encoding, frame.jpeg)
            w.write_camera_info(frame.stamp_ns, frame.intrinsics)
            if progress is not None:
                progress.update(1)
        for fix in fixes[gi:]:
            w.write_gnss(fix)
        for att in attitudes[ai:]:
            w.write_attitude(att)
    return dict(w.counts)


# ----------------------------------------------------------------------------------------------
# Reading


def _mcap_files(path: Path) -> list[Path]:
    if path.is_file():
        return [path]
    if not path.is_dir():
        msg = f'{path}: no such bag (expected an .mcap file or a rosbag2 folder)'
        raise BagError(msg)
    meta = path / 'metadata.yaml'
    files: list[Path] = []
    if meta.is_file():
        import yaml

        try:
            info = yaml.safe_load(meta.read_text())['rosbag2_bagfile_information']
        except (OSError, KeyError, TypeError, yaml.YAMLError) as exc:
            msg = f'{meta}: not a rosbag2 metadata file ({exc})'
            raise BagError(msg) from exc
        storage = info.get('storage_identifier', 'mcap')
        if storage != 'mcap':
            msg = f'{path}: storage {storage!r} is not supported, only mcap'
            raise BagError(msg)
        files = [path / p for p in info.get('relative_file_paths', [])]
        files = [f for f in files if f.is_file()] or files
    if not files:
        files = sorted(path.glob('*.mcap'))
    if not files or not all(f.is_file() for f in files):
        msg = f'{path}: no MCAP file found in the rosbag2 folder'
        raise BagError(msg)
    return files


class BagReader:
    """Iterate a bag's messages in log-time order; see the module docstring.

    After (or during) iteration: ``truncated`` (bool), ``error`` (str, why reading stopped),
    ``counts`` (messages yielded per topic) and ``topics`` (topic -> type of the channels seen).
    """

    def __init__(self, path: str | Path, topics: Iterable[str] | None = None) -> None:
        self.path = Path(path)
        self.files = _mcap_files(self.path)
        self.wanted = None if topics is None else set(topics)
        self.truncated = False
        self.error = ''
        self.counts: dict[str, int] = {}
        self.topics: dict[str, str] = {}
        self._store = _typestore()
        self._known: set[str] = set(self._store.types)

    def _decoder(self, schema: Any) -> str:
        name = schema.name
        if name not in self._known and schema.encoding == 'ros2msg':
            from rosbags.typesys import get_types_from_msg

            text = schema.data.decode() if isinstance(schema.data, bytes) else schema.data
            try:
                self._store.register(get_types_from_msg(text, name))
            except Exception as exc:  # rosbags raises several parser errors
                msg = f'{self.path}: cannot parse the schema of {name}: {exc}'
                raise BagError(msg) from exc
            self._known.add(name)
        return name

    def __iter__(self) -> Iterator[BagMessage]:
        for f in self.files:
            yield from self._iter_file(f)
            if self.truncated:
                return

    def _iter_file(self, path: Path) -> Iterator[BagMessage]:
        from mcap.exceptions import McapError
        from mcap.reader import make_reader

        with open(path, 'rb') as stream:
            try:
                reader = make_reader(stream)
                summary = reader.get_summary()
            except (McapError, struct.error, ValueError, EOFError) as exc:
                summary = None
                if not path.stat().st_size:
                    self.truncated, self.error = True, f'{path}: empty file ({exc})'
                    return
            if summary is not None and summary.chunk_indexes:
                for ch in summary.channels.values():
                    self.topics[ch.topic] = summary.schemas[ch.schema_id].name
                if self.wanted is not None and not self.wanted:
                    return
                it = reader.iter_messages(topics=None if self.wanted is None
                                          else sorted(self.wanted), log_time_order=True)
                for schema, channel, message in it:
                    yield self._decode(schema, channel, message)
                return
            stream.seek(0)
            yield from self._iter_sequential(path, stream)

    def _decode(self, schema: Any, channel: Any, message: Any) -> BagMessage:
        name = self._decoder(schema)
        try:
            msg = self._store.deserialize_cdr(message.data, name)
        except Exception as exc:  # a corrupt message: report which one
            text = f'{self.path}: cannot decode {channel.topic} at {message.log_time}: {exc}'
            raise BagError(text) from exc
        self.counts[channel.topic] = self.counts.get(channel.topic, 0) + 1
        return BagMessage(channel.topic, int(message.log_time), name, msg)

    def _iter_sequential(self, path: Path, stream: Any) -> Iterator[BagMessage]:
        """No summary: read record by record, chunks inline, until the file ends or breaks."""
        from mcap.exceptions import McapError
        from mcap.records import Channel, Chunk, DataEnd, Footer, Message, Schema
        from mcap.stream_reader import StreamReader, breakup_chunk

        schemas: dict[int, Any] = {}
        channels: dict[int, Any] = {}
        complete = False
        records = StreamReader(stream, skip_magic=False).records
        try:
            for record in records:
                inner = breakup_chunk(record) if isinstance(record, Chunk) else [record]
                for rec in inner:
                    if isinstance(rec, Schema):
                        schemas[rec.id] = rec
                    elif isinstance(rec, Channel):
                        channels[rec.id] = rec
                        if rec.schema_id in schemas:
                            self.topics[rec.topic] = schemas[rec.schema_id].name
                    elif isinstance(rec, Message):
                        ch = channels.get(rec.channel_id)
                        if ch is None or ch.schema_id not in schemas:
                            continue
                        if self.wanted is not None and ch.topic not in self.wanted:
                            continue
                        yield self._decode(schemas[ch.schema_id], ch, rec)
                    elif isinstance(rec, (DataEnd, Footer)):
                        complete = True
        except (McapError, struct.error, ValueError, EOFError, OSError) as exc:
            self.truncated = True
            self.error = (f'{path} is truncated (no summary; read sequentially up to the break '
                          f'at byte {stream.tell()}): {type(exc).__name__} {exc}'.rstrip())
            return
        if not complete:
            self.truncated = True
            self.error = f'{path} is truncated: it ends before its data-end record'


def iter_bag(path: str | Path, topics: Iterable[str] | None = None, *,
             allow_truncated: bool = False) -> Iterator[BagMessage]:
    """Decoded messages of an MCAP file or rosbag2 folder in log-time order.

    A truncated file yields every message up to the break, then raises BagError saying so,
    unless ``allow_truncated`` (use :class:`BagReader` to see ``truncated``/``error`` then)."""
    reader = BagReader(path, topics)
    yield from reader
    if reader.truncated and not allow_truncated:
        raise BagError(reader.error)


def bag_topics(path: str | Path) -> dict[str, str]:
    """Topic -> message type of a bag (from its summary, else by a sequential scan)."""
    reader = BagReader(path, topics=())
    for _ in reader:
        pass
    return dict(reader.topics)


def missing_topics(available: Mapping[str, str] | Iterable[str],
                   required: Iterable[str | tuple[str, ...]] = SURVEY_TOPICS) -> list[str]:
    """The required topics a bag lacks; a tuple in ``required`` is satisfied by any member and
    reported as ``a or b``."""
    have = set(available)
    out = []
    for req in required:
        options = (req,) if isinstance(req, str) else tuple(req)
        if not any(o in have for o in options):
            out.append(' or '.join(options))
    return out


def require_topics(path: str | Path, required: Iterable[str | tuple[str, ...]] = SURVEY_TOPICS
                   ) -> dict[str, str]:
    """Topic -> type of the bag; BagError naming every missing required topic."""
    topics = bag_topics(path)
    missing = missing_topics(topics, required)
    if missing:
        have = ', '.join(sorted(topics)) or 'none'
        msg = f'{path}: missing topic(s) {", ".join(missing)} (the bag has: {have})'
        raise BagError(msg)
    return topics

"""A rosbag2-compatible MCAP log of the pipeline's outputs (and optionally its inputs).

Written as it goes, so that a process killed with SIGKILL leaves a file whose complete chunks read
back: every frame's outputs are closed into a chunk and flushed to the OS before the next frame
(:meth:`McapLog.write_frame_result`), and inputs close a chunk when it reaches ``chunk_size``. A
normal :meth:`McapLog.close` adds what rosbag2's reader wants: the ``rosbag2`` metadata record
(the bag's metadata.yaml content), the summary with statistics, schemas and channels. A log never
overwrites an existing file.

The file follows rosbag2's MCAP layout: profile ``ros2``, schemas named ``pkg/msg/Type`` with
encoding ``ros2msg`` (the full definition text with dependencies), message encoding ``cdr``, and
channel metadata ``offered_qos_profiles`` (rosbag2 v9 YAML) and ``topic_type_hash`` (RIHS01).
Pure: no rclpy; messages come from :mod:`pv_thermal_matcher.io.encode`.
"""

from __future__ import annotations

import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import yaml

from ..core.errors import BagError
from ..core.geometry import EnuFrame
from ..core.types import FrameResult, SurveyResult
from .encode import DEFAULT_OUTPUT_TOPICS, Encoded, OutputEncoder, message_definition

#: rosbag2 metadata version written into the rosbag2 record (Jazzy writes 9).
ROSBAG2_VERSION = 9
# rclcpp's "infinite" duration as rosbag2 Jazzy dumps it.
_INFINITE = {'sec': 9223372036, 'nsec': 854775807}
_ZERO = {'sec': 0, 'nsec': 0}


def qos_profile_yaml(*, reliable: bool = True, depth: int = 10,
                     transient_local: bool = False) -> str:
    """The ``offered_qos_profiles`` channel metadata (rosbag2 v9 YAML) of one publisher."""
    profile = {
        'history': 'keep_last', 'depth': int(depth),
        'reliability': 'reliable' if reliable else 'best_effort',
        'durability': 'transient_local' if transient_local else 'volatile',
        'deadline': dict(_INFINITE), 'lifespan': dict(_INFINITE), 'liveliness': 'automatic',
        'liveliness_lease_duration': dict(_INFINITE), 'avoid_ros_namespace_conventions': False,
    }
    return yaml.safe_dump([profile], sort_keys=False).strip()


#: Sensor-data QoS (rclpy qos_profile_sensor_data: best effort, keep last 5).
SENSOR_QOS_YAML = qos_profile_yaml(reliable=False, depth=5)
#: The outputs' QoS (reliable, keep last 10).
OUTPUT_QOS_YAML = qos_profile_yaml()


@dataclass
class _Channel:
    id: int
    topic: str
    typename: str
    type_hash: str
    qos_yaml: str
    count: int = 0


class McapLog:
    """Writes outputs (and optionally raw inputs) to one ROS 2 MCAP file.

    ``path`` must not exist (BagError otherwise); its folder is created. ``topics`` maps output
    names (see :data:`~pv_thermal_matcher.io.encode.DEFAULT_OUTPUT_TOPICS`) to topic names, e.g.
    the node's resolved ones. ``compression`` is 'none' or 'zstd' (per chunk). Thread-safe.
    """

    def __init__(self, path: str | Path, *, topics: dict[str, str] | None = None,
                 chunk_size: int = 1 << 20, compression: str = 'none',
                 encoder: OutputEncoder | None = None) -> None:
        from mcap.writer import CompressionType, Writer

        if compression not in ('none', 'zstd'):
            msg = f'MCAP compression must be none or zstd, got {compression!r}'
            raise BagError(msg)
        self.path = Path(path)
        self.topics = {name: topic for name, (topic, _) in DEFAULT_OUTPUT_TOPICS.items()}
        self.topics.update(topics or {})
        self.encoder = encoder or OutputEncoder()
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file: BinaryIO | None = self.path.open('xb')
        except FileExistsError:
            msg = f'{self.path} exists already, not overwriting'
            raise BagError(msg) from None
        except OSError as exc:
            msg = f'cannot create MCAP log {self.path}: {exc}'
            raise BagError(msg) from None
        self._writer = Writer(self._file, chunk_size=chunk_size,
                              compression=CompressionType[compression.upper()])
        self._writer.start(profile='ros2', library='pv_thermal_matcher mcap_log')
        self._lock = threading.Lock()
        self._schemas: dict[str, int] = {}
        self._channels: dict[tuple[str, str], _Channel] = {}
        self._start_ns: int | None = None
        self._end_ns = 0

    # ------------------------------------------------------------------------------------------

    @property
    def closed(self) -> bool:
        return self._file is None

    def message_counts(self) -> dict[str, int]:
        """Messages written so far per topic."""
        return {c.topic: c.count for c in self._channels.values()}

    def _channel(self, topic: str, typename: str, qos_yaml: str) -> _Channel:
        key = (topic, typename)
        chan = self._channels.get(key)
        if chan is not None:
            return chan
        msgdef, type_hash = message_definition(typename)
        schema_id = self._schemas.get(typename)
        if schema_id is None:
            schema_id = self._writer.register_schema(name=typename, encoding='ros2msg',
                                                     data=msgdef.encode())
            self._schemas[typename] = schema_id
        cid = self._writer.register_channel(
            topic=topic, message_encoding='cdr', schema_id=schema_id,
            metadata={'offered_qos_profiles': qos_yaml, 'topic_type_hash': type_hash})
        chan = _Channel(cid, topic, typename, type_hash, qos_yaml)
        self._channels[key] = chan
        return chan

    def write(self, topic: str, typename: str, data: bytes | memoryview, log_time_ns: int, *,
              publish_time_ns: int | None = None, qos_yaml: str = OUTPUT_QOS_YAML) -> None:
        """Write one serialized (CDR) message; the channel is registered on first use."""
        with self._lock:
            if self._writer is None:
                msg = f'MCAP log {self.path} is closed'
                raise BagError(msg)
            chan = self._channel(topic, typename, qos_yaml)
            chan.count += 1
            self._writer.add_message(
                channel_id=chan.id, log_time=int(log_time_ns), data=bytes(data),
                publish_time=int(log_time_ns if publish_time_ns is None else publish_time_ns),
                sequence=chan.count)
            self._start_ns = log_time_ns if self._start_ns is None else min(self._start_ns,
                                                                            log_time_ns)
            self._end_ns = max(self._end_ns, log_time_ns)

    def write_input(self, topic: str, typename: str, data: bytes | memoryview,
                    log_time_ns: int) -> None:
        """Log a raw input message as received (sensor QoS)."""
        self.write(topic, typename, data, log_time_ns, qos_yaml=SENSOR_QOS_YAML)

    def write_encoded(self, outputs: list[Encoded], *, log_time_ns: int | None = None) -> None:
        """Write already encoded outputs (the bytes the node published) and close the chunk."""
        for out in outputs:
            self.write(self.topics[out.name], out.typename, out.data,
                       out.stamp_ns if log_time_ns is None else log_time_ns)
        self.flush()

    def write_frame_result(self, result: FrameResult, *, log_time_ns: int | None = None) -> None:
        """Encode and write one frame's outputs, stamped ``log_time_ns`` (default: image stamp)."""
        self.write_encoded(self.encoder.encode_frame(result, stamp_ns=log_time_ns))

    def write_survey_result(self, survey: SurveyResult, *, log_time_ns: int) -> None:
        """Write the final tie points and trajectory after the global refinement."""
        self.write_encoded(self.encoder.encode_survey(survey, stamp_ns=log_time_ns))

    def write_enu_origin(self, origin: EnuFrame) -> None:
        """Record the map frame's WGS84 origin (metadata record ``enu_origin``), once known."""
        with self._lock:
            if self._writer is not None:
                self._writer.add_metadata('enu_origin', {
                    'frame': 'ENU', 'latitude_deg': repr(origin.latitude_deg),
                    'longitude_deg': repr(origin.longitude_deg),
                    'altitude_m': repr(origin.altitude_m), 'altitude_reference': 'WGS84'})

    def flush(self) -> None:
        """Close the chunk in progress and hand everything to the OS (survives SIGKILL)."""
        with self._lock:
            if self._writer is not None:
                self._writer.flush()

    # ------------------------------------------------------------------------------------------

    def _rosbag2_metadata(self) -> str:
        start = self._start_ns or 0
        duration = max(0, self._end_ns - start)
        count = sum(c.count for c in self._channels.values())
        info = {
            'version': ROSBAG2_VERSION,
            'storage_identifier': 'mcap',
            'relative_file_paths': [self.path.name],
            'duration': {'nanoseconds': duration},
            'starting_time': {'nanoseconds_since_epoch': start},
            'message_count': count,
            'topics_with_message_count': [
                {'topic_metadata': {'name': c.topic, 'type': c.typename,
                                    'serialization_format': 'cdr',
                                    'offered_qos_profiles': yaml.safe_load(c.qos_yaml),
                                    'type_description_hash': c.type_hash},
                 'message_count': c.count} for c in self._channels.values()],
            'compression_format': '',
            'compression_mode': '',
            'files': [{'path': self.path.name, 'starting_time': {'nanoseconds_since_epoch': start},
                       'duration': {'nanoseconds': duration}, 'message_count': count}],
            'custom_data': {},
            'ros_distro': 'jazzy',
        }
        return yaml.safe_dump(info, sort_keys=False)

    def close(self) -> None:
        """Finalise the file: rosbag2 metadata record, summary, statistics. Idempotent."""
        with self._lock:
            if self._writer is None:
                return
            writer, self._writer = self._writer, None
            writer.add_metadata('rosbag2', {'serialized_metadata': self._rosbag2_metadata()})
            writer.finish()
            if self._file is not None:
                self._file.close()
                self._file = None

    def __enter__(self) -> McapLog:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


# ----------------------------------------------------------------------------------------------
# Reading back (tests, tools): tolerant of a file whose writer was killed.


@dataclass(frozen=True)
class LoggedMessage:
    topic: str
    typename: str
    log_time_ns: int
    data: bytes


class LogReadState:
    """Filled by :func:`iter_mcap_log` while it reads: whether the file ended properly."""

    def __init__(self) -> None:
        self.complete = False
        self.error = ''


def iter_mcap_log(path: str | Path, state: LogReadState | None = None) -> Iterator[LoggedMessage]:
    """Messages of an MCAP file in file order, streamed.

    Reads sequentially, chunk by chunk, so a file without its summary (writer killed) gives the
    messages of every complete chunk; a partial trailing record ends the read, and ``state``
    (when given) says whether the file was complete and why not.
    """
    from mcap.exceptions import McapError
    from mcap.records import Channel, DataEnd, Footer, Message, Schema
    from mcap.stream_reader import StreamReader

    state = state or LogReadState()
    schemas: dict[int, str] = {}
    channels: dict[int, tuple[str, int]] = {}
    with Path(path).open('rb') as f:
        try:
            for record in StreamReader(f, validate_crcs=True).records:
                if isinstance(record, Schema):
                    schemas[record.id] = record.name
                elif isinstance(record, Channel):
                    channels[record.id] = (record.topic, record.schema_id)
                elif isinstance(record, Message):
                    topic, sid = channels[record.channel_id]
                    yield LoggedMessage(topic, schemas.get(sid, ''), record.log_time,
                                        bytes(record.data))
                elif isinstance(record, (DataEnd, Footer)):
                    state.complete = True
        except (McapError, EOFError, ValueError, KeyError, OSError) as exc:
            state.complete = False
            state.error = f'{type(exc).__name__}: {exc}'


def read_mcap_log(path: str | Path) -> tuple[list[LoggedMessage], bool]:
    """All messages of an MCAP file (see :func:`iter_mcap_log`) and whether it was complete."""
    state = LogReadState()
    messages = list(iter_mcap_log(path, state))
    return messages, state.complete


def iter_topic(messages: list[LoggedMessage], topic: str) -> Iterator[LoggedMessage]:
    """The messages of one topic."""
    return (m for m in messages if m.topic == topic)

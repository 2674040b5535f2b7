"""matcher_node: a thin rclpy shell around the same core that process_bag runs.

Subscribes (raw CDR, sensor QoS) to the thermal images, camera_info, NavSatFix and attitude;
:class:`~pv_thermal_matcher.core.sync.FrameAssembler` turns them into frames in the callbacks (a
few bisections and numpy operations: nothing that waits); frames go to the pipeline worker
through a bounded drop-oldest queue. The worker publishes per image TiePointArray, FrameStats,
the camera poses (PoseStamped of the image, PoseArray of the cameras the adjustment moved, the
whole Path), the tie-point cloud (PointCloud2), and logs each to MCAP. A timer publishes
diagnostic_msgs status with every drop counted by reason.
"""

from __future__ import annotations

import collections
import dataclasses
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from ..core.errors import ConfigError, InputError, PvThermalError
from ..core.sync import FrameAssembler
from ..core.types import Frame, FrameResult
from ..io.encode import DEFAULT_OUTPUT_TOPICS, DIAG_ERROR, DIAG_OK, DIAG_WARN, OutputEncoder
from ..io.mcap_log import McapLog
from . import convert
from .params import RUNTIME_PARAMETERS, NodeSettings, parameter_specs, settings_from_values
from .worker import PipelineWorker, WorkItem

_ARRAY_TYPES = {'float': Parameter.Type.DOUBLE_ARRAY, 'int': Parameter.Type.INTEGER_ARRAY,
                'str': Parameter.Type.STRING_ARRAY}
# Latencies kept for the diagnostics' percentiles.
_LATENCY_WINDOW = 200


class MatcherNode(Node):
    """The live matcher. Raises ConfigError at construction when a parameter is invalid."""

    def __init__(self, node_name: str = 'matcher_node', **kwargs: Any) -> None:
        super().__init__(node_name, **kwargs)
        self.settings = self._declare_parameters()
        cfg = self.settings.node
        from ..core.pipeline import Pipeline  # the heavy imports (OpenCV, GTSAM) only here

        self._pipeline = Pipeline(self.settings.pipeline)
        self._lock = threading.Lock()  # assembler and counters: executor vs worker thread
        self._assembler = FrameAssembler(self.settings.sync)
        self._encoder = OutputEncoder(map_frame=cfg.map_frame,
                                      cumulative=cfg.publish_cumulative,
                                      cloud_interval_frames=cfg.cloud_interval_frames)
        self._errors: collections.Counter[str] = collections.Counter()
        self._latencies_ms: collections.deque[float] = collections.deque(maxlen=_LATENCY_WINDOW)
        self._last_warn: dict[str, float] = {}
        self._suppressed: collections.Counter[str] = collections.Counter()
        self._last_dropped = 0
        self._finished = False
        self._origin_logged = False

        out_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=cfg.output_qos_depth,
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE)
        self._pubs = {name: self.create_publisher(convert.message_class(typename), topic, out_qos)
                      for name, (topic, typename) in DEFAULT_OUTPUT_TOPICS.items()}
        self._log = None
        if cfg.mcap_log_path:
            self._log = McapLog(cfg.mcap_log_path, encoder=self._encoder,
                                compression=cfg.mcap_compression,
                                topics={n: p.topic_name for n, p in self._pubs.items()})
        self._subscribe(cfg)
        self._worker = PipelineWorker(self._pipeline.process, self._on_result,
                                      queue_size=cfg.queue_size, on_drop=self._on_queue_drop)
        self._worker.start()
        self._diag_timer = self.create_timer(cfg.diagnostics_period_s, self._publish_diagnostics)
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.get_logger().info(
            f'matching {self._subs["image"].topic_name} with {self._subs["fix"].topic_name} and '
            f'{self._subs["attitude"].topic_name} ({cfg.attitude_source}); MCAP log: '
            f'{cfg.mcap_log_path or "off"}')

    # ------------------------------------------------------------------------------------------
    # Parameters

    def _declare_parameters(self) -> NodeSettings:
        values: dict[str, Any] = {}
        specs = parameter_specs()
        self._spec_names = tuple(s.name for s in specs)
        for spec in specs:
            # dynamic typing: an integer where a float is expected, or a wrong type, reaches the
            # config's own validation, which names the field and what is allowed.
            descriptor = ParameterDescriptor(description=spec.description, dynamic_typing=True)
            default: Any = spec.default
            if spec.array_of and not default:
                # An empty array has no type of its own: declare it typed (not dynamic); unset
                # it reads as None, which is the empty default.
                descriptor = ParameterDescriptor(description=spec.description)
                value = self.declare_parameter(spec.name, _ARRAY_TYPES[spec.array_of],
                                               descriptor).value
                values[spec.name] = [] if value is None else list(value)
                continue
            if spec.array_of:
                default = list(default)
            values[spec.name] = self.declare_parameter(spec.name, default, descriptor).value
        try:
            return settings_from_values(values)
        except ConfigError as exc:
            self.get_logger().error(f'invalid parameter: {exc}')
            raise

    def _on_set_parameters(self, params: list[Parameter]) -> SetParametersResult:
        ours = [p for p in params if p.name in self._spec_names]
        if not ours:  # rclpy's own (use_sim_time ...)
            return SetParametersResult(successful=True)
        values = {n: self.get_parameter(n).value for n in self._spec_names}
        values.update({p.name: p.value for p in ours})
        try:
            settings = settings_from_values(values)
        except ConfigError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        fixed = [p.name for p in ours if p.name not in RUNTIME_PARAMETERS
                 and p.value != self.get_parameter(p.name).value]
        if fixed:
            reason = (f'{", ".join(fixed)} fixed at startup (restart the node to change); '
                      f'runtime parameters: {", ".join(RUNTIME_PARAMETERS)}')
            return SetParametersResult(successful=False, reason=reason)
        old_period = self.settings.node.diagnostics_period_s
        self.settings = dataclasses.replace(self.settings, node=settings.node)
        if settings.node.diagnostics_period_s != old_period:
            self._diag_timer.cancel()
            self.destroy_timer(self._diag_timer)
            self._diag_timer = self.create_timer(settings.node.diagnostics_period_s,
                                                 self._publish_diagnostics)
        return SetParametersResult(successful=True)

    # ------------------------------------------------------------------------------------------
    # Inputs (executor thread)

    def _subscribe(self, cfg: Any) -> None:
        if cfg.sensor_qos == 'reliable':
            reliability = ReliabilityPolicy.RELIABLE
        else:
            reliability = ReliabilityPolicy.BEST_EFFORT
        # The small streams get a deep history: at 20-50 Hz they are what piles up first when
        # the executor thread waits for the GIL, and a lost attitude sample drops an image.
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=cfg.sensor_qos_depth,
                         reliability=reliability, durability=DurabilityPolicy.VOLATILE)
        image_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=cfg.image_qos_depth,
                               reliability=reliability, durability=DurabilityPolicy.VOLATILE)
        image_type = convert.image_typename(cfg.image_transport)
        image_topic = cfg.image_topic + ('/compressed' if cfg.image_transport == 'compressed'
                                         else '')
        inputs = {
            'image': (image_topic, image_type, self._on_image),
            'camera_info': (cfg.camera_info_topic, convert.CAMERA_INFO, self._on_camera_info),
            'fix': (cfg.fix_topic, convert.NAV_SAT_FIX, self._on_fix),
            'attitude': (cfg.attitude_topic, convert.attitude_typename(cfg.attitude_source),
                         self._on_attitude),
        }
        self._input_types = {k: v[1] for k, v in inputs.items()}
        self._subs = {}
        for kind, (topic, typename, callback) in inputs.items():
            self._subs[kind] = self.create_subscription(
                convert.message_class(typename), topic, callback,
                image_qos if kind == 'image' else qos, raw=True)

    def _log_input(self, kind: str, data: bytes) -> None:
        if self._log is not None and self.settings.node.log_inputs:
            self._log.write_input(self._subs[kind].topic_name, self._input_types[kind], data,
                                  self.get_clock().now().nanoseconds)

    def _reject(self, kind: str, data: bytes, exc: Exception) -> None:
        stamp = convert.stamp_of_cdr(data, self._input_types[kind])
        with self._lock:
            self._assembler.count_drop(stamp, f'{kind}_invalid', str(exc))

    def _handle(self, kind: str, data: bytes, decode: Callable[[bytes], Any],
                feed: Callable[[Any], list[Frame]], received_ns: int | None = None) -> None:
        """Log, decode (a bad message is counted), feed the assembler, queue what completed."""
        self._log_input(kind, data)
        try:
            value = decode(data)
        except InputError as exc:
            self._reject(kind, data, exc)
        else:
            with self._lock:
                frames = feed(value)
            self._submit(frames, received_ns)
        self._warn_drops()

    def _on_image(self, data: bytes) -> None:
        received = time.monotonic_ns()
        self._handle('image', data,
                     lambda d: convert.image_from_cdr(d, self._input_types['image']),
                     lambda img: self._assembler.add_image(img.stamp_ns, img.image,
                                                           img.encoding, img.frame_id),
                     received)

    def _on_fix(self, data: bytes) -> None:
        self._handle('fix', data, convert.fix_from_cdr, self._assembler.add_fix)

    def _on_attitude(self, data: bytes) -> None:
        source = self.settings.node.attitude_source
        self._handle('attitude', data, lambda d: convert.attitude_from_cdr(d, source),
                     self._assembler.add_attitude)

    def _on_camera_info(self, data: bytes) -> None:
        # camera_info usually repeats unchanged with every image: only a change matters.
        self._handle('camera_info', data, convert.intrinsics_from_cdr,
                     lambda intr: [] if (self._assembler.has_camera_info
                                         and intr == self._assembler.intrinsics)
                     else self._assembler.set_intrinsics(intr))

    def _submit(self, frames: list[Frame], received_ns: int | None = None) -> None:
        for frame in frames:
            self._worker.submit(frame, received_ns)

    def _on_queue_drop(self, item: WorkItem) -> None:
        with self._lock:
            self._assembler.count_drop(item.frame.stamp_ns, 'queue_overflow',
                                       f'pipeline queue full ({self.settings.node.queue_size})')

    def _warn_drops(self) -> None:
        with self._lock:
            events = self._assembler.pop_drop_events()
        throttle = self.settings.node.warning_throttle_s
        now = time.monotonic()
        for ev in events:
            if now - self._last_warn.get(ev.reason, -1e18) < throttle:
                self._suppressed[ev.reason] += 1
                continue
            more = self._suppressed.pop(ev.reason, 0)
            suffix = f' (+{more} more since the last warning)' if more else ''
            self.get_logger().warning(f'dropped {ev.reason} at stamp {ev.stamp_ns} ns: '
                                      f'{ev.detail}{suffix}')
            self._last_warn[ev.reason] = now

    # ------------------------------------------------------------------------------------------
    # Outputs (worker thread)

    def _dropped_total(self) -> int:
        with self._lock:
            return self._assembler.dropped

    def _on_result(self, item: WorkItem, result: FrameResult | None,
                   exc: BaseException | None) -> None:
        try:
            if result is None:
                kind = 'pipeline_error' if isinstance(exc, PvThermalError) else 'pipeline_bug'
                self._errors[kind] += 1
                self._throttled_error(kind, f'frame {item.frame.stamp_ns} ns failed: {exc!r}')
                return
            if result.stats.error:  # the pipeline isolated a failure: outputs still go out
                self._errors['frame_error'] += 1
                self._throttled_error('frame_error', f'frame {result.stamp_ns} ns: '
                                                     f'{result.stats.error}')
            if not self._origin_logged:
                self._log_origin()
            result.stats.queue_length = item.queue_length
            result.stats.dropped_frames = self._dropped_total()
            now = self.get_clock().now().nanoseconds
            outputs = self._encoder.encode_frame(result, stamp_ns=now)
            # Logged (and flushed) before publishing: whatever a subscriber saw is in the file.
            if self._log is not None:
                self._log.write_encoded(outputs, log_time_ns=now)
            for out in outputs:
                self._pubs[out.name].publish(out.data)
            self._latencies_ms.append((time.monotonic_ns() - item.received_ns) / 1e6)
        except Exception as err:  # noqa: BLE001 - publishing must not kill the worker
            self._errors['publish_error'] += 1
            self._throttled_error('publish_error', f'cannot publish frame outputs: {err!r}')

    def _log_origin(self) -> None:
        with self._lock:
            origin = self._assembler.origin
        if origin is None:
            return
        self._origin_logged = True
        self.get_logger().info(f'{self.settings.node.map_frame} (ENU) origin: lat '
                               f'{origin.latitude_deg:.8f} lon {origin.longitude_deg:.8f} '
                               f'alt {origin.altitude_m:.3f} m (WGS84 ellipsoid)')
        if self._log is not None:
            self._log.write_enu_origin(origin)

    def _throttled_error(self, reason: str, text: str) -> None:
        now = time.monotonic()
        if now - self._last_warn.get(reason, -1e18) >= self.settings.node.warning_throttle_s:
            self._last_warn[reason] = now
            self.get_logger().error(text)

    def status(self) -> dict[str, Any]:
        """Counters and latency percentiles (what the diagnostics publish)."""
        with self._lock:
            a = self._assembler
            drops = dict(a.drops)
            origin = a.origin
            values: dict[str, Any] = {'images_received': a.images_in,
                                      'frames_assembled': a.frames_out,
                                      'frames_waiting_for_sync': a.pending}
        lat = np.array(self._latencies_ms)
        values.update({
            'frames_processed': self._worker.processed,
            'queue_length': self._worker.queue_length,
            'dropped_total': sum(drops.values()),
            'latency_p50_ms': f'{np.percentile(lat, 50):.1f}' if lat.size else 'n/a',
            'latency_p95_ms': f'{np.percentile(lat, 95):.1f}' if lat.size else 'n/a',
        })
        if origin is not None:
            values['enu_origin_lat_lon_alt'] = (f'{origin.latitude_deg:.9f} '
                                                f'{origin.longitude_deg:.9f} '
                                                f'{origin.altitude_m:.3f}')
        values.update({f'dropped.{k}': v for k, v in sorted(drops.items())})
        errors = dict(self._errors)  # one C-level copy: the worker thread may add a key
        values.update({f'errors.{k}': v for k, v in sorted(errors.items())})
        return values

    def _publish_diagnostics(self) -> None:
        values = self.status()
        dropped = values['dropped_total']
        errors = dict(self._errors)
        bugs = errors.get('pipeline_bug', 0) + errors.get('publish_error', 0)
        if bugs:
            level, message = DIAG_ERROR, f'{bugs} frames hit an unexpected error'
        elif errors:
            level, message = DIAG_WARN, f'{sum(errors.values())} frames failed'
        elif dropped > self._last_dropped:
            level, message = DIAG_WARN, f'{dropped - self._last_dropped} inputs dropped recently'
        else:
            level, message = DIAG_OK, 'matching'
        self._last_dropped = dropped
        data = convert.diagnostics_cdr(self.get_clock().now().nanoseconds, level=level,
                                       message=message, values=values)
        self._pubs['diagnostics'].publish(data)
        if self._log is not None:
            self._log.write(self._pubs['diagnostics'].topic_name, 'diagnostic_msgs/msg/'
                            'DiagnosticArray', data, self.get_clock().now().nanoseconds)
            self._log.flush()  # a chunk per period: the inputs logged since then are safe too

    # ------------------------------------------------------------------------------------------
    # Shutdown

    def finish(self) -> None:
        """Process what is queued, run the global refinement (finish_on_shutdown), publish and
        log it, and finalise the MCAP log. Idempotent; safe after the context is shut down."""
        if self._finished:
            return
        self._finished = True
        cfg = self.settings.node
        with self._lock:
            frames = self._assembler.flush()
        self._submit(frames)
        self._worker.stop(drain=True)
        try:
            if cfg.finish_on_shutdown:
                survey = self._pipeline.finish()
                ds = self._pipeline.densify_stats
                if ds is not None and ds.detached_after_runs:
                    self.get_logger().info(
                        f'final refinement: {ds.detached_after_runs} runs of images off the GNSS '
                        f'against their neighbours cut loose ({ds.detached_after_images} images)')
                if ds is not None and ds.split_tracks:
                    self.get_logger().info(
                        f'final refinement: {ds.split_tracks} tracks of {ds.split_pairs} image '
                        f'pairs tied against the GNSS split (> {ds.split_limit_m:.2f} m)')
                now = self.get_clock().now().nanoseconds
                outputs = self._encoder.encode_survey(survey, stamp_ns=now)
                for out in outputs:
                    try:
                        self._pubs[out.name].publish(out.data)
                    except Exception:  # noqa: BLE001, S110 - context may be gone at shutdown
                        pass
                if self._log is not None:
                    self._log.write_encoded(outputs, log_time_ns=now)
        except Exception as exc:  # noqa: BLE001 - still close the log below
            self.get_logger().error(f'final refinement failed: {exc!r}')
        finally:
            if self._log is not None:
                self._log.close()

    def destroy_node(self) -> None:
        self.finish()
        super().destroy_node()

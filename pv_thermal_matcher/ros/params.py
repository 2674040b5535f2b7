"""ROS parameters of matcher_node: the pipeline config fields one to one, plus the node's own.

Names follow ``core.config.flatten`` (``<stage>.<field>``); the node's own settings are the fields
of :class:`NodeConfig` at the top level. Descriptions come from the config classes' field
comments (units and the paper's values), so ``ros2 param describe`` shows the same text as the
source. Validation is the dataclasses' own ``__post_init__``: a bad value raises ConfigError
naming the field and what is allowed.
"""

from __future__ import annotations

import dataclasses
import inspect
import re
from dataclasses import dataclass
from typing import Any

from ..core.config import SyncConfig, check_choice, check_range, flatten, unflatten
from ..core.errors import ConfigError


@dataclass(frozen=True)
class NodeConfig:
    """matcher_node's own parameters (topics are relative names, remappable)."""

    image_topic: str = 'thermal/image_raw'  # Image; CompressedImage at <topic>/compressed
    image_transport: str = 'raw'  # raw (Image) or compressed (CompressedImage)
    camera_info_topic: str = 'thermal/camera_info'  # sensor_msgs/CameraInfo
    fix_topic: str = 'gnss/fix'  # sensor_msgs/NavSatFix, ellipsoidal altitude
    attitude_topic: str = 'thermal/attitude'  # QuaternionStamped or Vector3Stamped (DJI)
    attitude_source: str = 'quaternion'  # quaternion (optical -> ENU) or dji_angles (deg)
    sensor_qos: str = 'sensor_data'  # sensor_data (best effort) or reliable for the inputs
    sensor_qos_depth: int = 500  # history depth of fix/attitude/camera_info (small messages)
    image_qos_depth: int = 10  # history depth of the image subscription (~1 MB each)
    output_qos_depth: int = 10  # publisher history depth of the outputs (reliable)
    map_frame: str = 'map'  # frame_id of everything in local ENU
    queue_size: int = 4  # frames waiting for the pipeline worker; the oldest is dropped when full
    mcap_log_path: str = ''  # MCAP log of every published output; empty: no log
    log_inputs: bool = False  # also log the raw input messages to the MCAP file
    mcap_compression: str = 'none'  # none or zstd (per chunk)
    publish_cumulative: bool = True  # trajectory (Path) and tie-point cloud of the whole survey
    cloud_interval_frames: int = 10  # the cumulative cloud with every n-th frame (it grows)
    finish_on_shutdown: bool = True  # run the global refinement and publish/log it at shutdown
    diagnostics_period_s: float = 1.0  # period of the diagnostic_msgs status
    warning_throttle_s: float = 5.0  # a repeated warning of the same reason at most this often

    def __post_init__(self) -> None:
        for name in ('image_topic', 'camera_info_topic', 'fix_topic', 'attitude_topic',
                     'map_frame'):
            value = getattr(self, name)
            if not isinstance(value, str) or not value or ' ' in value:
                msg = f'NodeConfig.{name} must be a non-empty name without spaces, got {value!r}'
                raise ConfigError(msg)
        check_choice(self, 'image_transport', ('raw', 'compressed'))
        check_choice(self, 'attitude_source', ('quaternion', 'dji_angles'))
        check_choice(self, 'sensor_qos', ('sensor_data', 'reliable'))
        check_choice(self, 'mcap_compression', ('none', 'zstd'))
        check_range(self, 'sensor_qos_depth', 1, 100000)
        check_range(self, 'image_qos_depth', 1, 1000)
        check_range(self, 'output_qos_depth', 1, 10000)
        check_range(self, 'queue_size', 1, 1000)
        check_range(self, 'cloud_interval_frames', 1, 100000)
        check_range(self, 'diagnostics_period_s', 0.0, 3600.0, low_open=True)
        check_range(self, 'warning_throttle_s', 0.0, 3600.0)
        if not isinstance(self.mcap_log_path, str):
            msg = f'NodeConfig.mcap_log_path must be a string, got {self.mcap_log_path!r}'
            raise ConfigError(msg)


#: Parameters that may change while the node runs (everything else is fixed at startup).
RUNTIME_PARAMETERS = ('diagnostics_period_s', 'warning_throttle_s')


def pipeline_config_class() -> type:
    """The pipeline's config class (core.pipeline.PipelineConfig; imported late: heavy)."""
    from ..core.pipeline import PipelineConfig

    return PipelineConfig


def _has_sync(cls: type) -> bool:
    return any(f.name == 'sync' for f in dataclasses.fields(cls))


def _field_comments(cls: type, prefix: str = '') -> dict[str, str]:
    """``{'stage.field': 'comment'}`` from the source of a (nested) config dataclass."""
    out: dict[str, str] = {}
    try:
        src = inspect.getsource(cls)
    except (OSError, TypeError):
        src = ''
    for m in re.finditer(r'^\s+(\w+)\s*:[^=\n]*=[^#\n]*#\s*(.+)$', src, re.MULTILINE):
        out[f'{prefix}{m.group(1)}'] = m.group(2).strip()
    defaults = cls()
    for f in dataclasses.fields(cls):
        value = getattr(defaults, f.name)
        if dataclasses.is_dataclass(value):
            out.update(_field_comments(type(value), f'{prefix}{f.name}.'))
    return out


@dataclass(frozen=True)
class ParameterSpec:
    """One declared parameter: name, default, description and array element type (tuples)."""

    name: str
    default: Any
    description: str
    array_of: str = ''  # 'float', 'int', 'str' for tuple fields, '' otherwise


def _specs_of(cls: type, prefix: str = '') -> list[ParameterSpec]:
    comments = _field_comments(cls, prefix)
    annotations: dict[str, str] = {}
    defaults = cls()

    def walk(c: type, pre: str) -> None:
        d = c()
        for f in dataclasses.fields(c):
            value = getattr(d, f.name)
            if dataclasses.is_dataclass(value):
                walk(type(value), f'{pre}{f.name}.')
            else:
                annotations[f'{pre}{f.name}'] = str(f.type)

    walk(cls, prefix)
    specs = []
    for name, default in flatten(defaults, prefix).items():
        array_of = ''
        if isinstance(default, tuple):
            ann = annotations.get(name, '')
            array_of = 'float' if 'float' in ann else 'int' if 'int' in ann else 'str'
        kind = type(default).__name__ if not array_of else f'list of {array_of}'
        description = comments.get(name) or f'{name} ({kind}; see {cls.__name__})'
        specs.append(ParameterSpec(name, default, description, array_of))
    return specs


def parameter_specs() -> list[ParameterSpec]:
    """Every parameter of the node: pipeline stages, sync (if not part of the pipeline), node."""
    pipeline_cls = pipeline_config_class()
    specs = _specs_of(pipeline_cls)
    if not _has_sync(pipeline_cls):
        specs += _specs_of(SyncConfig, 'sync.')
    return specs + _specs_of(NodeConfig)


@dataclass(frozen=True)
class NodeSettings:
    """The validated configuration of one node: pipeline, sync and node settings."""

    pipeline: Any
    sync: SyncConfig
    node: NodeConfig


def _normalise(spec: ParameterSpec, value: Any) -> Any:
    if spec.array_of:
        return tuple(value) if value is not None else ()
    return value


def settings_from_values(values: dict[str, Any]) -> NodeSettings:
    """Build and validate all configs from flat parameter values (ConfigError on a bad value)."""
    specs = {s.name: s for s in parameter_specs()}
    unknown = sorted(set(values) - set(specs))
    if unknown:
        msg = f'unknown parameters: {", ".join(unknown)}'
        raise ConfigError(msg)
    flat = {k: _normalise(specs[k], v) for k, v in values.items()}
    pipeline_cls = pipeline_config_class()
    node_names = {f.name for f in dataclasses.fields(NodeConfig)}
    sync_separate = not _has_sync(pipeline_cls)
    pipe_values = {k: v for k, v in flat.items() if k not in node_names
                   and not (sync_separate and k.startswith('sync.'))}
    pipeline = unflatten(pipeline_cls, pipe_values)
    if sync_separate:
        sync = unflatten(SyncConfig, {k.removeprefix('sync.'): v for k, v in flat.items()
                                      if k.startswith('sync.')})
    else:
        sync = pipeline.sync
    node = unflatten(NodeConfig, {k: v for k, v in flat.items() if k in node_names})
    return NodeSettings(pipeline=pipeline, sync=sync, node=node)


def defaults_yaml(node_name: str = 'matcher_node') -> str:
    """config/matcher.yaml: every parameter with its default and description, ROS 2 params file."""
    lines = [f'# Parameters of {node_name}, every one with its default. Regenerate with',
             '#   python -m pv_thermal_matcher.ros.params > config/matcher.yaml',
             '# Use: matcher_node --ros-args --params-file config/matcher.yaml',
             f'{node_name}:', '  ros__parameters:']
    for spec in parameter_specs():
        lines.append(f'    # {spec.description}')
        lines.append(f'    {spec.name}: {_yaml_value(spec.default)}')
    return '\n'.join(lines) + '\n'


def _yaml_value(value: Any) -> str:
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, str):
        return "''" if value == '' else repr(value)
    if isinstance(value, tuple):
        return '[' + ', '.join(_yaml_value(v) for v in value) + ']'
    if isinstance(value, float):
        text = repr(value)
        # YAML 1.1 (PyYAML, ROS 2's parameter files) reads 1e-06 as a string: it wants a dot.
        if 'e' in text and '.' not in text:
            mantissa, exponent = text.split('e')
            text = f'{mantissa}.0e{exponent}'
        return text
    return str(value)


if __name__ == '__main__':
    # Regenerate the preset: python -m pv_thermal_matcher.ros.params > config/matcher.yaml
    print(defaults_yaml(), end='')

"""matcher_node's parameters mirror the configs one to one, and config/matcher.yaml is usable."""

from pathlib import Path

import pytest
import yaml

from pv_thermal_matcher.core.config import SyncConfig, flatten
from pv_thermal_matcher.core.errors import ConfigError
from pv_thermal_matcher.ros.params import (
    NodeConfig,
    _yaml_value,
    defaults_yaml,
    parameter_specs,
    pipeline_config_class,
    settings_from_values,
)

PRESET = Path(__file__).resolve().parents[2] / 'config' / 'matcher.yaml'


def test_parameters_are_the_config_fields_with_descriptions():
    names = {s.name for s in parameter_specs()}
    assert set(flatten(pipeline_config_class()())) <= names
    assert {f'sync.{n}' for n in flatten(SyncConfig())} <= names
    assert set(flatten(NodeConfig())) <= names
    assert all(s.description for s in parameter_specs())
    # The paper's values reach the descriptions (field comments).
    desc = {s.name: s.description for s in parameter_specs()}
    assert 'delta_1' in desc['frontend.criteria.length_ratio_max']


def test_preset_names_only_known_parameters_and_validates():
    values = yaml.safe_load(PRESET.read_text())['matcher_node']['ros__parameters']
    known = {s.name for s in parameter_specs()}
    assert set(values) <= known, sorted(set(values) - known)
    settings = settings_from_values(values)
    assert settings.node == NodeConfig()


@pytest.mark.parametrize('name,value,needle', [
    ('attitude_source', 'euler', 'attitude_source'),
    ('queue_size', 0, 'queue_size'),
    ('sync.attitude_tolerance_s', -1.0, 'attitude_tolerance_s'),
    ('frontend.criteria.length_ratio_max', 'big', 'length_ratio_max'),
    ('no_such_parameter', 1, 'unknown'),
])
def test_bad_values_are_refused_naming_the_field(name, value, needle):
    with pytest.raises(ConfigError, match=needle):
        settings_from_values({name: value})


def test_preset_holds_every_parameter_at_its_current_default():
    # Regenerate with: python -m pv_thermal_matcher.ros.params > config/matcher.yaml
    assert PRESET.read_text() == defaults_yaml()


@pytest.mark.parametrize('value', [1e-06, 2e-05, 1e+20, -3e-07, 0.0001, 1.5, 0.0])
def test_floats_are_written_as_yaml_floats(value):
    """PyYAML (YAML 1.1, ROS 2's parameter files) reads ``1e-06`` as a string: the preset
    writes exponents with a dot, so every float default reads back as the same float."""
    read = yaml.safe_load(f'x: {_yaml_value(value)}')['x']
    assert isinstance(read, float) and read == value, (_yaml_value(value), read)

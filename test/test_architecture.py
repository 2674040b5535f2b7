"""The pure core never imports rclpy or ROS message packages; only pv_thermal_matcher/ros does."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / 'pv_thermal_matcher'
PURE_SUBPACKAGES = ('core', 'io', 'sim')
ROS_ROOTS = {'rclpy', 'rosidl_runtime_py', 'rosidl_parser', 'builtin_interfaces', 'std_msgs',
             'sensor_msgs', 'geometry_msgs', 'nav_msgs', 'diagnostic_msgs', 'visualization_msgs',
             'rosgraph_msgs', 'pv_thermal_msgs'}


def _pure_modules() -> list[Path]:
    return sorted(p for sub in PURE_SUBPACKAGES for p in (PACKAGE / sub).rglob('*.py'))


def _imported_roots(path: Path) -> set[str]:
    roots = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            roots.update(alias.name.split('.')[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            roots.add(node.module.split('.')[0])
    return roots


def test_pure_modules_exist():
    assert any(p.name == 'geometry.py' for p in _pure_modules())


@pytest.mark.parametrize('path', _pure_modules(), ids=lambda p: str(p.relative_to(PACKAGE)))
def test_pure_module_source_imports_no_ros(path):
    assert not (_imported_roots(path) & ROS_ROOTS)


def test_importing_every_pure_module_loads_no_ros_package():
    rel = [p.relative_to(PACKAGE.parent).with_suffix('') for p in _pure_modules()]
    names = ['.'.join(r.parts) for r in rel]
    names = [n.removesuffix('.__init__') for n in names]
    code = ('import importlib, sys\n'
            f'for name in {names!r}:\n'
            '    importlib.import_module(name)\n'
            f'bad = sorted(m for m in sys.modules if m.split(".")[0] in {sorted(ROS_ROOTS)!r})\n'
            'print(",".join(bad))\n')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ''

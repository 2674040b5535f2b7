#!/usr/bin/env bash
# Creates .venv at the repository root with everything pv_thermal_matcher needs: the pinned
# Python dependencies (ROS 2 Jazzy wheels, OpenCV contrib, GTSAM, MCAP), the pv_thermal_msgs
# interface package built from msg_defs/ and this package (editable, console scripts in .venv/bin).
#
# Idempotent: each step keeps a stamp (a hash of its inputs) in .venv/ and is skipped when its
# inputs have not changed, so a second run with nothing changed takes about a second.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="${PV_VENV:-$ROOT/.venv}"
BUILD_DIR="$ROOT/.build/msg_defs"

say() { printf '[bootstrap] %s\n' "$*" >&2; }
die() { printf '[bootstrap] error: %s\n' "$*" >&2; exit 1; }

need_tool() {  # need_tool TOOL APT_PACKAGE
  command -v "$1" >/dev/null 2>&1 || die "'$1' not found: install it with 'apt-get install $2'"
}

find_python312() {
  # The ROS 2 Jazzy wheels on PyPI are built for CPython 3.12 only.
  local candidate
  if [ -n "${PV_PYTHON:-}" ]; then echo "$PV_PYTHON"; return 0; fi
  for candidate in python3.12 /usr/bin/python3.12 /usr/local/bin/python3.12; do
    if command -v "$candidate" >/dev/null 2>&1 \
        && "$candidate" -c 'import sys; assert sys.version_info[:2] == (3, 12)' 2>/dev/null; then
      command -v "$candidate"; return 0
    fi
  done
  if command -v pyenv >/dev/null 2>&1; then
    local root version
    root="$(pyenv root)"
    for version in $(pyenv versions --bare 2>/dev/null | grep -E '^3\.12(\.|$)' | sort -V -r); do
      if [ -x "$root/versions/$version/bin/python3.12" ]; then
        echo "$root/versions/$version/bin/python3.12"; return 0
      fi
    done
  fi
  return 1
}

hash_of() { cat "$@" | sha256sum | cut -d' ' -f1; }

stamp_ok() { [ -f "$VENV/.stamp-$1" ] && [ "$(cat "$VENV/.stamp-$1")" = "$2" ]; }
stamp_write() { echo "$2" > "$VENV/.stamp-$1"; }

# 1. Python 3.12 and the venv
if [ ! -x "$VENV/bin/python" ]; then
  PY312="$(find_python312)" || die "Python 3.12 not found (the ROS 2 Jazzy wheels are cp312 only):
  install it with 'pyenv install 3.12' or 'apt-get install python3.12 python3.12-venv',
  or point PV_PYTHON at a python3.12 binary"
  say "creating $VENV with $PY312"
  "$PY312" -m venv "$VENV"
fi
PY="$VENV/bin/python"

# 2. pinned dependencies
# bench.txt (pycolmap, the peer) is not a runtime dependency; the tests and benchmarks use it.
REQS=("$ROOT/requirements/runtime.txt" "$ROOT/requirements/build.txt" "$ROOT/requirements/test.txt"
      "$ROOT/requirements/bench.txt")
deps_hash="$(hash_of "${REQS[@]}")"
if ! stamp_ok deps "$deps_hash"; then
  say "installing pinned dependencies (about a minute on a fresh machine)"
  "$PY" -m pip install --quiet --disable-pip-version-check --upgrade pip
  "$PY" -m pip install --quiet --disable-pip-version-check \
    -r "$ROOT/requirements/runtime.txt" -r "$ROOT/requirements/build.txt" \
    -r "$ROOT/requirements/test.txt" -r "$ROOT/requirements/bench.txt"
  stamp_write deps "$deps_hash"
  rm -f "$VENV/.stamp-msgs"  # a new rosidl must rebuild the messages
fi

# 3. pv_thermal_msgs from msg_defs/ with plain CMake into the venv prefix
msgs_hash="$(hash_of "$ROOT"/msg_defs/CMakeLists.txt "$ROOT"/msg_defs/package.xml \
  "$ROOT"/msg_defs/msg/*.msg)"
if ! stamp_ok msgs "$msgs_hash" \
    || ! "$PY" -c 'import pv_thermal_msgs.msg' >/dev/null 2>&1; then
  need_tool cmake cmake
  need_tool ninja ninja-build
  need_tool g++ g++
  say "building pv_thermal_msgs from msg_defs/"
  # The wheels' exported *rosidl_generator_pyExport.cmake files hard-code the wheel builder's
  # Python and numpy include dirs: point them at this venv's.
  py_inc="$("$PY" -c 'import sysconfig; print(sysconfig.get_paths()["include"])')"
  np_inc="$("$PY" -c 'import numpy; print(numpy.get_include())')"
  { grep -rl --include='*rosidl_generator_pyExport*.cmake' '/opt/python/cp312-cp312' \
    "$VENV/share" 2>/dev/null || true; } | while read -r f; do
      sed -i -e "s#/opt/python/cp312-cp312/lib/python3.12/site-packages/numpy/_core/include#$np_inc#g" \
             -e "s#/opt/python/cp312-cp312/lib/python3.12/site-packages/numpy/core/include#$np_inc#g" \
             -e "s#/opt/python/cp312-cp312/include/python3.12#$py_inc#g" "$f"
    done
  rm -rf "$BUILD_DIR"; mkdir -p "$BUILD_DIR"
  export AMENT_PREFIX_PATH="$VENV"
  cmake -S "$ROOT/msg_defs" -B "$BUILD_DIR" -G Ninja -DCMAKE_PREFIX_PATH="$VENV" \
    -DCMAKE_INSTALL_PREFIX="$VENV" -DPython3_EXECUTABLE="$PY" -DBUILD_TESTING=OFF \
    > "$BUILD_DIR.log" 2>&1 || { tail -40 "$BUILD_DIR.log" >&2; die "msg_defs configure failed"; }
  cmake --build "$BUILD_DIR" >> "$BUILD_DIR.log" 2>&1 \
    || { tail -40 "$BUILD_DIR.log" >&2; die "msg_defs build failed (log: $BUILD_DIR.log)"; }
  cmake --install "$BUILD_DIR" >> "$BUILD_DIR.log" 2>&1 \
    || { tail -40 "$BUILD_DIR.log" >&2; die "msg_defs install failed (log: $BUILD_DIR.log)"; }
  "$PY" -c 'import pv_thermal_msgs.msg' || die "pv_thermal_msgs built but does not import"
  stamp_write msgs "$msgs_hash"
fi

# 4. this package, editable, so its console scripts land in .venv/bin
pkg_hash="$(hash_of "$ROOT/setup.py" "$ROOT/setup.cfg" "$ROOT/package.xml")"
if ! stamp_ok pkg "$pkg_hash"; then
  say "installing pv_thermal_matcher (editable)"
  "$PY" -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation \
    -e "$ROOT" > "$VENV/pip-editable.log" 2>&1 \
    || { cat "$VENV/pip-editable.log" >&2; die "installing the package failed"; }
  stamp_write pkg "$pkg_hash"
fi
say "ready: $VENV"

#!/usr/bin/env bash
# Build the tf2_msgs interface package (TFMessage, for /tf) into a pip-only venv and install it there.
#
#   scripts/build_tf2_msgs.sh [VENV]      (default .venv; `make venv` / `make test` call it)
#
# tf2_msgs has no PyPI wheel, but the rosidl / ament_cmake wheels can build it (see
# docs of the rosidl wheels: ../shared/reference/ros2-conventions.md, last section). Pinned and
# reproducible: the build tools come from requirements-interfaces.txt under constraints.txt, the
# message source is scripts/tf2_msgs/, and the result is installed into VENV's prefix, where the
# ros wheels' bootstrapper already puts VENV/lib on LD_LIBRARY_PATH and VENV/share is the ament
# index (AMENT_PREFIX_PATH=VENV). Needs cmake, a C/C++ compiler and ninja or make (Debian:
# cmake g++ ninja-build). Idempotent: a second run with nothing changed rebuilds in ~1 s.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${1:-.venv}"
VENV="$(cd "$VENV" && pwd)"
PY="$VENV/bin/python"
SRC="$PWD/scripts/tf2_msgs"
BUILD="$VENV/build/tf2_msgs"  # cached with the venv; `make clean` removes both

for tool in cmake c++; do
  command -v "$tool" >/dev/null || { echo "build_tf2_msgs: $tool not found (Debian: apt-get install cmake g++ ninja-build)" >&2; exit 2; }
done
"$PY" -m pip install -q -r requirements-interfaces.txt -c constraints.txt

# The message wheels' CMake exports name the wheel builder's Python and numpy include dirs
# (/opt/python/cp311-cp311/...); CMake refuses imported targets whose include dirs do not exist.
# Point them at this interpreter's (rewriting only that one property line; idempotent).
PY_INCLUDE="$("$PY" -c 'import sysconfig; print(sysconfig.get_paths()["include"])')"
NP_INCLUDE="$("$PY" -c 'import numpy; print(numpy.get_include())')"
for export in "$VENV"/share/*/cmake/*__rosidl_generator_pyExport.cmake; do
  if grep -q '/opt/python/' "$export"; then
    sed -i "s|INTERFACE_INCLUDE_DIRECTORIES \"/opt/python/[^\"]*\"|INTERFACE_INCLUDE_DIRECTORIES \"$PY_INCLUDE;$NP_INCLUDE\"|" "$export"
  fi
done

mkdir -p "$VENV/build"
GENERATOR=()
command -v ninja >/dev/null && GENERATOR=(-G Ninja)
export AMENT_PREFIX_PATH="$VENV" CMAKE_PREFIX_PATH="$VENV"
export PATH="$VENV/bin:$PATH"
if [ -f "$BUILD/CMakeCache.txt" ] && ! grep -q "CMAKE_HOME_DIRECTORY:INTERNAL=$SRC\$" "$BUILD/CMakeCache.txt"; then
  rm -rf "$BUILD"  # built from another checkout: start over
fi
cmake -S "$SRC" -B "$BUILD" "${GENERATOR[@]}" -DCMAKE_BUILD_TYPE=Release -DBUILD_TESTING=OFF \
  -DCMAKE_INSTALL_PREFIX="$VENV" -DPython3_EXECUTABLE="$PY" -DPYTHON_EXECUTABLE="$PY" \
  -DCMAKE_INSTALL_RPATH="$VENV/lib" >"$VENV/build/tf2_msgs.log" 2>&1 \
  || { tail -30 "$VENV/build/tf2_msgs.log" >&2; exit 1; }
cmake --build "$BUILD" --parallel 2 >>"$VENV/build/tf2_msgs.log" 2>&1 && cmake --install "$BUILD" >>"$VENV/build/tf2_msgs.log" 2>&1 \
  || { tail -30 "$VENV/build/tf2_msgs.log" >&2; exit 1; }

# The proof: the Python module imports and a TFMessage serialises (this needs the C typesupport).
"$PY" -c 'from rclpy.serialization import serialize_message; from tf2_msgs.msg import TFMessage; serialize_message(TFMessage())' \
  || { echo "build_tf2_msgs: tf2_msgs was built but does not import; see $VENV/build/tf2_msgs.log" >&2; exit 1; }
echo "tf2_msgs installed into $VENV"

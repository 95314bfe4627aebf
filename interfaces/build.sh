#!/usr/bin/env bash
# Build the interface packages (wing_inspection_msgs; tf2_msgs where the environment lacks it) from the ROS 2 Jazzy wheels
# into the virtual environment given as $1 (default: .venv).
# See shared/design/ROS_WHEELS.md for why each step is here.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
repo="$(cd "$here/.." && pwd)"
venv="$(cd "${1:-$repo/.venv}" && pwd)"
py="$venv/bin/python"

# The wheels' CMake exports hard-code the wheel builder's include paths.
py_inc="$("$py" -c 'import sysconfig; print(sysconfig.get_paths()["include"])')"
np_inc="$("$py" -c 'import numpy; print(numpy.get_include())')"
for f in "$venv"/share/*/cmake/*__rosidl_generator_pyExport.cmake; do
  sed -i -e "s#/opt/python/cp311-cp311/include/python3.11#${py_inc}#g" \
         -e "s#/opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include#${np_inc}#g" "$f"
done

export AMENT_PREFIX_PATH="$venv" CMAKE_PREFIX_PATH="$venv" PATH="$venv/bin:$PATH"
mkdir -p "$repo/build"
touch "$repo/build/COLCON_IGNORE"   # a colcon workspace holding this repository must not crawl the build tree

build_pkg() {   # build_pkg NAME: interfaces/NAME into the venv
  local name="$1" build="$repo/build/$1"
  rm -rf "$build"
  cmake -S "$here/$name" -B "$build" \
    -DCMAKE_INSTALL_PREFIX="$venv" -DCMAKE_BUILD_TYPE=Release \
    -DPython3_EXECUTABLE="$py" -DPYTHON_EXECUTABLE="$py" -DBUILD_TESTING=OFF >"$build.log" 2>&1 \
    || { tail -40 "$build.log"; echo "cmake configure of $name failed (log: $build.log)" >&2; exit 1; }
  cmake --build "$build" -j"$(nproc)" >>"$build.log" 2>&1 \
    || { tail -40 "$build.log"; echo "build of $name failed (log: $build.log)" >&2; exit 1; }
  cmake --install "$build" >>"$build.log" 2>&1 \
    || { tail -20 "$build.log"; echo "install of $name failed" >&2; exit 1; }
  echo "built $name into $venv"
}

# tf2_msgs (TFMessage for /tf and /tf_static) is not among the wheels: build it unless an environment has it
"$py" -c 'import tf2_msgs.msg' 2>/dev/null || build_pkg tf2_msgs
build_pkg wing_inspection_msgs

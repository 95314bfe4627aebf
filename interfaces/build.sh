#!/usr/bin/env bash
# Build the wing_inspection_msgs interface package from the ROS 2 Jazzy wheels
# into the virtual environment given as $1 (default: .venv).
# See shared/design/ROS_WHEELS.md for why each step is here.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
repo="$(cd "$here/.." && pwd)"
venv="$(cd "${1:-$repo/.venv}" && pwd)"
py="$venv/bin/python"
build="$repo/build/wing_inspection_msgs"

# The wheels' CMake exports hard-code the wheel builder's include paths.
py_inc="$("$py" -c 'import sysconfig; print(sysconfig.get_paths()["include"])')"
np_inc="$("$py" -c 'import numpy; print(numpy.get_include())')"
for f in "$venv"/share/*/cmake/*__rosidl_generator_pyExport.cmake; do
  sed -i -e "s#/opt/python/cp311-cp311/include/python3.11#${py_inc}#g" \
         -e "s#/opt/python/cp311-cp311/lib/python3.11/site-packages/numpy/_core/include#${np_inc}#g" "$f"
done

export AMENT_PREFIX_PATH="$venv" CMAKE_PREFIX_PATH="$venv" PATH="$venv/bin:$PATH"
rm -rf "$build"
mkdir -p "$(dirname "$build")"
touch "$(dirname "$build")/COLCON_IGNORE"   # a colcon workspace holding this repository must not crawl the build tree
cmake -S "$here/wing_inspection_msgs" -B "$build" \
  -DCMAKE_INSTALL_PREFIX="$venv" -DCMAKE_BUILD_TYPE=Release \
  -DPython3_EXECUTABLE="$py" -DPYTHON_EXECUTABLE="$py" -DBUILD_TESTING=OFF >"$build.log" 2>&1 \
  || { tail -40 "$build.log"; echo "cmake configure of wing_inspection_msgs failed (log: $build.log)" >&2; exit 1; }
cmake --build "$build" -j"$(nproc)" >>"$build.log" 2>&1 \
  || { tail -40 "$build.log"; echo "build of wing_inspection_msgs failed (log: $build.log)" >&2; exit 1; }
cmake --install "$build" >>"$build.log" 2>&1 \
  || { tail -20 "$build.log"; echo "install of wing_inspection_msgs failed" >&2; exit 1; }
echo "built wing_inspection_msgs into $venv"

#!/usr/bin/env bash
# Set up surfcli on a fresh Debian machine: system libraries, a virtual environment in .venv,
# and the package with its test extras. Safe to run again; it only installs what is missing.
set -euo pipefail
cd "$(dirname "$0")/.."

# open3d 0.20's wheel links libusb-1.0 (and libgomp); Debian ships them as packages.
need=()
for lib in libusb-1.0.so.0 libgomp.so.1; do
  ldconfig -p 2>/dev/null | grep -q "$lib" || need+=("$lib")
done
# The report's browser test renders report.html in Debian's headless chromium.
command -v chromium >/dev/null || need+=("chromium")
if [ ${#need[@]} -gt 0 ]; then
  pkgs="libusb-1.0-0 libgomp1 chromium"
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "setup: installing Debian packages: $pkgs" >&2
    (apt-get update -qq || true) && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $pkgs >/dev/null
  elif command -v sudo >/dev/null && command -v apt-get >/dev/null; then
    sudo apt-get update -qq && sudo DEBIAN_FRONTEND=noninteractive apt-get install -y -qq $pkgs
  else
    echo "setup: missing ${need[*]} (open3d needs the libraries, the report test needs chromium); install the Debian packages '$pkgs' (apt-get install $pkgs) and run again" >&2
    exit 1
  fi
fi

PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip >/dev/null 2>&1 || true
.venv/bin/python -m pip install -q -e ".[test]"
.venv/bin/python -c "import open3d, surfcli" || {
  echo "setup: open3d does not import; see the message above" >&2; exit 1; }
# Optional, for `make bench` only (no test needs it): PCL 1.13 and cmake, so that
# bench/bench_pcl_side_by_side.py can build PCL's RegionGrowingRGB reference programs and
# time them beside surfcli; without them those rows are skipped with a message. A few
# minutes of apt; asked for with SURFCLI_BENCH_PCL=1.
if [ "${SURFCLI_BENCH_PCL:-0}" = 1 ] && ! dpkg -s libpcl-dev >/dev/null 2>&1; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "setup: installing the optional benchmark packages libpcl-dev cmake" >&2
    (apt-get update -qq || true) && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libpcl-dev cmake >/dev/null
  else
    echo "setup: SURFCLI_BENCH_PCL=1 needs root and apt-get (libpcl-dev cmake); skipped" >&2
  fi
fi
# numba compiles the localize and sensor loops on first use and caches the machine code
# beside the modules: compile once here rather than in the first command (numba's code, also
# for the kernels compiled ahead of time below, which it runs where that build is missing).
SURFCLI_KERNELS=jit .venv/bin/python -c "from surfcli.rus.region_growing import knn_graph, region_growing_rgb
import numpy as np
p = np.random.default_rng(0).random((300, 3)); c = (p * 255).astype(np.uint8)
region_growing_rgb(p, c, knn=knn_graph(p, 100, exact_cuts=(30,)), min_cluster_size=5)
from surfcli.runs.lzf import lzf_decompress
lzf_decompress(np.array([0, 1], np.uint8), 1)
from surfcli.registration.composite import VoxelFusion
from surfcli.geometry.knn_grid import knn_distances
from surfcli.geometry.support_plane import ransac_plane
f = VoxelFusion(0.01, buffer_points=100, eager=True); f.add(p, c); f.add(p, c); f.result()
knn_distances(p, p, 5); ransac_plane(p, 0.01, 10)
from surfcli.geometry.curvature import surface_variation
from surfcli.rus.flann_ties import flann_tree
surface_variation(p, knn_graph(p, 50).index); flann_tree(p.astype(np.float32))" \
  || echo "setup: numba warm-up failed (the first localize compiles instead)" >&2
# The localize path's kernels compiled ahead of time into a CPython extension (numba's pycc,
# about 40 s on 2 cores), so that 'surfcli localize' does not import numba; without it numba
# runs the same functions.
.venv/bin/python scripts/build_kernels.py || true
# Byte-compiled modules, so that a command does not compile surfcli's sources on every start
# where Python does not write them itself (PYTHONDONTWRITEBYTECODE).
.venv/bin/python -m compileall -q surfcli >/dev/null || true
echo "setup: ready (.venv/bin/surfcli)" >&2

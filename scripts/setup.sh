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
echo "setup: ready (.venv/bin/surfcli)" >&2

#!/usr/bin/env bash
# Set up light-hoi on a machine that has nothing: the system library open3d needs, a virtualenv,
# the CPU build of torch that lies on this disk, then the project with its dev tools.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${VENV:-.venv}"
PYTHON="${PYTHON:-python3}"

if ! ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0'; then
  echo "installing libusb-1.0-0 (needed by open3d)"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
fi

[ -x "$VENV/bin/python" ] || "$PYTHON" -m venv "$VENV"
# torch first, pinned: any other request pulls a multi-GB CUDA build
"$VENV/bin/pip" install -q --disable-pip-version-check torch==2.13.0
"$VENV/bin/pip" install -q --disable-pip-version-check -c constraints.txt -e '.[dev]'
"$VENV/bin/python" -c "import open3d, torch, pyarrow, trimesh, prefect" 
echo "set up: $("$VENV/bin/python" -c 'import torch; print("torch", torch.__version__)')"

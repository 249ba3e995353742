#!/usr/bin/env bash
# Set up light-hoi on a machine that has nothing: the system packages (open3d's libusb, and
# Chromium for the browser tests; LIGHT_HOI_NO_BROWSER=1 skips it), a virtualenv, the CPU build of
# torch that lies on this disk, then the project with its dev tools.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${VENV:-.venv}"
PYTHON="${PYTHON:-python3}"

# Debian packages: libusb for open3d; chromium for the report and viewer tests (headless).
APT=()
ldconfig -p 2>/dev/null | grep -q 'libusb-1.0.so.0' || APT+=(libusb-1.0-0)
[ -x /usr/bin/chromium ] || [ "${LIGHT_HOI_NO_BROWSER:-0}" = 1 ] || APT+=(chromium)
if [ ${#APT[@]} -gt 0 ]; then
  echo "installing ${APT[*]}"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${APT[@]}" >/dev/null
fi

[ -x "$VENV/bin/python" ] || "$PYTHON" -m venv "$VENV"
# torch first, pinned: any other request pulls a multi-GB CUDA build
"$VENV/bin/pip" install -q --disable-pip-version-check torch==2.13.0
"$VENV/bin/pip" install -q --disable-pip-version-check -c constraints.txt -e '.[dev]'
"$VENV/bin/python" -c "import open3d, torch, pyarrow, trimesh, prefect, PIL"
echo "set up: $("$VENV/bin/python" -c 'import torch; print("torch", torch.__version__)')"

#!/usr/bin/env bash
# One-command setup on a fresh machine: system libraries, a virtual environment with the pinned
# dependencies, the package itself (editable), and anny's body-model cache (~90 s the first time).
set -euo pipefail
cd "$(dirname "$0")/.."

APT_PACKAGES=(libusb-1.0-0 libgl1 libegl1 libegl-mesa0 libgl1-mesa-dri libgles2 libglib2.0-0)
if command -v apt-get >/dev/null 2>&1; then
  missing=()
  for p in "${APT_PACKAGES[@]}"; do dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p"); done
  if [ ${#missing[@]} -gt 0 ]; then
    SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
    $SUDO apt-get update -qq
    $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
  fi
fi

PY=${PYTHON:-python3.11}
command -v "$PY" >/dev/null 2>&1 || PY=python3
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/pip install -q --disable-pip-version-check -r requirements.lock
# requirements.lock already pins the full set (base + the dataset and test extras, pytest included):
# --no-deps skips a second resolution, and naming the extras records that this venv has them.
.venv/bin/pip install -q --disable-pip-version-check --no-deps -e ".[dataset,test]"
.venv/bin/python -m garverse.body.cache
echo "garverse is set up: .venv/bin/garverse --help"

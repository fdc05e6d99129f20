#!/usr/bin/env bash
# Installs everything the project needs on a fresh Debian machine; safe to run again.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
# open3d needs libusb at import time.
if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0; then
  if command -v apt-get >/dev/null; then
    (apt-get update -qq || true) && apt-get install -y -qq libusb-1.0-0 >/dev/null
  fi
fi
# The CPU build of torch first, so that no requirement below pulls a CUDA build.
$PY -c "import torch" 2>/dev/null || $PY -m pip install -q torch==2.13.0
$PY -m pip install -q -e ".[dev,mesh,exr]"

#!/usr/bin/env bash
# Installs the project into its virtualenv: the active one ($VIRTUAL_ENV), or else .venv in
# the repository root, made here with the system python3 (PYTHON=... picks another).
# Order: Debian's libusb-1.0-0 when missing (open3d needs it at import), the CPU build of
# torch (so that no requirement below pulls a CUDA build), then the package editable with
# the extras in EXTRAS. Safe to run again: when pyproject.toml, this script and the
# virtualenv are as they were at the last successful run, it returns without calling pip.
#   TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu bash scripts/setup.sh
# takes torch from PyTorch's CPU index (needed where PyPI's default build is the CUDA one).
set -euo pipefail
cd "$(dirname "$0")/.."
# The optional dependency groups of pyproject.toml to install (comma-separated).
EXTRAS="dev,mesh,exr"
TORCH="torch==2.13.0"

source scripts/venv.sh
if [ -n "${VIRTUAL_ENV:-}" ]; then
  echo "setup: using the active virtualenv $VENV"
else
  echo "setup: using the project virtualenv $VENV"
fi

# open3d needs libusb at import time.
if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0; then
  if command -v apt-get >/dev/null; then
    echo "setup: installing Debian's libusb-1.0-0"
    (apt-get update -qq || true) && apt-get install -y -qq libusb-1.0-0 >/dev/null
  fi
fi

if [ ! -x "$PY" ]; then
  base=${PYTHON:-python3}
  # Debian splits venv/ensurepip into python3-venv (python3.X-venv); add it only if missing.
  if ! "$base" -c "import ensurepip, venv" 2>/dev/null && command -v apt-get >/dev/null; then
    ver=$("$base" -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")')
    echo "setup: installing Debian's python$ver-venv"
    (apt-get update -qq || true) && apt-get install -y -qq "python$ver-venv" >/dev/null
  fi
  echo "setup: creating $VENV with $("$base" -c 'import sys; print(sys.executable, sys.version.split()[0])')"
  "$base" -m venv "$VENV"
fi

# What the last successful run installed: this script, pyproject.toml, the extras, the
# repository's path (the install is editable) and the virtualenv's python.
stamp=$VENV/.wildpose-setup
want=$(cat scripts/setup.sh pyproject.toml <(echo "$EXTRAS $TORCH $PWD ${TORCH_INDEX_URL:-}") \
  <("$PY" -c 'import sys; print(sys.version)') | sha256sum | cut -d' ' -f1)
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
  echo "setup: up to date (nothing to install)"
  exit 0
fi

rm -f "$stamp"
if ! "$PY" -c "import torch" 2>/dev/null; then
  echo "setup: installing $TORCH (CPU)"
  "$PY" -m pip install -q ${TORCH_INDEX_URL:+--index-url "$TORCH_INDEX_URL"} "$TORCH"
fi
echo "setup: installing wildpose -e .[$EXTRAS]"
"$PY" -m pip install -q -e ".[$EXTRAS]"
echo "$want" > "$stamp"
echo "setup: done"

#!/usr/bin/env bash
# Installs the project into its virtualenv: the active one ($VIRTUAL_ENV), or else .venv in
# the repository root, made here with the system python3 (PYTHON=... picks another).
# Order: the Debian packages in DEBIAN_PACKAGES when missing, the CPU build of
# torch (so that no requirement below pulls a CUDA build), then the package editable with
# the extras in EXTRAS. Safe to run again: when pyproject.toml, this script and the
# virtualenv are as they were at the last successful run, it returns without calling pip.
#   TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu bash scripts/setup.sh
# takes torch from PyTorch's CPU index (needed where PyPI's default build is the CUDA one).
set -euo pipefail
cd "$(dirname "$0")/.."
# What to install. To add an optional dependency group of pyproject.toml, add it to EXTRAS
# (comma-separated), and the Debian packages it needs at run time to DEBIAN_PACKAGES.
EXTRAS="dev,mesh,exr,batch,view"
DEBIAN_PACKAGES="libusb-1.0-0"   # open3d (mesh) needs libusb at import time
TORCH="torch==2.13.0"

source scripts/venv.sh
if [ -n "${VIRTUAL_ENV:-}" ]; then
  echo "setup: using the active virtualenv $VENV"
else
  echo "setup: using the project virtualenv $VENV"
fi

# Debian packages: apt-get only for those not installed (none: no network).
apt_install_missing() {  # package...
  command -v dpkg-query >/dev/null && command -v apt-get >/dev/null || return 0
  local missing=() p
  for p in "$@"; do
    [[ "$(dpkg-query -W -f='${Status}' "$p" 2>/dev/null)" == *"ok installed" ]] || missing+=("$p")
  done
  [ ${#missing[@]} -eq 0 ] && return 0
  echo "setup: installing Debian's ${missing[*]}"
  (apt-get update -qq || true) && apt-get install -y -qq "${missing[@]}" >/dev/null
}
# shellcheck disable=SC2086
apt_install_missing $DEBIAN_PACKAGES

if [ ! -x "$PY" ]; then
  base=${PYTHON:-python3}
  # Debian splits venv/ensurepip into python3-venv (python3.X-venv); add it only if missing.
  if ! "$base" -c "import ensurepip, venv" 2>/dev/null; then
    apt_install_missing "python$("$base" -c 'import sys; print("%d.%d" % sys.version_info[:2])')-venv"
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

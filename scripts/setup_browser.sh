#!/usr/bin/env bash
# Headless Chromium and its WebDriver for the browser test of wp-view (tests/test_viewer.py).
# Idempotent: installs Debian's chromium and chromium-driver with apt only when either is
# missing. Selenium comes with the dev extra (pip install -e '.[dev]').
set -euo pipefail
if command -v chromium >/dev/null && command -v chromedriver >/dev/null; then
  echo "setup_browser: chromium and chromedriver present ($(chromium --version 2>/dev/null | head -1))"
  exit 0
fi
SUDO=""
if [ "$(id -u)" != 0 ]; then SUDO="sudo"; fi
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update -q
$SUDO apt-get install -y -q --no-install-recommends chromium chromium-driver
echo "setup_browser: installed $(chromium --version 2>/dev/null | head -1)"

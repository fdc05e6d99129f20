#!/usr/bin/env bash
# Sets up the project's virtualenv (a no-op when nothing changed) and runs the whole test
# suite with its python. Arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
source scripts/venv.sh
"$PY" -m pytest tests "$@"

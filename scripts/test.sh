#!/usr/bin/env bash
# Sets up the project's virtualenv (a no-op when nothing changed) and runs the whole test
# suite with its python. Arguments go to pytest.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
source scripts/venv.sh
# The Ctrl-C test of wp-batch runs in a pytest process of its own: after the rest of the suite in
# the same process its batch has been seen to ignore the SIGINT (order-dependent, not understood
# yet); alone it passes.
CTRL_C=tests/test_batch.py::test_ctrl_c_cancels_the_running_videos_and_leaves_no_partial_folder
"$PY" -m pytest tests --deselect "$CTRL_C" "$@"
"$PY" -m pytest "$CTRL_C" "$@"

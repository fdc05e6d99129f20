# Sourced by the scripts in scripts/ and by .ci/run: picks the project's virtualenv, the
# active one ($VIRTUAL_ENV) or else .venv in the repository root, and puts its bin/ first
# on PATH so that python3, pytest, ruff and the wp-* commands all come from it.
# Sets VENV (the virtualenv's folder) and PY (its python).
WILDPOSE_ROOT=$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)
VENV=${VIRTUAL_ENV:-$WILDPOSE_ROOT/.venv}
PY=$VENV/bin/python
export PATH="$VENV/bin:$PATH"

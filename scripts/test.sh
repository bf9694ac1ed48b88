#!/usr/bin/env bash
# The test command: set up (if needed), lint, type-check, and run the whole test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MUJOCO_GL=${MUJOCO_GL:-osmesa} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-osmesa}
. .venv/bin/activate
ruff check .
mypy
python -m pytest -q "$@"

#!/usr/bin/env bash
# The main job: set up (if needed) and harvest a generated orchard scene in the digital twin.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MUJOCO_GL=${MUJOCO_GL:-osmesa} PYOPENGL_PLATFORM=${PYOPENGL_PLATFORM:-osmesa}
exec .venv/bin/pomona demo "$@"

#!/usr/bin/env bash
# Set up (if needed) and run lalo's main job (on the CPU when no GPU is there).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MUJOCO_GL=${MUJOCO_GL:-egl}
exec .venv/bin/lalo-showcase "$@"

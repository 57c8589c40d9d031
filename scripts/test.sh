#!/usr/bin/env bash
# Set up (if needed) and run the whole test suite on the CPU.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MUJOCO_GL=${MUJOCO_GL:-egl}
# One pytest worker per CPU (pytest-xdist), each test file on one worker (its module fixtures are built once);
# LALO_TEST_WORKERS=0 runs everything in this process.
exec .venv/bin/python -m pytest -q -n "${LALO_TEST_WORKERS:-auto}" --dist loadfile "$@"

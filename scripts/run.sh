#!/usr/bin/env bash
# Set up (if needed) and run lalo's main job (on the CPU when no GPU is there):
#   1. lalo-showcase: the robot and the shipped policy (stand, walk forward, back and sideways, turn, stop, squat);
#   2. lalo-task pallet: scenario (b), depalletizing two 5 kg boxes and walking each 3 m to the place station, the
#      box poses from the rendered head depth camera (DepthBoxEstimator; needs EGL or OSMesa) (metrics line,
#      outputs/task/pallet.mp4).
# The exit status is that of the showcase; the task prints success=0/1 and the reason in its metrics line.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export MUJOCO_GL=${MUJOCO_GL:-egl}
status=0
.venv/bin/lalo-showcase "$@" || status=$?
echo
.venv/bin/lalo-task pallet --out outputs/task || echo "lalo-task pallet: the scenario did not succeed (reason in its metrics line above)"
exit $status

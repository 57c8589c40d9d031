#!/usr/bin/env bash
# Shortest useful GPU command (when little device time is left): env-vs-raw benchmark at 4096 envs
# (graphed and eager torch side), the CUDA graph tests (env step, learning phase), the learning-phase
# benchmark (rsl-rl's update vs graph_update), then 8192/16384 envs as time allows.
# usage (kit installed): bash experiments/gpu_quick.sh <total_seconds>     results in $OUT
set -uo pipefail
END=$(( $(date +%s) + ${1:-150} ))
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
left() { echo $(( END - $(date +%s) )); }
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
timeout $(( $(left) - 5 )) python3 -m lalo.cli.bench --num-envs 4096 --steps 100 --eager-baseline --out "$OUT/bench_4096.json" 2>&1 \
  | grep -v "^Module" | tee "$OUT/bench.log" | grep "N=\|Error\|error"
[ "$(left)" -gt 40 ] && timeout $(( $(left) - 5 )) python3 -m pytest -q -p no:cacheprovider tests/env/test_step_graph.py \
  tests/learning/test_graphed_update.py -k "graphed or cuda" -rfE --tb=short 2>&1 | grep -v "^Module" > "$OUT/cuda_tests.log"; grep -E "^(FAILED|ERROR)|passed|failed" "$OUT/cuda_tests.log" | tail -8  # whole log in $OUT
# the learning phase: rsl-rl's PPO.update vs graph_update (same process, same rollout)
[ "$(left)" -gt 60 ] && timeout $(( $(left) - 5 )) python3 -m lalo.cli.bench --num-envs 4096 --learning --out "$OUT/learn_4096.json" 2>&1 \
  | grep -v "^Module" | tee -a "$OUT/bench.log" | grep "N=\|Error\|error"
[ "$(left)" -gt 30 ] && timeout $(( $(left) - 3 )) python3 -m lalo.cli.bench --num-envs 8192 16384 --steps 100 --out "$OUT/bench_large.json" 2>&1 \
  | grep -v "^Module" | tee -a "$OUT/bench.log" | grep "N="
ls ~/.cache/warp/*/ | wc -l

#!/usr/bin/env bash
# One GPU command: throughput benchmark, then a first training run of `lalo` within the time left.
# usage (on the GPU machine, kit installed): bash experiments/gpu_session.sh <total_seconds> [extra lalo-train overrides]
# The benchmark runs first; training gets whatever is left of <total_seconds>.
set -uo pipefail
DEADLINE=$(( $(date +%s) + ${1:-500} )); shift || true
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
python3 -m lalo.cli.bench --num-envs 4096 8192 16384 --steps 200 --out "$OUT/bench.json" 2>&1 | grep -v "^Module" | tail -40
nvidia-smi --query-gpu=timestamp,memory.used,utilization.gpu --format=csv -l 10 > "$OUT/gpu_mem.csv" 2>/dev/null &
SMI=$!
TRAIN_S=$(( DEADLINE - $(date +%s) - 15 )); echo "training for ${TRAIN_S} s"
timeout "$TRAIN_S" python3 -m lalo.cli.train num_envs=4096 max_iterations=100000 save_interval=25 \
    hydra.run.dir=/root/run_lalo "$@" 2>&1 | grep -v "^Module" > "$OUT/train.log"
kill $SMI 2>/dev/null
tail -60 "$OUT/train.log"
ls /root/run_lalo
last=$(ls -v /root/run_lalo/model_*.pt 2>/dev/null | tail -1); [ -n "$last" ] && cp "$last" "$OUT/"
cp /root/run_lalo/events.out.tfevents.* "$OUT/" 2>/dev/null || true

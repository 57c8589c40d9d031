#!/usr/bin/env bash
# One GPU command: throughput benchmark, the CUDA-only tests, then training `lalo` within the time left.
# usage (on the GPU machine, kit installed):
#   bash experiments/gpu_session.sh <total_seconds> [resume_checkpoint|-] [extra lalo-train overrides]
# Leaves in $OUT: gpu.txt, bench.json/bench.log, cuda_tests.log, gpu_mem.csv, train.log, the last
# checkpoint and run.tgz (config.yaml, TensorBoard events, the export of the last checkpoint). SKIP_BENCH=1 skips the benchmark (e.g. a resumed run), SKIP_TRAIN=1 the training;
# EVAL_S=<s> keeps that many seconds at the end for lalo-eval of the last checkpoint ($OUT/eval.tgz).
set -uo pipefail
DEADLINE=$(( $(date +%s) + ${1:-500} )); shift || true
RESUME=${1:--}; shift || true
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.txt"
if [ "${SKIP_BENCH:-0}" != 1 ]; then
  python3 -m lalo.cli.bench --num-envs 4096 8192 16384 --steps 200 --eager-baseline --out "$OUT/bench.json" 2>&1 \
    | grep -v "^Module" | tee "$OUT/bench.log" | grep "N="
  python3 -m pytest -q -p no:cacheprovider tests/env/test_step_graph.py tests/env/test_reference.py tests/env/test_rewards.py \
    tests/learning/test_graphed_update.py -k "cuda or graphed or CUDA" -rfE --tb=short 2>&1 | grep -v "^Module" > "$OUT/cuda_tests.log"; grep -E "^(FAILED|ERROR)|passed|failed" "$OUT/cuda_tests.log" | tail -8  # whole log in $OUT
fi
[ "${SKIP_TRAIN:-0}" = 1 ] && exit 0
GRAPH=${GRAPH:-true}
grep -q "FAILED tests/env/test_step_graph" "$OUT/cuda_tests.log" 2>/dev/null && GRAPH=false && echo "graphed step test failed: training eagerly"
grep -q "FAILED tests/learning/test_graphed_update" "$OUT/cuda_tests.log" 2>/dev/null && echo "graph_update test failed: keep agent.algorithm.graph_update=false"
nvidia-smi --query-gpu=timestamp,memory.used,utilization.gpu --format=csv -l 10 > "$OUT/gpu_mem.csv" 2>/dev/null &
SMI=$!
RES=(); [ "$RESUME" != "-" ] && RES=(resume="$RESUME")
TRAIN_S=$(( DEADLINE - $(date +%s) - 45 - ${EVAL_S:-0} )); echo "training for ${TRAIN_S} s"
timeout "$TRAIN_S" python3 -m lalo.cli.train num_envs=4096 max_iterations=100000 save_interval=25 console=full \
    env.sim.graph_step=$GRAPH hydra.run.dir=/root/run_lalo "${RES[@]}" "$@" 2>&1 | grep -v "^Module" > "$OUT/train.log"
kill $SMI 2>/dev/null
grep -E "Learning iteration|Computation|Iteration time|Mean reward|Mean episode length|Total timesteps" "$OUT/train.log" | tail -14
ls /root/run_lalo | grep -v "^model_"; echo "$(ls /root/run_lalo/model_*.pt 2>/dev/null | wc -l) checkpoints"
last=$(ls -v /root/run_lalo/model_*.pt 2>/dev/null | tail -1); [ -n "$last" ] && cp "$last" "$OUT/"
# a run stopped by the timeout has no export: export its last checkpoint (policy.pt/.onnx/.json)
[ -n "$last" ] && timeout 120 python3 -m lalo.cli.export "$last" 2>&1 | grep -E "^(torchscript|metadata|lalo-export)"
(cd /root/run_lalo && tar czf "$OUT/run.tgz" config.yaml launch.json events.out.tfevents.* exported_model_* profile.txt 2>/dev/null) || true
if [ "${EVAL_S:-0}" -gt 0 ]; then
  timeout "$EVAL_S" python3 -m lalo.cli.eval /root/run_lalo --num-envs 2000 --duration 20 --device cuda:0 --out /root/eval 2>&1 \
    | grep -v "^Module" | tail -30
  tar czf "$OUT/eval.tgz" -C /root eval
fi

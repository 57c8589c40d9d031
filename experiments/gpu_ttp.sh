#!/usr/bin/env bash
# Time to policy (issue #17 deliverable 3): ONE command trains from scratch, exports and evaluates, and says how
# long each part took, counted from this script's start (kernel load/compile and start-up included).
# usage (kit installed, repo root, `source /root/site/env.sh` first):
#   bash experiments/gpu_ttp.sh <train_wall_s> [lalo-train overrides...]     e.g.
#   bash experiments/gpu_ttp.sh 420 num_envs=8192
# Env: EVAL_ENVS (2000), EVAL_S (timeout of lalo-eval, 100), CUDA_TESTS_K (pytest -k of CUDA tests run first; the
# graph_update test decides agent.algorithm.graph_update unless GRAPH_UPDATE is set).
# Leaves in $OUT: ttp.json (wall clock of each stage), train.log, the last checkpoint, run.tgz (config, events,
# first_pass.json, the export lalo-train writes when it stops), eval.tgz (lalo-eval report).
set -uo pipefail
T0=$(date +%s.%N)
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
RUN=/root/ttp_run
WALL=${1:?train wall-clock seconds}; shift
since() { python3 -c "import time; print(round(time.time() - $T0, 1))"; }
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$OUT/gpu.txt"
GU=${GRAPH_UPDATE:-false}
if [ -n "${CUDA_TESTS_K:-}" ]; then
  timeout 120 python3 -m pytest -q -p no:cacheprovider tests/learning/test_graphed_update.py tests/env/test_step_graph.py \
    -k "$CUDA_TESTS_K" -rA --tb=short 2>&1 | grep -v "^Module" > "$OUT/cuda_tests.log"
  grep -E "^(FAILED|ERROR|PASSED)|passed|failed" "$OUT/cuda_tests.log" | tail -6
  if [ -z "${GRAPH_UPDATE:-}" ] && grep -q "PASSED tests/learning/test_graphed_update" "$OUT/cuda_tests.log" \
     && ! grep -q "FAILED tests/learning/test_graphed_update" "$OUT/cuda_tests.log"; then GU=true; fi
fi
T_TESTS=$(since)
[ -d "$RUN" ] && mv "$RUN" "$RUN.$(date +%s)"  # never delete a run's checkpoints
nvidia-smi --query-gpu=timestamp,memory.used,utilization.gpu --format=csv -l 10 > "$OUT/gpu_mem.csv" 2>/dev/null &
SMI=$!
# max_wall_s stops lalo-train with a checkpoint; the outer timeout is only a safety net.
timeout $(( WALL + 90 )) python3 -m lalo.cli.train max_wall_s="$WALL" max_iterations=100000 save_interval=50 console=full \
  agent.algorithm.graph_update=$GU hydra.run.dir="$RUN" "$@" 2>&1 | grep -v "^Module" > "$OUT/train.log"
kill $SMI 2>/dev/null
T_TRAIN=$(since)
grep -E "Learning iteration|Total timesteps|Mean episode length|WallClock|wall" "$OUT/train.log" | tail -6
last=$(ls -v "$RUN"/model_*.pt 2>/dev/null | tail -1)
[ -n "$last" ] && cp "$last" "$OUT/"  # lalo-train exported it into $RUN/exported at the stop
T_EXPORT=$(since)
(cd "$RUN" && tar czf "$OUT/run.tgz" config.yaml launch.json first_pass.json events.out.tfevents.* exported* 2>/dev/null) || true
timeout "${EVAL_S:-100}" python3 -m lalo.cli.eval "$RUN" --num-envs "${EVAL_ENVS:-2000}" --duration 20 --device cuda:0 \
  --out /root/ttp_eval 2>&1 | grep -v "^Module" | tail -25
T_EVAL=$(since)
tar czf "$OUT/eval.tgz" -C /root ttp_eval 2>/dev/null
cat > "$OUT/ttp.json" <<EOF
{"gpu": "$(cat "$OUT/gpu.txt")", "graph_update": $GU, "train_wall_s": $WALL, "overrides": "$*",
 "t_tests_s": $T_TESTS, "t_train_end_s": $T_TRAIN, "t_export_end_s": $T_EXPORT, "t_eval_end_s": $T_EVAL,
 "checkpoint": "$(basename "${last:-none}")", "date": "$(date -u +%FT%TZ)"}
EOF
cat "$OUT/ttp.json"; [ -f "$RUN/first_pass.json" ] && cat "$RUN/first_pass.json"

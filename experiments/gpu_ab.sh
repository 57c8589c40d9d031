#!/usr/bin/env bash
# A/B of training recipes side by side on one GPU (issue #17): several lalo-train runs in the background of a warm
# machine (setsid), polled by short commands that bring every run's newest checkpoint and events back.
# One training at 4096 worlds used about half of an H100, so two or three share one card; their env steps stay
# equal because every run has the same num_envs and they advance together (compare them by env steps, not time).
# usage (kit installed, from the repo root, `source /root/site/env.sh` first):
#   bash experiments/gpu_ab.sh start "LABEL overrides..." "LABEL overrides..." ...   e.g.
#       bash experiments/gpu_ab.sh start "paper recipe=paper" "omni"
#   bash experiments/gpu_ab.sh poll <seconds>     wait, then copy each run's newest checkpoint (and its newest one 100+
#       iterations older, KEEP_BACK) + a tgz of the events
#   bash experiments/gpu_ab.sh finish <eval_s>    stop all, export each newest checkpoint, lalo-eval them in one report,
#       one column per run (--group-by source; EVAL_ENVS worlds x 20 s, default 2000) -> $OUT/ab_eval.tgz
# Env: NUM_ENVS (4096), SAVE (25), SEED (1), START_WAIT (60 s), CUDA_TESTS_K (pytest -k of the CUDA tests to run first).
set -uo pipefail
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
AB=/root/ab
cmd=${1:?start|poll|finish}; shift
newest() { ls -v "$1"/model_*.pt 2>/dev/null | tail -1; }
iter_of() { local b; b=$(basename "$1" .pt); echo "${b#model_}"; }
# the newest checkpoint of run dir $1 at least KEEP_BACK (100) iterations older than $2: a safety net, should the
# newest be from a run that has just begun to collapse (as gpu_bg.sh does)
older_than() {
  local n o="" f; n=$(iter_of "$2")
  for f in $(ls -v "$1"/model_*.pt 2>/dev/null); do [ "$(iter_of "$f")" -le $((n - ${KEEP_BACK:-100})) ] && o=$f; done
  echo "$o"
}
status() {
  for d in "$AB"/*/; do
    l=$(basename "$d")
    echo "== $l: $(basename "$(newest "$d")" 2>/dev/null) $(grep -E "Learning iteration" "$AB/$l.log" | tail -1 | tr -s ' ')"
    grep -E "Mean episode length|Metrics/lin_vel_error|speed_ratio|yaw_ratio|Randomization/level_mean|Error|error" \
      "$AB/$l.log" 2>/dev/null | tail -8 | tr -s ' '
  done
  nvidia-smi --query-gpu=memory.used,utilization.gpu --format=csv,noheader
}
bring_back() {
  for d in "$AB"/*/; do
    l=$(basename "$d"); last=$(newest "$d")
    [ -n "$last" ] && cp "$last" "$OUT/${l}_$(basename "$last")"
    [ -n "$last" ] && back=$(older_than "$d" "$last") && [ -n "$back" ] && cp "$back" "$OUT/${l}_$(basename "$back")"
  done
  (cd "$AB" && tar czf "$OUT/ab_runs.tgz" */config.yaml */events.out.tfevents.* */rollbacks.jsonl *.log 2>/dev/null) || true
}
case "$cmd" in
start)
  nvidia-smi --query-gpu=name,memory.total --format=csv,noheader | tee "$OUT/gpu.txt"
  if [ -n "${CUDA_TESTS_K:-}" ]; then  # e.g. "test_cuda_graph_replay": the graph_update CUDA test (~5 s + compile)
    timeout 150 python3 -m pytest -q -p no:cacheprovider tests/env/test_step_graph.py tests/learning/test_graphed_update.py \
      -k "$CUDA_TESTS_K" -rA --tb=short 2>&1 | grep -v "^Module" > "$OUT/cuda_tests.log"
    grep -E "^(FAILED|ERROR|PASSED)|passed|failed" "$OUT/cuda_tests.log" | tail -8
  fi
  [ -d "$AB" ] && mv "$AB" "$AB.$(date +%s)"  # never delete a run's checkpoints
  mkdir -p "$AB"
  for spec in "$@"; do
    read -r label overrides <<< "$spec"
    # shellcheck disable=SC2086
    setsid nohup python3 -m lalo.cli.train num_envs=${NUM_ENVS:-4096} max_iterations=100000 save_interval=${SAVE:-25} \
      seed=${SEED:-1} console=full hydra.run.dir="$AB/$label" $overrides > "$AB/$label.log" 2>&1 < /dev/null &
    echo "started $label: $overrides"
  done
  sleep "${START_WAIT:-60}"; status; bring_back ;;
poll)
  sleep "${1:-240}"
  n=$(pgrep -fc "[l]alo[.]cli[.]train"); echo "$n trainings running"
  status; bring_back ;;
finish)
  EVAL_S=${1:-150}
  # SIGTERM: each training ends after its iteration in progress and writes its checkpoint (a background job ignores
  # SIGINT); SIGKILL for one still running after 30 s
  pkill -TERM -f "[l]alo[.]cli[.]train"
  for _ in $(seq 30); do pgrep -f "[l]alo[.]cli[.]train" > /dev/null || break; sleep 1; done
  pkill -KILL -f "[l]alo[.]cli[.]train"; sleep 1
  status; bring_back
  runs=()
  for d in "$AB"/*/; do
    last=$(newest "$d"); [ -z "$last" ] && continue
    timeout 60 python3 -m lalo.cli.export "$last" 2>&1 | grep -E "^lalo-export|rror"
    runs+=("${d%/}")
  done
  if [ "$EVAL_S" -gt 0 ] && [ ${#runs[@]} -gt 0 ]; then
    # shellcheck disable=SC2086
    timeout "$EVAL_S" python3 -m lalo.cli.eval "${runs[@]}" --num-envs ${EVAL_ENVS:-2000} --duration 20 --device cuda:0 \
      --out /root/ab_eval --group-by source ${EVAL_ARGS:-} 2>&1 | grep -v "^Module" | tail -40
    tar czf "$OUT/ab_eval.tgz" -C /root ab_eval
  fi
  (cd "$AB" && tar czf "$OUT/ab_exports.tgz" */exported* 2>/dev/null) || true ;;
*) echo "unknown subcommand '$cmd' (start|poll|finish)"; exit 2 ;;
esac

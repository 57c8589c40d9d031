#!/usr/bin/env bash
# Training in the background of a warm GPU machine, polled by short commands that each bring the latest
# checkpoint back, so a machine taken back loses at most one poll interval and no per-chunk set-up is paid.
# (A process started with setsid outlives the command that started it, until the machine goes back.)
# usage (kit installed, from the repo root, `source /root/site/env.sh` first):
#   bash experiments/gpu_bg.sh start [resume_checkpoint|-] [lalo-train overrides]   CUDA tests + learning bench, then train
#       (SKIP_TESTS=1: neither; SKIP_BENCH=1: tests only; GRAPH_UPDATE=true|false|auto;
#        CUDA_TESTS_K: pytest -k of the CUDA tests, default "graphed or cuda")
#   bash experiments/gpu_bg.sh poll <seconds>       wait, then copy the newest checkpoint (and the newest one 100+
#       iterations older), the log tail and the events to $OUT
#   bash experiments/gpu_bg.sh finish <eval_s>      stop training, export, lalo-eval (2000 envs x 20 s) -> $OUT
#       (EVAL_ARGS="--level-sweep 0 0.5 1 --payload-grid base=0,10 box=0,5": more lalo-eval options)
# The next poll must come within the machine's idle release (30 s) of the last one.
set -uo pipefail
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
RUN=/root/run_lalo; LOG=/root/train.log
cmd=${1:?start|poll|finish}; shift
newest() { ls -v "$RUN"/model_*.pt 2>/dev/null | tail -1; }
iter_of() { local b; b=$(basename "$1" .pt); echo "${b#model_}"; }
# the newest checkpoint at least KEEP_BACK (100) iterations older than $1: a safety net, should $1 be from a
# run that has just begun to collapse (the collapse guard acts a few iterations after the drop)
older_than() {
  local n o="" f; n=$(iter_of "$1")
  for f in $(ls -v "$RUN"/model_*.pt 2>/dev/null); do [ "$(iter_of "$f")" -le $((n - ${KEEP_BACK:-100})) ] && o=$f; done
  echo "$o"
}
progress() { grep -E "collapse_guard|Learning iteration|Mean reward|Mean episode length|lin_vel_error|Curriculum/|Iteration time|Total timesteps|Error|error" "$LOG" 2>/dev/null | tail -${1:-8}; }
bring_back() {
  local last back; last=$(newest)
  [ -n "$last" ] && cp "$last" "$OUT/"
  [ -n "$last" ] && back=$(older_than "$last") && [ -n "$back" ] && cp "$back" "$OUT/"
  tail -c 20000 "$LOG" | grep -v "^Module" > "$OUT/train_tail.log"
  (cd "$RUN" 2>/dev/null && tar czf "$OUT/run.tgz" config.yaml launch.json events.out.tfevents.* profile.txt rollbacks.jsonl 2>/dev/null) || true
  nvidia-smi --query-gpu=memory.used,utilization.gpu --format=csv,noheader
  echo "newest checkpoint: ${last:-none}"
}
case "$cmd" in
start)
  RESUME=${1:--}; shift || true
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
  GRAPH_UPDATE=${GRAPH_UPDATE:-auto}
  if [ "${SKIP_TESTS:-0}" != 1 ]; then
    timeout 150 python3 -m pytest -q -p no:cacheprovider tests/env/test_step_graph.py tests/learning/test_graphed_update.py \
      -k "${CUDA_TESTS_K:-graphed or cuda}" -rA --tb=short 2>&1 | grep -v "^Module" > "$OUT/cuda_tests.log"; grep -E "^(FAILED|ERROR)|passed|failed" "$OUT/cuda_tests.log" | tail -8  # whole log in $OUT
    [ "${SKIP_BENCH:-0}" = 1 ] || timeout 120 python3 -m lalo.cli.bench --num-envs 4096 --learning --repeats 3 --out "$OUT/learn_4096.json" 2>&1 \
      | grep -v "^Module" | tee "$OUT/bench.log" | grep "N=\|Error\|error"
  fi
  GRAPH=true
  grep -q "FAILED tests/env/test_step_graph" "$OUT/cuda_tests.log" 2>/dev/null && GRAPH=false && echo "graphed env step test failed: env steps eagerly"
  if [ "$GRAPH_UPDATE" = auto ]; then
    GRAPH_UPDATE=false
    # on only when its CUDA test ran and passed (skipped without a GPU)
    grep -q "^PASSED tests/learning/test_graphed_update.py::test_cuda_graph_replay_equals_an_eager_step" "$OUT/cuda_tests.log" \
      2>/dev/null && GRAPH_UPDATE=true
  fi
  echo "env.sim.graph_step=$GRAPH agent.algorithm.graph_update=$GRAPH_UPDATE"
  if [ "$RESUME" != "-" ]; then  # a checkpoint of the last run would go with its folder: keep a copy
    [ -f "$RESUME" ] || { echo "no checkpoint at $RESUME"; exit 2; }
    case "$(realpath "$RESUME")" in "$RUN"/*) cp "$RESUME" /root/resume.pt && RESUME=/root/resume.pt ;; esac
  fi
  RES=(); [ "$RESUME" != "-" ] && RES=(resume="$RESUME")
  [ -d "$RUN" ] && mv "$RUN" "$RUN.$(date +%s)"  # never delete a run's checkpoints
  setsid nohup python3 -m lalo.cli.train num_envs=4096 max_iterations=100000 save_interval=25 console=full \
    env.sim.graph_step=$GRAPH agent.algorithm.graph_update=$GRAPH_UPDATE hydra.run.dir=$RUN "${RES[@]}" "$@" \
    > "$LOG" 2>&1 < /dev/null &
  sleep "${START_WAIT:-45}"; progress 8; bring_back ;;
poll)
  sleep "${1:-240}"
  pgrep -f lalo.cli.train > /dev/null || echo "TRAINING IS NOT RUNNING"
  progress 8; bring_back ;;
finish)
  EVAL_S=${1:-90}
  # SIGTERM: each training ends after its iteration in progress and writes its checkpoint (a background job ignores
  # SIGINT); SIGKILL for one still running after 30 s
  pkill -TERM -f "[l]alo[.]cli[.]train"
  for _ in $(seq 30); do pgrep -f "[l]alo[.]cli[.]train" > /dev/null || break; sleep 1; done
  pkill -KILL -f "[l]alo[.]cli[.]train"; sleep 1
  progress 4; bring_back
  last=$(newest)
  [ -n "$last" ] && timeout 120 python3 -m lalo.cli.export "$last" 2>&1 | grep -E "^(torchscript|metadata|lalo-export)"
  (cd "$RUN" && tar czf "$OUT/run.tgz" config.yaml launch.json events.out.tfevents.* exported_model_* profile.txt rollbacks.jsonl 2>/dev/null) || true
  if [ "$EVAL_S" -gt 0 ]; then
    timeout "$EVAL_S" python3 -m lalo.cli.eval "$RUN" --num-envs 2000 --duration 20 --device cuda:0 --out /root/eval ${EVAL_ARGS:-} 2>&1 \
      | grep -v "^Module" | tail -30
    tar czf "$OUT/eval.tgz" -C /root eval
  fi ;;
*) echo "unknown subcommand '$cmd' (start|poll|finish)"; exit 2 ;;
esac

#!/usr/bin/env bash
# The §IV-B ablation sweep in the background of a warm GPU machine (as gpu_bg.sh does for one run): several
# trainings at once on the one GPU, polled by short commands that each bring the sweep archive back.
# usage (kit installed, from the repo root, `source /root/site/env.sh` first):
#   bash experiments/gpu_ablation.sh start <time_limit_s> [sweep.tgz|-] [ablation.py train options] [-- lalo-train overrides]
#       unpack a carried archive (from an earlier session), then run experiments/ablation.py train in the
#       background for at most time_limit_s (default --jobs 2); returns after START_WAIT (60) s
#   bash experiments/gpu_ablation.sh poll <seconds>     wait, then status + $OUT/sweep.tgz (carry it to the next session)
#   bash experiments/gpu_ablation.sh finish [report]    stop the sweep, pack it; with "report" also lalo-eval of the
#       finished runs (2000 worlds x 20 s on cuda:0) and docs/results/ablation.md -> $OUT/results.tgz
# SWEEP (default /root/ablation) is the sweep directory; the archive unpacks into its parent.
set -uo pipefail
OUT=${OUT:-/tmp/out}; mkdir -p "$OUT"
SWEEP=${SWEEP:-/root/ablation}; LOG=/root/ablation_driver.log; PIDF=/root/ablation_driver.pid
cmd=${1:?start|poll|finish}; shift
bring_back() {
  python3 experiments/ablation.py status "$SWEEP" 2>&1 | grep -v "^Module"
  python3 experiments/ablation.py pack "$SWEEP" "$OUT/sweep.tgz" > /dev/null && ls -la "$OUT/sweep.tgz"
  tail -c 4000 "$LOG" > "$OUT/driver_tail.log" 2>/dev/null
  for f in "$SWEEP"/logs/*.log; do [ -f "$f" ] && { echo "== $(basename "$f")"; grep -E "^it |Error|error|collapse" "$f" | tail -2; }; done
  nvidia-smi --query-gpu=memory.used,utilization.gpu --format=csv,noheader
}
case "$cmd" in
start)
  LIMIT=${1:?time limit (s)}; shift; ARCHIVE=${1:--}; shift || true
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader | tee "$OUT/gpu.txt"
  if [ "$ARCHIVE" != "-" ]; then mkdir -p "$(dirname "$SWEEP")" && tar xzf "$ARCHIVE" -C "$(dirname "$SWEEP")"; fi
  case " $* " in *" --jobs "*) JOBS=() ;; *) JOBS=(--jobs 2) ;; esac
  setsid nohup python3 experiments/ablation.py train "$SWEEP" --time-limit "$LIMIT" "${JOBS[@]}" "$@" \
    > "$LOG" 2>&1 < /dev/null &
  echo $! > "$PIDF"
  sleep "${START_WAIT:-60}"; bring_back ;;
poll)
  sleep "${1:-240}"
  kill -0 "$(cat "$PIDF" 2>/dev/null)" 2>/dev/null || { echo "THE SWEEP IS NOT RUNNING"; tail -20 "$LOG"; }
  bring_back ;;
finish)
  pid=$(cat "$PIDF" 2>/dev/null); [ -n "$pid" ] && kill -TERM "$pid" 2>/dev/null
  for _ in $(seq 40); do kill -0 "$pid" 2>/dev/null || break; sleep 1; done
  bring_back
  if [ "${1:-}" = report ]; then
    python3 experiments/ablation.py report "$SWEEP" --eval-args "--device cuda:0" 2>&1 | grep -v "^Module" | tail -30
    tar czf "$OUT/results.tgz" docs/results "$SWEEP/eval"
  fi ;;
*) echo "unknown subcommand '$cmd' (start|poll|finish)"; exit 2 ;;
esac

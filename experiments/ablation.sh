#!/usr/bin/env bash
# Paper §IV-B ablation: 3 variants x 3 seeds (a Hydra multirun of lalo-train), then one lalo-eval
# report grouped by variant (mean ± std over seeds, training curves, action distributions).
#
#   bash experiments/ablation.sh                                  # full study (GPU)
#   SEEDS=1 EVAL_ARGS="--num-envs 4 --duration 1 --device cpu" \
#     bash experiments/ablation.sh experiment=smoke num_envs=2   # a CPU dry run of the pipeline
set -euo pipefail
BIN=${BIN:-$(cd "$(dirname "$0")/.." && pwd)/.venv/bin}
SWEEP=${SWEEP:-multirun/ablation_$(date +%Y-%m-%d_%H-%M-%S)}
SEEDS=${SEEDS:-1,2,3}
"$BIN/lalo-train" -m variant=lalo,fixed_offset_ref,fixed_offset_no_ref seed="$SEEDS" hydra.sweep.dir="$SWEEP" "$@"
# shellcheck disable=SC2086
"$BIN/lalo-eval" "$SWEEP"/*_s* --group-by variant --out "$SWEEP/report" ${EVAL_ARGS:-}
echo "report: $SWEEP/report/report.md"

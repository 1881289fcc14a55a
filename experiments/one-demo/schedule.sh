#!/usr/bin/env bash
# "One demonstration is enough": the test-time schedule swept on trained development runs, without retraining.
# Closed-loop success on the suite's validation tasks (training tasks; evaluation seed block 1, both demonstration
# draws, 20 episodes per task and k) and the held-out imitation error, for each (steps, lr) around the shipped
# recipes' 50 steps at lr 0.05. Usage: experiments/one-demo/schedule.sh SUITE RUN [STEPS:LR ...]
#   SUITE: ML45 or ML10; RUN: a run under runs/one-demo/, or a run's directory (runs/ml45-bc: a run trained on
#   every training task, the validation tasks included). Resumable: a finished cell is kept.
set -euo pipefail
cd "$(dirname "$0")/../.."
export OMP_NUM_THREADS=1
DMIL=.venv/bin/dmil
OUT=experiments/one-demo/results/schedule
# shellcheck source=experiments/one-demo/validation.sh
source experiments/one-demo/validation.sh
suite=$1 run=$2; shift 2
if [ -d "$run" ]; then dir=${run%/} run=$(basename "$run"); else dir=runs/one-demo/$run; fi
tasks=${VALIDATION[$suite]}
schedules=("${@:-20:0.05 150:0.05 50:0.02 50:0.1}")
mkdir -p "$OUT"
# shellcheck disable=SC2068
for schedule in ${schedules[@]}; do
  steps=${schedule%%:*} lr=${schedule##*:}
  name="$run-steps$steps-lr$lr"
  for draw in 0 1; do
    [ -f "$OUT/$name-draw$draw.json" ] && continue
    # shellcheck disable=SC2086
    $DMIL evaluate "$dir" --data "data/$suite" --out "$OUT/$name-draw$draw.json" --splits train \
      --tasks $tasks --eval-block 1 --draw "$draw" --workers 1 --adapt-steps "$steps" --adapt-lr "$lr"
  done
  # shellcheck disable=SC2086
  [ -f "$OUT/$name-heldout.json" ] || $DMIL heldout "$dir" --data "data/$suite" \
    --out "$OUT/$name-heldout.json" --splits train --tasks $tasks --adapt-steps "$steps" --adapt-lr "$lr"
done

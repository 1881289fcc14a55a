#!/usr/bin/env bash
# "One demonstration is enough": the test-time schedule swept on trained development runs, without retraining.
# Closed-loop success on ML45's five validation tasks (training tasks; evaluation seed block 1, both demonstration
# draws, 20 episodes per task and k) and the held-out imitation error, for each (steps, lr) around the shipped
# recipe's 50 steps at lr 0.05. Usage: experiments/one-demo/schedule.sh RUN_NAME [STEPS:LR ...]
set -euo pipefail
cd "$(dirname "$0")/../.."
export OMP_NUM_THREADS=1
DMIL=.venv/bin/dmil
OUT=experiments/one-demo/results/schedule
ML45_VAL="assembly-v3 dial-turn-v3 handle-press-side-v3 pick-place-wall-v3 reach-wall-v3"
run=$1; shift
schedules=("${@:-20:0.05 150:0.05 50:0.02 50:0.1}")
mkdir -p "$OUT"
# shellcheck disable=SC2068
for schedule in ${schedules[@]}; do
  steps=${schedule%%:*} lr=${schedule##*:}
  name="$run-steps$steps-lr$lr"
  for draw in 0 1; do
    [ -f "$OUT/$name-draw$draw.json" ] && continue  # resumable: a finished cell is kept
    # shellcheck disable=SC2086
    $DMIL evaluate "runs/one-demo/$run" --data data/ML45 --out "$OUT/$name-draw$draw.json" --splits train \
      --tasks $ML45_VAL --eval-block 1 --draw "$draw" --workers 1 --adapt-steps "$steps" --adapt-lr "$lr"
  done
  [ -f "$OUT/$name-heldout.json" ] || $DMIL heldout "runs/one-demo/$run" --data data/ML45 --out "$OUT/$name-heldout.json" \
    --splits train --tasks $ML45_VAL --adapt-steps "$steps" --adapt-lr "$lr"
done

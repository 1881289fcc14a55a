#!/usr/bin/env bash
# Every Meta-world number in docs/results/metaworld.md, in the order it was produced. Each run trains with one thread;
# two runs at a time fill a 2-core machine (run two copies of this script on different sections, or edit).
# Usage: experiments/metaworld/reproduce.sh [section...]
#   sections: data main ml45 ablations seeds schedule heldout draws reruns own_schedules
set -euo pipefail
cd "$(dirname "$0")/../.."
export OMP_NUM_THREADS=1
DMIL=.venv/bin/dmil

# train_run NAME DATA STEPS [flags...]: runs/NAME (resumes from its checkpoint; a finished run is left as it is)
train_run() {
  local name=$1 data=$2 steps=$3; shift 3
  $DMIL train --data "$data" --out "runs/$name" --steps "$steps" --inner-lr 0.05 --outer-lr 1e-3 \
    --adapt-lr 0.05 --adapt-steps 50 --checkpoint-every 100 --log-every 25 "$@"
}
# run NAME DATA STEPS [flags...]: train it, then evaluate it with the paper's protocol into docs/results/NAME.json
run() {
  train_run "$@"
  $DMIL evaluate "runs/$1" --data "$2" --out "docs/results/$1.json" --workers 1
}

data() {
  $DMIL collect metaworld --suite ML10 --out data/ML10
  $DMIL collect metaworld --suite ML45 --out data/ML45
}
main() {
  run ml10-dmil data/ML10 3000
  run ml10-maml-bc data/ML10 3000 --variant maml-bc
  run ml10-bc data/ML10 3000 --variant bc
  run ml10-em data/ML10 3000 --variant em
}
ml45() {
  run ml45-dmil data/ML45 5000
  run ml45-maml-bc data/ML45 5000 --variant maml-bc
  run ml45-bc data/ML45 5000 --variant bc
  run ml45-em data/ML45 5000 --variant em
}
ablations() {
  run ml10-dmil-high data/ML10 3000 --variant dmil-high
  run ml10-dmil-low data/ML10 3000 --variant dmil-low
  run ml10-dmil-nocont data/ML10 3000 --continuity 0
  run ml10-dmil-k2 data/ML10 3000 --num-skills 2
  run ml10-dmil-k5 data/ML10 3000 --num-skills 5
  # the trained DMIL, adapting only its sub-skills at test time
  $DMIL evaluate runs/ml10-dmil --data data/ML10 --out docs/results/ml10-dmil-li-only.json --workers 1 \
    --adapt-levels low
}
seeds() {
  run ml10-dmil-seed1 data/ML10 3000 --seed 1
  run ml10-bc-seed1 data/ML10 3000 --variant bc --seed 1
}
schedule() {  # test-time schedule study, 10 episodes per task and k
  for n in 1 5 20 150; do
    $DMIL evaluate runs/ml10-dmil --data data/ML10 --out "docs/results/schedule/ml10-dmil-steps$n.json" \
      --workers 1 --episodes 10 --adapt-steps "$n"
  done
  for run in ml10-bc ml10-em; do for n in 5; do
    $DMIL evaluate "runs/$run" --data data/ML10 --out "docs/results/schedule/$run-steps$n.json" \
      --workers 1 --episodes 10 --adapt-steps "$n"
  done; done
}
heldout() {
  $DMIL heldout runs/ml10-dmil --data data/ML10 --out docs/results/heldout/ml10-dmil.json
  for run in ml10-bc ml10-em ml10-maml-bc; do
    $DMIL heldout "runs/$run" --data data/ML10 --out "docs/results/heldout/$run.json" --splits test
  done
  for n in 1 5 20; do for run in ml10-dmil ml10-bc; do
    $DMIL heldout "runs/$run" --data data/ML10 --out "docs/results/heldout/$run-steps$n.json" --splits test \
      --shots 1 3 --adapt-steps "$n"
  done; done
}
draws() {  # a second draw of few-shot demonstrations on the meta-test tasks
  for run in ml10-dmil ml10-bc ml10-em ml10-maml-bc ml45-bc ml45-em ml45-maml-bc; do
    local suite=ML10
    [[ $run == ml45-* ]] && suite=ML45
    $DMIL evaluate "runs/$run" --data "data/$suite" --out "docs/results/draws/$run-draw1.json" --workers 1 \
      --splits test --draw 1
  done
  # DMIL's ML45 run is the shipped bundle
  $DMIL evaluate bundles/metaworld-ml45 --data data/ML45 --out docs/results/draws/ml45-dmil-draw1.json --workers 1 \
    --splits test --draw 1
}
reruns() {  # the ML45 baselines, retrained (ml45 section) before their draw 1: their draw 0 again, as a check
  for run in ml45-bc ml45-em ml45-maml-bc; do
    $DMIL evaluate "runs/$run" --data data/ML45 --out "docs/results/reruns/$run-draw0.json" --workers 1 \
      --splits test --draw 0
  done
}
# The baselines at their own test-time schedule, chosen on the validation tasks of "One demonstration is enough"
# (experiments/one-demo/run.sh baseline_schedules, then choose_schedule.py's rule) and applied to both suites, as
# DMIL's was; both demonstration draws of the meta-test.
own_schedules() {
  local method schedule suite steps
  for method in bc em maml-bc; do
    schedule=$(.venv/bin/python experiments/one-demo/choose_schedule.py "ml45-$method" | tail -1)
    for suite in ML10 ML45; do
      steps=3000
      [ "$suite" = ML45 ] && steps=5000
      local name=${suite,,}-$method
      train_run "$name" "data/$suite" "$steps" --variant "$method"  # resumes; a finished run is kept
      for draw in 0 1; do
        $DMIL evaluate "runs/$name" --data "data/$suite" --out "docs/results/own-schedule/$name-draw$draw.json" \
          --workers 1 --splits test --draw "$draw" --adapt-steps "${schedule%%:*}" --adapt-lr "${schedule##*:}"
      done
    done
  done
}

for section in "${@:-data main ml45 ablations seeds schedule heldout draws reruns own_schedules}"; do
  for s in $section; do "$s"; done
done

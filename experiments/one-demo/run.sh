#!/usr/bin/env bash
# "One demonstration is enough": the data and the validation runs, by section. Every run trains with one thread;
# at most two run at a time on a 2-core machine. Validation tasks are TRAINING tasks, fixed before the first run
# (README.md here); no section evaluates a meta-test task.
# Usage: experiments/one-demo/run.sh SECTION...   sections: data reference inner1 validate_reference validate_inner1
#   reference_seed1 inner1_seed1 validate_seed1 validate_reference_seed1 validate_inner1_seed1 ml10_reference ml10_inner1 ml10_reference_seed1 ml10_inner1_seed1
#   ml10_differences ml10_differences_seed1 validate_ml10 validate_ml10_reference validate_ml10_differences
#   differences differences_seed1 validate_differences validate_differences_seed1
#   ml10_steps6000 ml10_steps6000_seed1 validate_ml10_steps6000 validate_ml10_steps6000_seed1
#   baseline_schedules near_far generate8 generate_counts final_generate (COUNT=N)
#   inner_generate inner_generate_seed1 validate_inner_generate retrieval final_retrieval (COUNT=N)
set -euo pipefail
cd "$(dirname "$0")/../.."
export OMP_NUM_THREADS=1
DMIL=.venv/bin/dmil
OUT=experiments/one-demo/results
# shellcheck source=experiments/one-demo/validation.sh
source experiments/one-demo/validation.sh

dev_tasks() {  # the suite's training tasks less its validation tasks
  .venv/bin/python -c "import json, sys; m = json.load(open('$1/manifest.json')); val = set(sys.argv[1:]); \
print(' '.join(t for t in m['split']['train'] if t not in val))" $2
}

data() {
  $DMIL collect metaworld --suite ML10 --out data/ML10 --workers 1
  $DMIL collect metaworld --suite ML45 --out data/ML45 --workers 1
}
# suite_run SUITE STEPS NAME [flags...]: the suite's shipped recipe (experiments/metaworld/reproduce.sh: ML10 3000
# steps, ML45 5000) on its development tasks (its training tasks less its validation tasks); resumes a checkpoint
suite_run() {
  local suite=$1 steps=$2 name=$3; shift 3
  # shellcheck disable=SC2046
  $DMIL train --data "data/$suite" --out "runs/one-demo/$name" --tasks $(dev_tasks "data/$suite" "${VALIDATION[$suite]}") \
    --steps "$steps" --inner-lr 0.05 --outer-lr 1e-3 --adapt-lr 0.05 --adapt-steps 50 --checkpoint-every 100 \
    --log-every 25 "$@"
}
dev_run() { suite_run ML45 5000 "$@"; }
reference() { dev_run ml45-dev-reference; }
reference_seed1() { dev_run ml45-dev-reference-seed1 --seed 1; }

inner1() { dev_run ml45-dev-inner1 --inner-demos 1; }  # meta-trained the way a 1-shot test adapts
inner1_seed1() { dev_run ml45-dev-inner1-seed1 --inner-demos 1 --seed 1; }

# validate RUN NAME [SUITE]: closed-loop success on the suite's validation tasks (20 episodes per task and k,
# evaluation seed block 1, which the final tables do not use; both demonstration draws) and the held-out imitation
# error beside it (SUITE: ML45 unless given).
validate() {
  local run=$1 name=$2 suite=${3:-ML45}
  mkdir -p "$OUT"
  # shellcheck disable=SC2086
  for draw in 0 1; do
    $DMIL evaluate "$run" --data "data/$suite" --out "$OUT/$name-draw$draw.json" --splits train \
      --tasks ${VALIDATION[$suite]} --eval-block 1 --draw "$draw" --workers 1
  done
  # shellcheck disable=SC2086
  $DMIL heldout "$run" --data "data/$suite" --out "$OUT/$name-heldout.json" --splits train \
    --tasks ${VALIDATION[$suite]}
}
validate_reference() { validate runs/one-demo/ml45-dev-reference ml45-dev-reference; }
validate_inner1() { validate runs/one-demo/ml45-dev-inner1 ml45-dev-inner1; }
validate_reference_seed1() { validate runs/one-demo/ml45-dev-reference-seed1 ml45-dev-reference-seed1; }
validate_inner1_seed1() { validate runs/one-demo/ml45-dev-inner1-seed1 ml45-dev-inner1-seed1; }
validate_differences() { validate runs/one-demo/ml45-dev-differences ml45-dev-differences; }
validate_differences_seed1() { validate runs/one-demo/ml45-dev-differences-seed1 ml45-dev-differences-seed1; }
validate_seed1() {
  validate runs/one-demo/ml45-dev-reference-seed1 ml45-dev-reference-seed1
  validate runs/one-demo/ml45-dev-inner1-seed1 ml45-dev-inner1-seed1
}

# ML10: the shipped ML10 recipe (experiments/metaworld/reproduce.sh main: 3000 steps) on its 7 development tasks
ml10_run() { suite_run ML10 3000 "$@"; }
ml10_reference() { ml10_run ml10-dev-reference; }
ml10_reference_seed1() { ml10_run ml10-dev-reference-seed1 --seed 1; }
ml10_inner1() { ml10_run ml10-dev-inner1 --inner-demos 1; }
ml10_inner1_seed1() { ml10_run ml10-dev-inner1-seed1 --inner-demos 1 --seed 1; }
# The object and the goal relative to the hand, and the object relative to the goal, computed inside the model
# (dmil train --obs-differences): the Sawyer's observation and embodiment stay as they are.
DIFFERENCES="obj1_pos-hand_pos goal_pos-hand_pos obj1_pos-goal_pos"
# shellcheck disable=SC2086
ml10_differences() { ml10_run ml10-dev-differences --obs-differences $DIFFERENCES; }
# shellcheck disable=SC2086
ml10_differences_seed1() { ml10_run ml10-dev-differences-seed1 --obs-differences $DIFFERENCES --seed 1; }
# shellcheck disable=SC2086
differences() { dev_run ml45-dev-differences --obs-differences $DIFFERENCES; }
# shellcheck disable=SC2086
differences_seed1() { dev_run ml45-dev-differences-seed1 --obs-differences $DIFFERENCES --seed 1; }
validate_ml10_reference() {
  validate runs/one-demo/ml10-dev-reference ml10-dev-reference ML10
  validate runs/one-demo/ml10-dev-reference-seed1 ml10-dev-reference-seed1 ML10
}
validate_ml10_differences() {
  validate runs/one-demo/ml10-dev-differences ml10-dev-differences ML10
  validate runs/one-demo/ml10-dev-differences-seed1 ml10-dev-differences-seed1 ML10
}
# The training budget: twice the shipped ML10 recipe's meta-steps (6000), the rest unchanged
ml10_steps6000() { suite_run ML10 6000 ml10-dev-steps6000; }
ml10_steps6000_seed1() { suite_run ML10 6000 ml10-dev-steps6000-seed1 --seed 1; }
validate_ml10_steps6000() { validate runs/one-demo/ml10-dev-steps6000 ml10-dev-steps6000 ML10; }
validate_ml10_steps6000_seed1() { validate runs/one-demo/ml10-dev-steps6000-seed1 ml10-dev-steps6000-seed1 ML10; }
validate_ml10() {  # every ML10 development run that has finished, on ML10's three validation tasks
  for run in runs/one-demo/ml10-dev-*; do
    [ -f "$OUT/$(basename "$run")-heldout.json" ] || validate "$run" "$(basename "$run")" ML10
  done
}
# The baselines' own test-time schedule. They have no development runs (budget), so it is chosen on their final
# runs (experiments/metaworld/reproduce.sh ml45: every training task), on the same validation tasks: training tasks
# those runs saw, with DMIL's grid (the schedule sweep above) and nothing from the meta-test split.
baseline_schedules() {
  for schedule in 50:0.05 150:0.05 20:0.05 50:0.1 50:0.02; do  # the recipe's first: every method has it early
    for method in bc em maml-bc; do experiments/one-demo/schedule.sh ML45 "runs/ml45-$method" "$schedule"; done
  done
}

# "One demonstration, every position": the reference (retrained) on the validation tasks again, now that each episode
# records its distance from the demonstration; then success near and far from it (near_far.py), per task and pooled.
near_far() {
  near_far_eval ml45-dev-reference
  .venv/bin/python experiments/one-demo/near_far.py experiments/one-demo/results/near-far/ml45-dev-reference-draw*.json
}
# near_far_eval NAME [evaluate options...]: the reference run on the validation tasks, both draws, into near-far/
near_far_eval() {
  local out=experiments/one-demo/results/near-far name=$1 policy=${POLICY:-runs/one-demo/ml45-dev-reference}
  shift
  mkdir -p "$out"
  # shellcheck disable=SC2086
  for draw in 0 1; do
    [ -f "$out/$name-draw$draw.json" ] || $DMIL evaluate "$policy" --data data/ML45 \
      --out "$out/$name-draw$draw.json" --splits train --tasks ${VALIDATION[ML45]} --eval-block 1 --draw "$draw" \
      --workers 1 "$@"
  done
}
# The same reference adapted on each demonstration plus 8 generated from it (deploy/generate.py: new object and goal
# positions within the training range), no retraining: what generation alone buys, near and far
# (the run trained before the Sawyer's embodiment declared its frames: its bundle is exported with the built-in file,
# which has them; weights and adaptation defaults are the run's)
generate8() {
  local bundle=runs/one-demo/ml45-dev-reference-bundle
  [ -f "$bundle/spec.json" ] || $DMIL export runs/one-demo/ml45-dev-reference --embodiment sawyer-metaworld --out "$bundle"
  POLICY=$bundle near_far_eval ml45-dev-reference-generate8 --adapt-generate 8
  .venv/bin/python experiments/one-demo/near_far.py experiments/one-demo/results/near-far/ml45-dev-reference-generate8-draw*.json
}
# The count of generated demonstrations, chosen by the rule in README.md (fixed before these runs): 4, 6 and 8 on both
# training seeds' references, beside each reference without generation. Seed 1 trained after the Sawyer's file
# declared its frames, so its run is evaluated as it is.
generate_counts() {
  local seed0=runs/one-demo/ml45-dev-reference-bundle seed1=runs/one-demo/ml45-dev-reference-seed1
  [ -f "$seed0/spec.json" ] || $DMIL export runs/one-demo/ml45-dev-reference --embodiment sawyer-metaworld --out "$seed0"
  POLICY=$seed1 near_far_eval ml45-dev-reference-seed1
  for count in 4 6 8; do
    POLICY=$seed1 near_far_eval "ml45-dev-reference-seed1-generate$count" --adapt-generate "$count"
    [ "$count" = 8 ] || POLICY=$seed0 near_far_eval "ml45-dev-reference-generate$count" --adapt-generate "$count"
  done
  .venv/bin/python experiments/one-demo/near_far.py experiments/one-demo/results/near-far/ml45-dev-reference-seed1-draw*.json
}
# Meta-trained as a test that generates adapts (issue item 2): tau1 and tau2 from one demonstration and 8 generated
# from it (--inner-demos 1 --inner-generate 8), tau3 and tau4 from the task's other demonstrations; validated with 8
# generated at adaptation, beside the references' rows of generate_counts. Not run yet (two 5000-step trainings,
# about 30% slower a step than the reference's: 20 steps took 8 s against 6 s here).
inner_generate() { dev_run ml45-dev-inner-generate8 --inner-demos 1 --inner-generate 8; }
inner_generate_seed1() { dev_run ml45-dev-inner-generate8-seed1 --inner-demos 1 --inner-generate 8 --seed 1; }
validate_inner_generate() {
  for run in ml45-dev-inner-generate8 ml45-dev-inner-generate8-seed1; do
    POLICY=runs/one-demo/$run near_far_eval "$run-generate8" --adapt-generate 8
  done
}

# Retrieval (issue item 3; README "the rules, fixed before their runs"): both references exported with an index of
# their 40 development tasks (10000 segments), no retraining; 8 and 16 segments retrieved per demonstration.
retrieval() {
  for run in ml45-dev-reference ml45-dev-reference-seed1; do
    local bundle=runs/one-demo/$run-retrieval
    [ -f "$bundle/spec.json" ] || $DMIL export "runs/one-demo/$run" --embodiment sawyer-metaworld --out "$bundle" \
      --retrieval-index
    for count in 8 16; do POLICY=$bundle near_far_eval "$run-retrieve$count" --adapt-retrieve "$count"; done
  done
  .venv/bin/python experiments/one-demo/generate_rule.py --lever retrieve 8 16
}
# Its final runs (COUNT=N: the count of the rule's table above): the shipped ML45 and ML10 bundles re-exported with an
# index of their training tasks (same weights), once on their meta-test tasks, both draws, beside final_generate's rows
# without it (docs/results/generate/).
final_retrieval() {
  local count=${COUNT:?COUNT=N: the count of retrieved segments} out=docs/results/retrieval
  mkdir -p "$out"
  for suite in ML45 ML10; do
    local bundle=runs/one-demo/metaworld-${suite,,}-retrieval
    [ -f "$bundle/spec.json" ] || $DMIL export "bundles/metaworld-${suite,,}" --out "$bundle" --retrieval-index
    for draw in 0 1; do
      local name=${suite,,}-dmil-retrieve$count-draw$draw
      [ -f "$out/$name.json" ] || $DMIL evaluate "$bundle" --data "data/$suite" --out "$out/$name.json" --workers 1 \
        --splits test --draw "$draw" --adapt-retrieve "$count"
    done
  done
}

# The final runs with the count the rule chose (COUNT=N): the shipped ML45 and ML10 bundles, no retraining, on their
# meta-test tasks, both draws, each demonstration adapted on with N generated from it, and without them again beside
# it (the same code and episodes as the committed results: a check that they are the runs the docs report).
final_generate() {
  local count=${COUNT:?COUNT=N: the count of generated demonstrations the rule chose} out=docs/results/generate
  mkdir -p "$out"
  for suite in ML45 ML10; do
    for draw in 0 1; do
      local name=${suite,,}-dmil
      [ -f "$out/$name-draw$draw.json" ] || $DMIL evaluate "bundles/metaworld-${suite,,}" --data "data/$suite" \
        --out "$out/$name-draw$draw.json" --workers 1 --splits test --draw "$draw"
      [ -f "$out/$name-generate$count-draw$draw.json" ] || $DMIL evaluate "bundles/metaworld-${suite,,}" \
        --data "data/$suite" --out "$out/$name-generate$count-draw$draw.json" --workers 1 --splits test \
        --draw "$draw" --adapt-generate "$count"
    done
  done
}

for section in "$@"; do "$section"; done

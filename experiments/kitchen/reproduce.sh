#!/usr/bin/env bash
# Every Kitchen number in docs/results/kitchen.md (FrankaKitchen-v1, scripted demonstrations), in the order it
# was produced.
# Usage: experiments/kitchen/reproduce.sh [section...]   (default: data dmil baselines evaluate bundle)
#   data       one collection for every split: the 36 training orders (25 demonstrations each) and the three
#              distinct unseen orders (10 few-shot demonstrations each, as every order has), into data/Kitchen
#   dmil       DMIL at K=4 (the paper's) on each of the four splits (--split-of: the split's training orders)
#   baselines  MAML-BC, multi-task BC + fine-tune and multi-task EM + fine-tune (K=4) on each split
#   ablation   DMIL at K=2 and K=8 on the Kitchen-TopBurner split (the paper's K ablation)
#   heldout    the K choice, on the training orders only: held-out action error of DMIL at K=2, 4, 8 on the
#              Kitchen-TopBurner split's training orders (`dmil heldout`, 2 draws), into docs/results/kitchen/heldout/
#   evaluate   every run above on its split's unseen task, 1 and 3 demonstrations, 20 episodes each, into
#              docs/results/kitchen/<split>-<method>.json
#   draws      each method 1-shot with another draw of the unseen task's demonstration (--draw 1), into
#              docs/results/kitchen/draws/
#   figure     p(z|s) of the Kitchen-TopBurner DMIL run along its unseen task, docs/img/kitchen-topburner-dmil-skills.png
#   bundle     the shipped bundles/kitchen: DMIL at K=4 on all 36 orders, and its run on the three unseen orders
#   final      the four splits' DMIL runs at the test-time schedule chosen on the validation splits, both draws
#   final_baselines  the baselines at that schedule, both draws (retrained where missing)
#   train_untouched, final_untouched  DMIL with --randomize-untouched on the four splits, then evaluated as `final`
#   train_future_untouched, final_future_untouched  the same with --future-horizon 10 as well
#   bundle_schedule  the shipped bundle at the schedule chosen on Kitchen-Val-Orders, on the three unseen orders
#   sim        dmil-sim kitchen through the server with the shipped bundle on the three unseen orders
#   bundle_untouched  the shipped bundle's recipe with --randomize-untouched (the option chosen on the validation
#              splits), at the schedule bundle_schedule chose, on the three unseen orders; ship_untouched makes it
#              bundles/kitchen (then SIM_OUT=docs/results/kitchen/bundle/sim-untouched sim: through the server);
#              ship_window100 gives it the fine-tune's batch chosen there (100-step windows)
#   final_untouched_window100  the untouched runs' final evaluation again with 100-step windows
# Two sections (or one section on two SPLITS) run side by side fill the 2 cores (each training uses one thread): `dmil` beside `baselines`;
# `evaluate` skips runs still training and results already written, so it can be run again as runs finish
# (WORKERS=1 beside two trainings).
set -euo pipefail
cd "$(dirname "$0")/../.."
export OMP_NUM_THREADS=1 MUJOCO_GL=egl
DMIL=.venv/bin/dmil
PY=.venv/bin/python
source experiments/common.sh  # finished
#   playback   the demonstration with no learning (replayed; nearest-state lookup) on each test split, both draws
# SPLITS="Kitchen-Kettle" limits the per-split sections to some splits (two such jobs side by side fill the 2 cores).
read -r -a SPLITS <<< "${SPLITS:-Kitchen-TopBurner Kitchen-Microwave Kitchen-Kettle Kitchen-SlideCabinet}"
COMMON=(--data data/Kitchen --tasks-per-step 4 --steps 3000)

train() {  # train <split> <name> [options...]: runs/kitchen/<split>-<name>
  local split=$1 name=$2
  shift 2
  $DMIL train "${COMMON[@]}" --split-of "$split" --out "runs/kitchen/$split-$name" "$@"
}
data() {
  $DMIL collect kitchen --suite Kitchen --out data/Kitchen --demos-per-task 25 --fewshot-per-task 10 --workers 2
}
dmil() {
  for split in "${SPLITS[@]}"; do train "$split" dmil --num-skills 4; done
}
declare -A BASELINE=([maml-bc]="--variant maml-bc" [bc]="--variant bc" [em]="--variant em --num-skills 4")
train_baseline() {  # train_baseline <split> <maml-bc|bc|em>
  # shellcheck disable=SC2086  # the options are words
  train "$1" "$2" ${BASELINE[$2]}
}
baselines() {
  for split in "${SPLITS[@]}"; do
    for m in maml-bc bc em; do train_baseline "$split" "$m"; done
  done
}
ablation() {
  train Kitchen-TopBurner dmil-k2 --num-skills 2
  train Kitchen-TopBurner dmil-k8 --num-skills 8
}
evaluate() {
  for run in runs/kitchen/*/; do
    local name split
    name=$(basename "$run")
    split=$(echo "$name" | sed -E 's/^(Kitchen-[A-Za-z]+)-.*/\1/')  # Kitchen-TopBurner-dmil-k2 -> Kitchen-TopBurner
    [ "$split" = "$name" ] && continue  # all-dmil: the bundle's run has no unseen task
    [ -f "docs/results/kitchen/$name.json" ] && continue
    finished "$run" || { echo "skip $run: still training"; continue; }
    $DMIL evaluate "$run" --data data/Kitchen --split-of "$split" --splits test --workers "${WORKERS:-2}" \
      --out "docs/results/kitchen/$name.json"
  done
}
heldout() {
  for name in dmil-k2 dmil dmil-k8; do
    $DMIL heldout "runs/kitchen/Kitchen-TopBurner-$name" --data data/Kitchen --split-of Kitchen-TopBurner \
      --splits train --draws 2 --out "docs/results/kitchen/heldout/Kitchen-TopBurner-$name.json"
  done
}
draws() {
  for split in "${SPLITS[@]}"; do
    for m in dmil maml-bc bc em; do
      [ -f "docs/results/kitchen/draws/$split-$m-draw1.json" ] && continue
      $DMIL evaluate "runs/kitchen/$split-$m" --data data/Kitchen --split-of "$split" --splits test --shots 1 \
        --draw 1 --workers "${WORKERS:-2}" --out "docs/results/kitchen/draws/$split-$m-draw1.json"
    done
  done
}
figure() {
  $DMIL plot --skills runs/kitchen/Kitchen-TopBurner-dmil --data data/Kitchen \
    --tasks microwave,kettle,top-burner,light-switch --out docs/img/kitchen-topburner-dmil-skills.png
}
bundle() {
  $DMIL train --data data/Kitchen --tasks-per-step 4 --steps 3000 --num-skills 4 --out runs/kitchen/all-dmil
  $DMIL export runs/kitchen/all-dmil --out bundles/kitchen --name kitchen
  $DMIL evaluate runs/kitchen/all-dmil --data data/Kitchen --splits test --workers "${WORKERS:-2}" \
    --out docs/results/kitchen/bundle/Kitchen-all-dmil.json
}
# The test-time schedule chosen on the validation splits (experiments/kitchen-validation/README.md: 500 steps at lr
# 0.05, over two training seeds), applied once to the four test splits' DMIL runs (the `dmil` section's; trained
# here if they are missing), both demonstration draws, 1 and 3 shots, into docs/results/kitchen/final/.
SCHEDULE=(--adapt-steps 500 --adapt-lr 0.05)
evaluate_final() { evaluate_final_as "$1" "$2" "$2"; }  # <split> <method>: runs/kitchen/<split>-<method>
evaluate_final_as() {  # evaluate_final_as <split> <method> <name>: that run at SCHEDULE, both draws, as <name>
  mkdir -p docs/results/kitchen/final
  for draw in 0 1; do
    local out=docs/results/kitchen/final/$1-$3-draw$draw.json
    [ -f "$out" ] && continue
    $DMIL evaluate "runs/kitchen/$1-$2" --data data/Kitchen --split-of "$1" --splits test --draw "$draw" \
      --workers "${WORKERS:-1}" "${SCHEDULE[@]}" --out "$out"
  done
}
final() {
  for split in "${SPLITS[@]}"; do
    train "$split" dmil --num-skills 4  # resumes; a finished run is kept
    evaluate_final "$split" dmil
  done
}
# The candidate chosen on the validation splits if it is (experiments/kitchen-validation/README.md, "Future-state
# conditioning and objects the policy learns to ignore"): DMIL with --randomize-untouched on the four test splits,
# then evaluated once at the chosen schedule, both draws (train_untouched can run before the choice: it chooses
# nothing).
train_untouched() { for split in "${SPLITS[@]}"; do train "$split" dmil-untouched --num-skills 4 --randomize-untouched; done; }
final_untouched() {
  for split in "${SPLITS[@]}"; do
    train "$split" dmil-untouched --num-skills 4 --randomize-untouched  # resumes; a finished run is kept
    evaluate_final "$split" dmil-untouched
  done
}
# The fine-tune's batch the validation splits chose for the --randomize-untouched runs (experiments/kitchen-validation/
# README.md, "The third candidate"): 100-step windows; the final_untouched runs again with it, both draws.
final_untouched_window100() {
  local SCHEDULE=("${SCHEDULE[@]}" --adapt-window 100)  # bash's dynamic scope: what evaluate_final_as reads
  for split in "${SPLITS[@]}"; do evaluate_final_as "$split" dmil-untouched dmil-untouched-window100; done
}
# Both candidates together, if the validation splits choose them over --randomize-untouched alone
# (experiments/kitchen-validation/README.md, "The lookup in one demonstration, and both candidates together"): the
# same on the four test splits, looked up by episode (the conditioned bundles' default), evaluated once as `final`.
FUTURE_UNTOUCHED=(--num-skills 4 --future-horizon 10 --future-slots robot_joint_pos object_qpos --randomize-untouched)
train_future_untouched() { for split in "${SPLITS[@]}"; do train "$split" dmil-future-untouched "${FUTURE_UNTOUCHED[@]}"; done; }
final_future_untouched() {
  for split in "${SPLITS[@]}"; do
    train "$split" dmil-future-untouched "${FUTURE_UNTOUCHED[@]}"  # resumes; a finished run is kept
    evaluate_final "$split" dmil-future-untouched
  done
}
# The baselines at DMIL's chosen schedule (no sweep of their own on Kitchen: the same schedule for every method, as
# Table 2's first columns have at 50 steps), retrained with the `baselines` section's settings where missing.
final_baselines() {
  for split in "${SPLITS[@]}"; do
    for m in maml-bc bc em; do
      train_baseline "$split" "$m"
      evaluate_final "$split" "$m"
    done
  done
}
# The shipped bundle's test-time schedule, chosen on Kitchen-Val-Orders (experiments/kitchen-validation/README.md),
# written into its spec (same weights), then the bundle on the three unseen orders, both draws.
bundle_schedule() {
  if [ "$($PY -c 'import json; print(json.load(open("bundles/kitchen/spec.json"))["adaptation"]["steps"])')" != 500 ]; then
    $DMIL export bundles/kitchen --out runs/kitchen/bundle-500 --name kitchen "${SCHEDULE[@]}" \
      --schedule-chosen-on "Kitchen-Val-Orders (3 of the 36 orders held out; experiments/kitchen-validation): the \
highest mean of the 1- and 3-shot in-order sub-task counts over the held-out orders and both draws, 500 steps 1.35 \
against 1.29 (150) and 1.23 (50)"
    rm -rf bundles/kitchen && mv runs/kitchen/bundle-500 bundles/kitchen
  fi
  for draw in 0 1; do
    local out=docs/results/kitchen/bundle/kitchen-bundle-steps500-draw$draw.json
    [ -f "$out" ] || $DMIL evaluate bundles/kitchen --data data/Kitchen --splits test --draw "$draw" \
      --workers "${WORKERS:-1}" --out "$out"
  done
}
# The shipped bundle with the option chosen on the validation splits (experiments/kitchen-validation/README.md:
# --randomize-untouched): `bundle`'s recipe on all 36 orders, exported with the schedule Kitchen-Val-Orders chose,
# then on the three unseen orders, both draws (choosing nothing: the option and the schedule were chosen before).
bundle_untouched() {
  local run=runs/kitchen/all-dmil-untouched out=runs/kitchen/bundle-untouched
  $DMIL train --data data/Kitchen --tasks-per-step 4 --steps 3000 --num-skills 4 --randomize-untouched --out "$run"
  if [ ! -f "$out/spec.json" ]; then
    rm -rf "$out-50"
    $DMIL export "$run" --out "$out-50" --name kitchen
    $DMIL export "$out-50" --out "$out" --name kitchen "${SCHEDULE[@]}" --schedule-chosen-on "Kitchen-Val-Orders (as \
bundle_schedule: 500 steps at lr 0.05); --randomize-untouched chosen on the three validation splits"
    rm -rf "$out-50"
  fi
  for draw in 0 1; do
    local result=docs/results/kitchen/bundle/kitchen-bundle-untouched-steps500-draw$draw.json
    [ -f "$result" ] || $DMIL evaluate "$out" --data data/Kitchen --splits test --draw "$draw" \
      --workers "${WORKERS:-1}" --out "$result"
  done
}
ship_untouched() { rm -rf bundles/kitchen && cp -r runs/kitchen/bundle-untouched bundles/kitchen; }
# The shipped bundle's adaptation on 100-step windows (the fine-tune's batch the validation splits chose), same weights
ship_window100() {
  rm -rf runs/kitchen/bundle-window100
  $DMIL export bundles/kitchen --out runs/kitchen/bundle-window100 --name kitchen --adapt-window 100 \
    --schedule-chosen-on "the fine-tune's batch on the three validation splits (experiments/kitchen-validation/\
README.md, the third candidate): 100-step windows, the rule's value 1.342 / 1.233 against whole demonstrations' \
1.300 / 1.221 at the two training seeds"
  rm -rf bundles/kitchen && mv runs/kitchen/bundle-window100 bundles/kitchen
}
# dmil-sim kitchen through the server with the shipped bundle on the three unseen orders (5 episodes each, seed
# block 3, not one the result files use); the logs' summary lines go to docs/results/kitchen/bundle/sim/
sim() {  # SIM_OUT: where the summaries go (default docs/results/kitchen/bundle/sim)
  local out=${SIM_OUT:-docs/results/kitchen/bundle/sim}
  OUT=sim-out/kitchen experiments/sim_through_server.sh bundles/kitchen kitchen 3 5 \
    $($PY -c 'from dmil_deploy.envs.kitchen.suites import UNSEEN_ORDERS; print(" ".join(UNSEEN_ORDERS))')
  mkdir -p "$out"
  for log in sim-out/kitchen/*,*.log; do sed "s/; skill sequences.*//" "$log" > "$out/$(basename "$log")"; done
}

# The demonstration with no learning (dmil evaluate --playback): replayed open loop, and the nearest-state lookup, on
# each test split's unseen order, both draws, 1 and 3 shots: the rows every method must beat (they choose nothing;
# the bundle given only names the result, its weights are not used)
playback() {
  mkdir -p docs/results/kitchen/playback
  for split in "${SPLITS[@]}"; do
    for method in replay lookup; do
      for draw in 0 1; do
        local out=docs/results/kitchen/playback/$split-$method-draw$draw.json
        [ -f "$out" ] || $DMIL evaluate bundles/kitchen --data data/Kitchen --split-of "$split" --splits test \
          --draw "$draw" --playback "$method" --workers "${WORKERS:-1}" --out "$out"
      done
    done
  done
}

for section in "${@:-data dmil baselines evaluate bundle}"; do
  for s in $section; do "$s"; done
done

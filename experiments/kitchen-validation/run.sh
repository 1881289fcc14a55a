#!/usr/bin/env bash
# Kitchen settings chosen on validation splits (dmil_deploy/envs/kitchen/suites.py VALIDATION_SUITES: built like the
# paper's but excluding an object no test split excludes), never on a test split. Every training uses one thread;
# at most two run at a time. Trainings resume from their checkpoints; a result file already written is kept.
# Usage: experiments/kitchen-validation/run.sh SECTION...   sections:
#   data                       the one Kitchen collection (experiments/kitchen/reproduce.sh data, one worker)
#   reference                  the shipped recipe (DMIL K=4, 4 tasks per meta-batch, 3000 steps) on each split
#   reference_seed1            the reference at training seed 1 (a seed moves a cell by 0.2-0.3)
#   inner1                     the same with --inner-demos 1 (tau1/tau2 from one demonstration, tau3/tau4 others)
#   orders                     the reference on Kitchen-Val-Orders (3 of the 36 orders held out): the shipped
#                              bundle's settings are chosen there, then it trains on all 36
#   validate                   every finished run on its split's unseen order: 1 and 3 shots, 20 episodes, both
#                              demonstration draws, evaluation seed block 1 (the final tables use block 0)
#   schedule                   the test-time schedule on each split's reference run, without retraining (STEPS:LR in
#                              SCHEDULES; default 150:0.05 500:0.05 150:0.2 500:0.2, around where analyse.py found imitation
#                              still improving; SCHEDULE_RUN=dmil-inner1: on the --inner-demos 1 runs)
#   analyse                    analyse.py on each split's reference run
#   floor03                    the object joint positions' std floored at 0.3, on Kitchen-Val-HingeCabinet
#   playback                   the demonstration with no learning (dmil evaluate --playback replay / lookup) on each
#                              validation split and Kitchen-Val-Orders, as `validate` evaluates: choosing nothing
#   freeze                     the reference with the dimensions its training never moved fed as constants
#                              (freeze_unmoved.py), 500 steps at lr 0.05; and the retrained reference's draw 0 again
#   untouched                  the reference with --randomize-untouched (the readings of the objects a demonstration
#                              does not move drawn from elsewhere in the data or their declared range), seeds 0 and 1
#                              (untouched_seed1), then validate_untouched at the chosen schedule (500 steps, lr 0.05)
#   future                     the reference with --future-horizon 10 (both levels take the state 10 steps ahead in the
#                              demonstration: its own in training, looked up while acting; FIST's H), on the joint and
#                              object positions; seeds 0 and 1 (future_seed1), then validate_future (500 steps, lr 0.05)
#   validate_future_episode    the future runs again with the condition looked up in the demonstration nearest over
#                              the episode so far (--adapt-lookup episode), not the nearest at each step
#   future_untouched           both candidates together (--future-horizon 10 ... --randomize-untouched), seeds 0 and 1
#                              (future_untouched_seed1), then validate_future_untouched (LOOKUP: the lookup's select)
#   finetune                   the issue's third candidate, a longer fine-tune's shape, on the untouched runs: only the
#                              high level or only the sub-skills adapted, or adaptation on 100-step windows (the
#                              meta-training segments' length) instead of whole demonstrations
set -euo pipefail
cd "$(dirname "$0")/../.."
export OMP_NUM_THREADS=1 MUJOCO_GL=egl
DMIL=.venv/bin/dmil
PY=.venv/bin/python
source experiments/common.sh  # finished
OUT=experiments/kitchen-validation/results
SPLITS=(${KITCHEN_VAL_SPLITS:-Kitchen-Val-BottomBurner Kitchen-Val-LightSwitch Kitchen-Val-HingeCabinet})
RECIPE=(--data data/Kitchen --tasks-per-step 4 --steps 3000 --num-skills 4)  # experiments/kitchen/reproduce.sh's
# The hinge cabinet's doors open to 1.31 rad in Kitchen-Val-HingeCabinet's unseen demonstrations, past the limits
# (+-1.0: ten floored stds) of an object no training demonstration moved: that split's runs are evaluated as a
# bundle exported with wider object limits (the weights are the run's; franka-kitchen-wide.json says why).
WIDE=experiments/kitchen-validation/franka-kitchen-wide.json

data() {
  $DMIL collect kitchen --suite Kitchen --out data/Kitchen --demos-per-task 25 --fewshot-per-task 10 --workers 1
}
train() {  # train <split> <name> [options...]: runs/kitchen-validation/<split>-<name>
  local split=$1 name=$2
  shift 2
  $DMIL train "${RECIPE[@]}" --split-of "$split" --out "runs/kitchen-validation/$split-$name" "$@"
}
reference() { for split in "${SPLITS[@]}"; do train "$split" dmil; done; }
reference_seed1() { for split in "${SPLITS[@]}"; do train "$split" dmil-seed1 --seed 1; done; }
orders() { train Kitchen-Val-Orders dmil; }
floor03() {  # the object joint positions' std floored at 0.3 (franka-kitchen-floor03.json), on the hinge-cabinet split
  train Kitchen-Val-HingeCabinet dmil-floor03 --embodiment "$PWD/experiments/kitchen-validation/franka-kitchen-floor03.json"
}
inner1() { for split in "${SPLITS[@]}"; do train "$split" dmil-inner1 --inner-demos 1; done; }
untouched() { for split in "${SPLITS[@]}"; do train "$split" dmil-untouched --randomize-untouched; done; }
untouched_seed1() { for split in "${SPLITS[@]}"; do train "$split" dmil-untouched-seed1 --randomize-untouched --seed 1; done; }
FUTURE=(--future-horizon 10 --future-slots robot_joint_pos object_qpos)
future() { for split in "${SPLITS[@]}"; do train "$split" dmil-future "${FUTURE[@]}"; done; }
future_seed1() { for split in "${SPLITS[@]}"; do train "$split" dmil-future-seed1 "${FUTURE[@]}" --seed 1; done; }
validate_candidate() {  # validate_candidate NAME [evaluate options...]: both seeds' runs on each split at the
  local candidate=$1  # reference's chosen schedule (TAG: added to the result names)
  shift
  for name in "dmil-$candidate" "dmil-$candidate-seed1"; do
    for split in "${SPLITS[@]}"; do
      local run=runs/kitchen-validation/$split-$name
      [ -f "$run/checkpoint.json" ] && finished "$run" || { echo "skip $run: still training"; continue; }
      evaluate "$(policy_of "$run" "$split")" "$split" "$split-$name${TAG:-}-steps500-lr0.05" --adapt-steps 500 \
        --adapt-lr 0.05 "$@"
    done
  done
}
validate_untouched() { validate_candidate untouched; }
validate_future() { validate_candidate future; }
validate_future_episode() { TAG=-episode validate_candidate future --adapt-lookup episode; }
future_untouched() {
  for split in "${SPLITS[@]}"; do train "$split" dmil-future-untouched "${FUTURE[@]}" --randomize-untouched; done
}
future_untouched_seed1() {
  for split in "${SPLITS[@]}"; do
    train "$split" dmil-future-untouched-seed1 "${FUTURE[@]}" --randomize-untouched --seed 1
  done
}
finetune() {
  TAG=-levels-high validate_candidate untouched --adapt-levels high
  TAG=-levels-low validate_candidate untouched --adapt-levels low
  TAG=-window100 validate_candidate untouched --adapt-window 100
}
validate_future_untouched() { validate_candidate future-untouched --adapt-lookup "${LOOKUP:?LOOKUP=step|episode}"; }
policy_of() {  # policy_of <run> <split>: what evaluation adapts (the run, or its wide-limits bundle)
  # a higher floor keeps the opened hinge door inside the limits; randomised runs' limits span its declared range
  if [ "$2" = Kitchen-Val-HingeCabinet ] && [[ "$1" != *floor* ]] && [[ "$1" != *untouched* ]]; then
    [ -f "${1%/}-wide/spec.json" ] || $DMIL export "$1" --embodiment "$WIDE" --out "${1%/}-wide" >&2
    echo "${1%/}-wide"
  else
    echo "${1%/}"
  fi
}
evaluate() {  # evaluate <run> <split> <name> [evaluate options...]   (DRAWS="0": one draw only)
  local run=$1 split=$2 name=$3
  shift 3
  mkdir -p "$(dirname "$OUT/$name")"
  for draw in ${DRAWS:-0 1}; do
    [ -f "$OUT/$name-draw$draw.json" ] && continue
    $DMIL evaluate "$run" --data data/Kitchen --split-of "$split" --splits test --eval-block 1 --draw "$draw" \
      --workers "${WORKERS:-1}" --out "$OUT/$name-draw$draw.json" "$@"
  done
}
validate() {
  for run in runs/kitchen-validation/*/; do
    [ -f "$run/checkpoint.json" ] || continue  # a wide-limits bundle, not a run
    local name split
    name=$(basename "$run")
    split=$(echo "$name" | sed -E 's/^(Kitchen-Val-[A-Za-z]+)-.*/\1/')  # Kitchen-Val-Orders-dmil -> Kitchen-Val-Orders
    finished "$run" || { echo "skip $run: still training"; continue; }
    evaluate "$(policy_of "$run" "$split")" "$split" "$name"
  done
}
playback() {  # the bundle given only names the result: a playback uses the demonstrations, not weights
  for split in "${SPLITS[@]}" Kitchen-Val-Orders; do
    for method in replay lookup; do evaluate bundles/kitchen "$split" "playback/$split-$method" --playback "$method"; done
  done
}
schedule() {  # STEPS:LR pairs around the shipped 50 steps at lr 0.05 (SCHEDULES overrides) on each split's run
  local run=${SCHEDULE_RUN:-dmil}  # dmil-inner1: the --inner-demos 1 runs
  for split in "${SPLITS[@]}"; do
    for s in ${SCHEDULES:-150:0.05 500:0.05 150:0.2 500:0.2}; do
      evaluate "$(policy_of "runs/kitchen-validation/$split-$run" "$split")" "$split" \
        "$split-$run-steps${s%%:*}-lr${s##*:}" --adapt-steps "${s%%:*}" --adapt-lr "${s##*:}"
    done
  done
}
analyse() {
  for split in "${SPLITS[@]}"; do
    [ -f "$OUT/analysis/$split-dmil.json" ] && continue
    $PY experiments/kitchen-validation/analyse.py "$(policy_of "runs/kitchen-validation/$split-dmil" "$split")" "$split" \
      --out "$OUT/analysis/$split-dmil.json"
  done
  # the comparison: the shipped bundle, which trained on every order (BottomBurner's unseen one included)
  [ -f "$OUT/analysis/bundle-kitchen-Kitchen-Val-BottomBurner.json" ] || $PY experiments/kitchen-validation/analyse.py \
    bundles/kitchen Kitchen-Val-BottomBurner --out "$OUT/analysis/bundle-kitchen-Kitchen-Val-BottomBurner.json"
}
freeze() {  # the reference with the dimensions its training never moved fed as constants (freeze_unmoved.py), 500 steps
  local sched=(--adapt-steps 500 --adapt-lr 0.05)
  for split in "${SPLITS[@]}"; do
    local run=runs/kitchen-validation/$split-dmil
    train "$split" dmil  # resumes; a finished run is kept
    [ -d "$run-frozen" ] || $PY experiments/kitchen-validation/freeze_unmoved.py "$run" "$split" "$run-frozen"
    evaluate "$run-frozen" "$split" "$split-dmil-frozen-steps500-lr0.05" "${sched[@]}"  # nothing left to refuse
    # the check that a retrained reference is the run the comparison's results came from: its draw 0 again
    DRAWS=0 evaluate "$(policy_of "$run" "$split")" "$split" "rerun/$split-dmil-steps500-lr0.05" "${sched[@]}"
  done
}

for section in "$@"; do "$section"; done

#!/usr/bin/env bash
# Every robosuite Panda number in docs/results/panda.md, in the order it was produced (2 cores: each step fills both).
# Usage: experiments/panda/reproduce.sh [section...]
#   sections: diagnosis data bc dmil ceiling probes (earlier layouts, at the commits named) family methods bundle
#             budget budget_methods
#
# Earlier layouts (the code collects the present layout, so run these at the commit named):
#   diagnosis  single-task BC per training task on the first Panda layout (data/Panda5, panda-robosuite/1): at
#              commit 79363c1, `dmil collect robosuite --suite Panda5 --out data/Panda5 --workers 1` collects it
#   data       Panda5 in panda-robosuite/2 (52-d), the experts whose grasp and release end on the fingers settling
#              and without their integral term: at commit 7ececd2 (the results named v2-integral-term-*: ea5ef96)
#   bc         single-task BC per training task on that data (at 7ececd2)
#   dmil       DMIL on it, evaluated with the paper's protocol (at 7ececd2)
#   (Panda9 in panda-robosuite/2, docs/results/panda-earlier/panda9-v2-dmil.json: `family` and `method dmil` at
#   commit 8c6a9f1; in panda-robosuite/3, docs/results/panda-earlier/panda9-v3-*.json: `family methods` at
#   commit 7b734de, which writes them as docs/results/panda9-<method>.json)
#   ceiling    (panda-robosuite/3, at commit 7b734de, after `family`) single-task BC per training task (the
#              imitation ceiling), then the held-out tasks, measured once; the training tasks' demonstrations are
#              the same, array for array, in panda-robosuite/4
#   probes     (panda-robosuite/3, at commit 7b734de, after `family methods`) after the fact, on the held-out
#              tasks: DMIL 1-shot with two other few-shot draws, with only the sub-skills adapted, and on Lift with
#              its absent object B's slot filled with object A's values, into docs/results/panda-probes/ (what led
#              to version 4)
#
# The present layout, panda-robosuite/4 (70-d: each object's rotation in the grip site's frame; a task without an
# object B repeats object A there):
#   family     Panda9: seven training tasks, Lift and PickPlaceCereal held out, 200 demonstrations per task
#   methods    the four methods on Panda9 (DMIL, MAML-BC, multi-task BC + fine-tune, multi-task EM + fine-tune),
#              each trained with one thread, evaluated with the paper's protocol into docs/results/panda9-<method>.json
#   bundle     the shipped bundles/panda from the Panda9 DMIL run
#   budget     what limits the multi-task model, on the training tasks only: multi-task BC with 3x the steps, with
#              512 hidden units, without test-time adaptation and at test-time lr 0.01, into
#              docs/results/panda-probes/panda9-bc-*.json
#   budget_methods  the four methods at the 9000 steps chosen by the probes (not yet run to the end; about 2.5
#              hours on 2 cores), into docs/results/panda9-steps9000/panda9-<method>.json
set -euo pipefail
cd "$(dirname "$0")/../.."
export OMP_NUM_THREADS=1
DMIL=.venv/bin/dmil
PY=.venv/bin/python

diagnosis() {
  $PY experiments/panda-diagnosis/diagnosis.py --data data/Panda5 --runs runs/panda-v1-bc \
    --out docs/results/panda-diagnosis/v1-observation.json
  $PY experiments/panda-diagnosis/diagnosis.py --data data/Panda5 --runs runs/panda-v1-bc \
    --out docs/results/panda-diagnosis/v1-budget.json --tasks Stack,NutAssemblySquare --choices prev-action --steps 15000
}
data() {
  $DMIL collect robosuite --suite Panda5 --out data/Panda5-v2 --demos-per-task 200 --workers 2
}
bc() {
  $PY experiments/panda-diagnosis/diagnosis.py --data data/Panda5-v2 --runs runs/panda-v2-bc \
    --out docs/results/panda-diagnosis/v2-single-task-bc.json --choices as-collected
  # the held-out task, measured once after the observation and the experts were fixed
  $PY experiments/panda-diagnosis/diagnosis.py --data data/Panda5-v2 --runs runs/panda-v2-bc \
    --out docs/results/panda-diagnosis/v2-single-task-bc-lift.json --choices as-collected --tasks Lift \
    --measure-held-out --workers 1
}
dmil() {
  $DMIL train --data data/Panda5-v2 --out runs/panda5-v2-dmil-noI --tasks-per-step 4
  $DMIL evaluate runs/panda5-v2-dmil-noI --data data/Panda5-v2 --out docs/results/panda-earlier/panda5-v2-dmil.json --workers 2
}

family() {
  $DMIL collect robosuite --suite Panda9 --out data/Panda9 --demos-per-task 200 --workers 2
}
ceiling() {
  $PY experiments/panda-diagnosis/diagnosis.py --data data/Panda9 --runs runs/panda9-bc-single \
    --out docs/results/panda-diagnosis/v3-single-task-bc.json --choices as-collected
  $PY experiments/panda-diagnosis/diagnosis.py --data data/Panda9 --runs runs/panda9-bc-single \
    --out docs/results/panda-diagnosis/v3-single-task-bc-held-out.json --choices as-collected \
    --tasks Lift,PickPlaceCereal --measure-held-out
}
method() {  # method NAME [train flags...]
  local name=$1; shift
  $DMIL train --data data/Panda9 --out "runs/panda9-$name" --tasks-per-step 4 "$@"
  $DMIL evaluate "runs/panda9-$name" --data data/Panda9 --out "docs/results/panda9-$name.json" --workers 2
}
methods() {
  method dmil
  method maml-bc --variant maml-bc
  method bc --variant bc
  method em --variant em
}
bundle() {
  $DMIL export runs/panda9-dmil --out bundles/panda --name panda
}
budget() {
  $DMIL train --data data/Panda9 --out runs/panda9-bc-steps9000 --tasks-per-step 4 --variant bc --steps 9000
  $DMIL train --data data/Panda9 --out runs/panda9-bc-h512 --tasks-per-step 4 --variant bc --hidden 512
  local train=(--data data/Panda9 --splits train --workers 2)
  $DMIL evaluate runs/panda9-bc-steps9000 "${train[@]}" --out docs/results/panda-probes/panda9-bc-steps9000.json
  $DMIL evaluate runs/panda9-bc-h512 "${train[@]}" --out docs/results/panda-probes/panda9-bc-h512.json
  $DMIL evaluate runs/panda9-bc-steps9000 "${train[@]}" --shots 1 --adapt-steps 0 \
    --out docs/results/panda-probes/panda9-bc-steps9000-noadapt.json
  $DMIL evaluate runs/panda9-bc-steps9000 "${train[@]}" --adapt-lr 0.01 \
    --out docs/results/panda-probes/panda9-bc-steps9000-lr0.01.json
}
budget_methods() {
  for m in dmil maml-bc em; do
    local variant=(); [ "$m" = dmil ] || variant=(--variant "$m")
    $DMIL train --data data/Panda9 --out "runs/panda9-$m-steps9000" --tasks-per-step 4 --steps 9000 "${variant[@]}"
  done
  for m in dmil maml-bc em bc; do
    $DMIL evaluate "runs/panda9-$m-steps9000" --data data/Panda9 --workers 2 \
      --out "docs/results/panda9-steps9000/panda9-$m.json"
  done
}
probes() {
  for d in 1 2; do
    $DMIL evaluate runs/panda9-dmil --data data/Panda9 --out "docs/results/panda-probes/panda9-dmil-test-draw$d.json" \
      --splits test --shots 1 --draw "$d" --workers 2
  done
  $DMIL evaluate runs/panda9-dmil --data data/Panda9 --out docs/results/panda-probes/panda9-dmil-test-li-only.json \
    --splits test --shots 1 --adapt-levels low --workers 2
  for m in dmil em; do  # the two methods with a high level
    $PY experiments/panda-absent-slot/probe.py "runs/panda9-$m" --data data/Panda9 \
      --out "docs/results/panda-probes/lift-absent-slot-$m.json"
  done
}

for section in "${@:-family methods bundle}"; do
  for s in $section; do "$s"; done
done

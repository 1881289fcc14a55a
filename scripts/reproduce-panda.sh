#!/usr/bin/env bash
# Every robosuite Panda number in docs/results.md, in the order it was produced (2 cores: each step fills both).
# Usage: scripts/reproduce-panda.sh [section...]   sections: diagnosis data bc dmil family methods bundle
#   diagnosis  single-task BC per training task on the first Panda layout (data/Panda5, panda-robosuite/1),
#              collected before the layout and the experts changed: at commit 79363c1,
#              `dmil collect robosuite --suite Panda5 --out data/Panda5 --workers 1` collects it again
#   data       Panda5 in panda-robosuite/2, with the experts whose grasp and release end on the fingers settling
#              and that have no integral term (the results named v2-integral-term-* were measured on data collected
#              with the integral term still in: `scripts/reproduce-panda.sh data bc dmil` at commit ea5ef96)
#   bc         single-task BC per training task on that data (the imitation ceiling)
#   dmil       DMIL on it, evaluated with the paper's protocol (meta-train and held-out Lift, k = 1 and 3)
#   family     Panda9: seven training tasks, Lift and PickPlaceCereal held out. The chunks of the four tasks whose
#              experts did not change (Lift, Stack, Door, NutAssemblySquare) are reused from data/Panda5-v2 where
#              present: the same expert, seeds and noise give the same demos; PickPlaceCan's expert changed
#   methods    the four methods on Panda9 (DMIL, MAML-BC, multi-task BC + fine-tune, multi-task EM + fine-tune),
#              each trained with one thread, evaluated with the paper's protocol into docs/results/panda9-<method>.json
#   bundle     the shipped bundles/panda from the Panda9 DMIL run
set -euo pipefail
cd "$(dirname "$0")/.."
export OMP_NUM_THREADS=1
DMIL=.venv/bin/dmil
PY=.venv/bin/python

diagnosis() {
  $PY scripts/panda_diagnosis.py --data data/Panda5 --runs runs/panda-v1-bc \
    --out docs/results/panda-diagnosis/v1-observation.json
  $PY scripts/panda_diagnosis.py --data data/Panda5 --runs runs/panda-v1-bc \
    --out docs/results/panda-diagnosis/v1-budget.json --tasks Stack,NutAssemblySquare --choices prev-action --steps 15000
}
data() {
  $DMIL collect robosuite --suite Panda5 --out data/Panda5-v2 --demos-per-task 200 --workers 2
}
bc() {
  $PY scripts/panda_diagnosis.py --data data/Panda5-v2 --runs runs/panda-v2-bc \
    --out docs/results/panda-diagnosis/v2-single-task-bc.json --choices as-collected
  # the held-out task, measured once after the observation and the experts were fixed
  $PY scripts/panda_diagnosis.py --data data/Panda5-v2 --runs runs/panda-v2-bc \
    --out docs/results/panda-diagnosis/v2-single-task-bc-lift.json --choices as-collected --tasks Lift \
    --measure-held-out --workers 1
}
dmil() {
  $DMIL train --data data/Panda5-v2 --out runs/panda5-v2-dmil-noI --tasks-per-step 4
  $DMIL evaluate runs/panda5-v2-dmil-noI --data data/Panda5-v2 --out docs/results/panda5-v2-dmil.json --workers 2
}
family() {
  for split in train fewshot; do
    for task in Lift Stack Door NutAssemblySquare; do
      if [ -d "data/Panda5-v2/.chunks/$split/$task" ] && [ ! -d "data/Panda9/.chunks/$split/$task" ]; then
        mkdir -p "data/Panda9/.chunks/$split" && cp -r "data/Panda5-v2/.chunks/$split/$task" "data/Panda9/.chunks/$split/"
      fi
    done
  done
  $DMIL collect robosuite --suite Panda9 --out data/Panda9 --demos-per-task 200 --workers 2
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

for section in "${@:-diagnosis data bc dmil family methods bundle}"; do
  for s in $section; do "$s"; done
done

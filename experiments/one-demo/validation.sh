# The validation tasks of "One demonstration is enough", fixed before the first run: training tasks that every
# setting is chosen on (ML45's are its sorted training tasks 0, 9, 18, 27, 36; none is an ML10 meta-test task).
# Sourced by run.sh and schedule.sh.
# shellcheck disable=SC2034
declare -A VALIDATION=(
  [ML45]="assembly-v3 dial-turn-v3 handle-press-side-v3 pick-place-wall-v3 reach-wall-v3"
  [ML10]="basketball-v3 drawer-close-v3 push-v3"
)

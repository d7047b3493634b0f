#!/usr/bin/env bash
# Rebuild the shipped demos and checkpoints (policies/checkpoints/) exactly as committed.
# Demos are not committed (they are large and reproducible within one install; docs/tasks.md,
# "Demonstrations"); each checkpoint records the sha256 of the demo file it was trained
# on, the seed, the steps, the final loss and the numeric libraries' versions.
# Learning rate: the config default (1e-3 since the (32, 64) U-Net; see configuration.py).
set -euo pipefail
cd "$(dirname "$0")/.."
DISCO=${DISCO:-.venv/bin/disco}
PYTHON=${PYTHON:-.venv/bin/python}
# The recipe (demo episodes and noise, steps, config overrides, the epsilon alternatives) has one
# home, the tasks' TrainingRecipe in sim/tasks.py (why each value: the comments there); this
# evaluates it as the bash tables EPISODES, NOISE, DIFFUSION_STEPS, DIFFUSION_SET, STATE_STEPS
# (overridable from the environment), EPSILON_EPISODES and EPSILON_STEPS.
recipe=$("$PYTHON" -c 'from sim.tasks import recipe_shell; print(recipe_shell())')
eval "$recipe"

# demos TASK EPISODES PATH: record the demos unless PATH holds a file of this recipe already.
demos() {
  local task=$1 episodes=$2 path=$3 want have
  want="$episodes $(printf '%g' "${NOISE[$task]}") 0"
  if [ -f "$path" ]; then
    # An existing demo file is reused only if it was made with this recipe (an older file, e.g.
    # with noise 0.1, would silently give other checkpoints); it is never deleted here.
    have=$("$PYTHON" -c "import sys; from sim.demos import load_demos; m = load_demos(sys.argv[1]).meta; print(m['episodes'], float(m['noise']), m['seed'])" "$path")
    if [ "$have" != "$want" ]; then
      echo "$path was made with episodes/noise/seed $have, this recipe wants $want:" \
        "move it away and rerun" >&2
      exit 2
    fi
  else
    "$DISCO" demos "$task" --episodes "$episodes" --noise "${NOISE[$task]}" --seed 0 --out "$path"
  fi
}

for task in intersection block-choice drawers; do
  demos "$task" "${EPISODES[$task]}" "demos/$task.npz"
done
for task in block-choice drawers; do
  demos "$task" "${EPSILON_EPISODES[$task]}" "demos/$task-${EPSILON_EPISODES[$task]}.npz"
done
for task in intersection block-choice drawers; do
  extra=()
  for kv in ${DIFFUSION_SET[$task]}; do extra+=(--set "$kv"); done
  "$DISCO" train "$task" --policy diffusion --demos "demos/$task.npz" \
    --steps "${DIFFUSION_STEPS[$task]}" --seed 0 --threads 1 "${extra[@]}" --out policies/checkpoints/
  "$DISCO" train "$task" --policy state-based --demos "demos/$task.npz" --steps "$STATE_STEPS" \
    --seed 0 --threads 1 --out policies/checkpoints/
done
for task in block-choice drawers; do
  "$DISCO" train "$task" --policy diffusion --demos "demos/$task-${EPSILON_EPISODES[$task]}.npz" \
    --steps "${EPSILON_STEPS[$task]}" --seed 0 --threads 1 --out policies/checkpoints/epsilon/
done

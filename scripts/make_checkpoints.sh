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
declare -A EPISODES=([intersection]=400 [block-choice]=4800 [drawers]=960)
# Executed-action noise of the demos (DART-style state diversity; labels stay the expert's):
# 0.25 on the intersection and Block Choice, where the corrupted pilot drives far from the
# expert's path (with 0.1, DiSCo at beta = 0 often crashed in corrupted intersection episodes
# and stalled on Block Choice; figures in docs/results.md and docs/history.md).
declare -A NOISE=([intersection]=0.25 [block-choice]=0.25 [drawers]=0.1)
declare -A DIFFUSION_STEPS=([intersection]=8000 [block-choice]=40000 [drawers]=10000)
# The arm tasks' diffusion networks predict the clean window x0 instead of the noise: with the
# epsilon target their autonomous policies stayed far below the bars; with x0, six / three times
# the demos and (Block Choice) 40,000 steps they meet them (figures in docs/results.md). The intersection keeps the paper's epsilon.
declare -A DIFFUSION_SET=([intersection]="" [block-choice]="prediction_type=sample" [drawers]="prediction_type=sample")
STATE_STEPS=${STATE_STEPS:-4000}
# The arm tasks' epsilon alternatives (policies/checkpoints/epsilon/): the diffusion checkpoints
# shipped before x0, on fewer demos; DiSCo repairs a corrupted pilot more with them and their
# autonomous policies miss the bars (docs/copilots.md, "The ε alternatives"; docs/results.md).
declare -A EPSILON_EPISODES=([block-choice]=800 [drawers]=320)
declare -A EPSILON_STEPS=([block-choice]=20000 [drawers]=10000)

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
  if [ -n "${DIFFUSION_SET[$task]}" ]; then extra=(--set "${DIFFUSION_SET[$task]}"); fi
  "$DISCO" train "$task" --policy diffusion --demos "demos/$task.npz" \
    --steps "${DIFFUSION_STEPS[$task]}" --seed 0 --threads 1 "${extra[@]}" --out policies/checkpoints/
  "$DISCO" train "$task" --policy state-based --demos "demos/$task.npz" --steps "$STATE_STEPS" \
    --seed 0 --threads 1 --out policies/checkpoints/
done
for task in block-choice drawers; do
  "$DISCO" train "$task" --policy diffusion --demos "demos/$task-${EPSILON_EPISODES[$task]}.npz" \
    --steps "${EPSILON_STEPS[$task]}" --seed 0 --threads 1 --out policies/checkpoints/epsilon/
done

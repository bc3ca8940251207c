#!/usr/bin/env bash
# SB3 SAC with the paper's settings, sparse vs MARVL (and the dense Oracle as a reference), on three of the
# paper's tasks with the offline `mini` backbone, several seeds; then the success-rate plot.
#
# The paper runs 1M steps with 10k random warm-up steps that double as CTS calibration. A CPU run here
# renders + encodes every step, so the default budget is scaled down, warm-up and calibration with it:
#   STEPS (default 12000) env steps per run, LEARNING_STARTS (default 2000) random steps before SAC updates,
#   the CTS threshold from `marvl calibrate --steps LEARNING_STARTS` (random actions, like the warm-up).
# Usage: STEPS=12000 SEEDS="0 1" bash examples/rl_comparison.sh     (OUT=runs, TASKS, MODES to override)
set -euo pipefail
cd "$(dirname "$0")/.."
STEPS=${STEPS:-12000}
LEARNING_STARTS=${LEARNING_STARTS:-2000}
SEEDS=${SEEDS:-0 1}
TASKS=${TASKS:-drawer-close button-press-topdown reach}
MODES=${MODES:-marvl sparse dense}
OUT=${OUT:-runs}
PY=${PY:-.venv/bin/python}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}  # one core per run: SAC's small MLPs gain nothing from more
for task in $TASKS; do
  $PY -m marvl_envs.cli calibrate "MARVL-$task-v0" --backbone mini --steps "$LEARNING_STARTS"
done
for seed in $SEEDS; do
  for reward in $MODES; do
    for task in $TASKS; do
      name="MARVL-$task-v0-sac-$reward-mini-s$seed"
      if [ -f "$OUT/$name/model.zip" ]; then echo "skip $name (done)"; continue; fi
      $PY examples/train_sb3.py --env "MARVL-$task-v0" --reward "$reward" --backbone mini --steps "$STEPS" \
        --seed "$seed" --learning-starts "$LEARNING_STARTS" --log-interval 1 --stats-window 5 --out "$OUT"
    done
  done
done
$PY examples/plot_success.py "$OUT" --out docs/rl_success.png

#!/usr/bin/env bash
# SB3 SAC with the paper's settings, sparse vs MARVL (and the dense Oracle as a reference), on three of the
# paper's tasks with the offline `mini` backbone, several seeds; then the success-rate plot.
#
# The paper runs 1M steps with 10k random warm-up steps that double as CTS calibration. A CPU run here
# renders + encodes every step, so the default budget is scaled down, warm-up and calibration with it:
#   STEPS (default 6000) env steps per run, LEARNING_STARTS (default 1000) random steps before SAC updates,
#   the CTS threshold from `marvl calibrate --steps CALIBRATION_STEPS` (default 2000 random-action steps).
# Usage: STEPS=6000 SEEDS="0 1" bash examples/rl_comparison.sh     (OUT=runs, TASKS, MODES to override)
set -euo pipefail
cd "$(dirname "$0")/.."
STEPS=${STEPS:-6000}
LEARNING_STARTS=${LEARNING_STARTS:-1000}
CALIBRATION_STEPS=${CALIBRATION_STEPS:-2000}
SEEDS=${SEEDS:-0 1}
TASKS=${TASKS:-drawer-close button-press-topdown reach}
MODES=${MODES:-marvl sparse dense}
OUT=${OUT:-runs}
PY=${PY:-.venv/bin/python}
export OMP_NUM_THREADS=${OMP_NUM_THREADS:-1}  # one core per run: SAC's small MLPs gain nothing from more
if [[ " $MODES " == *" marvl "* && -z "${SKIP_CALIBRATION:-}" ]]; then  # SKIP_CALIBRATION=1: reuse the files
  for task in $TASKS; do
    $PY -m marvl_envs.cli calibrate "MARVL-$task-v0" --backbone mini --steps "$CALIBRATION_STEPS"
  done
fi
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
$PY examples/plot_success.py "$OUT" --out docs/rl_success.png --title \
  "SB3 SAC (paper settings), $STEPS steps per run, $LEARNING_STARTS random warm-up steps, backbone mini, rho 0.05"

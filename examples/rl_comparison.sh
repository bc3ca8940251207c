#!/usr/bin/env bash
# SB3 SAC with the paper's settings, sparse vs MARVL, on three paper tasks with the offline `mini`
# backbone, several seeds; then the success-rate plot. Budget per run: STEPS env steps (default
# 50k: about an hour per run on a 2-core CPU with rendering + mini encoding every step).
# Usage: bash examples/rl_comparison.sh [STEPS] [SEEDS...]
set -euo pipefail
cd "$(dirname "$0")/.."
STEPS=${1:-50000}; shift || true
SEEDS=${*:-0 1 2}
PY=${PY:-.venv/bin/python}
for env in MARVL-drawer-open-v0 MARVL-button-press-topdown-v0 MARVL-reach-v0; do
  .venv/bin/marvl calibrate "$env" --backbone mini --steps 2000
  for seed in $SEEDS; do
    for reward in sparse marvl; do
      $PY examples/train_sb3.py --env "$env" --reward "$reward" --backbone mini --steps "$STEPS" --seed "$seed" \
        --learning-starts "$(( STEPS / 10 < 10000 ? STEPS / 10 : 10000 ))"
    done
  done
done
$PY examples/plot_success.py runs/ --out docs/rl_success.png

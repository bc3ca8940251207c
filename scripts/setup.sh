#!/usr/bin/env bash
# Create .venv with marvl_envs and everything it uses (simulators, torch, open_clip, SB3, dev tools).
# Idempotent: re-running only installs what is missing. Used by the README and by CI.
set -euo pipefail
cd "$(dirname "$0")/.."

# MuJoCo renders headless through EGL; Mesa provides it on machines without a GPU.
if ! ldconfig -p 2>/dev/null | grep -q 'libEGL.so.1' || ! ls /usr/lib/*/dri/swrast_dri.so >/dev/null 2>&1; then
    if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
        apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq libegl1 libegl-mesa0 libgl1-mesa-dri libgl1 >/dev/null
    else
        echo "warning: EGL/Mesa not found; install libegl1 libegl-mesa0 libgl1-mesa-dri (or set MUJOCO_GL=osmesa)" >&2
    fi
fi

PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
# torch first, pinned to a release with a matching torchvision (open_clip needs both)
.venv/bin/python -m pip install -q "torch==2.14.1" "torchvision==0.29.1"
.venv/bin/python -m pip install -q -e ".[dev,docs]"

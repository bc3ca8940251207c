#!/usr/bin/env bash
# The whole check, exactly as CI runs it: set up .venv, lint, type-check, test (expensive ones too).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/ruff check marvl_envs tests tools bench examples
.venv/bin/ruff format --check marvl_envs tests tools bench examples
.venv/bin/mypy
.venv/bin/pytest -q -p no:cacheprovider --durations=20 "$@"

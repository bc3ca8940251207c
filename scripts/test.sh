#!/usr/bin/env bash
# The whole check, exactly as CI runs it: set up .venv, lint, type-check, test (expensive ones too).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/ruff check marvl_envs tests tools bench examples
.venv/bin/ruff format --check marvl_envs tests tools bench examples
.venv/bin/mypy
.venv/bin/pytest -q -p no:cacheprovider --durations=20 "$@"

# The oldest Gymnasium we support (Ray RLlib 2.61 pins 1.2.2): the env, vector and seeding tests against it,
# through a no-deps overlay so the venv keeps the newest release (1.4) for everything above.
.venv/bin/python -m pip install -q --no-deps --target .venv/gymnasium-floor "gymnasium==1.2.2"
PYTHONPATH=.venv/gymnasium-floor .venv/bin/python -c "import gymnasium; assert gymnasium.__version__ == '1.2.2', gymnasium.__version__"
PYTHONPATH=.venv/gymnasium-floor .venv/bin/pytest -q -p no:cacheprovider -m "not expensive" \
    tests/test_envs.py tests/test_reward_modes.py tests/test_registry_files.py -k "check or vector or seed or register"

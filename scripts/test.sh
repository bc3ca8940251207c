#!/usr/bin/env bash
# The whole check, exactly as CI runs it: set up .venv, lint, type-check, test (expensive ones too).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
.venv/bin/ruff check marvl_envs tests tools bench examples
.venv/bin/ruff format --check marvl_envs tests tools bench examples
.venv/bin/mypy
bash scripts/docs.sh  # the docs site: built offline, warnings (a broken link inside it too) as errors
.venv/bin/pytest -q -p no:cacheprovider --durations=20 "$@"
# the docstring examples (marvl_envs.rllib needs ray: its pass is below)
.venv/bin/pytest -q -p no:cacheprovider --doctest-modules marvl_envs --ignore=marvl_envs/rllib.py

# The oldest Gymnasium we support (Ray RLlib 2.61 pins 1.2.2): the env, vector and seeding tests against it,
# through a no-deps overlay so the venv keeps the newest release (1.4) for everything above.
.venv/bin/python -m pip install -q --no-deps --target .venv/gymnasium-floor "gymnasium==1.2.2"
PYTHONPATH=.venv/gymnasium-floor .venv/bin/python -c "import gymnasium; assert gymnasium.__version__ == '1.2.2', gymnasium.__version__"
PYTHONPATH=.venv/gymnasium-floor .venv/bin/pytest -q -p no:cacheprovider -m "not expensive" \
    tests/test_envs.py tests/test_reward_modes.py tests/test_registry_files.py -k "check or vector or seed or register"

# Ray RLlib (tests/test_rllib.py: PPO on 2 env runners by id string): ray[rllib] 2.61 pins gymnasium 1.2.2, so it
# gets an overlay too. Only what the venv lacks or has at another version goes in (pip's own dry-run says which),
# with --no-deps, so torch, numpy and the rest stay the venv's. The timeout keeps a hung Ray from eating CI's time.
RLLIB_REQUIREMENTS=("ray[rllib]==2.61.0" "gymnasium==1.2.2")
.venv/bin/python -m pip install -q --dry-run --report .venv/rllib-overlay.json "${RLLIB_REQUIREMENTS[@]}"
.venv/bin/python -c "import json, sys
for p in json.load(open(sys.argv[1]))['install']: print(p['metadata']['name'] + '==' + p['metadata']['version'])" \
    .venv/rllib-overlay.json > .venv/rllib-overlay.txt
.venv/bin/python -m pip install -q --no-deps --upgrade --target .venv/rllib-overlay -r .venv/rllib-overlay.txt
PYTHONPATH=.venv/rllib-overlay timeout 600 .venv/bin/pytest -q -p no:cacheprovider -m rllib tests/test_rllib.py
bash scripts/check_wheel.sh  # sdist + wheel built, the wheel installed in a clean venv and smoke-tested

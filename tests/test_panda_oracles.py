"""Scripted Panda-Gym oracles: they solve their tasks and pass the default stage boundaries in order.

Rolls each oracle in the real (headless) simulator for seeds 0..4 under the env's own TimeLimit;
~10 s in all. Success bars are the measured rates (seeds 0..9) minus a margin, see ``MIN_SUCCESS``.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("panda_gym")

from marvl_envs import catalog
from marvl_envs.conditions import Condition
from marvl_envs.sim.panda_oracles import (
    PANDA_GYM_IDS,
    PANDA_SIGNALS,
    PANDA_TASKS,
    make_panda_env,
    make_panda_oracle,
    panda_signals,
)

# the built-in tasks' stages (registry/panda_tasks.toml), by Panda task name: what the oracles must pass
_REG = catalog.registry()
DEFAULT_STAGES = {
    task: [(s.text, s.until.text) for s in spec.stages]
    for task, gym_id in PANDA_GYM_IDS.items()
    for spec in _REG.tasks.values()
    if spec.backend_task == gym_id and catalog.is_builtin(spec.source)
}
SEEDS = range(5)
# measured on seeds 0..9: 10/10 for every task but flip (3/10; 2/5 on seeds 0..4), which is only partly solved
MIN_SUCCESS = {"reach": 0.8, "push": 0.8, "slide": 0.8, "pick-and-place": 0.8, "stack": 0.8, "flip": 0.2}


def _rollout(task: str, seed: int) -> tuple[bool, list[int]]:
    """(success, step at which each stage condition first held, checked in order) of one episode."""
    env = make_panda_env(task)
    oracle = make_panda_oracle(task)
    oracle.reset()
    obs, _ = env.reset(seed=seed)
    init, stages = obs, [Condition.parse(c) for _, c in DEFAULT_STAGES[task]]
    fired: list[int] = []
    success = False
    for step in range(1, env.spec.max_episode_steps + 1):
        action = oracle(env, obs)
        assert action.dtype == np.float32 and action.shape == env.action_space.shape
        assert np.all(np.abs(action) <= 1.0)
        obs, _, terminated, truncated, info = env.step(action)
        signals = panda_signals(task, env, obs, init, step)
        assert set(signals) == PANDA_SIGNALS[task]
        assert signals["success"] == float(info["is_success"])
        while len(fired) < len(stages) and stages[len(fired)].holds(signals):
            fired.append(step)
        success |= bool(info["is_success"])
        if terminated or truncated:
            break
    env.close()
    return success, fired


@pytest.fixture(scope="module")
def rollouts() -> dict[str, list[tuple[bool, list[int]]]]:
    return {task: [_rollout(task, seed) for seed in SEEDS] for task in PANDA_TASKS}


def test_tables_are_consistent() -> None:
    assert set(PANDA_GYM_IDS) == set(PANDA_SIGNALS) == set(DEFAULT_STAGES) == set(PANDA_TASKS)
    for task, stages in DEFAULT_STAGES.items():
        assert stages[-1][1] == "success > 0.5"
        for text, cond in stages:
            assert text
            Condition.parse(cond).check_signals(PANDA_SIGNALS[task], f"panda {task}")


@pytest.mark.parametrize("task", [t for t in PANDA_TASKS if t != "flip"])
def test_oracle_solves_task(task: str, rollouts: dict) -> None:
    rate = np.mean([ok for ok, _ in rollouts[task]])
    assert rate >= MIN_SUCCESS[task], f"{task}: success {rate:.2f} on seeds 0..4"


def test_flip_oracle_partial(rollouts: dict) -> None:
    """PARTIAL ORACLE: flip is not solved reliably. With the ee orientation fixed the oracle can only roll the
    cube 90 degrees at a time (press on the top face and drag); a roll works roughly 60% of the time, so about
    a third of the goals are reached in 50 steps (3/10 on seeds 0..9, 25/80 on seeds 0..79). This asserts what
    it does achieve: well above doing nothing (~4% of random goals are within panda's threshold at reset).
    ``make_panda_env`` seeds flip's goal, which panda-gym draws from numpy's global RNG."""
    rate = np.mean([ok for ok, _ in rollouts["flip"]])
    assert rate >= MIN_SUCCESS["flip"], f"flip: success {rate:.2f} on seeds 0..4"


@pytest.mark.parametrize("task", PANDA_TASKS)
def test_stages_fire_in_order(task: str, rollouts: dict) -> None:
    n = len(DEFAULT_STAGES[task])
    # stack: panda's lenient 6-d threshold (0.1 m) can call success while the first cube is placed,
    # before the later stages; such seeds are skipped, but one seed must pass every boundary
    complete = [fired for ok, fired in rollouts[task] if ok and len(fired) == n]
    assert complete, f"{task}: no seed in 0..4 passed all {n} stage boundaries"
    for fired in complete:
        assert np.all(np.diff(fired) > 0), f"{task}: stages not in order {fired}"
    if n > 1:  # the stage goal images must differ: boundaries a few steps apart on at least one seed
        assert any(min(np.diff(fired)) >= 2 for fired in complete), f"{task}: boundaries too close {complete}"

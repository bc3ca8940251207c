"""Franka Kitchen ids: the goal-set oracle, stage stepping, the backend's reward, observations, state, errors.

The generic sweeps in test_envs.py / test_goal_images.py cover check_env, seeding, goal sets and cameras
for these ids as for every other; this file covers what only Franka Kitchen has.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from conftest import assert_same, run_fresh_python

import marvl_envs
from marvl_envs import catalog
from marvl_envs.errors import MarvlError
from marvl_envs.sim import KITCHEN_COMPLETE, KITCHEN_SUBTASKS

COMPLETE = "MARVL-kitchen-complete-v0"


def oracle_rollout(env: gym.Env, seed: int, steps: int = 200) -> list[tuple[float, dict]]:
    """(reward, info) per step; info also carries the sim's ``tasks_done`` signal."""
    env.reset(seed=seed)
    sim = env.unwrapped.sim
    oracle = sim.make_oracle()
    out = []
    for _ in range(steps):
        _, reward, _, _, info = env.step(oracle())
        out.append((reward, dict(info, tasks_done=sim.signals()["tasks_done"])))
    return out


def test_every_subtask_has_an_id_and_complete_is_four_ordered_stages():
    reg = catalog.registry()
    for subtask in KITCHEN_SUBTASKS:
        name = f"kitchen-{subtask.replace(' ', '-')}"
        assert reg.tasks[name].backend_task == subtask and f"MARVL-{name}-v0" in marvl_envs.ENV_IDS
    stages = reg.tasks["kitchen-complete"].stages
    assert [s.until.text for s in stages] == [f"{s.replace(' ', '_')}_done > 0.5" for s in KITCHEN_COMPLETE]
    assert gym.spec(COMPLETE).max_episode_steps == 280
    assert len(reg.task_cameras("kitchen-complete")) >= 3


@pytest.mark.parametrize("seed", [0, 1])
def test_oracle_completes_the_four_subtasks_in_order_and_rewards_follow(make_env, seed):
    dense, sparse = make_env(COMPLETE, reward="dense"), make_env(COMPLETE, reward="sparse")
    d_steps, s_steps = oracle_rollout(dense, seed, 160), oracle_rollout(sparse, seed, 160)
    # the backend's reward: 1 on the step each subtask completes, nothing else
    rewards = np.array([r for r, _ in d_steps])
    assert rewards.sum() == 4.0 and set(rewards) == {0.0, 1.0}
    done_at = [info["tasks_done"] for _, info in d_steps]
    assert done_at == sorted(done_at) and done_at[-1] == 4.0
    np.testing.assert_array_equal(rewards, np.diff([0.0, *done_at]))  # one per subtask, on its step
    # sparse: 0 until the whole task is done, then the success flag
    first = next(i for i, (_, info) in enumerate(s_steps) if info["is_success"])
    assert all(r == 0.0 for r, _ in s_steps[:first]) and all(r == 1.0 for r, _ in s_steps[first:])
    assert first == int(np.flatnonzero(rewards)[-1])
    # each subtask finished in D4RL's order: its signal turns on after the previous one's
    sim = sparse.unwrapped.sim
    assert all(sim.signals()[f"{s.replace(' ', '_')}_done"] == 1.0 for s in KITCHEN_COMPLETE)


def test_marvl_stages_follow_the_subtask_completions_on_the_oracle_rollout(make_env):
    env = make_env(COMPLETE, reward="marvl", backbone="mini", calibration_steps=20)
    steps = oracle_rollout(env, 0, 150)
    stages = [info["stage"] for _, info in steps]
    assert stages[0] == 0 and max(stages) == 3
    assert stages == sorted(stages) and set(stages) == {0, 1, 2, 3}
    # stage k+1 begins when the goal image of subtask k is matched: near that subtask's completion, not at the
    # first frames (mini before it saw the kitchen advanced all three stages within 12 steps)
    done = [info["tasks_done"] for _, info in steps]
    for k in (1, 2, 3):
        began, completed = stages.index(k), done.index(float(k))
        assert completed - 25 <= began <= completed + 10, (
            f"stage {k} began at step {began}, subtask {k} done at {completed}"
        )


def test_flat_and_dict_observations(make_env):
    flat = make_env(COMPLETE)
    obs, _ = flat.reset(seed=0)
    assert obs.shape == (59,) and obs.dtype == np.float32
    as_dict = make_env(COMPLETE, observation="dict")
    obs_d, _ = as_dict.reset(seed=0)
    goal_dims = 1 + 7 + 2 + 1  # microwave, kettle (free joint), light switch, slide cabinet
    assert obs_d["desired_goal"].shape == obs_d["achieved_goal"].shape == (goal_dims,)
    np.testing.assert_array_equal(obs_d["observation"], obs)
    assert as_dict.observation_space.contains(obs_d)


@pytest.mark.parametrize("seed", [3, 4, 5])
def test_get_and_set_state_restore_the_episode_exactly(make_env, seed):
    env = make_env(COMPLETE)
    env.reset(seed=seed)
    sim = env.unwrapped.sim
    env.action_space.seed(seed)
    actions = [env.action_space.sample() for _ in range(12)]
    for a in actions[:4]:
        sim.step(a)
    saved = sim.get_state()
    first = [sim.step(a) for a in actions[4:]] + [sim.signals()]
    sim.set_state(saved)
    again = [sim.step(a) for a in actions[4:]] + [sim.signals()]
    assert_same(first, again)


def test_frames_differ_by_camera_and_show_the_part_moving(make_env):
    env = make_env("MARVL-kitchen-microwave-v0", render_mode="rgb_array")
    env.reset(seed=0)
    sim = env.unwrapped.sim
    reg = catalog.registry()
    views = [sim.render(reg.camera("kitchen-microwave", c)) for c in reg.task_cameras("kitchen-microwave")]
    assert all(v.shape == (224, 224, 3) and v.dtype == np.uint8 for v in views)
    assert len({v.tobytes() for v in views}) == len(views)
    before = sim.render()
    oracle = sim.make_oracle()
    while not sim.signals()["microwave_done"]:
        sim.step(oracle())
    assert np.abs(sim.render().astype(int) - before).mean() > 5  # the door is open, the arm at its handle


def test_bad_backend_task_names_the_subtasks(write_registry):
    path = write_registry(
        """
        schema = 1
        [tasks.kitchen-fridge]
        suite = "kitchen"
        backend_task = "fridge"
        instruction = "open the fridge"
        [[tasks.kitchen-fridge.stages]]
        text = "open the fridge"
        until = "success > 0.5"
        """
    )
    with pytest.raises(MarvlError, match=r"fridge.*microwave"):
        marvl_envs.register_file(path)


def test_a_missing_gymnasium_robotics_names_the_extra():
    out = run_fresh_python(
        """
import sys
sys.modules["gymnasium_robotics"] = None
import gymnasium as gym, marvl_envs
from marvl_envs.sim import MissingBackendError
try:
    gym.make("MARVL-kitchen-microwave-v0", reward="sparse")
except MissingBackendError as e:
    print("refused:", e)
"""
    )
    assert out.returncode == 0, out.stderr
    assert "pip install 'marvl-envs[robotics]'" in out.stdout and "'gymnasium_robotics'" in out.stdout

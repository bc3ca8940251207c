"""The glue (MarvlEnv, VlmReward, vector envs, calibration) on a fake numpy backend: no MuJoCo, no PyBullet.

``tests/fake_sim.py`` adds a backend the way a new suite would (an adapter module, a backend-table entry,
a registry file), so these tests also check that nothing else in the package needs to know about it. The envs
get the fake as injected parts (``MarvlEnv(..., parts=env_parts())``: its registry and backend entry), so this
process's backend table and registry stay as they are; registering it (``register_backend``, ``register_file``,
``gym.make`` by id) is tested in a fresh interpreter.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from fake_sim import env_parts
from gymnasium.utils.env_checker import check_env

from marvl_envs.compose import EnvParts
from marvl_envs.env import MarvlEnv
from marvl_envs.vector import MarvlVectorEnv

TINY = "tiny-random"
TASK = "dot-reach"


@pytest.fixture(scope="module")
def parts() -> EnvParts:
    return env_parts()


@pytest.mark.parametrize("reward", ["sparse", "dense", "marvl", "clip"])
def test_fake_envs_pass_gymnasiums_env_checker(parts, reward):
    env = MarvlEnv(TASK, reward=reward, backbone=TINY, calibration_steps=5, parts=parts)
    try:
        check_env(env, skip_render_check=True)
    finally:
        env.close()


def test_episode_goals_come_from_the_fake_oracle_and_the_stages_advance(parts):
    env = MarvlEnv(TASK, backbone=TINY, reward="marvl", calibration_steps=5, stage_threshold=-1.0, patience=1,
                   parts=parts)  # fmt: skip
    try:
        _, info = env.reset(seed=1)
        assert info["goal_source"] == "episode" and info["episode_goals_reached"] == 2
        oracle = env.sim.make_oracle()
        stages, success = [], False
        for _ in range(40):
            _, _, terminated, truncated, info = env.step(oracle())
            stages.append(info["stage"])
            success |= info["is_success"]
            if terminated or truncated:
                break
        assert success and max(stages) == 1  # the tracker moved to the second stage (threshold -1: at once)
    finally:
        env.close()


def test_the_vector_env_matches_single_envs_step_for_step(parts):
    kw = dict(backbone=TINY, reward="marvl", calibration_steps=5, parts=parts)
    vec = MarvlVectorEnv(num_envs=2, task=TASK, **kw)
    singles = [MarvlEnv(TASK, **kw) for _ in range(2)]
    # a vector env gates with one threshold: the single envs share one calibrator too (stepped in the same order)
    singles[1].reward_model.share_calibrator(singles[0].reward_model)
    try:
        obs_v, _ = vec.reset(seed=[3, 4])
        obs_s = [s.reset(seed=seed)[0] for s, seed in zip(singles, (3, 4), strict=True)]
        np.testing.assert_array_equal(obs_v, np.stack(obs_s))
        rng = np.random.default_rng(0)
        for _ in range(12):  # past the 5 calibration steps
            actions = rng.uniform(-1, 1, (2, 2)).astype(np.float32)
            _, rew_v, _, _, _ = vec.step(actions)
            rew_s = [s.step(a)[1] for s, a in zip(singles, actions, strict=True)]
            np.testing.assert_allclose(rew_v, rew_s, rtol=0, atol=1e-6)
    finally:
        vec.close()
        for s in singles:
            s.close()


def test_cameras_of_the_fake_backend_see_different_pictures(parts):
    top = MarvlEnv(TASK, "top", reward="sparse", render_mode="rgb_array", parts=parts)
    turned = MarvlEnv(TASK, "turned", reward="sparse", render_mode="rgb_array", parts=parts)
    try:
        top.reset(seed=2)
        turned.reset(seed=2)
        a, b = top.render(), turned.render()
        assert a.shape == b.shape == (32, 32, 3) and not np.array_equal(a, b)
    finally:
        top.close()
        turned.close()


def run_with_fake_sim(code: str) -> subprocess.CompletedProcess[str]:
    here = str(Path(__file__).parent)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([here, os.environ.get("PYTHONPATH", "")])}
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, env=env, timeout=300
    )


def test_the_glue_runs_without_any_simulator_imported():
    out = run_with_fake_sim(
        """
        import sys
        from fake_sim import env_parts
        from marvl_envs.env import MarvlEnv
        from marvl_envs.vector import MarvlVectorEnv
        parts = env_parts()
        env = MarvlEnv("dot-reach", backbone="tiny-random", reward="marvl", calibration_steps=3, parts=parts)
        env.reset(seed=0)
        for _ in range(5):
            env.step(env.action_space.sample())
        env.close()
        vec = MarvlVectorEnv(2, task="dot-reach", backbone="tiny-random", calibration_steps=3, parts=parts)
        vec.reset(seed=0)
        vec.step(vec.action_space.sample())
        vec.close()
        print([m for m in ("mujoco", "metaworld", "pybullet", "panda_gym") if m in sys.modules])
        """
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "[]"


def test_one_adapter_one_table_entry_and_a_registry_file_make_ids():
    """Registered (a plugin's way: register_backend, then register_file), the fake has gym ids like any suite."""
    out = run_with_fake_sim(
        """
        import gymnasium as gym
        from fake_sim import BACKEND, install
        from marvl_envs.backends import register_backend
        print(sorted(install()))
        try:
            register_backend(BACKEND)
        except ValueError as e:
            print("refused:", e)
        env = gym.make("MARVL-dot-reach-turned-v0", reward="sparse")
        print(env.reset(seed=0)[0].shape)
        env.close()
        """
    )
    assert out.returncode == 0, out.stderr
    ids, refused, shape = out.stdout.strip().splitlines()[-3:]
    assert ids == str(sorted(["MARVL-dot-reach-v0", "MARVL-dot-reach-top-v0", "MARVL-dot-reach-turned-v0"]))
    assert refused.startswith("refused:") and "already in the table" in refused
    assert shape == "(4,)"

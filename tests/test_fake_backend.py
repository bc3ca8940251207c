"""The glue (MarvlEnv, VlmReward, vector envs, calibration) on a fake numpy backend: no MuJoCo, no PyBullet.

``tests/fake_sim.py`` adds a backend the way a new suite would (an adapter module, a backend-table entry,
a registry file), so these tests also check that nothing else in the package needs to know about it.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from fake_sim import BACKEND, install
from gymnasium.utils.env_checker import check_env

from marvl_envs.errors import MarvlError
from marvl_envs.sim import register_backend

TINY = "tiny-random"
ENV_ID = "MARVL-dot-reach-v0"


@pytest.fixture(scope="module", autouse=True)
def fake_ids() -> list[str]:
    return install()


def test_one_adapter_one_table_entry_and_a_registry_file_make_ids(fake_ids):
    assert set(fake_ids) == {ENV_ID, "MARVL-dot-reach-top-v0", "MARVL-dot-reach-turned-v0"}
    with pytest.raises(MarvlError, match="already in the table"):
        register_backend(BACKEND)


@pytest.mark.parametrize("reward", ["sparse", "dense", "marvl", "clip"])
def test_fake_ids_pass_gymnasiums_env_checker(reward):
    env = gym.make(ENV_ID, reward=reward, backbone=TINY, calibration_steps=5)
    try:
        check_env(env.unwrapped, skip_render_check=True)
    finally:
        env.close()


def test_episode_goals_come_from_the_fake_oracle_and_the_stages_advance():
    env = gym.make(ENV_ID, backbone=TINY, reward="marvl", calibration_steps=5, stage_threshold=-1.0, patience=1)
    try:
        _, info = env.reset(seed=1)
        assert info["goal_source"] == "episode" and info["episode_goals_reached"] == 2
        sim = env.unwrapped.sim
        oracle = sim.make_oracle()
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


def test_the_vector_env_matches_single_envs_step_for_step():
    kw = dict(backbone=TINY, reward="marvl", calibration_steps=5)
    vec = gym.make_vec(ENV_ID, num_envs=2, **kw)
    singles = [gym.make(ENV_ID, **kw) for _ in range(2)]
    # a vector env gates with one threshold: the single envs share one calibrator too (stepped in the same order)
    singles[1].unwrapped.reward_model.share_calibrator(singles[0].unwrapped.reward_model)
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


def test_cameras_of_the_fake_backend_see_different_pictures():
    top = gym.make("MARVL-dot-reach-top-v0", reward="sparse", render_mode="rgb_array")
    turned = gym.make("MARVL-dot-reach-turned-v0", reward="sparse", render_mode="rgb_array")
    try:
        top.reset(seed=2)
        turned.reset(seed=2)
        a, b = top.render(), turned.render()
        assert a.shape == b.shape == (32, 32, 3) and not np.array_equal(a, b)
    finally:
        top.close()
        turned.close()


def test_the_glue_runs_without_any_simulator_imported():
    code = textwrap.dedent(
        """
        import sys
        import gymnasium as gym
        from fake_sim import install
        install()
        env = gym.make("MARVL-dot-reach-v0", backbone="tiny-random", reward="marvl", calibration_steps=3)
        env.reset(seed=0)
        for _ in range(5):
            env.step(env.action_space.sample())
        env.close()
        vec = gym.make_vec("MARVL-dot-reach-v0", num_envs=2, backbone="tiny-random", calibration_steps=3)
        vec.reset(seed=0)
        vec.step(vec.action_space.sample())
        vec.close()
        print([m for m in ("mujoco", "metaworld", "pybullet", "panda_gym") if m in sys.modules])
        """
    )
    here = str(Path(__file__).parent)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([here, os.environ.get("PYTHONPATH", "")])}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == "[]"

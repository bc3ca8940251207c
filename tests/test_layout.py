"""Task layouts: a hidden Meta-World goal comes with one layout for every episode (the paper's protocol, as
Meta-World's goal-hidden envs and FuRL have it); ``layout_seed`` pins it; ``layout="episode"`` draws anew."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import marvl_envs  # noqa: F401  (registers the ids)
from marvl_envs.env import layout_for
from marvl_envs.errors import MarvlError

pytest.importorskip("metaworld")
REACH = "MARVL-reach-v0"


def goal_of(env: gym.Env) -> np.ndarray:
    """Where the (hidden) goal is: the backend's own goal, not what the agent sees."""
    return np.array(env.unwrapped.sim.env._target_pos, dtype=float)


def test_hidden_goal_keeps_one_layout_until_the_next_seed():
    env = gym.make(REACH, reward="sparse")
    try:
        assert env.unwrapped.layout == "fixed"
        obs, _ = env.reset(seed=0)
        first = goal_of(env)
        assert np.all(obs[-3:] == 0.0)  # hidden from the agent
        for _ in range(3):  # unseeded resets: the same task every episode
            env.reset()
            np.testing.assert_array_equal(goal_of(env), first)
        env.reset(seed=1)  # a new seed: a new (again fixed) layout
        second = goal_of(env)
        assert not np.allclose(second, first)
        env.reset()
        np.testing.assert_array_equal(goal_of(env), second)
    finally:
        env.close()


def test_layout_seed_pins_the_layout_whatever_the_reset_seed():
    # the training env and its evaluation env (other reset seeds) must see the same task
    train, evaluate = gym.make(REACH, reward="sparse", layout_seed=7), gym.make(REACH, reward="dense", layout_seed=7)
    try:
        train.reset(seed=0)
        goals = {tuple(goal_of(train))}
        for seed in (10_000, 10_001):
            evaluate.reset(seed=seed)
            goals.add(tuple(goal_of(evaluate)))
        assert len(goals) == 1
        other = gym.make(REACH, reward="sparse", layout_seed=8)
        other.reset(seed=0)
        assert tuple(goal_of(other)) not in goals
        other.close()
    finally:
        train.close()
        evaluate.close()


def test_episode_layout_and_visible_goal_draw_a_new_layout_every_episode():
    for kwargs in ({"layout": "episode"}, {"goal_observation": "visible"}):
        env = gym.make(REACH, reward="sparse", **kwargs)
        try:
            assert env.unwrapped.layout == "episode"
            env.reset(seed=0)
            goals = {tuple(goal_of(env))}
            for _ in range(3):
                env.reset()
                goals.add(tuple(goal_of(env)))
            assert len(goals) == 4
        finally:
            env.close()


def test_layout_for_says_what_make_builds_without_building_it():
    assert layout_for(REACH) == "fixed"
    assert layout_for(REACH, "visible") == "episode"
    assert layout_for(REACH, "visible", "fixed") == "fixed"
    assert layout_for("MARVL-panda-reach-v0") == "episode"  # Panda-Gym's goal is observed: new goals each episode
    with pytest.raises(MarvlError, match="env id"):
        layout_for("MARVL-nope-v0")


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"layout": "fixd"}, "unknown layout 'fixd'"),
        ({"layout": "episode", "layout_seed": 3}, 'layout="episode"'),
        ({"layout_seed": "3"}, "expected an integer seed"),
        ({"layout_seed": True}, "expected an integer seed"),
        ({"layout_seed": -1}, r"\[0, 2\*\*31 - 1\)"),
    ],
)
def test_bad_layout_options_are_refused_naming_them(kwargs, message):
    with pytest.raises(MarvlError, match=message):
        gym.make(REACH, reward="sparse", **kwargs)


@pytest.mark.usefixtures("torch_first")
def test_calibration_is_keyed_by_the_layout():
    # theta measured on one fixed layout is not the threshold of per-episode layouts, nor of another seed's
    keys = {}
    for name, kwargs in {"fixed7": {"layout_seed": 7}, "fixed8": {"layout_seed": 8}, "episode": {"layout": "episode"},
                         "fixed": {}}.items():  # fmt: skip
        env = gym.make(REACH, backbone="tiny-random", **kwargs)
        keys[name] = dict(env.unwrapped.reward_model.calibration_key().params)
        env.close()
    assert keys["fixed7"]["layout"] == "fixed:7" and keys["fixed8"]["layout"] == "fixed:8"
    assert keys["fixed"]["layout"] == "fixed"
    assert "layout" not in keys["episode"]  # files made before layouts existed (per-episode) stay valid


def test_camera_evaluation_runs_the_policy_on_its_training_layout(tmp_path, monkeypatch):
    # `marvl evaluate --layout-seed N`: every camera's episodes show the task the policy trained on
    from stable_baselines3 import SAC

    from marvl_envs.policy_eval import evaluate_on_cameras

    env = gym.make(REACH, reward="sparse", layout_seed=3)
    SAC("MlpPolicy", env, learning_starts=0, buffer_size=10, seed=0).save(tmp_path / "policy.zip")
    env.close()
    seen = []
    original = gym.make

    def recording_make(env_id, **kwargs):
        made = original(env_id, **kwargs)
        seen.append((env_id, made.unwrapped.layout, made.unwrapped.layout_seed))
        return made

    monkeypatch.setattr(gym, "make", recording_make)
    results = evaluate_on_cameras(tmp_path / "policy.zip", REACH, episodes=1, reward="sparse", layout_seed=3)
    assert len(seen) == len(results) and all((layout, seed) == ("fixed", 3) for _, layout, seed in seen)
    assert all(0.0 <= r["success_rate"] <= 1.0 for r in results.values())


def test_sub_envs_keep_their_own_fixed_layouts_unless_layout_seed_is_given():
    from marvl_envs.sb3 import make_sb3_vec_env

    for options, shared in (({}, False), ({"layout_seed": 4}, True)):
        venv = make_sb3_vec_env(REACH, n_envs=2, seed=0, reward="sparse", **options)
        try:
            venv.reset()
            first, second = (goal_of(env) for env in venv.envs)
            assert np.array_equal(first, second) == shared
        finally:
            venv.close()

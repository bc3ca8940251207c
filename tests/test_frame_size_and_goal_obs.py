"""gym.make's frame size ("auto" from the encoder's input size, validated) and Meta-World's goal observation."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import marvl_envs  # noqa: F401 - registers the ids
from marvl_envs.env import MAX_IMAGE_SIDE, check_image_size, resolve_image_size
from marvl_envs.errors import MarvlError

DRAWER, PANDA = "MARVL-drawer-open-v0", "MARVL-panda-reach-v0"


class _Encoder:
    def __init__(self, input_size: int | None) -> None:
        self.input_size = input_size


@pytest.mark.parametrize(
    ("requested", "input_size", "expected"),
    [
        (None, 64, (128, 128)),  # mini: twice its input
        (None, 224, (224, 224)),  # CLIP ViT-B-32: capped at the suite's size, not 448
        (None, None, (224, 224)),  # an encoder that takes any size, or no encoder (sparse / dense)
        ((96, 80), 64, (96, 80)),  # the user's size always wins
    ],
)
def test_auto_frame_size_rule(requested, input_size, expected):
    assert resolve_image_size(requested, (224, 224), _Encoder(input_size)) == expected


@pytest.mark.parametrize(
    ("value", "expected"), [("auto", None), (None, None), (64, (64, 64)), ((48, 96), (48, 96)), ([32, 32], (32, 32))]
)
def test_image_size_forms(value, expected):
    assert check_image_size(value) == expected


@pytest.mark.parametrize(
    ("value", "named"),
    [
        ((0, 0), "0"),
        ((-1, -1), "-1"),
        ((64.7, 64), "64.7"),
        ((MAX_IMAGE_SIDE + 1, 64), str(MAX_IMAGE_SIDE + 1)),
        ((10000, 10000), "10000"),
        ((True, 64), "True"),
        ("big", "big"),
        ((64, 64, 3), "(64, 64, 3)"),
    ],
)
def test_bad_image_size_is_refused_at_make_naming_the_value(value, named):
    with pytest.raises(MarvlError, match="image_size") as err:
        gym.make(DRAWER, reward="sparse", image_size=value)
    assert named in str(err.value) and "16" in str(err.value)


def test_env_renders_at_the_auto_size_and_the_given_size(torch_first):
    auto = gym.make(DRAWER, backbone="tiny-random", render_mode="rgb_array")  # 64 px tower -> 128 px frames
    sparse = gym.make(DRAWER, reward="sparse", render_mode="rgb_array")
    given = gym.make(DRAWER, backbone="tiny-random", image_size=(48, 80), render_mode="rgb_array")
    try:
        for env, shape in ((auto, (128, 128, 3)), (sparse, (224, 224, 3)), (given, (48, 80, 3))):
            env.reset(seed=0)
            env.step(env.action_space.sample())
            assert env.render().shape == shape
    finally:
        for env in (auto, sparse, given):
            env.close()


def test_goal_is_hidden_by_default_and_the_expert_still_succeeds():
    """Hidden: obs[-3:] is zero for the agent, but the backend (and its scripted expert) still sees the goal."""
    hidden = gym.make("MARVL-reach-v0", reward="sparse")
    visible = gym.make("MARVL-reach-v0", reward="sparse", goal_observation="visible")
    try:
        obs_h, _ = hidden.reset(seed=3)
        obs_v, _ = visible.reset(seed=3)
        assert np.array_equal(obs_h[-3:], np.zeros(3, np.float32))
        assert not np.allclose(obs_v[-3:], 0.0)
        np.testing.assert_array_equal(obs_h[:-3], obs_v[:-3])  # only the goal entries differ
        expert = hidden.unwrapped.sim.make_oracle()
        for _ in range(200):
            obs_h, _, _, _, info = hidden.step(expert())
            assert np.array_equal(obs_h[-3:], np.zeros(3, np.float32))
            if info["is_success"]:
                break
        assert info["is_success"], "the scripted expert must still reach the hidden goal"
    finally:
        hidden.close()
        visible.close()


def test_goal_observation_choices_are_checked():
    with pytest.raises(MarvlError, match="goal_observation"):
        gym.make(DRAWER, reward="sparse", goal_observation="secret")
    with pytest.raises(MarvlError, match="Panda"):
        gym.make(PANDA, reward="sparse", goal_observation="hidden")
    env = gym.make(PANDA, reward="sparse", goal_observation="visible")  # Panda's goal stays observable
    env.close()


def test_limit_threads_caps_every_pool(monkeypatch):
    import os

    from marvl_envs.threads import THREAD_VARS, limit_threads

    for var in (*THREAD_VARS, "XLA_FLAGS"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=true --xla_dump_to=/tmp/x")
    limit_threads(1)
    assert all(os.environ[v] == "1" for v in THREAD_VARS)
    flags = os.environ["XLA_FLAGS"].split()
    assert "--xla_dump_to=/tmp/x" in flags  # the user's other XLA flags survive
    assert "--xla_cpu_multi_thread_eigen=false" in flags and "--xla_cpu_multi_thread_eigen=true" not in flags
    with pytest.raises(ValueError, match="limit_threads"):
        limit_threads(0)

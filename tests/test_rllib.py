"""Ray RLlib trains on a MARVL id string: one PPO iteration on 2 env runners x 2 envs, local Ray, 2 CPUs.

Needs ``ray[rllib]`` (which pins gymnasium 1.2.2), so it runs in its own pass of ``scripts/test.sh``
against an overlay (``PYTHONPATH=.venv/rllib-overlay pytest -m rllib tests/test_rllib.py``); the main
run, without ray, skips it at import.
"""

from __future__ import annotations

import os
import sys
from typing import Any

import pytest

pytest.importorskip("ray.rllib", reason="ray[rllib] is not installed (scripts/test.sh runs this in its RLlib pass)")

import ray
from ray.rllib.algorithms.ppo import PPOConfig

from marvl_envs.rllib import MarvlMetricsCallback

pytestmark = pytest.mark.rllib

EPISODE_STEPS = 10
# per layout: each sub-env draws its own fixed layout (reach's hidden goal), and a threshold is used only on the
# layout it was measured on, so each sub-env's first episode (10 steps) calibrates and its second is gated
CALIBRATION_STEPS = 10


def describe_runner(runner: Any) -> dict[str, Any]:
    """What one env runner built: its process, vector env, sub-envs and their encoders (runs in the runner)."""
    vector = runner.env.unwrapped
    subs = getattr(vector, "envs", [])
    return {
        "pid": os.getpid(),
        "vector": type(vector).__name__,
        "num_envs": vector.num_envs,
        "modes": {sub.mode.name for sub in subs},
        "backbones": {sub.reward_model.encoder.spec for sub in subs},
        "encoders": len({id(sub.reward_model.encoder) for sub in subs}),
        "image_sizes": {tuple(sub.image_size) for sub in subs},
    }


@pytest.fixture
def local_ray() -> Any:
    # address="local": a fresh cluster of our own even if another one runs on this machine
    ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False)
    # the runners cannot import this test module, so describe_runner travels by value
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    try:
        yield
    finally:
        ray.shutdown()


def test_ppo_trains_on_two_env_runners_with_the_batched_marvl_env(local_ray: Any) -> None:
    config = (
        PPOConfig()
        .environment(
            "marvl_envs:MARVL-reach-v0",
            env_config={
                "backbone": "mini",
                "image_size": 32,
                "max_episode_steps": EPISODE_STEPS,
                "calibration_steps": CALIBRATION_STEPS,
            },
        )
        .env_runners(num_env_runners=2, num_envs_per_env_runner=2, gym_env_vectorize_mode="vector_entry_point")
        # 80 steps = 20 per sub-env = 2 episodes each, 1 small epoch: the iteration is about the plumbing
        .training(train_batch_size_per_learner=80, minibatch_size=40, num_epochs=1)
        .callbacks(MarvlMetricsCallback)
    )
    algo = config.build_algo()
    try:
        result = algo.train()
        runners = algo.env_runner_group.foreach_env_runner(describe_runner, local_env_runner=False)
    finally:
        algo.stop()

    # the runners built MARVL's batched vector env in two processes, neither of them this one
    assert len(runners) == 2
    assert len({r["pid"] for r in runners} | {os.getpid()}) == 3
    for runner in runners:
        assert runner["vector"] == "MarvlVectorEnv"
        assert runner["num_envs"] == 2
        assert runner["modes"] == {"marvl"}
        assert runner["backbones"] == {"mini"}
        assert runner["encoders"] == 1  # one encoder per runner, shared by its sub-envs
        assert runner["image_sizes"] == {(32, 32)}

    env_runners = result["env_runners"]
    assert env_runners["num_env_steps_sampled"] >= 80
    assert env_runners["num_episodes"] >= 4
    assert env_runners["episode_len_mean"] == EPISODE_STEPS
    # MARVL's diagnostics from info, per episode
    assert 0.0 <= env_runners["marvl/success_rate"] <= 1.0
    assert env_runners["marvl/stage"] >= 0
    # each runner's first episodes fall in its calibration window, its later ones are gated by a threshold
    assert 0.0 < env_runners["marvl/calibrating"] < 1.0
    assert -1.0 <= env_runners["marvl/theta"] <= 1.0
    assert 0.0 <= env_runners["marvl/r_vlm"] <= 1.0
    assert -1.0 <= env_runners["marvl/goal_similarity"] <= 1.0
    # the learner updated on what the runners sampled
    assert result["learners"]["default_policy"]["num_module_steps_trained"] > 0


def load_example() -> Any:
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "examples" / "rllib_train.py"
    spec = importlib.util.spec_from_file_location("rllib_train", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.mark.parametrize("runners", [0, 1, 2, 4])
def test_example_sac_config_has_the_paper_settings(runners: int) -> None:
    from ray.rllib.algorithms.dqn.dqn import calculate_rr_weights

    example = load_example()
    args = example.parse_args(["--algo", "sac", "--runners", str(runners), "--envs-per-runner", "2"])
    config = example.build_config(args)
    assert (config.actor_lr, config.critic_lr, config.alpha_lr) == (3e-4, 3e-4, 3e-4)
    assert (config.train_batch_size_per_learner, config.tau, config.gamma) == (256, 0.005, 0.99)
    assert config.target_entropy == -4 / 2  # reach's action space is 4-d
    assert config.model_config["fcnet_hiddens"] == [256, 256]
    assert config.replay_buffer_config["type"] == "EpisodeReplayBuffer"
    assert config.num_steps_sampled_before_learning_starts == 10_000
    assert config.env == "marvl_envs:MARVL-reach-v0"
    assert config.gym_env_vectorize_mode == "vector_entry_point"
    assert config.callbacks_class is MarvlMetricsCallback
    # one update of 256 per sampled env step: RLlib's round robin stores once, then trains once per step sampled
    sampled_per_round = config.get_rollout_fragment_length() * 2 * max(runners, 1)
    assert calculate_rr_weights(config) == [1, sampled_per_round]


def test_example_refuses_an_unknown_id() -> None:
    example = load_example()
    with pytest.raises(SystemExit):
        example.parse_args(["--env", "MARVL-rech-v0"])


@pytest.mark.parametrize("mode", ["sync", "vector_entry_point"])
def test_callback_warns_when_the_runner_env_is_not_the_batched_one(mode: str, caplog: Any) -> None:
    import gymnasium as gym

    # what RLlib's runner passes to on_environment_created: its vector env, unwrapped
    env = gym.make_vec("MARVL-reach-v0", num_envs=2, vectorization_mode=mode, reward="sparse")
    try:
        with caplog.at_level("WARNING", logger="marvl_envs.rllib"):
            MarvlMetricsCallback().on_environment_created(env_runner=None, env=env.unwrapped)
    finally:
        env.close()
    warned = [r.getMessage() for r in caplog.records if r.name == "marvl_envs.rllib"]
    if mode == "sync":
        assert len(warned) == 1 and 'gym_env_vectorize_mode="vector_entry_point"' in warned[0]
    else:
        assert warned == []

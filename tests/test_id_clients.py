"""Other RL libraries use a MARVL id unchanged: TorchRL's ``GymEnv(id)`` and skrl's ``wrap_env`` on ``gym.make_vec``.

What each needs from us: TorchRL passes ``frameskip=`` and drops it only on a TypeError naming it; ``import
torchrl.envs`` imports mujoco before marvl_envs sets MUJOCO_GL; skrl's wrapper renders through the vector
env's ``call("render")`` (the Sync/AsyncVectorEnv interface, compared here with Gymnasium's SyncVectorEnv).
TorchRL and skrl are in the dev extra: a missing one fails these tests rather than skipping them.
"""

from __future__ import annotations

import importlib.util
import json
import textwrap

import gymnasium as gym
import numpy as np
import pytest
from conftest import run_fresh_python

from marvl_envs.errors import UnknownChoiceError
from marvl_envs.vector import MarvlVectorEnv

ENV_ID = "MARVL-reach-v0"
N = 2


def require(module: str) -> None:
    assert importlib.util.find_spec(module) is not None, f"{module} is not installed: pip install -e '.[dev]'"


# --- TorchRL -----------------------------------------------------------------------------------------------------


def test_torchrl_gymenv_on_an_id_after_torchrl_imported_mujoco() -> None:
    require("torchrl")
    # a fresh interpreter: the client's import order (torchrl first, so mujoco picks its GL backend before
    # marvl_envs sets MUJOCO_GL) can't be recreated in this process, which imported marvl_envs first
    code = textwrap.dedent(
        f"""
        import json, sys
        import torchrl.envs
        from torchrl.envs import GymEnv
        assert "mujoco" in sys.modules and "marvl_envs" not in sys.modules, "the import order under test"
        import marvl_envs

        env = GymEnv({ENV_ID!r}, reward="sparse", from_pixels=True, pixels_only=False)
        td = env.rollout(5)
        pixels = td["next", "pixels"].numpy()
        skip = GymEnv({ENV_ID!r}, reward="sparse", frame_skip=2)
        out = {{
            "batch": list(td.batch_size),
            "keys": sorted("/".join(k) if isinstance(k, tuple) else k for k in td.keys(True, True)),
            "obs": list(td["observation"].shape),
            "action": list(td["action"].shape),
            "reward": list(td["next", "reward"].shape),
            "pixels": list(pixels.shape),
            "pixels_vary": float(pixels.std()),
            "wrapper_frame_skip": [env.wrapper_frame_skip, skip.wrapper_frame_skip],
            "skip_rollout": list(skip.rollout(3)["observation"].shape),
        }}
        print("RESULT", json.dumps(out))
        """
    )
    result = run_fresh_python(code)
    assert result.returncode == 0, result.stderr[-4000:]
    out = json.loads(result.stdout.split("RESULT ", 1)[1])
    assert out["batch"] == [5]
    expected = {"action", "done", "terminated", "truncated", "observation", "pixels"}
    expected |= {f"next/{k}" for k in ("done", "terminated", "truncated", "observation", "pixels", "reward")}
    assert set(out["keys"]) == expected, out["keys"]
    assert (out["obs"], out["action"], out["reward"]) == ([5, 39], [5, 4], [5, 1])
    assert out["pixels"] == [5, 224, 224, 3] and out["pixels_vary"] > 1.0  # a real frame, not a blank buffer
    # frameskip was dropped from gym.make (our TypeError) and done by TorchRL's wrapper instead
    assert out["wrapper_frame_skip"] == [1, 2] and out["skip_rollout"] == [3, 39]


def test_torchrl_gymenv_unknown_option_raises_a_type_error() -> None:
    require("torchrl")
    from torchrl.envs import GymEnv

    with pytest.raises(TypeError, match="unexpected keyword argument 'rewrd'") as exc:
        GymEnv(ENV_ID, reward="sparse", rewrd="dense")
    assert isinstance(exc.value, UnknownChoiceError) and isinstance(exc.value, ValueError)
    assert "reward" in str(exc.value).split("valid choices (closest first): ", 1)[1].split(",")[0]


def test_gym_make_unknown_option_is_the_type_error_torchrl_matches() -> None:
    with pytest.raises(TypeError) as exc:
        gym.make(ENV_ID, reward="sparse", frameskip=4)
    # the text TorchRL's GymEnv looks for (torchrl.envs.libs.gym.ACCEPTED_TYPE_ERRORS["frame_skip"])
    assert "unexpected keyword argument 'frameskip'" in str(exc.value)
    assert str(exc.value).startswith("MarvlEnv.__init__() got an unexpected keyword argument 'frameskip'; ")
    assert isinstance(exc.value, UnknownChoiceError)


# --- skrl --------------------------------------------------------------------------------------------------------


def skrl_rollout(steps: int, **kwargs: object) -> None:
    require("skrl")
    import torch
    from skrl.envs.wrappers.torch import wrap_env

    venv = gym.make_vec(ENV_ID, num_envs=N, vectorization_mode="vector_entry_point", render_mode="rgb_array", **kwargs)
    env = wrap_env(venv)
    try:
        assert isinstance(venv.unwrapped, MarvlVectorEnv) and env.num_envs == N
        obs, _ = env.reset()
        assert obs.shape == (N, 39)
        venv.action_space.seed(0)
        for _ in range(steps):
            actions = torch.as_tensor(venv.action_space.sample())
            obs, reward, terminated, truncated, _ = env.step(actions)
            assert obs.shape == (N, 39) and reward.shape == terminated.shape == truncated.shape == (N, 1)
            assert torch.isfinite(reward).all()
            frames = env.render()  # skrl's trainers call this every step: MarvlVectorEnv.call("render")
            side = 128 if kwargs.get("backbone") == "mini" else 224  # image_size "auto": 2x mini's 64 px input
            assert len(frames) == N and all(f.shape == (side, side, 3) for f in frames)
    finally:
        env.close()


def test_skrl_wraps_a_marvl_vector_env() -> None:
    skrl_rollout(3, reward="sparse")


@pytest.mark.expensive  # ~24 s alone (torch + open_clip import, the encoder), ~16 s after the other tests
def test_skrl_wraps_a_marvl_vector_env_with_a_vlm_reward(torch_first) -> None:
    # the batched-encoder path (mini: offline and small); 3 calibration steps, so the gate opens within the run
    skrl_rollout(5, backbone="mini", calibration_steps=3)


# --- MarvlVectorEnv.call / get_attr / set_attr, against Gymnasium's SyncVectorEnv ---------------------------------


@pytest.fixture(scope="module")
def vector_pair():
    """Our vector env and Gymnasium's SyncVectorEnv on the same id, both reset with the same seed."""
    envs = {
        mode: gym.make_vec(ENV_ID, num_envs=N, vectorization_mode=mode, reward="sparse", render_mode="rgb_array")
        for mode in ("vector_entry_point", "sync")
    }
    for venv in envs.values():
        venv.reset(seed=0)
    assert isinstance(envs["vector_entry_point"].unwrapped, MarvlVectorEnv)
    yield envs["vector_entry_point"], envs["sync"]
    for venv in envs.values():
        venv.close()


def test_get_attr_spec_names_the_id(vector_pair) -> None:
    ours, sync = vector_pair
    specs, sync_specs = ours.get_attr("spec"), sync.get_attr("spec")
    assert isinstance(specs, tuple) and len(specs) == N
    assert [s.id for s in specs] == [s.id for s in sync_specs] == [ENV_ID] * N
    # what gym.make gave each of Gymnasium's sub-envs: the user's kwargs, without the vector-only ones
    assert [s.kwargs for s in specs] == [s.kwargs for s in sync_specs]
    assert [s.max_episode_steps for s in specs] == [s.max_episode_steps for s in sync_specs]


def test_call_render_returns_one_frame_per_sub_env(vector_pair) -> None:
    ours, sync = vector_pair
    frames, sync_frames = ours.call("render"), sync.call("render")
    assert isinstance(frames, tuple) and len(frames) == N
    assert all(f.shape == (224, 224, 3) and f.dtype == np.uint8 for f in frames)
    assert all(np.array_equal(a, b) for a, b in zip(frames, sync_frames, strict=True))  # same seeds, same scenes
    assert all(np.array_equal(a, b) for a, b in zip(frames, ours.render(), strict=True))


def test_call_and_get_attr_semantics_match_sync(vector_pair) -> None:
    ours, sync = vector_pair
    for venv in (ours, sync):
        assert venv.call("render_mode") == venv.get_attr("render_mode") == ("rgb_array",) * N  # attribute: read
        # a method is called with the args, one result per sub-env
        (obs0, _), (obs1, _) = venv.call("reset", seed=7)
        assert obs0.shape == (39,) and np.array_equal(obs0, obs1)  # both sub-envs got seed 7
        with pytest.raises(AttributeError):
            venv.get_attr("no_such_attribute")
    assert ours.get_attr("camera_name") == sync.get_attr("camera_name")  # a property of the sub-env
    for (a, _), (b, _) in zip(ours.call("reset", seed=3), sync.call("reset", seed=3), strict=True):
        assert np.array_equal(a, b)


def test_set_attr_takes_one_value_or_one_per_sub_env(vector_pair) -> None:
    ours, sync = vector_pair
    for venv in (ours, sync):
        venv.set_attr("terminate_on_success", True)
        assert venv.get_attr("terminate_on_success") == (True,) * N
        venv.set_attr("terminate_on_success", [True, False])
        assert venv.get_attr("terminate_on_success") == (True, False)
        with pytest.raises(ValueError, match="length equal to the number of environments"):
            venv.set_attr("terminate_on_success", [True])
        venv.set_attr("terminate_on_success", (False,) * N)
        assert venv.get_attr("terminate_on_success") == (False,) * N
    assert [env.terminate_on_success for env in ours.unwrapped.envs] == [False] * N  # reached the sub-envs

"""An env from parts passed in (``MarvlEnv(..., parts=EnvParts(...))``, issue 33 part 3).

An env built from injected parts (a simulator adapter, an encoder, a reward model, a registry, a backend entry)
steps exactly as ``gym.make`` builds it; parts that do not fit the options are refused naming what is wrong; the
env closes what it built and not what it was given; and nothing process-wide changes.
"""

from __future__ import annotations

import dataclasses
import pickle

import gymnasium as gym
import numpy as np
import pytest
from conftest import assert_same
from fake_sim import BACKEND, DotAdapter, env_parts

from marvl_envs import catalog
from marvl_envs.backends import BACKENDS, SimOptions
from marvl_envs.compose import EnvParts, build_vlm_reward, make_adapter
from marvl_envs.encoders.base import Encoder
from marvl_envs.env import MarvlEnv
from marvl_envs.errors import MarvlError
from marvl_envs.reward.modes import get_mode
from marvl_envs.vector import MarvlVectorEnv

TINY = "tiny-random"


class HashEncoder(Encoder):
    """A torch-free encoder of the caller's own (not in the encoder cache)."""

    def __init__(self) -> None:
        super().__init__(spec="hash", embed_dim=8)

    def _encode_image_batch(self, images: np.ndarray) -> np.ndarray:
        return images.reshape(len(images), -1)[:, :8].astype(np.float32) + 1.0

    def _encode_text_batch(self, texts: list[str]) -> np.ndarray:
        return np.array([[len(t), *map(ord, t[:7].ljust(7))] for t in texts], np.float32)


def run_both(made: gym.Env, injected: MarvlEnv, steps: int = 12) -> None:
    """Same seed, same actions: identical observations, rewards, flags and infos."""
    assert_same(made.reset(seed=5), injected.reset(seed=5), "reset")
    rng = np.random.default_rng(0)
    for t in range(steps):
        action = rng.uniform(-1, 1, injected.action_space.shape).astype(np.float32)
        assert_same(made.step(action), injected.step(action), f"step {t}")


def reach_sim(image_size: tuple[int, int]) -> object:
    reg = catalog.registry()
    return make_adapter(reg.tasks["reach"], reg.camera("reach", None), image_size, "fast", "flat")


def test_an_injected_meta_world_sim_steps_like_gym_make():
    reg = catalog.registry()
    made = gym.make("MARVL-reach-v0", reward="sparse")
    sim = reach_sim(made.unwrapped.image_size)
    injected = MarvlEnv(reg.tasks["reach"], reward="sparse", parts=EnvParts(registry=reg, sim=sim))
    try:
        assert injected.sim is sim and injected.task_spec is reg.tasks["reach"]
        run_both(made, injected)
    finally:
        made.close()
        injected.close()
        sim.close()


@pytest.mark.usefixtures("torch_first")
def test_an_injected_encoder_and_reward_model_reward_like_gym_make():
    from marvl_envs.encoders import clear_encoder_cache
    from marvl_envs.encoders.tiny import TinyRandomEncoder

    kw = dict(reward="marvl", calibration_steps=5)
    made = gym.make("MARVL-reach-v0", backbone=TINY, **kw)
    base = made.unwrapped
    clear_encoder_cache()  # an injected encoder is not the cache's: the cache stays empty
    encoder = TinyRandomEncoder(device="cpu")
    with_encoder = MarvlEnv("reach", **kw, parts=EnvParts(encoder=encoder))
    reg = catalog.registry()
    model = build_vlm_reward(
        task=reg.tasks["reach"], camera=base.camera_spec, frames=base._frame_setup(),
        options=SimOptions("fast", "flat"), encoder=encoder, backbone=TINY, mode=get_mode("marvl"),
        goal_mode=reg.tasks["reach"].goal_mode, calibration=None, overrides={"calibration_steps": 5},
    )  # fmt: skip
    with_model = MarvlEnv("reach", parts=EnvParts(sim=CountingFactory.build, reward_model=model))
    try:
        from marvl_envs.encoders import spec as encoder_spec

        assert not encoder_spec._CACHE
        for env in (with_encoder, with_model):
            assert env.image_size == base.image_size and env.reward_model.encoder is encoder
            assert env.reward_model.calibration_key() == base.reward_model.calibration_key()
        assert with_model.reward_model is model and with_model.mode.name == "marvl"
        assert with_model.sim is CountingFactory.built[-1]
        run_both(made, with_encoder)
        made.close()
        made = gym.make("MARVL-reach-v0", backbone=TINY, **kw)
        run_both(made, with_model)
    finally:
        for env in (made, with_encoder, with_model):
            env.close()


class CountingFactory:
    """A simulator factory of the caller's own (an adapter class's ``build`` is one), keeping what it built."""

    built: list[object] = []  # noqa: RUF012

    @classmethod
    def build(cls, task, suite, camera, image_size, options):
        sim = BACKENDS[suite.backend].adapter_class().build(task, suite, camera, image_size, options)
        cls.built.append(sim)
        return sim


class CountingDot(DotAdapter):
    closed = 0

    def close(self) -> None:
        type(self).closed += 1


def fake_specs():
    reg = env_parts().registry
    assert reg is not None
    task = reg.tasks["dot-reach"]
    return reg, task, reg.suites[task.suite], reg.cameras[task.suite]


def test_the_env_closes_what_it_built_and_not_what_it_was_given():
    _, task, suite, cams = fake_specs()
    given = CountingDot(task, suite, cams["top"], (32, 32))
    env = MarvlEnv(task, reward="sparse", parts=env_parts(sim=given))
    env.reset(seed=0)
    env.close()
    assert CountingDot.closed == 0  # the caller's
    env = MarvlEnv(task, reward="sparse", parts=env_parts(sim=CountingDot.build))
    assert isinstance(env.sim, CountingDot) and env.sim is not given
    env.close()
    assert CountingDot.closed == 1  # built by the env from the factory: the env's
    given.close()
    encoder = HashEncoder()
    made = MarvlEnv(task, reward="marvl", calibration_steps=3, parts=env_parts(encoder=encoder))
    model = made.reward_model
    assert model is not None
    closed = []
    model.close = lambda: closed.append("model")  # type: ignore[method-assign]
    borrowing = MarvlEnv(task, parts=env_parts(sim=CountingDot.build, reward_model=model))
    borrowing.reset(seed=1)
    borrowing.close()
    assert closed == []
    made.close()
    assert closed == ["model"]


def test_building_from_parts_leaves_the_process_wide_tables_as_they_were():
    from marvl_envs.encoders import spec as encoder_spec

    before = (dict(BACKENDS), catalog.registry(), catalog.env_ids(), set(gym.registry), set(encoder_spec._CACHE))
    _, task, suite, cams = fake_specs()
    sim = DotAdapter(task, suite, cams["turned"], (32, 32))
    env = MarvlEnv(task, "turned", reward="marvl", calibration_steps=3, parts=env_parts(sim=sim, encoder=HashEncoder()))
    env.reset(seed=0)
    for _ in range(5):
        env.step(env.action_space.sample())
    env.close()
    after = (dict(BACKENDS), catalog.registry(), catalog.env_ids(), set(gym.registry), set(encoder_spec._CACHE))
    assert after[0] == before[0] and "fake" not in BACKENDS
    assert after[1] is before[1] and "dot-reach" not in catalog.registry().tasks
    assert after[2:] == before[2:]


def test_a_registry_file_of_an_unregistered_backend_loads_against_a_table_of_the_callers():
    from fake_sim import TOML

    from marvl_envs.errors import RegistryError
    from marvl_envs.registry import load_files

    with pytest.raises(RegistryError, match=r"suites\.fake\.backend: expected one of .*got 'fake'"):
        load_files([TOML])  # the process-wide table has no fake backend
    reg = load_files([TOML], backends={**BACKENDS, BACKEND.name: BACKEND})
    assert reg.suites["fake"].backend == "fake" and "fake" not in BACKENDS


def bad_parts(case: str) -> tuple[dict, str]:
    """(MarvlEnv keyword arguments for the fake task, a fragment of the refusal)."""
    reg, task, suite, cams = fake_specs()
    dot = DotAdapter(task, suite, cams["top"], (32, 32))
    other_task = dataclasses.replace(task, name="dot-elsewhere")
    return {
        "sim-task": (dict(parts=env_parts(sim=DotAdapter(other_task, suite, cams["top"], (32, 32)))),
                     "its task is 'dot-elsewhere' (the env's: 'dot-reach')"),
        "sim-camera": (dict(camera="turned", parts=env_parts(sim=dot)), "its camera is 'top' (the env's: 'turned'"),
        "sim-size": (dict(image_size=48, parts=env_parts(sim=dot)), "it renders (32, 32) frames (image_size=(48, 48))"),
        "sim-type": (dict(parts=env_parts(sim="DotAdapter")), "parts.sim: expected a SimAdapter or a factory"),
        "encoder-unused": (dict(parts=env_parts(encoder=HashEncoder())), "reward='sparse' encodes no frames"),
        "encoder-backbone": (dict(reward="marvl", backbone=TINY, parts=env_parts(encoder=HashEncoder())),
                             "backbone='tiny-random' contradicts parts.encoder, whose spec is 'hash'"),
        "encoder-precision": (dict(reward="marvl", precision="bf16", parts=env_parts(encoder=HashEncoder())),
                              "precision='bf16' contradicts parts.encoder, which has precision='fp32'"),
        "backend-name": (dict(parts=EnvParts(registry=reg, backend=BACKENDS["metaworld"])),
                         "parts.backend is the 'metaworld' backend, but suite 'fake' runs on 'fake'"),
        "backend-missing": (dict(parts=EnvParts(registry=reg)), "or pass it to one env as EnvParts(backend=...)"),
        "parts-type": (dict(parts={"sim": dot}), "parts: expected a marvl_envs.compose.EnvParts, got dict"),
    }[case]  # fmt: skip


@pytest.mark.parametrize(
    "case",
    ["sim-task", "sim-camera", "sim-size", "sim-type", "encoder-unused", "encoder-backbone", "encoder-precision",
     "backend-name", "backend-missing", "parts-type"],
)  # fmt: skip
def test_parts_that_do_not_fit_the_options_are_refused(case):
    kwargs, fragment = bad_parts(case)
    kwargs.setdefault("reward", "sparse")
    with pytest.raises(MarvlError) as excinfo:
        MarvlEnv("dot-reach", **kwargs)
    assert fragment in str(excinfo.value)


def test_a_reward_model_that_does_not_fit_is_refused():
    task = fake_specs()[1]
    made = MarvlEnv(task, reward="marvl", calibration_steps=3, parts=env_parts(encoder=HashEncoder()))
    model = made.reward_model
    try:
        cases = [
            (dict(reward="sparse"), "reward='sparse' has no reward model"),
            (dict(reward="clip"), "parts.reward_model computes reward='marvl', not 'clip'"),
            (dict(rho=0.5), "rho: these configure the reward model"),
            (dict(camera="turned"), "its camera is 'top' (the env's: 'turned')"),
            (dict(image_size=48), "its frame setup is"),
        ]
        for kwargs, fragment in cases:
            with pytest.raises(MarvlError) as excinfo:
                MarvlEnv(task, parts=env_parts(sim=DotAdapter.build, reward_model=model), **kwargs)
            assert fragment in str(excinfo.value), (kwargs, str(excinfo.value))
    finally:
        made.close()


def test_an_env_from_parts_does_not_pickle_and_vector_envs_refuse_one_shared_sim():
    _, task, suite, cams = fake_specs()
    dot = DotAdapter(task, suite, cams["top"], (32, 32))
    env = MarvlEnv(task, reward="sparse", parts=env_parts(sim=dot))
    with pytest.raises(MarvlError, match=r"parts passed in \(registry, backend, sim\).*does not pickle"):
        pickle.dumps(env)
    env.close()
    with pytest.raises(MarvlError, match=r"parts\.sim is one object, and 2 sub-envs cannot share it"):
        MarvlVectorEnv(2, task="dot-reach", reward="sparse", parts=env_parts(sim=dot))
    vec = MarvlVectorEnv(2, task="dot-reach", reward="sparse", parts=env_parts(sim=DotAdapter.build))
    assert vec.envs[0].sim is not vec.envs[1].sim
    vec.close()


def test_a_task_spec_of_the_callers_own_is_used_here_only():
    reg = catalog.registry()
    spec = dataclasses.replace(reg.tasks["reach"], instruction="touch the red ball")
    env = MarvlEnv(spec, reward="sparse")
    try:
        assert env.task_spec is spec and catalog.registry().tasks["reach"].instruction != spec.instruction
        with pytest.raises(MarvlError, match="a task spec the registry lacks"):
            pickle.dumps(env)
    finally:
        env.close()
    named = MarvlEnv(reg.tasks["reach"], reward="sparse")  # the registry's own spec pickles by its name
    try:
        copy = pickle.loads(pickle.dumps(named))
        assert copy.task_spec is reg.tasks["reach"]
        copy.close()
    finally:
        named.close()

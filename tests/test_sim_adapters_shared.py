"""The shared adapter bases (issue 33, part 4): ``BackendAdapter`` (built from the checked make options),
``GoalConditionedAdapter`` (Panda-Gym, Fetch) and ``MujocoAdapter`` (Meta-World, Fetch, Kitchen).

What the adapters do is covered by the per-backend tests and the id sweeps; this checks what the bases own:
every table adapter is built from its ``SimOptions`` by the one ``build``, the version string comes from the
table's distributions, the goal-conditioned step's dense reward leaves the backend's reward type alone, and an
adapter constructed directly (not through ``Backend.build``, which refuses a bad option first) still gives a
clear error for an option it cannot interpret. ~10 s.
"""

from __future__ import annotations

import importlib.util
from importlib.metadata import version

import numpy as np
import pytest
from gymnasium import spaces

import marvl_envs  # noqa: F401  (registers the ids)
from marvl_envs import catalog
from marvl_envs.backends import BACKENDS, SimOptions
from marvl_envs.errors import UnknownChoiceError
from marvl_envs.sim.base import BackendAdapter, goal_observation_space

REG = catalog.registry()
SIZE = (32, 32)

needs_panda = pytest.mark.skipif(importlib.util.find_spec("panda_gym") is None, reason="panda-gym not installed")
needs_robotics = pytest.mark.skipif(
    importlib.util.find_spec("gymnasium_robotics") is None, reason="gymnasium-robotics not installed"
)
needs_metaworld = pytest.mark.skipif(importlib.util.find_spec("metaworld") is None, reason="metaworld not installed")


def specs(task: str) -> tuple:
    spec = REG.tasks[task]
    return spec, REG.suites[spec.suite], REG.camera(task, None), SIZE


def test_a_bad_observation_form_is_refused_where_it_is_read():
    space = spaces.Dict(
        {k: spaces.Box(-1.0, 1.0, shape=(3,)) for k in ("observation", "achieved_goal", "desired_goal")}
    )
    assert goal_observation_space(space, "flat").shape == (6,)
    assert set(goal_observation_space(space, "dict").spaces) == set(space.spaces)
    with pytest.raises(UnknownChoiceError, match=r"unknown observation form 'Dict'"):
        goal_observation_space(space, "Dict")


@needs_panda
def test_panda_is_built_from_its_options_and_shares_the_goal_conditioned_step():
    from marvl_envs.sim.goal_conditioned import GoalConditionedAdapter
    from marvl_envs.sim.panda import PandaAdapter

    sim = BACKENDS["panda"].build(
        *specs("panda-push"), SimOptions(observation="dict", pybullet_renderer="tiny-noshadow")
    )
    try:
        assert isinstance(sim, PandaAdapter) and isinstance(sim, GoalConditionedAdapter)
        assert sim.renderer == "tiny-noshadow" and isinstance(sim.observation_space, spaces.Dict)
        assert sim.backend_version() == f"panda-gym {version('panda-gym')}, pybullet {version('pybullet')}"
        sim.reset(0, fresh=True)
        obs, info = sim.step(np.zeros(sim.action_space.shape, np.float32))
        distance = float(np.linalg.norm(obs["achieved_goal"] - obs["desired_goal"]))
        assert sim.dense_reward(info) == pytest.approx(-distance, abs=1e-6)
        assert sim.env.task.reward_type == "sparse"  # put back after the dense reward
    finally:
        sim.close()
    # constructed directly: the renderer keyword is the option; a bad one is refused
    direct = PandaAdapter(*specs("panda-reach"), renderer="tiny-noshadow")
    try:
        assert direct.options.pybullet_renderer == "tiny-noshadow" and direct.renderer == "tiny-noshadow"
    finally:
        direct.close()
    with pytest.raises(UnknownChoiceError, match=r"unknown pybullet_renderer 'opengl'"):
        PandaAdapter(*specs("panda-reach"), SimOptions(pybullet_renderer="opengl"))


@needs_robotics
def test_fetch_and_kitchen_are_built_from_their_options():
    from marvl_envs.sim.fetch import FetchAdapter
    from marvl_envs.sim.goal_conditioned import GoalConditionedAdapter
    from marvl_envs.sim.kitchen import KitchenAdapter
    from marvl_envs.sim.mujoco_frames import MujocoAdapter

    expected = f"gymnasium-robotics {version('gymnasium-robotics')}, mujoco {version('mujoco')}"
    fetch = BACKENDS["fetch"].build(*specs("fetch-push"), SimOptions(render_quality="no-msaa", observation="dict"))
    try:
        assert isinstance(fetch, FetchAdapter)
        assert isinstance(fetch, GoalConditionedAdapter) and isinstance(fetch, MujocoAdapter)
        assert fetch.render_quality == fetch.frames.render_quality == "no-msaa"
        assert isinstance(fetch.observation_space, spaces.Dict)
        assert fetch.backend_version() == expected
        fetch.reset(0, fresh=True)
        obs, info = fetch.step(np.zeros(fetch.action_space.shape, np.float32))
        distance = float(np.linalg.norm(obs["achieved_goal"] - obs["desired_goal"]))
        assert fetch.dense_reward(info) == pytest.approx(-distance, abs=1e-6)
        assert fetch.env.reward_type == "sparse"
        assert fetch.render().shape == (*SIZE, 3)
    finally:
        fetch.close()
    kitchen = BACKENDS["kitchen"].build(*specs("kitchen-microwave"), SimOptions(observation="dict"))
    try:
        assert isinstance(kitchen, KitchenAdapter) and isinstance(kitchen, MujocoAdapter)
        assert isinstance(kitchen.observation_space, spaces.Dict) and kitchen.backend_version() == expected
    finally:
        kitchen.close()
    # constructed directly with a form the adapter cannot read: a clear error, not a silent dict/flat
    with pytest.raises(UnknownChoiceError, match=r"unknown observation form 'Flat'"):
        FetchAdapter(*specs("fetch-reach"), SimOptions(observation="Flat"))
    with pytest.raises(UnknownChoiceError, match=r"unknown observation form 'Flat'"):
        KitchenAdapter(*specs("kitchen-microwave"), SimOptions(observation="Flat"))


@needs_metaworld
def test_metaworld_is_built_from_its_options():
    from marvl_envs.sim.metaworld import MetaWorldAdapter

    sim = BACKENDS["metaworld"].build(*specs("drawer-open"), SimOptions(render_quality="no-msaa"))
    try:
        assert isinstance(sim, MetaWorldAdapter) and isinstance(sim, BackendAdapter)
        assert sim.goal_observation == BACKENDS["metaworld"].goal_observations[0]  # unset: the table's default
        assert sim.render_quality == "no-msaa"
        assert sim.backend_version() == f"metaworld {version('metaworld')}, mujoco {version('mujoco')}"
    finally:
        sim.close()
    with pytest.raises(UnknownChoiceError, match=r"unknown goal_observation 'shown'"):
        MetaWorldAdapter(*specs("drawer-open"), SimOptions(goal_observation="shown"))


def test_every_table_adapter_shares_the_base():
    for entry in BACKENDS.values():
        if entry.name not in ("metaworld", "panda", "fetch", "kitchen"):
            continue  # a test's or plugin's backend
        if any(importlib.util.find_spec(name) is None for name in entry.requires):
            continue
        cls = entry.adapter_class()
        assert issubclass(cls, BackendAdapter), entry.name
        assert "build" not in vars(cls), f"{entry.name}: built by BackendAdapter.build from the checked options"

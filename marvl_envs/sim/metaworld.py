"""Meta-World v3 (MuJoCo) adapter: seeding that works, a correct observation space, upright frames.

Facts about metaworld 3.1.1 this adapter exists to handle:
- ``reset(seed=)`` is ignored; seeding goes through ``env.seed(s)`` with ``seeded_rand_vec = True``.
- Its observation_space bounds are wrong (reset observations fall outside), and it defines
  ``compute_reward``, which makes SB3 treat it as a GoalEnv. We hold it by composition instead.
- Two envs rendering through Gymnasium's shared MujocoRenderer corrupt each other's frames, so
  every adapter owns a ``mujoco.Renderer`` of its own.
- The corner cameras render rotated by 180 degrees (declared as ``rotate`` in the registry).
- Its reset observation is computed before ``mj_forward``, so it shows the previous layout.
- The goal is hidden (zeros) by default. The backend runs goal-observable (its scripted experts read
  the goal from obs[-3:]); ``goal_observation="hidden"`` zeroes those three entries in what the agent
  sees, as Meta-World's hidden-goal benchmark (and the paper's FuRL protocol) does. Every reset draws the
  layout from its seed; a fixed layout (the env's default with a hidden goal) is the env resetting with
  the same seed every episode (``MarvlEnv(layout=...)``), so this adapter keeps Meta-World's task vector
  unfrozen.
"""

from __future__ import annotations

import copy
import os
from collections.abc import Callable
from typing import Any

import numpy as np
from gymnasium import spaces

from marvl_envs.backends import backend
from marvl_envs.errors import unknown_choice
from marvl_envs.sim.metaworld_signals import METAWORLD_SIGNALS, metaworld_signals
from marvl_envs.sim.mujoco_frames import (
    RENDER_SETTINGS,
    MujocoAdapter,
    exact_state,
    free_camera,
    restore_exact_state,
)
from marvl_envs.specs import GOAL_OBSERVATIONS

os.environ.setdefault("MUJOCO_GL", "egl")  # headless; before metaworld first imports mujoco

import mujoco
from metaworld.env_dict import ALL_V3_ENVIRONMENTS

# What Meta-World's reset() and each task's reset_model() keep as attributes of the env for the episode: the goal,
# the object's and hand's start (init_tcp, obj_init_pos, ...; the dense reward and success read them), the task
# vector, the path length and the previous observation. Which ones exist differs per task, so a snapshot takes
# every array and scalar attribute (the constants among them are put back unchanged).
EPISODE_ATTRIBUTE_TYPES = (np.ndarray, np.generic, int, float, type(None))


def episode_attributes(env: Any) -> dict[str, Any]:
    return {k: copy.deepcopy(v) for k, v in vars(env).items() if isinstance(v, EPISODE_ATTRIBUTE_TYPES)}


def metaworld_task_names() -> list[str]:
    return sorted(ALL_V3_ENVIRONMENTS)


class MetaWorldAdapter(MujocoAdapter):
    def _open(self) -> None:
        super()._open()  # MujocoAdapter: the display, render_quality
        # unset: the backend table's default (its first goal observation), the one MarvlEnv's layout follows
        self.goal_observation = self.options.goal_observation or backend("metaworld").goal_observations[0]
        if self.goal_observation not in GOAL_OBSERVATIONS:  # refused by Backend.check_options unless made directly
            raise unknown_choice("goal_observation", self.goal_observation, GOAL_OBSERVATIONS)
        self.env = ALL_V3_ENVIRONMENTS[self.task.backend_task]()  # the registry has checked the task name
        # Unfreeze per-reset task variation and make it follow env.seed() (Meta-World's own recipe for MT1).
        self.env._freeze_rand_vec = False
        self.env._set_task_called = True
        self.env.seeded_rand_vec = True
        # The backend runs goal-observable: the scripted experts read the goal from obs[-3:], and with it
        # hidden (zeros, then clipped to a zero-width box) push, reach, assembly, sweep, ... never succeed.
        # What the agent sees is masked in _agent_obs instead (goal_observation="hidden").
        self.env._partially_observable = False
        self.env.__dict__.pop("sawyer_observation_space", None)  # cached with the hidden-goal bounds
        self.max_episode_steps = int(self.env.max_path_length)
        self.max_rollout_steps = self.max_episode_steps  # Meta-World refuses to step past max_path_length
        backend_space: Any = self.env.observation_space
        dim = backend_space.shape[0]
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(dim,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=self.env.action_space.shape, dtype=np.float32)
        self.signal_names = METAWORLD_SIGNALS
        self._init_frames(self.env.model, self.env.data, self.env.model_name)
        self._obs = np.zeros(dim)
        self._init_obs = np.zeros(dim)
        self._info: dict[str, Any] = {}
        self._steps = 0
        self._seeded = False

    # --- episode -------------------------------------------------------------------------------------------------
    def reset(self, seed: int | None, fresh: bool = False) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is not None:
            self.env.seed(int(seed))
            self._seeded = True
        elif not self._seeded:
            self.env.seed(int(np.random.SeedSequence().generate_state(1)[0] >> 1))
            self._seeded = True
        self.env.reset()
        # Meta-World's reset_model moves bodies via model.body(...).pos without mj_forward, so its
        # reset observation (and a frame rendered now) show the previous layout for several tasks
        # (drawer, dial, faucet, lever, windows). Recompute both from the real state.
        mujoco.mj_forward(self.env.model, self.env.data)
        self.env._prev_obs = self.env._get_curr_obs_combined_no_goal()
        obs = self.env._get_obs()
        self._obs = np.array(obs, dtype=np.float64)
        self._init_obs = self._obs.copy()  # its own array: nothing that edits the current observation moves it
        self._info = self._reset_info()
        self._steps = 0
        return self._agent_obs(), dict(self._info)

    def _reset_info(self) -> dict[str, Any]:
        """The info signals of the reset state: the flags 0 (nothing is done yet) and the distances (obj_to_target)
        as Meta-World's own evaluation computes them, so per-stage progress starts from the real distance, not 0.
        ``evaluate_state`` reads the state, but some tasks cache a scalar on their first call (bin-picking's
        ``_target_to_obj_init``, from the first step's observation): the scalar attributes are put back, so every
        task's rollout stays bit-identical (tests/test_state_rewards.py). Arrays are left alone: some are live views
        into the simulator's data (``init_left_pad`` is ``get_body_com``'s view), which a copy put back would freeze."""
        scalars = {
            k: v for k, v in vars(self.env).items() if v is None or isinstance(v, (bool, int, float, np.generic))
        }
        try:
            _, info = self.env.evaluate_state(self._obs, np.zeros(self.action_space.shape, np.float64))
        finally:
            for name, value in scalars.items():
                setattr(self.env, name, value)
        return {"success": 0.0, "near_object": 0.0, "grasp_success": 0.0, "unscaled_reward": 0.0,
                "obj_to_target": float(info.get("obj_to_target", 0.0))}  # fmt: skip

    def step(self, action: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
        obs, reward, _, _, info = self.env.step(np.asarray(action, dtype=np.float64))
        self._obs = np.asarray(obs, dtype=np.float64)
        self._info = dict(info, dense_reward=float(reward))
        self._steps += 1
        return self._agent_obs(), self._info

    def _agent_obs(self) -> np.ndarray:
        obs = self._obs.astype(np.float32)
        if self.goal_observation == "hidden":
            obs[-3:] = 0.0  # the goal position, as Meta-World's partially observable mode zeroes it
        return obs

    def is_success(self, info: dict[str, Any]) -> bool:
        return bool(info.get("success", 0.0) > 0.5)

    def make_oracle(self) -> Callable[[], np.ndarray]:
        from metaworld.policies import ENV_POLICY_MAP  # Meta-World's scripted expert for every v3 task

        policy: Any = ENV_POLICY_MAP[self.task.backend_task]()  # type: ignore[abstract]
        # a copy: door-open's and door-close's experts edit the observation they are given in place
        # (door-open: pos_door[0] -= 0.05), which shifted the signals read from it (obj_moved by +0.05)
        return lambda: np.clip(policy.get_action(self._obs.copy()), -1.0, 1.0).astype(np.float32)

    def signals(self) -> dict[str, float]:
        return metaworld_signals(self.env, self._obs, self._info, self._init_obs, self._steps)

    # --- state ---------------------------------------------------------------------------------------------------
    def get_state(self) -> dict[str, Any]:
        env = self.env
        return {
            "physics": exact_state(env.model, env.data),  # no mj_forward: mujoco_frames.KINEMATICS
            # reset_model places the episode's bodies and goal site in the model itself, outside the physics state
            "placement": {"body_pos": env.model.body_pos.copy(), "site_pos": env.model.site_pos.copy()},
            "task": episode_attributes(env),
            "rng": env.np_random.bit_generator.state,  # the next unseeded reset's layout
            "obs": self._obs.copy(),
            "init_obs": self._init_obs.copy(),
            "info": dict(self._info),
            "steps": self._steps,
        }

    def set_state(self, state: dict[str, Any]) -> None:
        env = self.env
        env.model.body_pos[:] = state["placement"]["body_pos"]
        env.model.site_pos[:] = state["placement"]["site_pos"]
        for name, value in state["task"].items():
            setattr(env, name, copy.deepcopy(value))
        env.np_random.bit_generator.state = state["rng"]
        restore_exact_state(env.model, env.data, state["physics"])
        self._obs, self._init_obs = state["obs"].copy(), state["init_obs"].copy()
        self._info, self._steps = dict(state["info"]), state["steps"]


__all__ = [
    "EPISODE_ATTRIBUTE_TYPES",
    "RENDER_SETTINGS",
    "MetaWorldAdapter",
    "episode_attributes",
    "free_camera",
    "metaworld_task_names",
]

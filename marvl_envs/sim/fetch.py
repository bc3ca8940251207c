"""Gymnasium-Robotics Fetch (MuJoCo) adapter: Reach, Push, Slide, PickAndPlace with our own upright frames.

The backend env (``gymnasium_robotics``' ``MujocoFetch*Env``, made with no render mode) is held by
composition; frames come from :class:`~marvl_envs.sim.mujoco_frames.MujocoFrames`, as Meta-World's do,
so ``render_quality`` applies. Facts about gymnasium-robotics 1.4.2 this adapter handles:

- The red goal sphere (site ``target0``) is moved to the goal only by the env's ``_render_callback``, which
  its own ``render()`` calls; we render ourselves, so the adapter places it after every reset and
  ``set_state`` (else every frame shows it at its model position, in the air beside the robot's base). That
  callback also runs ``mj_forward``, which changes the next step's warm start: the backend's episodes differ
  (by up to 8 mm within 50 random-action PickAndPlace steps, rendered every step) with and without its own
  rendering. The adapter places the sphere without it, so its episodes are the unrendered backend's, whether
  frames are drawn or not.
- The faint green lines through the gripper are the backend's mocap-target markers; they are drawn as in the
  backend's own frames.
- ``reset(seed=)`` reseeds ``np_random`` and ``_reset_sim`` starts from ``mj_resetData``, so a seeded reset
  does not depend on earlier episodes (no rebuild needed, unlike Panda's PyBullet).
- Its observations are float64; ours are float32: ``flat`` = ``[observation, desired_goal]``, ``dict`` =
  the backend's Dict with float32 Boxes.

Signals (the Panda vocabulary, ``FETCH_SIGNALS``) are computed from the observation the backend returned
(grip site ``robot0:grip``, object site ``object0``, finger joints), so a restored state gives them exactly.
"""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import numpy as np

from marvl_envs.backends import FETCH_GYM_IDS, FETCH_SIGNALS
from marvl_envs.sim.fetch_oracles import fetch_signals, make_fetch_oracle
from marvl_envs.sim.goal_conditioned import GoalConditionedAdapter
from marvl_envs.sim.mujoco_frames import MujocoAdapter, exact_state, restore_exact_state

os.environ.setdefault("MUJOCO_GL", "egl")  # headless; before gymnasium_robotics first imports mujoco

import mujoco


def _make_backend(gym_id: str) -> Any:
    """The unwrapped ``MujocoFetch*Env``, with no render mode: it never renders (no MujocoRenderer GL context)."""
    import contextlib
    import io

    import gymnasium as gym

    with contextlib.redirect_stderr(io.StringIO()):  # its import prints a notice about Adroit envs, which we do not use
        import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    return gym.make(gym_id).unwrapped


class FetchAdapter(GoalConditionedAdapter, MujocoAdapter):
    def _open(self) -> None:
        super()._open()  # MujocoAdapter: the display, render_quality
        self.fetch_task = self._task_name(FETCH_GYM_IDS, "Fetch task")
        self.env = _make_backend(self.task.backend_task)
        self._init_goal_env()
        self.signal_names = FETCH_SIGNALS
        self._init_frames(self.env.model, self.env.data, self.env.fullpath)
        self._target_site = mujoco.mj_name2id(self.env.model, mujoco.mjtObj.mjOBJ_SITE, "target0")

    # --- episode -------------------------------------------------------------------------------------------------
    def _place_target(self) -> None:
        """Put the goal marker (site ``target0``) on the goal, as the backend's ``_render_callback`` does, but
        without its ``mj_forward``: that would change the next step's warm start (see ``mujoco_frames.KINEMATICS``)."""
        model, data = self.env.model, self.env.data
        site = self._target_site
        model.site_pos[site] = self.env.goal - data.xpos[model.site_bodyid[site]]  # its body (floor0) is unrotated
        data.site_xpos[site] = self.env.goal

    def reset(self, seed: int | None, fresh: bool = False) -> tuple[Any, dict[str, Any]]:
        # every reset starts from mj_resetData, so ``fresh`` needs nothing more
        obs, _ = self.env.reset(seed=None if seed is None else int(seed))
        self._place_target()
        return self._start_episode(obs, self.env._is_success(obs["achieved_goal"], obs["desired_goal"]))

    def make_oracle(self) -> Callable[[], np.ndarray]:
        oracle = make_fetch_oracle(self.fetch_task)
        return lambda: oracle(self._obs)

    def signals(self) -> dict[str, float]:
        return fetch_signals(self.fetch_task, self._obs, self._init_obs, self._steps)

    # --- state ---------------------------------------------------------------------------------------------------
    def get_state(self) -> dict[str, Any]:
        return {
            "physics": exact_state(self.env.model, self.env.data),  # no mj_forward: mujoco_frames.KINEMATICS
            "goal": np.array(self.env.goal),
            "obs": {k: v.copy() for k, v in self._obs.items()},
            "init_obs": {k: v.copy() for k, v in self._init_obs.items()},
            "info": dict(self._info),
            "steps": self._steps,
        }

    def set_state(self, state: dict[str, Any]) -> None:
        model, data = self.env.model, self.env.data
        self.env.goal = np.array(state["goal"])
        restore_exact_state(model, data, state["physics"])
        self._place_target()
        self._obs = {k: v.copy() for k, v in state["obs"].items()}
        self._init_obs = {k: v.copy() for k, v in state["init_obs"].items()}
        self._info, self._steps = dict(state["info"]), state["steps"]


__all__ = [
    "FetchAdapter",
]

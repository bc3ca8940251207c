"""The base of the goal-conditioned adapters (Panda-Gym, Gymnasium-Robotics Fetch).

Both backends are ``GoalEnv``-style: a Dict observation (observation / achieved_goal / desired_goal), a
``compute_reward(achieved_goal, desired_goal, info)`` whose ``reward_type`` picks the sparse or the dense
reward, an ``is_success`` info flag and a gymnasium spec that gives the episode length. What the adapters do
with that is the same and lives here: the agent's observation form (``flat``/``dict``,
:func:`~marvl_envs.sim.base.goal_observation_space`), the spaces, the step with the backend's own dense
reward, success, and the episode bookkeeping their signals and states read (``_obs``, ``_init_obs``,
``_info``, ``_steps``). No simulator is imported here.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from gymnasium import spaces

from marvl_envs.errors import unknown_choice
from marvl_envs.sim.base import BackendAdapter, format_goal_observation, goal_observation_space


class GoalConditionedAdapter(BackendAdapter):
    """A goal-conditioned backend env (``self.env``, unwrapped) behind the adapter interface.

    A subclass builds ``self.env`` and then calls :meth:`_init_goal_env`; its ``reset`` returns
    :meth:`_start_episode`. :meth:`_reward_env` is the object whose ``compute_reward`` gives the dense reward."""

    env: Any
    observation: str

    def _task_name(self, gym_ids: Mapping[str, str], label: str) -> str:
        """Our task name (``push``) for this task's backend gym id (``FetchPush-v4``); the registry has checked it
        is one of ``gym_ids``."""
        by_gym_id = {gym_id: name for name, gym_id in gym_ids.items()}
        if self.task.backend_task not in by_gym_id:
            raise unknown_choice(label, self.task.backend_task, by_gym_id, "check backend_task")
        return by_gym_id[self.task.backend_task]

    def _init_goal_env(self) -> None:
        """Episode limits from the backend's gymnasium spec, the agent's spaces, and empty episode state."""
        import gymnasium as gym

        self.max_episode_steps = int(gym.spec(self.task.backend_task).max_episode_steps or 50)
        self.max_rollout_steps = 4 * self.max_episode_steps  # the unwrapped env has no time limit
        self.observation = self.options.observation
        self.observation_space = goal_observation_space(self.env.observation_space, self.observation)
        self.action_space = spaces.Box(-1.0, 1.0, shape=self.env.action_space.shape, dtype=np.float32)
        self._obs: dict[str, np.ndarray] = {}
        self._init_obs: dict[str, np.ndarray] = {}
        self._info: dict[str, Any] = {}
        self._steps = 0

    def _reward_env(self) -> Any:
        """The object with ``compute_reward`` and ``reward_type`` (the env itself; Panda-Gym: its task)."""
        return self.env

    # --- episode -------------------------------------------------------------------------------------------------
    def _format(self, obs: dict[str, np.ndarray]) -> Any:
        return format_goal_observation(obs, self.observation)

    def _start_episode(self, obs: dict[str, np.ndarray], success: bool) -> tuple[Any, dict[str, Any]]:
        """Record the backend's reset observation (and its success flag); what ``reset`` returns."""
        self._obs, self._init_obs = obs, {k: np.array(v) for k, v in obs.items()}
        self._info = {"is_success": bool(success)}
        self._steps = 0
        return self._format(obs), dict(self._info)

    def step(self, action: np.ndarray) -> tuple[Any, dict[str, Any]]:
        obs, _, _, _, info = self.env.step(np.asarray(action, dtype=np.float32))
        self._obs = obs
        self._info = {"is_success": bool(info.get("is_success", False)), "dense_reward": self._dense(obs)}
        self._steps += 1
        return self._format(obs), self._info

    def _dense(self, obs: dict[str, np.ndarray]) -> float:
        """The backend's own dense reward (minus the goal distance; Panda-Gym's flip: the angle distance), as its
        ``*Dense`` envs compute it."""
        source = self._reward_env()
        saved, source.reward_type = source.reward_type, "dense"
        try:
            return float(source.compute_reward(obs["achieved_goal"], obs["desired_goal"], {}))
        finally:
            source.reward_type = saved

    def is_success(self, info: dict[str, Any]) -> bool:
        return bool(info.get("is_success", False))


__all__ = [
    "GoalConditionedAdapter",
]

"""Panda-Gym (PyBullet) adapter: Tiny renderer (headless), flat or dict observations, orbit cameras.

Observations are a flat float32 Box ``[observation, desired_goal]`` by default (what state-based
agents take; a VLM reward cannot be relabelled by HER anyway), or the backend's own Dict form
with ``observation="dict"``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from gymnasium import spaces

from marvl_envs.errors import unknown_choice
from marvl_envs.registry import CameraSpec, SuiteSpec, TaskSpec
from marvl_envs.sim.base import SimAdapter, rotate_upright
from marvl_envs.sim.panda_oracles import (
    PANDA_GYM_IDS,
    PANDA_SIGNALS,
    make_panda_env,
    make_panda_oracle,
    panda_signals,
)

OBSERVATION_FORMS = ("flat", "dict")


class PandaAdapter(SimAdapter):
    def __init__(
        self,
        task: TaskSpec,
        suite: SuiteSpec,
        camera: CameraSpec,
        image_size: tuple[int, int],
        observation: str = "flat",
    ) -> None:
        super().__init__(task, suite, camera, image_size)
        import gymnasium as gym

        by_gym_id = {gym_id: name for name, gym_id in PANDA_GYM_IDS.items()}
        if task.backend_task not in by_gym_id:
            raise unknown_choice("Panda-Gym task", task.backend_task, by_gym_id, "check backend_task")
        if observation not in OBSERVATION_FORMS:
            raise unknown_choice("observation form", observation, OBSERVATION_FORMS)
        self.panda_task = by_gym_id[task.backend_task]
        height, width = image_size
        # Tiny is PyBullet's CPU renderer: works with no display and no GL. make_panda_env also repairs
        # flip (its texture is missing from the panda-gym 3.0.7 wheel; its goal ignores reset(seed=)).
        self._make_env = lambda: (
            make_panda_env(
                self.panda_task, render_mode="rgb_array", renderer="Tiny", render_width=width, render_height=height
            ).unwrapped
        )
        self.env: Any = self._make_env()  # panda_gym's RobotTaskEnv
        self.max_episode_steps = int(gym.spec(task.backend_task).max_episode_steps or 50)
        self.max_rollout_steps = 4 * self.max_episode_steps  # the unwrapped env has no time limit
        self.observation = observation
        backend_space: Any = self.env.observation_space
        if observation == "flat":
            dim = backend_space["observation"].shape[0] + backend_space["desired_goal"].shape[0]
            self.observation_space = spaces.Box(-np.inf, np.inf, shape=(dim,), dtype=np.float32)
        else:
            self.observation_space = spaces.Dict(
                {k: spaces.Box(-np.inf, np.inf, shape=s.shape, dtype=np.float32) for k, s in backend_space.items()}
            )
        self.action_space = spaces.Box(-1.0, 1.0, shape=self.env.action_space.shape, dtype=np.float32)
        self.signal_names = PANDA_SIGNALS[self.panda_task]
        self._obs: dict[str, np.ndarray] = {}
        self._init_obs: dict[str, np.ndarray] = {}
        self._info: dict[str, Any] = {}
        self._steps = 0
        self._dirty = False  # stepped or reset since the simulator was built

    def _format(self, obs: dict[str, np.ndarray]) -> Any:
        if self.observation == "flat":
            return np.concatenate([obs["observation"], obs["desired_goal"]]).astype(np.float32)
        return {k: np.asarray(v, dtype=np.float32) for k, v in obs.items()}

    def reset(self, seed: int | None, fresh: bool = False) -> tuple[Any, dict[str, Any]]:
        if fresh and self._dirty:
            # PyBullet keeps solver/contact caches across panda-gym's resets (neither zeroing velocities
            # nor restoreState clears them), so an episode after another one drifts ~5e-4 from a fresh
            # env's. An explicitly seeded reset rebuilds the simulator to be exactly reproducible.
            self.env.close()
            self.env = self._make_env()
        self._dirty = True
        obs, info = self.env.reset(seed=None if seed is None else int(seed))
        self._obs, self._init_obs = obs, {k: np.array(v) for k, v in obs.items()}
        self._info = {"is_success": bool(info.get("is_success", False))}
        self._steps = 0
        return self._format(obs), dict(self._info)

    def step(self, action: np.ndarray) -> tuple[Any, dict[str, Any]]:
        obs, _, _, _, info = self.env.step(np.asarray(action, dtype=np.float32))
        self._obs = obs
        self._info = {"is_success": bool(info.get("is_success", False)), "dense_reward": self._dense(obs)}
        self._steps += 1
        return self._format(obs), self._info

    def _dense(self, obs: dict[str, np.ndarray]) -> float:
        # panda-gym's own dense reward (negative goal distance; angle distance for flip)
        task = self.env.task
        saved, task.reward_type = task.reward_type, "dense"
        try:
            return float(task.compute_reward(obs["achieved_goal"], obs["desired_goal"], {}))
        finally:
            task.reward_type = saved

    def is_success(self, info: dict[str, Any]) -> bool:
        return bool(info.get("is_success", False))

    def dense_reward(self, info: dict[str, Any]) -> float:
        return float(info.get("dense_reward", 0.0))

    def make_oracle(self) -> Callable[[], np.ndarray]:
        oracle = make_panda_oracle(self.panda_task)
        oracle.reset()
        return lambda: oracle(self.env, self._obs)

    def signals(self) -> dict[str, float]:
        return panda_signals(self.panda_task, self.env, self._obs, self._init_obs, self._steps)

    def render(self, camera: CameraSpec | None = None) -> np.ndarray:
        camera = camera or self.camera
        if camera.kind != "orbit":
            raise ValueError(f"camera {camera.name!r}: Panda-Gym cameras are orbits (target/distance/yaw/pitch)")
        height, width = self.image_size
        frame = self.env.sim.render(
            width=width,
            height=height,
            target_position=np.asarray(camera.target),
            distance=camera.distance,
            yaw=camera.yaw,
            pitch=camera.pitch,
            roll=camera.roll,
        )
        return rotate_upright(np.ascontiguousarray(frame[..., :3], dtype=np.uint8), camera.rotate)

    def get_state(self) -> dict[str, Any]:
        return {
            "state_id": self.env.save_state(),
            "obs": {k: v.copy() for k, v in self._obs.items()},
            "info": dict(self._info),
            "steps": self._steps,
        }

    def set_state(self, state: dict[str, Any]) -> None:
        self.env.restore_state(state["state_id"])
        self._obs, self._info, self._steps = dict(state["obs"]), dict(state["info"]), state["steps"]

    def backend_version(self) -> str:
        from importlib.metadata import version

        return f"panda-gym {version('panda-gym')}, pybullet {version('pybullet')}"

    def close(self) -> None:
        self.env.close()

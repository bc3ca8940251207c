"""A fake simulator backend for glue tests: a dot on a plane, rendered with numpy (no MuJoCo, no PyBullet).

It is also the proof of the architecture's claim: a backend is one ``SimAdapter`` module + one
``marvl_envs.backends.Backend`` entry + registry TOML (``fake_backend/fake.toml``); nothing else in the
package knows about it. :func:`env_parts` passes it to an env (``MarvlEnv(..., parts=env_parts())``) without
changing any process-wide table; ``install()`` registers it (once per process, for the tests of registration
itself) and returns the new env ids.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces

import marvl_envs
from marvl_envs import catalog
from marvl_envs.backends import BACKENDS, Backend, SimOptions, register_backend
from marvl_envs.compose import EnvParts
from marvl_envs.registry import Registry, load_files
from marvl_envs.sim.base import SimAdapter
from marvl_envs.specs import CameraSpec, SuiteSpec, TaskSpec

TOML = Path(__file__).with_name("fake_backend") / "fake.toml"
SIGNALS = frozenset(("success", "dist", "step"))
BACKEND = Backend(
    name="fake",
    label="the fake dot backend",
    adapter="fake_sim:DotAdapter",
    extra="dev",
    requires=("numpy",),
    distributions=("numpy",),
    camera_kinds=("orbit",),
    pose_keys="target/distance/yaw/pitch",
    signals={"dot-reach": SIGNALS},
    oracle="fake_sim.DotAdapter.make_oracle (straight to the goal)",
)
_installed: list[str] = []


class DotAdapter(SimAdapter):
    """A dot moving on [-1, 1]^2 (0.05 per unit action) towards a goal drawn from the episode seed; success
    within 0.1."""

    @classmethod
    def build(
        cls, task: TaskSpec, suite: SuiteSpec, camera: CameraSpec, image_size: tuple[int, int], options: SimOptions
    ) -> DotAdapter:
        return cls(task, suite, camera, image_size)

    def __init__(self, task: TaskSpec, suite: SuiteSpec, camera: CameraSpec, image_size: tuple[int, int]) -> None:
        super().__init__(task, suite, camera, image_size)
        self.observation_space = spaces.Box(-1.0, 1.0, shape=(4,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self.max_episode_steps = 40
        self.max_rollout_steps = 40
        self.signal_names = SIGNALS
        self.pos = np.zeros(2)
        self.goal = np.zeros(2)
        self.steps = 0

    def _obs(self) -> np.ndarray:
        return np.concatenate([self.pos, self.goal]).astype(np.float32)

    def reset(self, seed: int | None, fresh: bool = False) -> tuple[Any, dict[str, Any]]:
        rng = np.random.default_rng(seed)
        # opposite quadrants: the two stages end several steps apart on every seed (goal images must differ)
        self.pos, self.goal, self.steps = rng.uniform(-0.9, -0.3, 2), rng.uniform(0.3, 0.9, 2), 0
        return self._obs(), {}

    def step(self, action: np.ndarray) -> tuple[Any, dict[str, Any]]:
        self.pos = np.clip(self.pos + 0.05 * np.asarray(action, float), -1.0, 1.0)
        self.steps += 1
        dist = float(np.linalg.norm(self.pos - self.goal))
        return self._obs(), {"dist": dist, "success": float(dist < 0.1)}

    def is_success(self, info: dict[str, Any]) -> bool:
        return bool(info["success"])

    def dense_reward(self, info: dict[str, Any]) -> float:
        return -float(info["dist"])

    def signals(self) -> dict[str, float]:
        dist = float(np.linalg.norm(self.pos - self.goal))
        return {"success": float(dist < 0.1), "dist": dist, "step": float(self.steps)}

    def render(self, camera: CameraSpec | None = None) -> np.ndarray:
        """The goal as a green square and the dot as a red one, the plane turned by the camera's yaw."""
        cam = camera or self.camera
        h, w = self.image_size
        frame = np.full((h, w, 3), 40, np.uint8)
        turn = math.radians(cam.yaw or 0.0)
        rot = np.array([[math.cos(turn), -math.sin(turn)], [math.sin(turn), math.cos(turn)]])
        for point, colour in ((self.goal, (0, 200, 0)), (self.pos, (220, 30, 30))):
            x, y = rot @ point
            r, c = int((1 - (y + 1) / 2) * (h - 1)), int((x + 1) / 2 * (w - 1))
            frame[max(0, r - 2) : r + 3, max(0, c - 2) : c + 3] = colour
        return frame

    def make_oracle(self) -> Callable[[], np.ndarray]:
        return lambda: np.clip((self.goal - self.pos) / 0.05, -1, 1).astype(np.float32)

    def get_state(self) -> Any:
        return self.pos.copy(), self.goal.copy(), self.steps

    def set_state(self, state: Any) -> None:
        pos, goal, self.steps = state
        self.pos, self.goal = pos.copy(), goal.copy()


def registry() -> Registry:
    """The built-in registry plus the fake suite, checked against the backend table plus the fake backend; the
    process-wide registry and table are left as they are."""
    return load_files([TOML], base=catalog.registry(), backends={**BACKENDS, BACKEND.name: BACKEND})


def env_parts(**parts: Any) -> EnvParts:
    """The parts that make a fake env without registering anything: its registry and backend entry (+ ``parts``)."""
    return EnvParts(registry=registry(), backend=BACKEND, **parts)


def install() -> list[str]:
    """Register the fake backend and its registry file (once per process); the env ids it adds."""
    if not _installed:
        register_backend(BACKEND)
        _installed.extend(marvl_envs.register_file(TOML))
    return list(_installed)

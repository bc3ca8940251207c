"""The interface every simulator adapter implements.

Only the adapter modules (``marvl_envs.sim.metaworld``, ``.panda``, ``.fetch``, ``.kitchen`` and the MuJoCo
frame helper ``.mujoco_frames`` they share) import a simulator, and they do so when an env is made, never when
``marvl_envs`` is imported.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from typing import Any

import numpy as np
from gymnasium import spaces

from marvl_envs.backends import SimOptions, backend
from marvl_envs.errors import unknown_choice
from marvl_envs.specs import CameraSpec, SuiteSpec, TaskSpec


class SimAdapter(ABC):
    """A backend task behind a uniform, upright-rendering, seedable interface."""

    observation_space: spaces.Space
    action_space: spaces.Box
    max_episode_steps: int
    # how long an oracle rollout for goal images may run (the backend may allow more than an episode)
    max_rollout_steps: int
    signal_names: frozenset[str]

    def __init__(self, task: TaskSpec, suite: SuiteSpec, camera: CameraSpec, image_size: tuple[int, int]) -> None:
        self.task, self.suite, self.camera = task, suite, camera
        self.image_size = image_size

    @classmethod
    def build(
        cls, task: TaskSpec, suite: SuiteSpec, camera: CameraSpec, image_size: tuple[int, int], options: SimOptions
    ) -> SimAdapter:
        """The adapter for the make options (the backend table's ``build`` has checked they apply).

        :class:`BackendAdapter`, the base of every adapter a backend-table entry names, implements this
        (stand-ins such as the render workers' ``RemoteSim`` are built by their owners instead)."""
        raise NotImplementedError(f"{cls.__name__} is not built from make options")

    @abstractmethod
    def reset(self, seed: int | None, fresh: bool = False) -> tuple[Any, dict[str, Any]]:
        """Start an episode; ``seed`` (when given) fixes the backend's initial-state randomness.

        ``fresh``: the episode must not depend on earlier ones (the user seeded this reset).
        """

    @abstractmethod
    def step(self, action: np.ndarray) -> tuple[Any, dict[str, Any]]:
        """Advance one control step; returns (observation, backend info)."""

    @abstractmethod
    def is_success(self, info: dict[str, Any]) -> bool:
        """The backend's own success flag for the last step."""

    @abstractmethod
    def dense_reward(self, info: dict[str, Any]) -> float:
        """The backend's hand-made dense reward for the last step (the paper's Oracle)."""

    @abstractmethod
    def signals(self) -> dict[str, float]:
        """Stage signals (see ``marvl_envs.conditions``) for the current state."""

    @abstractmethod
    def render(self, camera: CameraSpec | None = None) -> np.ndarray:
        """An upright uint8 (H, W, 3) frame from ``camera`` (default: the env's camera)."""

    @abstractmethod
    def make_oracle(self) -> Callable[[], np.ndarray]:
        """A scripted expert for this task: each call returns the action for the current state."""

    def set_camera(self, camera: CameraSpec) -> None:
        self.camera = camera

    @abstractmethod
    def get_state(self) -> Any:
        """A snapshot of the simulator state that :meth:`set_state` restores exactly."""

    @abstractmethod
    def set_state(self, state: Any) -> None: ...

    def backend_version(self) -> str:
        return "unknown"

    def close(self) -> None:  # noqa: B027 - optional hook
        pass


class BackendAdapter(SimAdapter):
    """What every adapter a backend-table entry names shares: it is built from the make options
    ``Backend.check_options`` has already checked (``options``; constructed directly, the defaults) by its
    :meth:`_open`, its dense reward is the one its ``step`` put in the info, and its version string names the
    entry's distributions."""

    def __init__(
        self,
        task: TaskSpec,
        suite: SuiteSpec,
        camera: CameraSpec,
        image_size: tuple[int, int],
        options: SimOptions | None = None,
    ) -> None:
        super().__init__(task, suite, camera, image_size)
        self.options = options or SimOptions()
        self._open()

    @abstractmethod
    def _open(self) -> None:
        """Build the backend env and set the interface's attributes (spaces, episode limits, signal names) from
        ``task``, ``suite`` and ``options``; the constructor's work."""

    @classmethod
    def build(
        cls, task: TaskSpec, suite: SuiteSpec, camera: CameraSpec, image_size: tuple[int, int], options: SimOptions
    ) -> SimAdapter:
        return cls(task, suite, camera, image_size, options)

    def dense_reward(self, info: dict[str, Any]) -> float:
        return float(info.get("dense_reward", 0.0))

    def backend_version(self) -> str:
        """``"<distribution> <version>, ..."`` for the backend's ``distributions`` (what data sets record)."""
        from importlib.metadata import version

        return ", ".join(f"{name} {version(name)}" for name in backend(self.suite.backend).distributions)


OBSERVATION_FORMS = ("flat", "dict")  # the ``observation`` make option of goal-conditioned backends


def goal_observation_space(backend_space: Any, form: str) -> spaces.Space:
    """The agent's space for a goal-conditioned backend's Dict space (observation / achieved_goal / desired_goal):
    ``flat`` = one float32 Box of ``[observation, desired_goal]``; ``dict`` = the same keys as float32 Boxes."""
    if form == "flat":
        dim = backend_space["observation"].shape[0] + backend_space["desired_goal"].shape[0]
        return spaces.Box(-np.inf, np.inf, shape=(dim,), dtype=np.float32)
    if form == "dict":
        return spaces.Dict(
            {k: spaces.Box(-np.inf, np.inf, shape=s.shape, dtype=np.float32) for k, s in backend_space.items()}
        )
    # Backend.check_options refuses it first; this is for an adapter constructed directly
    raise unknown_choice("observation form", form, OBSERVATION_FORMS)


def format_goal_observation(obs: dict[str, np.ndarray], form: str) -> Any:
    """A goal-conditioned backend's observation in the agent's form (see :func:`goal_observation_space`)."""
    if form == "flat":
        return np.concatenate([obs["observation"], obs["desired_goal"]]).astype(np.float32)
    return {k: np.asarray(v, dtype=np.float32) for k, v in obs.items()}


def rotate_upright(frame: np.ndarray, degrees: int) -> np.ndarray:
    """Rotate (never mirror) a frame counter-clockwise by ``degrees`` so its up is up."""
    if degrees % 360 == 0:
        return frame
    return np.ascontiguousarray(np.rot90(frame, k=(degrees // 90) % 4))


__all__ = [
    "OBSERVATION_FORMS",
    "BackendAdapter",
    "SimAdapter",
    "format_goal_observation",
    "goal_observation_space",
    "rotate_upright",
]

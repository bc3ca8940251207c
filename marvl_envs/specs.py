"""The frozen specs a registry file declares: suites, cameras, tasks and their stages.

Plain data (no file parsing, no simulator): adapters, goal images, the reward and the collectors read
these; ``marvl_envs.registry`` loads and validates them from TOML.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from marvl_envs.conditions import Condition
from marvl_envs.progress import ProgressTarget

CAMERA_KINDS = ("named", "pose", "orbit")
GOAL_MODES = ("fixed", "episode")
RENDER_QUALITIES = ("full", "no-msaa", "fast", "decimated")
GOAL_OBSERVATIONS = ("hidden", "visible")  # Meta-World: is obs[-3:] (the goal position) shown
LAYOUTS = ("fixed", "episode")  # one task layout (goal, object positions) for every episode, or a new one each


@dataclass(frozen=True)
class CameraSpec:
    """One camera of a suite. ``kind``: named (a camera in the model), pose (free camera), orbit (PyBullet)."""

    suite: str
    name: str
    kind: str
    model_camera: str | None = None  # named: the camera's name in the MuJoCo model
    rotate: int = 0  # degrees to rotate the rendered frame so it is upright (Meta-World corners: 180)
    position: tuple[float, float, float] | None = None  # pose
    lookat: tuple[float, float, float] | None = None  # pose
    fovy: float | None = None  # pose (degrees); None keeps the model's
    target: tuple[float, float, float] | None = None  # orbit
    distance: float | None = None  # orbit
    yaw: float | None = None  # orbit
    pitch: float | None = None  # orbit
    roll: float = 0.0  # orbit
    source: str = ""

    def pose_dict(self) -> dict[str, Any]:
        """The declared pose as plain data (for manifests and calibration keys)."""
        keys = {
            "named": ("model_camera", "rotate"),
            "pose": ("position", "lookat", "fovy", "rotate"),
            "orbit": ("target", "distance", "yaw", "pitch", "roll", "rotate"),
        }[self.kind]
        pose = {k: getattr(self, k) for k in keys}
        return {"kind": self.kind, **{k: list(v) if isinstance(v, tuple) else v for k, v in pose.items()}}


@dataclass(frozen=True)
class StageSpec:
    """A sub-task: its text, how its end is recognised on an oracle rollout, optional user goal image."""

    text: str
    until: Condition
    goal: Path | None = None
    progress: ProgressTarget | None = None  # how a 0/1 end condition's progress is measured (marvl_envs.progress)


@dataclass(frozen=True)
class SuiteSpec:
    name: str
    backend: str
    default_camera: str
    image_size: tuple[int, int]  # (height, width)
    render_quality: str
    baseline: str
    max_episode_steps: int | None = None  # None: the backend's own episode length
    pybullet_renderer: str = "tiny"  # PyBullet suites: tiny | tiny-noshadow | egl
    source: str = ""


@dataclass(frozen=True)
class TaskSpec:
    name: str
    suite: str
    backend_task: str
    instruction: str
    baseline: str
    stages: tuple[StageSpec, ...]
    cameras: tuple[str, ...] | None  # None: every camera of the suite
    goal_mode: str
    reward: Mapping[str, Any] = field(default_factory=dict)  # per-task overrides
    reward_by_backbone: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    max_episode_steps: int | None = None  # overrides the suite's
    source: str = ""
    tags: tuple[str, ...] = ()  # e.g. "paper": the MARVL paper's Meta-World tasks


__all__ = [
    "CAMERA_KINDS",
    "GOAL_MODES",
    "GOAL_OBSERVATIONS",
    "RENDER_QUALITIES",
    "CameraSpec",
    "StageSpec",
    "SuiteSpec",
    "TaskSpec",
]

"""The composition root: the one place that turns make options into an env's parts.

``MarvlEnv`` checks its options, then asks here for its simulator adapter (through the backend table),
its encoder and its VLM reward. The parts get explicit inputs (task and camera specs, frame setup, a goal
source, an encoder, resolved parameters) and know nothing of the env, so each can be built, tested and
reused alone (the vector env shares one encoder; ``goal_mode="episode"`` gets a scratch simulator from
the factory built here).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

from marvl_envs import catalog
from marvl_envs.backends import SimOptions, backend
from marvl_envs.episode_goals import EpisodeGoals, FixedGoals, GoalSource
from marvl_envs.reward.modes import RewardMode, resolve_params
from marvl_envs.reward.vlm import FrameSetup, VlmReward
from marvl_envs.specs import CameraSpec, TaskSpec

if TYPE_CHECKING:
    from marvl_envs.encoders import Encoder
    from marvl_envs.sim.base import SimAdapter


def make_adapter(
    task: TaskSpec,
    camera: CameraSpec,
    image_size: tuple[int, int],
    render_quality: str,
    observation: str,
    goal_observation: str | None = None,
    pybullet_renderer: str | None = None,
) -> SimAdapter:
    """The sim adapter for a task, from the backend table; imports its simulator only now."""
    suite = catalog.registry().suites[task.suite]
    options = SimOptions(render_quality, observation, goal_observation, pybullet_renderer)
    return backend(suite.backend).build(task, suite, camera, image_size, options)


def build_encoder(
    backbone: str | None, device: str | None = None, precision: str | None = None, runtime: str | None = None
) -> Encoder:
    """The (process-cached) encoder for a backbone spec; torch is imported only now."""
    from marvl_envs.encoders import get_encoder

    return get_encoder(backbone, device=device, precision=precision, runtime=runtime)


def build_goal_source(
    task: TaskSpec, camera: CameraSpec, goal_mode: str, frames: FrameSetup, options: SimOptions
) -> GoalSource:
    if camera.name == "inline" and goal_mode == "fixed":
        goal_mode = "episode"  # no shipped images exist for an inline pose: render them per episode
    if goal_mode == "fixed":
        return FixedGoals(task, camera)

    def scratch() -> SimAdapter:  # captures specs and options only: no reference to the env
        return make_adapter(
            task, camera, frames.image_size, options.render_quality, options.observation,
            pybullet_renderer=options.pybullet_renderer,
        )  # fmt: skip

    return EpisodeGoals(task, camera, scratch)


def build_vlm_reward(
    *,
    task: TaskSpec,
    camera: CameraSpec,
    frames: FrameSetup,
    options: SimOptions,
    encoder: Encoder,
    backbone: str | None,
    mode: RewardMode,
    goal_mode: str,
    calibration: str | os.PathLike[str] | None,
    overrides: Mapping[str, Any],
) -> VlmReward:
    """The VLM reward for a task x camera: registry reward settings layered under ``overrides``."""
    from marvl_envs.encoders import resolve_backbone

    spec = resolve_backbone(backbone)  # the spec as the user named it: calibration files are keyed by it
    # a derived backbone (finetuned:<dir>) takes the registry's reward settings of the backbone it came from
    layers = catalog.registry().reward_layers(task.name, getattr(encoder, "reward_key", spec))
    params = resolve_params(*layers, overrides)
    goals = build_goal_source(task, camera, goal_mode, frames, options)
    return VlmReward(
        task=task, camera=camera, frames=frames, encoder=encoder, backbone=spec, mode=mode, params=params,
        goals=goals, calibration=calibration,
    )  # fmt: skip


__all__ = ["build_encoder", "build_goal_source", "build_vlm_reward", "make_adapter"]

"""Glue between an env, its encoder, its goal images and the numeric reward pipeline.

Builds the stage embeddings once (texts are cached by the encoder; goal images are encoded once,
or once per episode for ``goal_mode="episode"``), owns the calibrator (which survives resets), and
keys calibration files by everything theta depends on.
"""

from __future__ import annotations

import hashlib
import os
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from marvl_envs import catalog
from marvl_envs.goals import GoalError, GoalFrames, image_sha256, load_fixed_goals, oracle_goal_frames
from marvl_envs.reward.calibration import CalibrationKey, load_calibration
from marvl_envs.reward.gating import OnlineCalibrator
from marvl_envs.reward.modes import RewardMode, RewardParams, resolve_params
from marvl_envs.reward.pipeline import RewardPipeline, StageEmbeddings

if TYPE_CHECKING:
    from marvl_envs.encoders import Encoder
    from marvl_envs.env import MarvlEnv


class VlmReward:
    """The VLM part of one env's reward."""

    def __init__(
        self,
        env: MarvlEnv,
        encoder: Encoder,
        backbone: str,
        mode: RewardMode,
        params: RewardParams,
        goal_mode: str,
        goals: GoalFrames | None,
        calibration: str | os.PathLike[str] | None,
    ) -> None:
        self.env, self.encoder, self.backbone, self.mode, self.params = env, encoder, backbone, mode, params
        # what the calibration key reads of the env, kept here so the key still works after close()
        self._keyed = (
            env.task_spec, env.camera_spec, tuple(env.image_size), env.sim_render_quality,
            getattr(env.sim, "renderer", "tiny"),  # PyBullet's renderer: EGL is another picture
        )  # fmt: skip
        self.goal_mode, self.fixed_goals = goal_mode, goals
        task = env.task_spec
        self.texts = [s.text for s in task.stages] if mode.multi_stage else [task.instruction]
        self.n_stages = len(self.texts)
        embedded = encoder.encode_texts([*self.texts, task.baseline])
        self.text_emb, self.baseline_emb = embedded[:-1], embedded[-1]
        self._scratch: Any = None
        self.episode_goals_reached = self.n_stages
        goal_emb = self._encode_goals(goals) if goals is not None else np.zeros_like(self.text_emb)
        if calibration == "auto":  # the file `marvl calibrate` wrote by default for exactly this setup, if any
            from marvl_envs.calibrate import find_calibration

            calibration = find_calibration(self.calibration_key())
        if calibration is not None:
            env_id = f"MARVL-{task.name}-{env.camera_spec.name}-v0"
            theta = load_calibration(calibration, self.calibration_key(), n_stages=self.n_stages, env_id=env_id)
            calibrator = OnlineCalibrator.from_theta(theta, n_steps=params.calibration_steps, quantile=params.quantile)
        else:
            calibrator = OnlineCalibrator(params.calibration_steps, params.quantile, self.n_stages)
        self.pipeline = RewardPipeline(mode, params, self._stage_embeddings(goal_emb), calibrator)

    @classmethod
    def build(
        cls,
        env: MarvlEnv,
        backbone: str | None,
        encoder: Encoder,
        goal_mode: str,
        calibration: str | os.PathLike[str] | None,
        overrides: Mapping[str, Any],
    ) -> VlmReward:
        from marvl_envs.encoders import resolve_backbone

        spec = resolve_backbone(backbone)  # the spec as the user named it: calibration files are keyed by it
        reg, task = catalog.registry(), env.task_spec
        # a derived backbone (finetuned:<dir>) takes the registry's reward settings of the backbone it came from
        params = resolve_params(*reg.reward_layers(task.name, getattr(encoder, "reward_key", spec)), overrides)
        if env.camera_spec.name == "inline" and goal_mode == "fixed":
            goal_mode = "episode"  # no shipped images exist for an inline pose: render them per episode
        goals = load_fixed_goals(task, env.camera_spec) if goal_mode == "fixed" else None
        return cls(env, encoder, spec, env.mode, params, goal_mode, goals, calibration)

    # --- embeddings ------------------------------------------------------------------------------------------------
    def _encode_goals(self, goals: GoalFrames) -> np.ndarray:
        images = list(goals.stages) if self.mode.multi_stage else [goals.stages[-1]]
        return self.encoder.encode_images(np.stack(images))

    def _stage_embeddings(self, goal_emb: np.ndarray) -> StageEmbeddings:
        return StageEmbeddings(texts=self.text_emb, goals=goal_emb, baseline=self.baseline_emb)

    def encode(self, frames: Sequence[np.ndarray]) -> np.ndarray:
        return self.encoder.encode_images(np.stack(list(frames)))

    @property
    def calibrator(self) -> OnlineCalibrator:
        return self.pipeline.calibrator

    def calibration_key(self) -> CalibrationKey:
        """Everything theta depends on; a file made under any other value is stale."""
        task, camera, image_size, render_quality, renderer = self._keyed
        params: dict[str, Any] = {
            "alpha": self.params.alpha,
            "quantile": self.params.quantile,
            "stage_texts": _digest(self.texts + [task.baseline]),
            "camera_pose": _digest([repr(sorted(camera.pose_dict().items()))]),
            "image_size": "x".join(map(str, image_size)),
            "render_quality": render_quality,
            "goal_mode": self.goal_mode,
        }
        if renderer != "tiny":  # keyed only when not Tiny, so files made before the choice existed stay valid
            params["pybullet_renderer"] = renderer
        if self.fixed_goals is not None:
            params["goal_images"] = _digest([image_sha256(g) for g in self.fixed_goals.stages])
        return CalibrationKey(task.name, camera.name, self.backbone, self.mode.name, params)

    # --- episode -------------------------------------------------------------------------------------------------
    def reset(self, first_frame: np.ndarray, episode_seed: int) -> dict[str, Any]:
        if self.goal_mode == "episode":
            self._render_episode_goals(episode_seed)
        self.pipeline.reset(self.encode([first_frame])[0])
        return {
            "stage": 0,
            "n_stages": self.n_stages,
            "theta": None if self.pipeline.theta is None else float(self.pipeline.theta[0]),
            "goal_source": self.goal_mode,
            "episode_goals_reached": self.episode_goals_reached,
        }

    def _render_episode_goals(self, episode_seed: int) -> None:
        if self._scratch is None:
            from marvl_envs.env import make_adapter

            env = self.env
            self._scratch = make_adapter(
                env.task_spec, env.camera_spec, env.image_size, env.sim_render_quality, env.observation_form,
                pybullet_renderer=env.pybullet_renderer,
            )  # fmt: skip
        camera = self.env.camera_spec
        try:
            frames = oracle_goal_frames(self._scratch, self.env.task_spec, episode_seed, [camera])[camera.name]
            self.episode_goals_reached = self.n_stages
        except GoalError:
            # the scripted expert fails on a few seeds of a few tasks: fall back to the shipped images
            # and say so in info["episode_goals_reached"] rather than train on a missing goal
            if self.fixed_goals is None:
                self.fixed_goals = load_fixed_goals(self.env.task_spec, camera)
            frames = self.fixed_goals
            self.episode_goals_reached = 0
        self.pipeline.emb = self._stage_embeddings(self._encode_goals(frames))

    def step(self, embedding: np.ndarray) -> tuple[float, dict[str, Any]]:
        return self.pipeline.step(embedding)

    def close(self) -> None:
        if self._scratch is not None:
            self._scratch.close()
            self._scratch = None
        # break the env <-> reward reference cycle: a closed env is then freed at once by reference counting,
        # not at the next full garbage collection (bench/soak.py saw ~10 MiB per make/close cycle wait for it)
        self.env = None  # type: ignore[assignment]


def _digest(items: Sequence[str]) -> str:
    return hashlib.sha256("\x1f".join(items).encode()).hexdigest()[:16]


__all__ = ["VlmReward"]

"""The VLM part of one env's reward: an encoder, stage texts, a goal source and the numeric pipeline.

Built by the composition root (``marvl_envs.compose``) from explicit parts; it holds no reference to
an env. It builds the stage embeddings once (texts are cached by the encoder; goal images are encoded
once, or once per episode for ``goal_mode="episode"``), owns the calibrator (which survives resets),
and keys calibration files by everything theta depends on.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from marvl_envs.catalog import env_id
from marvl_envs.digest import short_digest
from marvl_envs.goals import GoalFrames, image_sha256
from marvl_envs.reward.calibration import CalibrationKey, find_calibration, load_calibration
from marvl_envs.reward.gating import OnlineCalibrator
from marvl_envs.reward.modes import RewardMode, RewardParams
from marvl_envs.reward.pipeline import RewardPipeline, StageEmbeddings

if TYPE_CHECKING:
    from marvl_envs.encoders import Encoder
    from marvl_envs.episode_goals import GoalSource
    from marvl_envs.specs import CameraSpec, TaskSpec


@dataclass(frozen=True)
class FrameSetup:
    """What the frames the reward sees depend on (besides task and camera): part of the calibration key."""

    image_size: tuple[int, int]
    render_quality: str
    pybullet_renderer: str = "tiny"  # PyBullet's renderer: EGL is another picture
    layout: str = "episode"  # "episode" | "fixed" | "fixed:<seed>": the layouts the frames show


class VlmReward:
    """The VLM part of one env's reward."""

    def __init__(
        self,
        *,
        task: TaskSpec,
        camera: CameraSpec,
        frames: FrameSetup,
        encoder: Encoder,
        backbone: str,
        mode: RewardMode,
        params: RewardParams,
        goals: GoalSource,
        calibration: str | os.PathLike[str] | None,
    ) -> None:
        """``backbone``: the spec as the user named it (calibration files are keyed by it); ``calibration``:
        a ``marvl calibrate`` file, ``"auto"`` (the file ``marvl calibrate`` wrote by default for exactly this
        setup, if any) or None (calibrate online)."""
        self.task, self.camera, self.frames = task, camera, frames
        self.encoder, self.backbone, self.mode, self.params, self.goals = encoder, backbone, mode, params, goals
        self.goal_mode = goals.mode
        self.texts = [s.text for s in task.stages] if mode.multi_stage else [task.instruction]
        self.n_stages = len(self.texts)
        embedded = encoder.encode_texts([*self.texts, task.baseline])
        self.text_emb, self.baseline_emb = embedded[:-1], embedded[-1]
        self.episode_goals_reached = self.n_stages
        # fixed goals are encoded once here; episode goals at a reset that brings new ones (zeros until the first)
        self._episode_goal_frames: GoalFrames | None = None
        goal_emb = self._encode_goals(goals.frames) if goals.frames is not None else np.zeros_like(self.text_emb)
        if calibration == "auto":
            calibration = find_calibration(self.calibration_key())
        if calibration is not None:
            theta = load_calibration(
                calibration, self.calibration_key(), n_stages=self.n_stages, env_id=env_id(task.name, camera.name)
            )
            calibrator = OnlineCalibrator.from_theta(theta, n_steps=params.calibration_steps, quantile=params.quantile)
        else:
            calibrator = OnlineCalibrator(params.calibration_steps, params.quantile, self.n_stages)
        self.pipeline = RewardPipeline(mode, params, self._stage_embeddings(goal_emb), calibrator)

    # --- embeddings ------------------------------------------------------------------------------------------------
    def _encode_goals(self, goals: GoalFrames) -> np.ndarray:
        images = list(goals.stages) if self.mode.multi_stage else [goals.stages[-1]]
        return encode_goal_images(self.encoder, images)

    def _stage_embeddings(self, goal_emb: np.ndarray) -> StageEmbeddings:
        return StageEmbeddings(texts=self.text_emb, goals=goal_emb, baseline=self.baseline_emb)

    def encode(self, frames: Sequence[np.ndarray]) -> np.ndarray:
        return self.encoder.encode_images(np.stack(list(frames)))

    # --- calibration -----------------------------------------------------------------------------------------------
    @property
    def calibrator(self) -> OnlineCalibrator:
        return self.pipeline.calibrator

    def share_calibrator(self, other: VlmReward) -> None:
        """Gate with ``other``'s calibrator from now on: the sub-envs of a vector env then have one threshold."""
        self.pipeline.calibrator = other.calibrator

    def calibration_key(self) -> CalibrationKey:
        """Everything theta depends on; a file made under any other value is stale."""
        task, camera, frames = self.task, self.camera, self.frames
        params: dict[str, Any] = {
            "alpha": self.params.alpha,
            "quantile": self.params.quantile,
            "stage_texts": _digest(self.texts + [task.baseline]),
            "camera_pose": _digest([repr(sorted(camera.pose_dict().items()))]),
            "image_size": "x".join(map(str, frames.image_size)),
            "render_quality": frames.render_quality,
            "goal_mode": self.goal_mode,
        }
        if frames.pybullet_renderer != "tiny":  # keyed only when not Tiny, so files made before the choice stay valid
            params["pybullet_renderer"] = frames.pybullet_renderer
        if frames.layout != "episode":  # keyed only when fixed: files made with per-episode layouts stay valid
            params["layout"] = frames.layout
        weights = self.encoder.weights_id
        if weights is not None:  # keyed only where the spec does not name the weights (files stay valid otherwise)
            params["weights"] = _digest([weights])
        if self.goals.frames is not None:
            params["goal_images"] = _digest([image_sha256(g) for g in self.goals.frames.stages])
        return CalibrationKey(task.name, camera.name, self.backbone, self.mode.name, params)

    # --- episode -------------------------------------------------------------------------------------------------
    def reset(self, first_frame: np.ndarray, episode_seed: int) -> dict[str, Any]:
        if self.goal_mode == "episode":
            frames, rendered = self.goals.for_episode(episode_seed)
            self.episode_goals_reached = self.n_stages if rendered else 0
            if frames is not self._episode_goal_frames:  # the same goals as last episode keep their embeddings
                self.pipeline.emb = self._stage_embeddings(self._encode_goals(frames))
                self._episode_goal_frames = frames
        self.pipeline.reset(self.encode([first_frame])[0])
        return {
            "stage": 0,
            "n_stages": self.n_stages,
            "theta": None if self.pipeline.theta is None else float(self.pipeline.theta[0]),
            "goal_source": self.goal_mode,
            "episode_goals_reached": self.episode_goals_reached,
        }

    def step(self, embedding: np.ndarray) -> tuple[float, dict[str, Any]]:
        return self.pipeline.step(embedding)

    def close(self) -> None:
        self.goals.close()


def encode_goal_images(encoder: Encoder, images: Sequence[np.ndarray]) -> np.ndarray:
    """Embeddings (N, D) of goal images, which may differ in size (a user's PNGs): encoders resize their input as
    they resize frames, so images of differing shapes are encoded one by one; images of one shape (every shipped
    set) are encoded as one batch, exactly as before."""
    if len({image.shape for image in images}) <= 1:
        return encoder.encode_images(np.stack(images))
    return np.concatenate([encoder.encode_images(image[None]) for image in images])


def _digest(items: Sequence[str]) -> str:
    return short_digest(items, 16)


__all__ = ["FrameSetup", "VlmReward", "encode_goal_images"]

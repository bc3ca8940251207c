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
from marvl_envs.reward.calibration import (
    CalibrationKey,
    CalibrationStale,
    find_calibration,
    load_calibration,
    read_calibration,
)
from marvl_envs.reward.gating import OnlineCalibrator
from marvl_envs.reward.modes import RewardMode, RewardParams
from marvl_envs.reward.pipeline import RewardPipeline, StageEmbeddings

if TYPE_CHECKING:
    from marvl_envs.encoders import Encoder
    from marvl_envs.episode_goals import GoalSource
    from marvl_envs.specs import CameraSpec, TaskSpec


PENDING_LAYOUT = "fixed"  # a fixed layout not drawn yet: reset(seed=...) draws it, and keys it "fixed:<seed>"


@dataclass(frozen=True)
class Threshold:
    """One layout's CTS calibrator and where its theta comes from (``online`` or ``file:<path>``)."""

    calibrator: OnlineCalibrator
    source: str


@dataclass(frozen=True)
class FrameSetup:
    """What the frames the reward sees depend on (besides task and camera): part of the calibration key."""

    image_size: tuple[int, int]
    render_quality: str
    pybullet_renderer: str = "tiny"  # PyBullet's renderer: EGL is another picture
    layout: str = "episode"  # "episode" | "fixed:<seed>" | "fixed" (drawn at reset): the layouts the frames show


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
        self._calibration = calibration
        # theta is measured on one layout (or one distribution of layouts) and used only there: one calibrator per
        # layout, shared by the sub-envs of a vector env. A fixed layout drawn at reset(seed=...) is known only then.
        self._thresholds: dict[str, Threshold] = {}
        self.layout = frames.layout
        if calibration is not None and calibration != "auto":
            self._check_file_at_make(calibration)
        placeholder = OnlineCalibrator(params.calibration_steps, params.quantile, self.n_stages)
        self.pipeline = RewardPipeline(mode, params, self._stage_embeddings(goal_emb), placeholder)
        self.threshold_source = "online"
        if not self.layout_pending:
            self._use_layout(self.layout)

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

    @property
    def layout_pending(self) -> bool:
        """A fixed layout whose seed comes from ``reset(seed=...)``: its threshold is chosen at each reset."""
        return self.layout == PENDING_LAYOUT

    def share_calibrator(self, other: VlmReward) -> None:
        """Gate with ``other``'s thresholds from now on: the sub-envs of a vector env then have one threshold per
        layout (one in all where they share a layout or draw a new one every episode)."""
        self._thresholds = other._thresholds
        if not self.layout_pending:
            self._use_layout(self.layout)

    def _env_id(self) -> str:
        return env_id(self.task.name, self.camera.name)

    def _use_layout(self, layout: str) -> None:
        """Gate with the threshold measured on ``layout``: from the calibration file made for it (an explicit file
        made for another layout is refused), else measured online on this layout from now on."""
        threshold = self._thresholds.get(layout)
        if threshold is None:
            threshold = self._threshold_for(self.calibration_key(layout), layout)
            self._thresholds[layout] = threshold
        self.layout = layout
        self.pipeline.calibrator, self.threshold_source = threshold.calibrator, threshold.source

    def _check_file_at_make(self, path: str | os.PathLike[str]) -> None:
        """Refuse a corrupt file or one made for another setup at make; where the layout is drawn at reset, the
        layout is checked then (every other field now)."""
        if not self.layout_pending:
            return  # _use_layout checks the whole key now
        rebuild = self.calibrate_command()
        made_for = dict(read_calibration(path, self._env_id(), rebuild=rebuild)["key"].params).get("layout")
        if made_for == PENDING_LAYOUT:
            raise CalibrationStale(
                f"calibration file {path} was made for a fixed layout without saying which (before thresholds were "
                f"keyed by the layout drawn); its theta may belong to another layout. Re-run `{rebuild}`"
            )
        layout = made_for if isinstance(made_for, str) and made_for.startswith("fixed:") else PENDING_LAYOUT
        load_calibration(path, self.calibration_key(layout), n_stages=self.n_stages, env_id=self._env_id(),
                         rebuild=rebuild)  # fmt: skip

    def _threshold_for(self, key: CalibrationKey, layout: str) -> Threshold:
        params, path = self.params, self._calibration
        if path == "auto":
            path = find_calibration(key)
        if path is None:
            return Threshold(OnlineCalibrator(params.calibration_steps, params.quantile, self.n_stages), "online")
        theta = load_calibration(
            path, key, n_stages=self.n_stages, env_id=self._env_id(), rebuild=self.calibrate_command(layout)
        )
        calibrator = OnlineCalibrator.from_theta(theta, n_steps=params.calibration_steps, quantile=params.quantile)
        return Threshold(calibrator, f"file:{path}")

    def calibrate_command(self, layout: str | None = None) -> str:
        """The ``marvl calibrate`` command that measures this setup's threshold on ``layout`` (default: the
        current one), for error messages."""
        layout = layout or self.layout
        parts = [f"marvl calibrate {self._env_id()} --backbone {self.backbone}"]
        if self.mode.name != "marvl":
            parts.append(f"--reward {self.mode.name}")
        if layout.startswith("fixed:"):
            parts.append(f"--option layout_seed={layout.split(':', 1)[1]}")
        if self.encoder.precision != "fp32":
            parts.append(f"--option precision={self.encoder.precision}")
        return " ".join(parts)  # plus --option KEY=VALUE for any other gym.make option the user set

    def calibration_key(self, layout: str | None = None) -> CalibrationKey:
        """Everything theta depends on (on ``layout``, default the current one); a file made under any other value
        is stale."""
        task, camera, frames = self.task, self.camera, self.frames
        layout = layout or self.layout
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
        if layout != "episode":  # keyed only when fixed: files made with per-episode layouts stay valid
            params["layout"] = layout
        precision = self.encoder.precision
        if precision != "fp32":  # keyed only when not fp32: files made before precision was part of the key stay valid
            params["precision"] = precision
        runtime = getattr(self.encoder, "runtime", "torch")
        if runtime != "torch":  # another runtime computes (slightly) other scores
            params["runtime"] = runtime
        weights = self.encoder.weights_id
        if weights is not None:  # keyed only where the spec does not name the weights (files stay valid otherwise)
            params["weights"] = _digest([weights])
        if self.goals.frames is not None:
            params["goal_images"] = _digest([image_sha256(g) for g in self.goals.frames.stages])
        return CalibrationKey(task.name, camera.name, self.backbone, self.mode.name, params)

    # --- episode -------------------------------------------------------------------------------------------------
    def reset(self, first_frame: np.ndarray, episode_seed: int, layout: str | None = None) -> dict[str, Any]:
        """Start an episode; ``layout``: the layout it shows (``fixed:<backend seed>``), where it was drawn by
        this reset (a fixed layout from ``reset(seed=...)``): its own threshold is used from now on."""
        if layout is not None and layout != self.layout:
            self._use_layout(layout)
        if self.layout_pending:
            raise RuntimeError("VlmReward.reset: a fixed layout drawn at reset needs its layout key")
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
            "theta": None if (theta := self.pipeline.thresholds()) is None else float(theta[0]),
            "goal_source": self.goal_mode,
            "episode_goals_reached": self.episode_goals_reached,
            "layout": self.layout,
            "theta_source": self.threshold_source,
        }

    def start_value(self) -> float:
        """The r_vlm of this episode's first frame (after :meth:`reset`), the first potential of potential-based
        shaping."""
        start = self.pipeline.start_of(0)
        return self.pipeline.value(start)

    def step(self, embedding: np.ndarray) -> tuple[float, dict[str, Any]]:
        r_vlm, diagnostics = self.pipeline.step(embedding)
        diagnostics["theta_source"] = self.threshold_source  # "online" or "file:<path>": where theta came from
        return r_vlm, diagnostics

    # --- pickling (the env's __getstate__) -------------------------------------------------------------------------
    def thresholds_state(self) -> dict[str, Any]:
        """Every layout's calibrator state and source, and the current layout (JSON-able)."""
        return {
            "layout": self.layout,
            "by_layout": {k: {"calibrator": t.calibrator.state_dict(), "source": t.source}
                          for k, t in self._thresholds.items()},
        }  # fmt: skip

    def load_thresholds_state(self, state: dict[str, Any]) -> None:
        for layout, entry in state["by_layout"].items():
            calibrator = OnlineCalibrator(self.params.calibration_steps, self.params.quantile, self.n_stages)
            calibrator.load_state_dict(entry["calibrator"])
            self._thresholds[layout] = Threshold(calibrator, entry["source"])
        if state["layout"] != PENDING_LAYOUT:
            self._use_layout(state["layout"])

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

"""The perfect-perception controls: MARVL's reward with its per-stage score read off the simulator's state.

``marvl-state`` is the MARVL pipeline (stages, CTS gate calibrated online from the first ``calibration_steps``
steps, ``(k + r_stage) / K``) with the frame's score against stage k replaced by stage k's progress
(:mod:`marvl_envs.progress`); a stage advances when its registry condition holds. ``progress`` is the plainest
shaping: the overall progress ``(k + progress_k) / K`` with no gate. Neither renders a frame, so a run costs
what a sparse run costs. They say what the pipeline could do with a perfect encoder: upper-bound diagnostics,
not rewards to train real robots with (they read object and goal positions a camera-only robot does not have).
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from typing import Any

import numpy as np

from marvl_envs.digest import short_digest
from marvl_envs.errors import MarvlInputError
from marvl_envs.progress import StageProgress, TaskProgress
from marvl_envs.reward.calibration import CalibrationKey, find_calibration, load_calibration
from marvl_envs.reward.gating import OnlineCalibrator, cts_gate
from marvl_envs.reward.modes import SCORE_KINDS, RewardMode, RewardParams
from marvl_envs.reward.stages import staged_reward
from marvl_envs.specs import TaskSpec

STATE_CAMERA = STATE_BACKBONE = "state"  # what a state mode's calibration key has where a VLM mode's names them


def task_progress(task: TaskSpec, available: set[str] | frozenset[str]) -> TaskProgress:
    """The task's stages as progress trackers, over the signals its backend reports."""
    return TaskProgress([StageProgress.of(s.until, available, s.progress) for s in task.stages])


class StateReward:
    """Stateful per-env reward of a state mode; :meth:`reset` at every episode start, :meth:`step` every step.

    Example:
        >>> from marvl_envs.conditions import Condition
        >>> from marvl_envs.reward.modes import MODES, RewardParams
        >>> tp = TaskProgress([StageProgress.of(Condition.parse("d < 0.1"), {"d"})])
        >>> r = StateReward(MODES["progress"], RewardParams(), tp)
        >>> _ = r.reset({"d": 0.5})
        >>> round(r.step({"d": 0.3})[0], 3)
        0.5
    """

    def __init__(
        self,
        mode: RewardMode,
        params: RewardParams,
        progress: TaskProgress,
        task: str = "",
        calibration: str | os.PathLike[str] | None = None,
        calibrator: OnlineCalibrator | None = None,
    ) -> None:
        """``calibration``: a ``marvl calibrate`` file, ``"auto"`` or None (online), as for the VLM modes.

        ``calibrator``: one threshold for every layout, measured by the caller (the reward evaluation fills it
        from its own random episodes, as it does the VLM pipelines'); not with ``calibration``.
        """
        if not mode.from_state:
            kinds = [k for k, v in SCORE_KINDS.items() if v.reads == "state"]
            raise MarvlInputError(
                f"reward mode {mode.name!r} does not score the simulator's state (score={mode.score!r}); a "
                f"StateReward needs a mode whose score reads the state: {kinds}"
            )
        if calibration is not None and calibrator is not None:
            raise MarvlInputError("StateReward takes a calibration file or a calibrator, not both")
        self.mode, self.params, self.progress, self.task = mode, params, progress, task
        self.progress.lookahead = params.stage_lookahead  # the reward's parameter, as the frame pipeline's tracker
        self._calibration = calibration
        # one threshold per layout, as the VLM pipeline has (theta is only used on the layout it was measured on)
        self._thresholds: dict[str, tuple[OnlineCalibrator, str]] = {}
        self._given = calibrator is not None
        self.layout = ""
        self.calibrator = calibrator if calibrator is not None else self._new_calibrator()
        self.threshold_source = "given" if self._given else "online"

    def _new_calibrator(self) -> OnlineCalibrator:
        return OnlineCalibrator(self.params.calibration_steps, self.params.quantile, self.progress.n_stages)

    def calibration_key(self, layout: str | None = None) -> CalibrationKey:
        """What theta depends on: the task, its stage conditions and progress targets, the quantile, the layout."""
        stages = [f"{s.condition.text} | {s.targets}" for s in self.progress.stages]
        params: dict[str, Any] = {"quantile": self.params.quantile, "stages": short_digest(stages, 16)}
        params["layout"] = layout or self.layout
        return CalibrationKey(self.task, STATE_CAMERA, STATE_BACKBONE, self.mode.name, params)

    def reset(self, signals: Mapping[str, float], layout: str = "episode") -> dict[str, Any]:
        """Start an episode on ``layout`` (``episode`` or ``fixed:<backend seed>``): its own threshold from now on."""
        if self.mode.gated and layout != self.layout and not self._given:
            if layout not in self._thresholds:
                self._thresholds[layout] = self._threshold_for(layout)
            self.calibrator, self.threshold_source = self._thresholds[layout]
        self.layout = layout
        self.progress.reset(signals)
        theta = self.thresholds()
        return {"stage": 0, "n_stages": self.progress.n_stages, "layout": layout,
                "theta": None if theta is None else float(theta[0]), "theta_source": self.threshold_source}  # fmt: skip

    def _threshold_for(self, layout: str) -> tuple[OnlineCalibrator, str]:
        key, path = self.calibration_key(layout), self._calibration
        if path == "auto":
            path = find_calibration(key)
        if path is None:
            return self._new_calibrator(), "online"
        theta = load_calibration(path, key, n_stages=self.progress.n_stages)
        calibrator = OnlineCalibrator.from_theta(theta, self.params.calibration_steps, self.params.quantile)
        return calibrator, f"file:{path}"

    def thresholds(self) -> np.ndarray | None:
        """The thresholds (K,) the gate applies: theta, raised to ``gate_floor`` (a stage's progress is 0 at its
        start and 1 at its goal, so the floor of reward/pipeline.py's gate floors is the fraction itself); None
        while calibrating or for an ungated mode."""
        if not (self.mode.gated and self.calibrator.ready):
            return None
        theta = np.asarray(self.calibrator.theta, dtype=np.float64)
        return np.maximum(theta, self.params.gate_floor) if self.params.gate_floor > 0 else theta

    def value(self, signals: Mapping[str, float]) -> float:
        """The reward these signals would earn now, with no side effect (the potential of potential-based shaping)."""
        if not self.mode.gated:
            return self.progress.overall(signals)
        if not self.calibrator.ready:
            return 0.0
        k = self.progress.stage
        return staged_reward(k, self.progress.n_stages, self._gate(self.progress.per_stage(signals)[k], k))

    def _gate(self, score: float, stage: int) -> float:
        theta = self.thresholds()
        assert theta is not None
        return float(cts_gate(score, float(theta[stage]), self.params.kappa))

    def step(self, signals: Mapping[str, float]) -> tuple[float, dict[str, Any]]:
        """Reward for the state after a step; returns (r_vlm, diagnostics) with the VLM pipeline's keys."""
        stage = self.progress.stage
        scores = self.progress.per_stage(signals)
        theta = self.thresholds()
        calibrating = self.mode.gated and theta is None
        if calibrating:
            self.calibrator.add(scores)
        overall = self.progress.update(signals)
        if not self.mode.gated:
            r, r_stage = overall, scores[stage]
        elif theta is None:
            r = r_stage = 0.0  # the gate is closed until theta is known, as in the VLM pipeline
        else:
            r_stage = self._gate(scores[stage], stage)
            r = staged_reward(stage, self.progress.n_stages, r_stage)
        return r, {
            "stage": stage,
            "next_stage": self.progress.stage,
            "stage_advanced": self.progress.stage != stage,
            "score": float(scores[stage]),
            "r_stage": float(r_stage),
            "progress": overall,
            "theta": None if theta is None else float(np.asarray(theta)[stage]),
            "calibrating": calibrating,
            "theta_source": self.threshold_source,
        }


__all__ = ["StateReward", "task_progress"]

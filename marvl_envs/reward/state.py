"""The perfect-perception controls: MARVL's reward with its per-stage score read off the simulator's state.

``marvl-state`` is the MARVL pipeline (stages, CTS gate calibrated online from the first ``calibration_steps``
steps, ``(k + r_stage) / K``) with the frame's score against stage k replaced by stage k's progress
(:mod:`marvl_envs.progress`); a stage advances when its registry condition holds. ``progress`` is the plainest
shaping: the overall progress ``(k + progress_k) / K`` with no gate. Neither renders a frame, so a run costs
what a sparse run costs. They say what the pipeline could do with a perfect encoder: upper-bound diagnostics,
not rewards to train real robots with (they read object and goal positions a camera-only robot does not have).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from marvl_envs.progress import StageProgress, TaskProgress
from marvl_envs.reward.gating import OnlineCalibrator, cts_gate
from marvl_envs.reward.modes import RewardMode, RewardParams
from marvl_envs.reward.stages import staged_reward
from marvl_envs.specs import TaskSpec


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
        >>> r.reset({"d": 0.5})
        >>> round(r.step({"d": 0.3})[0], 3)
        0.5
    """

    def __init__(self, mode: RewardMode, params: RewardParams, progress: TaskProgress) -> None:
        self.mode, self.params, self.progress = mode, params, progress
        # measured on the env's own layouts, as the VLM pipeline's online calibration is (it survives resets)
        self.calibrator = OnlineCalibrator(params.calibration_steps, params.quantile, progress.n_stages)

    def reset(self, signals: Mapping[str, float]) -> None:
        self.progress.reset(signals)

    def value(self, signals: Mapping[str, float]) -> float:
        """The reward these signals would earn now, with no side effect (the potential of potential-based shaping)."""
        if not self.mode.gated:
            return self.progress.overall(signals)
        if not self.calibrator.ready:
            return 0.0
        k = self.progress.stage
        return staged_reward(k, self.progress.n_stages, self._gate(self.progress.per_stage(signals)[k], k))

    def _gate(self, score: float, stage: int) -> float:
        assert self.calibrator.theta is not None
        return float(cts_gate(score, float(self.calibrator.theta[stage]), self.params.kappa))

    def step(self, signals: Mapping[str, float]) -> tuple[float, dict[str, Any]]:
        """Reward for the state after a step; returns (r_vlm, diagnostics) with the VLM pipeline's keys."""
        stage = self.progress.stage
        scores = self.progress.per_stage(signals)
        theta = self.calibrator.theta if self.mode.gated and self.calibrator.ready else None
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
        }


__all__ = ["StateReward", "task_progress"]

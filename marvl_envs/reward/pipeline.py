"""The per-step MARVL reward on embeddings: stage tracker -> score (TDP) -> CTS gate -> staged reward.

Pure numpy: embeddings in, floats out; no simulator, no model.

Choices the paper leaves open, and what we do:
- ``o_start`` of stage 0 is the first frame of *this* episode (so c_t = 0 at the start, whatever the
  episode's randomised layout); ``o_start`` of stage k > 0 is stage k-1's goal image. A stage only
  advances once the frame matches that goal image (cosine > stage_threshold for `patience` steps),
  so at the transition the two are near-identical, and unlike "the frame at the transition" it is
  also defined for stages the calibration rollout never reached.
- Across stages the reward is ``(k + r_stage) / K`` (``staged_reward``): finishing a stage adds an
  offset, so the reward does not drop at a transition, and gated rewards stay in [0, 1].
- During online calibration (the first ``calibration_steps`` steps of an env) gated modes return
  r_vlm = 0 (the gate is closed until theta is known: no spurious reward from noise) and
  ``info["theta"]`` is None. Pre-calibrate with ``marvl calibrate`` to skip the window.
- The calibration collects, every step, the ungated score against every stage, so each stage gets
  its own theta from the same frames.

Gate floors (``gate_floor = f > 0``, not the paper's; default 0, off): CTS's theta is the noise floor of
random-policy frames, and a frame at a stage's start (the previous stage's goal: the arm hovering next to the
object) is not noise, so it clears theta and the gate pays the stage in full before any of it is done. With a
floor, stage k's threshold is ``max(theta_k, s_k(start_k) + f * (s_k(goal_k) - s_k(start_k)))``, where ``s_k`` is
the stage's own ungated score: the gate opens only once the frame scores f of the way from what the stage's start
scores to what its goal image scores. It reads nothing the reward does not already have (the stage's start and
goal embeddings); stage 0's floor is set at each reset from the episode's first frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from marvl_envs.errors import MarvlInputError
from marvl_envs.reward.gating import OnlineCalibrator, cts_gate
from marvl_envs.reward.modes import SCORE_KINDS, RewardMode, RewardParams
from marvl_envs.reward.projection import StageScore, cosine
from marvl_envs.reward.stages import StageTracker, staged_reward


@dataclass(frozen=True)
class StageEmbeddings:
    """What the reward compares frames with: one row per stage."""

    texts: np.ndarray  # (K, D) stage texts (or the instruction, for single-stage modes)
    goals: np.ndarray  # (K, D) stage goal images
    baseline: np.ndarray  # (D,) baseline text ("robot arm")

    @property
    def n_stages(self) -> int:
        return int(self.texts.shape[0])


class RewardPipeline:
    """Stateful per-env reward; :meth:`reset` at every episode start, :meth:`step` after every frame.

    Example:
        >>> import numpy as np
        >>> from marvl_envs.reward.modes import MODES, RewardParams
        >>> e = np.eye(4)
        >>> emb = StageEmbeddings(texts=e[[1]], goals=e[[1]], baseline=e[0])
        >>> p = RewardPipeline(MODES["clip"], RewardParams(), emb)
        >>> p.reset(e[0])
        >>> round(p.step(e[1])[0], 3)
        1.0
    """

    def __init__(
        self,
        mode: RewardMode,
        params: RewardParams,
        embeddings: StageEmbeddings,
        calibrator: OnlineCalibrator | None = None,
    ) -> None:
        kind = mode.score_kind
        if kind is None or kind.function is None:
            raise MarvlInputError(
                f"reward mode {mode.name!r} scores no frame (score={mode.score!r}); a RewardPipeline needs a mode "
                f"whose score reads the frame: {[k for k, v in SCORE_KINDS.items() if v.function is not None]}"
            )
        self._score_of: StageScore = kind.function  # the score kind's function (reward/modes.py, SCORE_KINDS)
        self._uses_start = kind.uses_start
        self.mode, self.params, self.emb = mode, params, embeddings
        n = embeddings.n_stages
        self.tracker = StageTracker(n, params.stage_threshold, params.patience, params.stage_lookahead)
        # shared across resets (and across the envs of a vector env when passed in)
        self.calibrator = calibrator or OnlineCalibrator(params.calibration_steps, params.quantile, n)
        self._episode_start: np.ndarray | None = None
        self._floors: np.ndarray | None = None  # (K,) gate floors of this episode (gate_floor > 0 only)

    @property
    def theta(self) -> np.ndarray | None:
        """The calibrated CTS thresholds (K,), before any gate floor; None while calibrating."""
        return self.calibrator.theta if self.calibrator.ready else None

    def thresholds(self) -> np.ndarray | None:
        """The thresholds (K,) the gate applies in this episode: theta raised to the gate floors; None while
        calibrating."""
        theta = self.theta
        if theta is None or self._floors is None:
            return theta
        return np.maximum(theta, self._floors)

    def reset(self, first_frame: np.ndarray) -> None:
        self.tracker.reset()
        self._episode_start = np.asarray(first_frame, dtype=np.float64)
        if self.mode.gated and self.params.gate_floor > 0:
            self._floors = self.gate_floors()

    def gate_floors(self) -> np.ndarray:
        """Per stage, its score f = gate_floor of the way from its start's score to its goal image's (module doc)."""
        f, emb = self.params.gate_floor, self.emb
        floors = np.empty(emb.n_stages)
        for k in range(emb.n_stages):
            start, goal, text = self.start_of(k), emb.goals[k], emb.texts[k]
            at_start, at_goal = (float(self._score_of(x, start, goal, text, emb.baseline, self.params.alpha))
                                 for x in (start, goal))  # fmt: skip
            floors[k] = at_start + f * (at_goal - at_start)
        return floors

    def start_of(self, stage: int) -> np.ndarray:
        assert self._episode_start is not None, "call reset() before step()"
        return self._episode_start if stage == 0 else self.emb.goals[stage - 1]

    def scores(self, frame: np.ndarray) -> np.ndarray:
        """The ungated score of ``frame`` against every stage, shape (K,)."""
        return np.array([self._score(frame, k) for k in range(self.emb.n_stages)])

    def _score(self, frame: np.ndarray, k: int) -> float:
        emb = self.emb
        start = self.start_of(k) if self._uses_start else None
        return float(self._score_of(frame, start, emb.goals[k], emb.texts[k], emb.baseline, self.params.alpha))

    def value(self, frame: np.ndarray) -> float:
        """The r_vlm ``frame`` would earn in the current stage, with no side effect (no calibration sample, no
        stage update): the potential of potential-based shaping."""
        frame = np.asarray(frame, dtype=np.float64)
        stage, n = self.tracker.stage, self.emb.n_stages
        score = self._score(frame, stage)
        if self.mode.gated:
            theta = self.thresholds()
            if theta is None:
                return 0.0  # the calibration window pays nothing
            score = float(cts_gate(score, float(theta[stage]), self.params.kappa))
        return staged_reward(stage, n, score) if self.mode.multi_stage else score

    def step(self, frame: np.ndarray) -> tuple[float, dict[str, Any]]:
        """Reward for one frame embedding; returns (r_vlm, diagnostics)."""
        frame = np.asarray(frame, dtype=np.float64)
        stage_before = self.tracker.stage
        scores = self.scores(frame) if self.mode.gated else None
        score = float(scores[stage_before]) if scores is not None else self._score(frame, stage_before)
        calibrating = False
        theta = None
        if self.mode.gated:
            # theta as it was before this step: the step that completes the window is still a window step
            theta = self.thresholds()
            calibrating = theta is None
            if calibrating and scores is not None:
                self.calibrator.add(scores)
            r_stage = 0.0 if theta is None else float(cts_gate(score, float(theta[stage_before]), self.params.kappa))
        else:
            r_stage = score
        goal_similarity, ahead = watched_similarities(self.tracker, self.emb.goals, frame)
        if self.mode.multi_stage:
            self.tracker.update(goal_similarity, ahead)
            # no reward at all while calibrating, not even a finished stage's offset
            r_vlm = 0.0 if calibrating else staged_reward(stage_before, self.emb.n_stages, r_stage)
        else:
            r_vlm = r_stage
        return r_vlm, {
            "stage": stage_before,
            "next_stage": self.tracker.stage,
            "stage_advanced": self.tracker.stage != stage_before,
            "score": score,
            "r_stage": r_stage,
            "goal_similarity": goal_similarity,
            "theta": None if theta is None else float(theta[stage_before]),
            "calibrating": calibrating,
        }


def watched_similarities(tracker: StageTracker, goals: np.ndarray, frame: np.ndarray) -> tuple[float, list[float]]:
    """What ``tracker.update`` reads for this frame: cos(frame, the current stage's goal image) and the cosines with
    the later goal images it watches (none unless it has a lookahead)."""
    stage = tracker.stage
    similarity = float(cosine(frame, goals[stage]))
    later = goals[stage + 1 : stage + tracker.watched]
    return similarity, ([float(c) for c in np.atleast_1d(cosine(later, frame))] if len(later) else [])


__all__ = [
    "RewardPipeline",
    "StageEmbeddings",
    "watched_similarities",
]

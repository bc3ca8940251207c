"""Multi-stage progress: stage transitions (paper Sec. 3.2 "Reward and Transition") and the staged reward.

The current stage k advances once the frame's cosine with stage k's goal image stays above a threshold
for ``patience`` consecutive steps (paper: threshold 0.997, patience 4). Stages only move forward.

Example:
    >>> t = StageTracker(n_stages=2, threshold=0.9, patience=2)
    >>> [t.update(s) for s in (0.95, 0.5, 0.95, 0.95, 0.1)]
    [0, 0, 0, 1, 1]
"""

from __future__ import annotations

import math

from marvl_envs.errors import MarvlInputError


class StageTracker:
    """Tracks the current stage index; ``update`` once per environment step, ``reset`` per episode.

    Attributes:
        stage: current stage index in [0, n_stages - 1]; never decreases until ``reset``.
        streak: consecutive steps (at the current stage) with goal similarity > threshold.
        just_advanced: True only on the ``update`` call that moved to the next stage.
    """

    def __init__(self, n_stages: int, threshold: float, patience: int) -> None:
        if isinstance(n_stages, bool) or int(n_stages) != n_stages or n_stages < 1:
            raise MarvlInputError(f"n_stages must be a positive integer, got {n_stages!r}")
        if isinstance(patience, bool) or int(patience) != patience or patience < 1:
            raise MarvlInputError(f"patience must be an integer >= 1, got {patience!r}")
        if not math.isfinite(threshold):
            raise MarvlInputError(f"stage threshold must be a finite float, got {threshold!r}")
        self.n_stages, self.threshold, self.patience = int(n_stages), float(threshold), int(patience)
        self.reset()

    def reset(self) -> None:
        self.stage = 0
        self.streak = 0
        self.just_advanced = False

    @property
    def final(self) -> bool:
        return self.stage == self.n_stages - 1

    def update(self, goal_similarity: float) -> int:
        """Feed cos(frame, goal image of the current stage); returns the stage index after this step.

        A NaN similarity counts as "not above threshold" (comparison is False), so it resets the streak.
        """
        self.just_advanced = False
        if goal_similarity > self.threshold:
            self.streak += 1
        else:
            self.streak = 0
        # The final stage has no successor: keep counting the streak (useful as a success signal) but stay.
        if self.streak >= self.patience and not self.final:
            self.stage += 1
            self.streak = 0  # the next stage's goal must be held on its own
            self.just_advanced = True
        return self.stage


def staged_reward(stage: int, n_stages: int, r_stage: float) -> float:
    """(stage + r_stage) / n_stages: completed stages contribute a fixed offset of 1 / n_stages each.

    With r_stage in [0, 1] the result is in [0, 1] and never drops at a stage transition: the last value
    in stage k is at most (k + 1) / n_stages, the first in stage k + 1 is at least that.

    Example:
        >>> staged_reward(0, 2, 1.0), staged_reward(1, 2, 0.0), staged_reward(1, 2, 1.0)
        (0.5, 0.5, 1.0)
    """
    if isinstance(n_stages, bool) or int(n_stages) != n_stages or n_stages < 1:
        raise MarvlInputError(f"n_stages must be a positive integer, got {n_stages!r}")
    if int(stage) != stage or not 0 <= stage < n_stages:
        raise MarvlInputError(f"stage must be an integer in [0, {n_stages - 1}], got {stage!r}")
    return (float(stage) + float(r_stage)) / float(n_stages)


__all__ = [
    "StageTracker",
    "staged_reward",
]

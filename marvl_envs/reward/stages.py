"""Multi-stage progress: stage transitions (paper Sec. 3.2 "Reward and Transition") and the staged reward.

The current stage k advances once the frame's cosine with stage k's goal image stays above a threshold
for ``patience`` consecutive steps (paper: threshold 0.997, patience 4). Stages only move forward.

With ``lookahead = n > 0`` (not the paper's; 0 by default) the tracker also watches the next n stages' goal
images, and a goal image held for ``patience`` steps finishes its stage and every stage before it: a frame that
already shows a later stage done (the success state at the start of a reversed video, or an agent that got there
another way) is scored in the stage it is in, not in the first unfinished one of the list.

Example:
    >>> t = StageTracker(n_stages=2, threshold=0.9, patience=2)
    >>> [t.update(s) for s in (0.95, 0.5, 0.95, 0.95, 0.1)]
    [0, 0, 0, 1, 1]
    >>> ahead = StageTracker(n_stages=3, threshold=0.9, patience=2, lookahead=2)
    >>> [ahead.update(0.1, [0.2, s]) for s in (0.95, 0.95)]  # the final goal held while in stage 0
    [0, 2]
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from marvl_envs.errors import MarvlInputError


class StageTracker:
    """Tracks the current stage index; ``update`` once per environment step, ``reset`` per episode.

    Attributes:
        stage: current stage index in [0, n_stages - 1]; never decreases until ``reset``.
        just_advanced: True only on the ``update`` call that moved to the next stage.
    """

    def __init__(self, n_stages: int, threshold: float, patience: int, lookahead: int = 0) -> None:
        if isinstance(n_stages, bool) or int(n_stages) != n_stages or n_stages < 1:
            raise MarvlInputError(f"n_stages must be a positive integer, got {n_stages!r}")
        if isinstance(patience, bool) or int(patience) != patience or patience < 1:
            raise MarvlInputError(f"patience must be an integer >= 1, got {patience!r}")
        if not math.isfinite(threshold):
            raise MarvlInputError(f"stage threshold must be a finite float, got {threshold!r}")
        if isinstance(lookahead, bool) or int(lookahead) != lookahead or lookahead < 0:
            raise MarvlInputError(f"stage lookahead must be an integer >= 0, got {lookahead!r}")
        self.n_stages, self.threshold, self.patience = int(n_stages), float(threshold), int(patience)
        self.lookahead = int(lookahead)
        self.reset()

    def reset(self) -> None:
        self.stage = 0
        self._streaks = [0] * (self.lookahead + 1)  # per goal watched: the current stage's, then the next ones'
        self.just_advanced = False

    @property
    def streak(self) -> int:
        """Consecutive steps (at the current stage) with the current stage's goal similarity above threshold."""
        return self._streaks[0]

    @property
    def watched(self) -> int:
        """How many goal images ``update`` reads: the current stage's and up to ``lookahead`` after it."""
        return min(self.lookahead, self.n_stages - 1 - self.stage) + 1

    @property
    def final(self) -> bool:
        return self.stage == self.n_stages - 1

    def update(self, goal_similarity: float, ahead: Sequence[float] = ()) -> int:
        """Feed cos(frame, goal image of the current stage) and, with a lookahead, the cosines with the next
        stages' goal images (``ahead``, the first :attr:`watched` - 1 are read); returns the stage after this step.

        A NaN similarity counts as "not above threshold" (comparison is False), so it resets the streak.
        """
        self.just_advanced = False
        sims = [goal_similarity, *ahead][: self.watched]
        if len(sims) < self.watched:
            raise MarvlInputError(
                f"stage {self.stage} watches {self.watched} goal images, got {len(sims)} similarities"
            )
        held = -1  # the furthest watched goal held for `patience` steps
        for i, sim in enumerate(sims):
            self._streaks[i] = self._streaks[i] + 1 if sim > self.threshold else 0
            if self._streaks[i] >= self.patience:
                held = i
        # The final stage has no successor: keep counting the streak (useful as a success signal) but stay.
        target = min(self.stage + held + 1, self.n_stages - 1) if held >= 0 else self.stage
        if target > self.stage:
            self.stage = target
            self._streaks = [0] * (self.lookahead + 1)  # the next stage's goal must be held on its own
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

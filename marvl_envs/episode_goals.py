"""Goal sources for the VLM reward: the shipped images of a task x camera, or images rendered per episode.

``goal_mode="fixed"`` reads the shipped (hash-checked) images once. ``goal_mode="episode"`` rolls the task's
scripted oracle out from the episode's own initial state in a scratch simulator (built on first use by
the factory the composition root passes, so this module imports no simulator), and falls back to the
shipped images on the few seeds where the oracle fails, saying so.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

from marvl_envs.goals import GoalError, GoalFrames, load_fixed_goals, oracle_goal_frames

if TYPE_CHECKING:
    from marvl_envs.sim.base import SimAdapter
    from marvl_envs.specs import CameraSpec, TaskSpec


class FixedGoals:
    """The shipped (or user-supplied) goal images, the same every episode."""

    mode = "fixed"

    def __init__(self, task: TaskSpec, camera: CameraSpec) -> None:
        self.frames = load_fixed_goals(task, camera)

    def for_episode(self, episode_seed: int) -> tuple[GoalFrames, bool]:
        """(goal frames, whether they were rendered for this episode)."""
        return self.frames, False

    def close(self) -> None:
        pass


class EpisodeGoals:
    """Goal images of this episode's own initial state, rendered by the oracle in a scratch simulator."""

    mode = "episode"
    frames = None  # no fixed images: they are rendered for each episode

    def __init__(self, task: TaskSpec, camera: CameraSpec, make_scratch: Callable[[], SimAdapter]) -> None:
        self.task, self.camera, self._make_scratch = task, camera, make_scratch
        self._scratch: SimAdapter | None = None
        self._fallback: GoalFrames | None = None
        # a fixed layout resets from the same seed every episode: its goals are rolled out once, not per reset
        self._last: tuple[int, tuple[GoalFrames, bool]] | None = None
        self.rollouts = 0  # oracle rollouts so far (the scratch simulator's cost)

    def for_episode(self, episode_seed: int) -> tuple[GoalFrames, bool]:
        """(goal frames, whether they were rendered for this episode: False when the fallback was used)."""
        if self._last is not None and self._last[0] == episode_seed:
            return self._last[1]  # the same initial state, so the same (deterministic) rollout
        if self._scratch is None:
            self._scratch = self._make_scratch()
        self.rollouts += 1
        try:
            goals = oracle_goal_frames(self._scratch, self.task, episode_seed, [self.camera])[self.camera.name], True
        except GoalError:
            # the scripted expert fails on a few seeds of a few tasks: fall back to the shipped images
            # (info["episode_goals_reached"] then says 0) rather than train on a missing goal
            if self._fallback is None:
                self._fallback = load_fixed_goals(self.task, self.camera)
            goals = self._fallback, False
        self._last = (episode_seed, goals)
        return goals

    def close(self) -> None:
        if self._scratch is not None:
            self._scratch.close()
            self._scratch = None


GoalSource = FixedGoals | EpisodeGoals

__all__ = ["EpisodeGoals", "FixedGoals", "GoalSource"]

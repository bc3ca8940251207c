"""Per-stage progress from the simulator's state: how far a stage has gone, in [0, 1], without looking at a frame.

A stage ends when its registry ``until`` condition holds. Its progress is how far its progress signals have
moved from where the stage began (the signal's value at the step the previous stage ended, or at reset) toward
the threshold they must cross: for ``tcp_to_obj < 0.05`` starting at 0.30, a distance of 0.175 is progress 0.5.
A clause on a 0/1 flag (``success > 0.5``, ``microwave_done > 0.5``) has no distance to cover, so it is read
through a signal that has one: the stage's ``progress = "<signal> -> <target>"`` in the registry if declared,
else ``obj_to_target -> 0`` for ``success`` (Meta-World, Panda-Gym, Fetch) and ``<subtask>_dist -> 0`` for a
Franka Kitchen ``<subtask>_done``; a flag with neither counts 0 or 1. A condition of several clauses averages
their progress. Progress is 1 exactly when the condition holds; it can fall again (an object pushed back).

This is privileged information (object and goal positions, the backend's success flags): it defines labels and
upper-bound controls (``reward="marvl-state"`` / ``"progress"``), not a reward to train a real robot with.

Example:
    >>> from marvl_envs.conditions import Condition
    >>> p = StageProgress.of(Condition.parse("tcp_to_obj < 0.05"), available={"tcp_to_obj"})
    >>> p.value({"tcp_to_obj": 0.175}, start={"tcp_to_obj": 0.30})
    0.5
    >>> p.value({"tcp_to_obj": 0.04}, start={"tcp_to_obj": 0.30})
    1.0
"""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from marvl_envs.conditions import Clause, Condition, ConditionError
from marvl_envs.errors import MarvlInputError

_TARGET = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*->\s*([-+]?[0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*$")


@dataclass(frozen=True)
class ProgressTarget:
    """A signal and the value it moves toward during a stage (``"obj_to_target -> 0"``)."""

    signal: str
    target: float

    @classmethod
    def parse(cls, text: str) -> ProgressTarget:
        match = _TARGET.match(text) if isinstance(text, str) else None
        if match is None:
            raise ConditionError(f"expected a progress target like 'obj_to_target -> 0', got {text!r}")
        return cls(match.group(1), float(match.group(2)))

    def fraction(self, signals: Mapping[str, float], start: Mapping[str, float]) -> float:
        """How far the signal has gone from its start value toward the target, clipped to [0, 1]."""
        begin, now = float(start[self.signal]), float(signals[self.signal])
        span = self.target - begin
        if abs(span) < 1e-9:  # started at the target: nothing left to cover
            return 1.0
        return min(max((now - begin) / span, 0.0), 1.0)


def is_flag(clause: Clause) -> bool:
    """A clause on a 0/1 flag: ``success > 0.5``, ``grasp_success >= 1``, ``<subtask>_done > 0.5``."""
    flag_name = clause.signal in ("success", "grasp_success", "near_object") or clause.signal.endswith("_done")
    return flag_name and clause.op in (">", ">=") and 0.0 < clause.value <= 1.0


def flag_target(clause: Clause, available: set[str] | frozenset[str]) -> ProgressTarget | None:
    """The distance a flag clause is read through by default (None: none exists; the flag counts 0 or 1)."""
    if clause.signal == "success" and "obj_to_target" in available:
        return ProgressTarget("obj_to_target", 0.0)
    if clause.signal.endswith("_done"):
        dist = clause.signal[: -len("_done")] + "_dist"
        if dist in available:
            return ProgressTarget(dist, 0.0)
    return None


@dataclass(frozen=True)
class StageProgress:
    """The progress of one stage: its condition, and one target per clause (None: a flag counted 0/1)."""

    condition: Condition
    targets: tuple[ProgressTarget | None, ...]

    @classmethod
    def of(
        cls, condition: Condition, available: set[str] | frozenset[str], declared: ProgressTarget | None = None
    ) -> StageProgress:
        """``declared``: the stage's registry ``progress`` (used for every flag clause)."""
        targets: list[ProgressTarget | None] = []
        for clause in condition.clauses:
            if is_flag(clause):
                targets.append(declared or flag_target(clause, available))
            else:
                targets.append(ProgressTarget(clause.signal, clause.value))
        return cls(condition, tuple(targets))

    @property
    def signals(self) -> tuple[str, ...]:
        """Every signal the progress reads."""
        names = [c.signal for c in self.condition.clauses] + [t.signal for t in self.targets if t is not None]
        return tuple(dict.fromkeys(names))

    def value(self, signals: Mapping[str, float], start: Mapping[str, float]) -> float:
        """Progress in [0, 1] (1 exactly when the condition holds); ``start``: the signals where the stage began."""
        if self.condition.holds(signals):
            return 1.0
        parts = [
            (1.0 if clause.holds(signals) else 0.0) if target is None else target.fraction(signals, start)
            for clause, target in zip(self.condition.clauses, self.targets, strict=True)
        ]
        return min(sum(parts) / len(parts), 0.999)  # not done until the condition holds


class TaskProgress:
    """Stage index and per-stage progress along an episode, from the simulator's signals each step.

    The stage advances when its condition holds (the simulator's state is exact: no patience needed); a stage's
    start signals are the ones of the step it began. ``overall`` is ``(k + progress_k) / K``.

    Example:
        >>> from marvl_envs.conditions import Condition
        >>> stages = [StageProgress.of(Condition.parse(c), {"d", "lift"}) for c in ("d < 0.1", "lift > 0.2")]
        >>> tp = TaskProgress(stages)
        >>> tp.reset({"d": 0.5, "lift": 0.0})
        >>> tp.update({"d": 0.3, "lift": 0.0}), tp.stage
        (0.25, 0)
        >>> tp.update({"d": 0.05, "lift": 0.0}), tp.stage
        (0.5, 1)
    """

    def __init__(self, stages: Sequence[StageProgress], lookahead: int = 0) -> None:
        """``lookahead``: as the frame pipeline's stage tracker (reward/stages.py); 0, the paper's: only the current
        stage's condition advances it; n > 0: a condition of one of the next n stages that holds finishes every
        stage up to its own."""
        if not stages:
            raise MarvlInputError("TaskProgress needs at least one stage")
        if isinstance(lookahead, bool) or int(lookahead) != lookahead or lookahead < 0:
            raise MarvlInputError(f"stage lookahead must be an integer >= 0, got {lookahead!r}")
        self.stages = tuple(stages)
        self.lookahead = int(lookahead)
        self.stage = 0
        self._start: dict[str, float] = {}
        self._episode_start: dict[str, float] = {}

    @property
    def n_stages(self) -> int:
        return len(self.stages)

    def reset(self, signals: Mapping[str, float]) -> None:
        self.stage = 0
        self._start = self._episode_start = dict(signals)

    def per_stage(self, signals: Mapping[str, float]) -> list[float]:
        """Every stage's progress now: finished stages 1, the current one from its start, later ones from the
        episode's start (what a frame would be scored against for each stage)."""
        out = []
        for k, stage in enumerate(self.stages):
            if k < self.stage:
                out.append(1.0)
            else:
                out.append(stage.value(signals, self._start if k == self.stage else self._episode_start))
        return out

    def update(self, signals: Mapping[str, float]) -> float:
        """Advance past every stage whose condition holds now (in order; with a lookahead, past the furthest watched
        stage whose condition holds); return the overall progress."""
        final = self.n_stages - 1
        while self.stage < final:
            watched = range(self.stage, min(self.stage + self.lookahead, final) + 1)
            held = [k for k in watched if self.stages[k].condition.holds(signals)]
            if not held:
                break
            self.stage = min(max(held) + 1, final)
            self._start = dict(signals)
        return self.overall(signals)

    def overall(self, signals: Mapping[str, float]) -> float:
        current = self.stages[self.stage].value(signals, self._start)
        return (self.stage + current) / self.n_stages


__all__ = ["ProgressTarget", "StageProgress", "TaskProgress", "flag_target", "is_flag"]

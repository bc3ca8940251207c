"""Stage-boundary conditions: tiny, safe expressions over a simulator's signals.

A registry stage says how its end is recognised on an oracle rollout, e.g.
``until = "near_object > 0.5"`` or ``until = "grasp_success >= 1 and obj_lift > 0.02"``.
Signals are the floats a sim adapter reports each step (``SimAdapter.signals()``):
the backend's own info entries plus a few privileged-state quantities. We parse a
fixed grammar instead of calling ``eval`` so a registry file can never run code.

Example:
    >>> c = Condition.parse("near_object > 0.5 and step >= 3")
    >>> c.holds({"near_object": 1.0, "step": 3.0})
    True
    >>> c.signals
    ('near_object', 'step')
"""

from __future__ import annotations

import math
import operator
import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass

from marvl_envs.errors import ConditionError

_OPS: dict[str, Callable[[float, float], bool]] = {
    "<=": operator.le,
    ">=": operator.ge,
    "<": operator.lt,
    ">": operator.gt,
    "==": operator.eq,
}
_CLAUSE = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*(<=|>=|==|<|>)\s*([-+]?[0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*$")


@dataclass(frozen=True)
class Clause:
    signal: str
    op: str
    value: float

    def holds(self, signals: Mapping[str, float]) -> bool:
        return _OPS[self.op](float(signals[self.signal]), self.value)


@dataclass(frozen=True)
class Condition:
    """A conjunction of ``signal op number`` clauses."""

    text: str
    clauses: tuple[Clause, ...]

    @classmethod
    def parse(cls, text: str) -> Condition:
        if not isinstance(text, str) or not text.strip():
            raise ConditionError(f"expected a condition like 'success > 0.5', got {text!r}")
        clauses = []
        for part in re.split(r"\s+and\s+", text.strip()):
            match = _CLAUSE.match(part)
            if match is None:
                raise ConditionError(
                    f"cannot parse {part!r} in condition {text!r}: expected "
                    "'<signal> <op> <number>' with op one of < <= > >= ==, clauses joined by 'and'"
                )
            value = float(match.group(3))
            if not math.isfinite(value):
                raise ConditionError(f"condition {text!r} compares against a non-finite number")
            clauses.append(Clause(match.group(1), match.group(2), value))
        return cls(text.strip(), tuple(clauses))

    @property
    def signals(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(c.signal for c in self.clauses))

    def check_signals(self, available: set[str] | frozenset[str], where: str) -> None:
        """Raise if the condition names a signal the adapter does not report."""
        missing = [s for s in self.signals if s not in available]
        if missing:
            raise ConditionError(
                f"{where}: condition {self.text!r} uses unknown signal(s) {missing}; "
                f"available signals: {sorted(available)}"
            )

    def holds(self, signals: Mapping[str, float]) -> bool:
        return all(c.holds(signals) for c in self.clauses)


__all__ = [
    "Clause",
    "Condition",
    "ConditionError",
]

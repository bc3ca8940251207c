"""How the shaping reward joins the task reward: the task reward's convention, absolute or potential-based shaping.

``r = r_task + rho * r_shaping``, where

- ``r_task`` follows ``task_reward``: ``"success"`` (1 on a successful step, else 0; the paper's text, the default)
  or ``"success-1"`` (``success - 1``: -1 on every step, 0 on success; the FuRL code the paper adopts stores this
  for every method, SAC baseline included; with SAC's near-zero initial Q-values it explores optimistically);
- ``r_shaping`` follows ``shaping``: ``"absolute"`` (``r_vlm(t)``, the paper's form, the default) or
  ``"potential"`` (``gamma * r_vlm(t) - r_vlm(t-1)``, potential-based shaping after Ng, Harada and Russell (1999),
  with ``r_vlm(-1)`` the first frame's value and 0 in place of ``r_vlm(t)`` on a terminal step). Potential-based
  shaping leaves the optimal policy unchanged and pays nothing for standing still in a high-scoring state (the
  hover problem); ``gamma`` must be the learner's discount.

``dense`` is the backend's own reward and takes neither option.

Example:
    >>> task_reward_of(False, "success-1"), task_reward_of(True, "success-1")
    (-1.0, 0.0)
    >>> from marvl_envs.reward.modes import MODES
    >>> shaping = Shaping.of("potential", 0.99, MODES["marvl"])
    >>> round(shaping.term(previous=0.5, now=0.5, terminated=False), 3)  # hovering earns (almost) nothing
    -0.005
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

from marvl_envs.errors import MarvlInputError, unknown_choice
from marvl_envs.reward.modes import RewardMode

TASK_REWARDS = ("success", "success-1")
SHAPINGS = ("absolute", "potential")


def check_task_reward(task_reward: object) -> str:
    if not isinstance(task_reward, str) or task_reward not in TASK_REWARDS:
        raise unknown_choice(
            "task_reward", task_reward, TASK_REWARDS, '"success": 1 on success else 0; "success-1": -1 else 0'
        )
    return task_reward


def task_reward_of(success: bool, convention: str) -> float:
    """The task reward of a step under ``convention`` (see the module docstring)."""
    return float(success) - (1.0 if convention == "success-1" else 0.0)


@dataclass(frozen=True)
class Shaping:
    name: str = "absolute"
    gamma: float | None = None  # potential-based shaping's discount (the learner's)

    @classmethod
    def of(cls, name: object, gamma: object, mode: RewardMode) -> Shaping:
        """Validated options: ``potential`` needs the learner's ``gamma`` in (0, 1], ``absolute`` takes none."""
        if not isinstance(name, str) or name not in SHAPINGS:
            raise unknown_choice("shaping", name, SHAPINGS)
        if name == "absolute":
            if gamma is not None:
                raise MarvlInputError(f'gamma={gamma!r} is used only with shaping="potential"; drop it, or add that')
            return cls()
        if not mode.shaped:
            raise MarvlInputError(
                f'shaping="potential" needs a shaped reward mode; reward={mode.name!r} adds no shaping'
            )
        if isinstance(gamma, bool) or not isinstance(gamma, numbers.Real) or not 0.0 < float(gamma) <= 1.0:
            raise MarvlInputError(
                f'shaping="potential" needs gamma=<the learner\'s discount> in (0, 1] (SB3/sbx SAC: 0.99), got '
                f"{gamma!r}: the shaping leaves the optimal policy unchanged only with the learner's own gamma"
            )
        if not math.isfinite(float(gamma)):
            raise MarvlInputError(f"gamma={gamma!r}: expected a finite number in (0, 1]")
        return cls(name, float(gamma))

    def term(self, previous: float, now: float, terminated: bool) -> float:
        """The shaping reward of a step whose state scores ``now``, after a state that scored ``previous``."""
        if self.gamma is None:
            return now
        return (0.0 if terminated else self.gamma * now) - previous


__all__ = ["SHAPINGS", "TASK_REWARDS", "Shaping", "check_task_reward", "task_reward_of"]

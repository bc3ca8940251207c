"""Reward modes: which parts of MARVL a reward uses, and the parameters it takes.

=================  ============  ===========  =====  ============================================
mode               stages        score        CTS    what it is
=================  ============  ===========  =====  ============================================
sparse             -             -            -      task reward only (1 on success, else 0)
dense              -             -            -      the backend's hand-made dense reward (Oracle)
clip               single        cosine       no     raw image/instruction cosine (VLM-RM style)
vlmrm              single        vlmrm        no     goal-baseline regularisation (VLM-RMs-GB)
tdp                single        tdp          no     task direction projection, ungated
tdp+cts            single        tdp          yes    TDP + confidence-thresholded shaping
marvl              multi         tdp          yes    the full method
marvl-no-tdp       multi         cosine       yes    ablation: no task direction projection
marvl-no-stages    single        tdp          yes    ablation: no multi-stage (same as tdp+cts)
marvl-no-cts       multi         tdp          no     ablation: no gating
marvl-state        multi         progress     yes    control: MARVL with a perfect encoder (state)
progress           multi         progress     no     control: r_task + rho * state progress
=================  ============  ===========  =====  ============================================

Single-stage modes use one stage: the whole-task instruction and the final stage's goal image. The two
controls read each stage's progress off the simulator's state (``marvl_envs.progress``) and render nothing:
upper-bound diagnostics, not rewards for real robots.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

from marvl_envs.errors import MarvlError, unknown_choice


@dataclass(frozen=True)
class RewardMode:
    name: str
    uses_vlm: bool
    multi_stage: bool = False
    score: str = "cosine"  # cosine | tdp | vlmrm | progress (from the simulator's state)
    gated: bool = False

    @property
    def from_state(self) -> bool:
        """A perfect-perception control: its score is the simulator's per-stage progress, not a frame's."""
        return self.score == "progress"

    @property
    def shaped(self) -> bool:
        """Adds rho * a shaping reward to the task reward (every mode but sparse and dense)."""
        return self.uses_vlm or self.from_state


MODES: dict[str, RewardMode] = {
    m.name: m
    for m in (
        RewardMode("sparse", uses_vlm=False),
        RewardMode("dense", uses_vlm=False),
        RewardMode("clip", uses_vlm=True),
        RewardMode("vlmrm", uses_vlm=True, score="vlmrm"),
        RewardMode("tdp", uses_vlm=True, score="tdp"),
        RewardMode("tdp+cts", uses_vlm=True, score="tdp", gated=True),
        RewardMode("marvl", uses_vlm=True, multi_stage=True, score="tdp", gated=True),
        RewardMode("marvl-no-tdp", uses_vlm=True, multi_stage=True, score="cosine", gated=True),
        RewardMode("marvl-no-stages", uses_vlm=True, score="tdp", gated=True),
        RewardMode("marvl-no-cts", uses_vlm=True, multi_stage=True, score="tdp"),
        RewardMode("marvl-state", uses_vlm=False, multi_stage=True, score="progress", gated=True),
        RewardMode("progress", uses_vlm=False, multi_stage=True, score="progress"),
    )
}


def get_mode(name: str) -> RewardMode:
    if name not in MODES:
        raise unknown_choice("reward mode", name, MODES, "pass reward=<mode> to gym.make")
    return MODES[name]


@dataclass(frozen=True)
class RewardParams:
    """The reward's numbers; defaults are the paper's (registry/reward.toml)."""

    rho: float = 0.05
    alpha: float = 0.8
    quantile: float = 0.97
    kappa: float = 100.0
    stage_threshold: float = 0.997
    patience: int = 4
    calibration_steps: int = 10_000

    def __post_init__(self) -> None:
        checks = {
            "rho": math.isfinite(self.rho) and self.rho >= 0,  # a negative weight would reward moving away
            "alpha": 0.0 <= self.alpha <= 1.0,
            "quantile": 0.0 < self.quantile <= 1.0,
            "kappa": math.isfinite(self.kappa) and self.kappa > 0,
            "stage_threshold": -1.0 <= self.stage_threshold <= 1.0,
            "patience": isinstance(self.patience, int) and self.patience >= 1,
            "calibration_steps": isinstance(self.calibration_steps, int) and self.calibration_steps >= 1,
        }
        expected = {
            "rho": "a finite number >= 0",
            "alpha": "a number in [0, 1]",
            "quantile": "a number in (0, 1]",
            "kappa": "a positive number",
            "stage_threshold": "a cosine in [-1, 1]",
            "patience": "an integer >= 1",
            "calibration_steps": "an integer >= 1",
        }
        for name, ok in checks.items():
            if not ok:
                raise MarvlError(f"reward parameter {name}={getattr(self, name)!r}: expected {expected[name]}")

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


PARAM_NAMES = tuple(RewardParams.__dataclass_fields__)
# the integer parameters (counts of steps); the others are reals. Read off the annotations, so a new parameter
# is declared once (``from __future__ import annotations`` makes them strings)
INT_PARAMS = tuple(f.name for f in fields(RewardParams) if f.type in (int, "int"))


def resolve_params(*layers: Mapping[str, Any]) -> RewardParams:
    """Merge parameter layers (registry defaults, task, task-by-backbone, make() kwargs); later wins."""
    merged: dict[str, Any] = {}
    for layer in layers:
        for key, value in layer.items():
            if key == "mode":
                continue
            if key not in PARAM_NAMES:
                raise unknown_choice("reward parameter", key, PARAM_NAMES)
            merged[key] = _param_number(key, value)
    return RewardParams(**merged)


def _param_number(key: str, value: Any) -> int | float:
    """``value`` as the int or float parameter ``key`` takes. Only numbers pass: float("0.1") would accept a
    string that registry files refuse, and True is an int whose float is 1.0."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Real):
        kind = "an integer" if key in INT_PARAMS else "a number (int or float)"
        got = "a bool" if isinstance(value, (bool, np.bool_)) else f"{type(value).__name__} {value!r}"
        raise MarvlError(f"reward parameter {key}={value!r}: expected {kind}, got {got}")
    if key not in INT_PARAMS:
        return float(value)
    if isinstance(value, numbers.Integral):
        return int(value)  # numpy integers too
    # 4.0 is an integer count; 4.5 stays a float, and RewardParams says it needs an integer
    number = float(value)
    return int(number) if number.is_integer() else number

"""Reward modes: which parts of MARVL a reward uses, and the parameters it takes.

A mode is a :class:`RewardMode`, one entry of the table :data:`MODES`: the score its shaping term is computed
from (one of the closed set :data:`SCORE_KINDS`, or none), whether it tracks the task's stages, whether CTS
gates it, and whether its base reward is the backend's own dense reward instead of the task reward. Every
consumer (the env, the reward pipeline, the state reward, the reward evaluation, the docs) reads these fields,
never a mode's name, so a new combination of existing parts is one table entry, or one
:func:`register_reward_mode` call outside the package. Per step::

    base   = info["dense_reward"] if mode.backend_reward else r_task
    reward = base + rho * shaping(r_vlm)   if mode.score is set (mode.shaped), else base

The table, with each mode's description, is generated into the docs (``docs/site/rewards.md``, "Reward modes").
Single-stage modes use one stage: the whole-task instruction and the final stage's goal image. The ``progress``
score reads each stage's progress off the simulator's state (``marvl_envs.progress``) and renders nothing: its
modes are upper-bound diagnostics, not rewards for real robots.

Example:
    >>> MODES["marvl"].score, MODES["marvl"].multi_stage, MODES["marvl"].gated, MODES["marvl"].uses_vlm
    ('tdp', True, True, True)
    >>> MODES["dense"].backend_reward, MODES["dense"].shaped
    (True, False)
    >>> try:  # a typo'd score kind is refused, naming the valid ones
    ...     RewardMode("my-mode", score="tpd")
    ... except ValueError as e:
    ...     for part in str(e).split("; "):
    ...         print(part)
    reward mode 'my-mode': unknown score kind 'tpd'
    valid choices (closest first): tdp, coordinate, cosine, progress, vlmrm (or score=None for no shaping term)
"""

from __future__ import annotations

import math
import numbers
import re
from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from types import MappingProxyType
from typing import Any

import numpy as np

from marvl_envs.errors import MarvlInputError, UnknownChoiceError, unknown_choice
from marvl_envs.reward.projection import (
    StageScore,
    coordinate_stage_score,
    cosine_stage_score,
    tdp_stage_score,
    vlmrm_stage_score,
)

READS = ("frame", "state")  # what a score kind reads: the encoder's embedding of the frame, or the simulator's state


@dataclass(frozen=True)
class ScoreKind:
    """One way to score a step against a stage: what it reads and the function that computes it.

    ``frame`` kinds are computed by :class:`~marvl_envs.reward.pipeline.RewardPipeline` with ``function`` on
    embeddings (so a mode of that kind loads the encoder and renders every step); the ``state`` kind is the
    stage's progress off the simulator's signals, computed by :class:`~marvl_envs.reward.state.StateReward`
    (``function`` None)."""

    name: str
    reads: str  # one of READS
    description: str
    function: StageScore | None = None  # reward/projection.py's *_stage_score
    uses_start: bool = False  # reads the stage's start embedding (the episode's first frame, or the last goal)
    single_stage: bool = True  # offers single-stage modes (the state score always follows every stage)

    def __post_init__(self) -> None:
        if self.reads not in READS:
            raise unknown_choice(f"score kind {self.name!r}: reads", self.reads, READS)
        if (self.function is not None) != (self.reads == "frame"):
            raise MarvlInputError(f"score kind {self.name!r}: a frame score has a function, a state score none")


# The closed set of scores. A new kind is a function in reward/projection.py (pure numpy, with a doctest; a frame
# kind's with the StageScore signature) and an entry here; modes (built-in or registered) only choose among these.
#: The closed set of score kinds a :class:`RewardMode` chooses from, by name (read-only).
SCORE_KINDS: Mapping[str, ScoreKind] = MappingProxyType(
    {
        k.name: k
        for k in (
            ScoreKind("cosine", "frame", "cos(frame, stage text): the raw image/text similarity", cosine_stage_score),
            ScoreKind(
                "tdp",
                "frame",
                "task direction projection: cos(P(frame - start) + start, P(text))",
                tdp_stage_score,
                uses_start=True,
            ),
            ScoreKind(
                "vlmrm", "frame", "VLM-RMs goal-baseline regularisation of the frame/text distance", vlmrm_stage_score
            ),
            ScoreKind(
                "coordinate",
                "frame",
                "the projected progress coordinate c_t (Appendix D), stage start to goal image, in [0, 1]",
                coordinate_stage_score,
                uses_start=True,
            ),
            ScoreKind(
                "progress",
                "state",
                "the stage's progress read off the simulator's state (perfect perception)",
                single_stage=False,
            ),
        )
    }
)

_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9+._-]*")


@dataclass(frozen=True)
class RewardMode:
    """One reward mode (an entry of :data:`MODES`); every field is checked when it is built.

    Args:
        name: what ``gym.make(..., reward=<name>)`` takes: letters, digits and ``+ . _ -``.
        score: the :data:`SCORE_KINDS` kind its shaping term ``r_vlm`` is computed from; None: no shaping term
            (the reward is the base reward alone).
        multi_stage: track the task's stages (``r_vlm = (k + r_stage) / K``); else one stage (the instruction and
            the final goal image). Needs a score.
        gated: CTS-gate the score (``sigmoid(kappa * (score - theta))``, theta calibrated per layout). Needs a score.
        backend_reward: the base reward is the backend's own dense reward (``info["dense_reward"]``, the paper's
            Oracle) instead of the task reward ``r_task``.
        description: one line for the docs' mode table.
    """

    name: str
    score: str | None = None
    multi_stage: bool = False
    gated: bool = False
    backend_reward: bool = False
    description: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not _NAME.fullmatch(self.name):
            raise MarvlInputError(
                f"reward mode name {self.name!r}: expected letters, digits and + . _ - (starting with a letter or a "
                "digit), as gym.make(reward=...) takes it"
            )
        if self.score is not None and self.score not in SCORE_KINDS:
            raise UnknownChoiceError(
                f"reward mode {self.name!r}: {unknown_choice('score kind', self.score, SCORE_KINDS)}"
                " (or score=None for no shaping term)"
            )
        for flag in ("multi_stage", "gated", "backend_reward"):
            if not isinstance(getattr(self, flag), bool):
                raise MarvlInputError(
                    f"reward mode {self.name!r}: {flag}={getattr(self, flag)!r}: expected True or False"
                )
        for flag in ("multi_stage", "gated"):
            if getattr(self, flag) and self.score is None:
                raise MarvlInputError(
                    f"reward mode {self.name!r}: {flag}=True needs a score to apply to (score=None adds no shaping "
                    f"term); choose a score kind: {', '.join(SCORE_KINDS)}"
                )
        kind = self.score_kind
        if kind is not None and not kind.single_stage and not self.multi_stage:
            raise MarvlInputError(
                f"reward mode {self.name!r}: score {self.score!r} follows every stage of the task; set multi_stage=True"
            )
        if not isinstance(self.description, str):
            raise MarvlInputError(f"reward mode {self.name!r}: description must be a string")

    @property
    def score_kind(self) -> ScoreKind | None:
        """The :data:`SCORE_KINDS` entry of :attr:`score` (None for an unshaped mode)."""
        return None if self.score is None else SCORE_KINDS[self.score]

    @property
    def uses_vlm(self) -> bool:
        """Scores frames with the encoder: the env loads it and renders every step."""
        kind = self.score_kind
        return kind is not None and kind.reads == "frame"

    @property
    def from_state(self) -> bool:
        """A perfect-perception control: its score is the simulator's per-stage progress, not a frame's."""
        kind = self.score_kind
        return kind is not None and kind.reads == "state"

    @property
    def shaped(self) -> bool:
        """Adds rho * a shaping reward to its base reward (every mode with a score)."""
        return self.score is not None

    @property
    def backend_only(self) -> bool:
        """The backend's own dense reward with nothing added (``dense``): the reference reward evaluations compare
        every mode with."""
        return self.backend_reward and not self.shaped


_TABLE: dict[str, RewardMode] = {
    m.name: m
    for m in (
        RewardMode("sparse", description="task reward only (1 on success, else 0)"),
        RewardMode("dense", backend_reward=True, description="the backend's hand-made dense reward (Oracle)"),
        RewardMode("clip", score="cosine", description="raw image/instruction cosine (VLM-RM style)"),
        RewardMode("vlmrm", score="vlmrm", description="goal-baseline regularisation (VLM-RMs-GB)"),
        RewardMode("tdp", score="tdp", description="task direction projection, ungated"),
        RewardMode("tdp+cts", score="tdp", gated=True, description="TDP + confidence-thresholded shaping"),
        RewardMode("marvl", score="tdp", multi_stage=True, gated=True, description="the full method"),
        RewardMode(
            "marvl-no-tdp",
            score="cosine",
            multi_stage=True,
            gated=True,
            description="ablation: no task direction projection",
        ),
        RewardMode(
            "marvl-no-stages", score="tdp", gated=True, description="ablation: no multi-stage (same as tdp+cts)"
        ),
        RewardMode("marvl-no-cts", score="tdp", multi_stage=True, description="ablation: no gating"),
        RewardMode(
            "marvl-coordinate",
            score="coordinate",
            multi_stage=True,
            description="variant: stages scored by the progress coordinate c_t, ungated (the start earns 0)",
        ),
        RewardMode(
            "marvl-state",
            score="progress",
            multi_stage=True,
            gated=True,
            description="control: MARVL with a perfect encoder (state)",
        ),
        RewardMode(
            "progress", score="progress", multi_stage=True, description="control: r_task + rho * state progress"
        ),
    )
}
#: The package's own modes' names, in table order (registered modes follow them in :data:`MODES`).
BUILTIN_MODES = tuple(_TABLE)
#: The reward-mode table, by name: read-only, and live (:func:`register_reward_mode` adds to it).
MODES: Mapping[str, RewardMode] = MappingProxyType(_TABLE)


def register_reward_mode(mode: RewardMode) -> RewardMode:
    """Add a reward mode: ``gym.make(id, reward=mode.name)`` and registry files' ``[reward] mode`` then take it.

    A mode combines the existing parts (a :data:`SCORE_KINDS` score, stages, the CTS gate, the base reward); its
    fields are checked when the :class:`RewardMode` is built. Refuses a name already in the table, so a plugin
    cannot silently replace a built-in mode. Returns ``mode``.

    Example:
        >>> import marvl_envs
        >>> marvl_envs.register_reward_mode(
        ...     marvl_envs.RewardMode("dense+marvl", score="tdp", multi_stage=True, gated=True, backend_reward=True,
        ...                           description="the backend's dense reward + rho * MARVL's"))  # doctest: +SKIP
    """
    if not isinstance(mode, RewardMode):
        raise MarvlInputError(f"register_reward_mode: expected a marvl_envs.RewardMode, got {type(mode).__name__}")
    if mode.name in _TABLE:
        raise MarvlInputError(f"register_reward_mode: a reward mode named {mode.name!r} is already in the table")
    _TABLE[mode.name] = mode
    return mode


def get_mode(name: str) -> RewardMode:
    if name not in MODES:
        raise unknown_choice("reward mode", name, MODES, "pass reward=<mode> to gym.make")
    return MODES[name]


def reference_mode() -> RewardMode:
    """The reward the reward evaluation compares every mode with: the first :attr:`~RewardMode.backend_only` mode
    of the table (``dense``; built-in modes come first)."""
    return next(m for m in MODES.values() if m.backend_only)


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
    # not the paper's: 0 leaves the CTS threshold at the random-frame quantile; f > 0 raises stage k's threshold to
    # at least its score f of the way from the stage's start to its goal image (reward/pipeline.py, gate floors)
    gate_floor: float = 0.0
    # not the paper's: 0 compares the frame with the current stage's goal image only; n > 0 with the next n stages'
    # goal images too, and a goal held for `patience` steps finishes every stage up to its own (reward/stages.py)
    stage_lookahead: int = 0

    def __post_init__(self) -> None:
        checks = {
            "rho": math.isfinite(self.rho) and self.rho >= 0,  # a negative weight would reward moving away
            "alpha": 0.0 <= self.alpha <= 1.0,
            "quantile": 0.0 < self.quantile <= 1.0,
            "kappa": math.isfinite(self.kappa) and self.kappa > 0,
            "stage_threshold": -1.0 <= self.stage_threshold <= 1.0,
            "patience": isinstance(self.patience, int) and self.patience >= 1,
            "calibration_steps": isinstance(self.calibration_steps, int) and self.calibration_steps >= 1,
            "gate_floor": 0.0 <= self.gate_floor <= 1.0,
            "stage_lookahead": isinstance(self.stage_lookahead, int) and self.stage_lookahead >= 0,
        }
        expected = {
            "rho": "a finite number >= 0",
            "alpha": "a number in [0, 1]",
            "quantile": "a number in (0, 1]",
            "kappa": "a positive number",
            "stage_threshold": "a cosine in [-1, 1]",
            "patience": "an integer >= 1",
            "calibration_steps": "an integer >= 1",
            "gate_floor": "a fraction in [0, 1] (0: the paper's threshold alone)",
            "stage_lookahead": "an integer >= 0 (0: the paper's, the current stage's goal image only)",
        }
        for name, ok in checks.items():
            if not ok:
                raise MarvlInputError(f"reward parameter {name}={getattr(self, name)!r}: expected {expected[name]}")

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
        raise MarvlInputError(f"reward parameter {key}={value!r}: expected {kind}, got {got}")
    if key not in INT_PARAMS:
        return float(value)
    if isinstance(value, numbers.Integral):
        return int(value)  # numpy integers too
    # 4.0 is an integer count; 4.5 stays a float, and RewardParams says it needs an integer
    number = float(value)
    return int(number) if number.is_integer() else number


__all__ = [
    "BUILTIN_MODES",
    "INT_PARAMS",
    "MODES",
    "PARAM_NAMES",
    "READS",
    "SCORE_KINDS",
    "RewardMode",
    "RewardParams",
    "ScoreKind",
    "get_mode",
    "reference_mode",
    "register_reward_mode",
    "resolve_params",
]

"""The composition root: the one place that turns make options into an env's parts.

``MarvlEnv`` checks its options, then asks here for its simulator adapter (through the backend table),
its encoder and its VLM reward. The parts get explicit inputs (task and camera specs, frame setup, a goal
source, an encoder, resolved parameters) and know nothing of the env, so each can be built, tested and
reused alone (the vector env shares one encoder; ``goal_mode="episode"`` gets a scratch simulator from
the factory built here).

Each part can also be passed in (:class:`EnvParts`, ``MarvlEnv(..., parts=EnvParts(...))``): a registry of the
caller's own instead of ``catalog.registry()``, a backend entry instead of the backend table's, a
simulator adapter (or a factory of them), an encoder instead of the encoder cache's, a reward model. What is
not passed is built here as ``gym.make`` builds it; what is passed is checked against the options
(:func:`check_sim`, :func:`check_encoder`, :func:`check_reward_model`) and never closed by the env.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any

from marvl_envs import catalog
from marvl_envs.backends import Backend, SimOptions, backend
from marvl_envs.episode_goals import EpisodeGoals, FixedGoals, GoalSource
from marvl_envs.errors import MarvlInputError
from marvl_envs.registry import Registry
from marvl_envs.reward.modes import RewardMode, resolve_params
from marvl_envs.reward.vlm import FrameSetup, VlmReward
from marvl_envs.specs import CameraSpec, SuiteSpec, TaskSpec

if TYPE_CHECKING:
    from marvl_envs.encoders import Encoder
    from marvl_envs.reward.state import StateReward
    from marvl_envs.sim.base import SimAdapter

# what builds a simulator adapter: called as ``SimAdapter.build`` is (an adapter class's ``build`` is one)
SimFactory = Callable[[TaskSpec, SuiteSpec, CameraSpec, tuple[int, int], SimOptions], "SimAdapter"]


@dataclass(frozen=True)
class EnvParts:
    """The parts of a :class:`~marvl_envs.env.MarvlEnv` its caller passes in; each one left None is built as
    ``gym.make`` builds it (from the process-wide registry, backend table and encoder cache).

    Attributes:
        registry: where the env reads its task, suite, cameras and reward defaults (e.g. a
            :func:`marvl_envs.registry.load_files` result); default ``catalog.registry()``.
        backend: the backend-table entry of the task's suite (its name must be the suite's ``backend``): option
            checks, camera kinds, signals, and the simulators it builds; default the table's entry of that name.
        sim: a :class:`~marvl_envs.sim.base.SimAdapter` for this task, suite, camera and options (borrowed: the env
            never closes it), or a ``SimFactory`` (e.g. an adapter class's ``build``) the env calls for its own
            simulator and for ``goal_mode="episode"``'s scratch simulator (those it owns and closes). Default: the
            backend entry builds them.
        encoder: the encoder of a VLM mode (borrowed); default the encoder cache's for ``backbone``.
        reward_model: a :class:`~marvl_envs.reward.vlm.VlmReward` (VLM modes) or
            :class:`~marvl_envs.reward.state.StateReward` (state modes) built for this env's task, camera and
            frames (borrowed: the env does not close it); default built from the registry and the options.

    An env given parts does not pickle (its parts are the caller's): build it in the process that uses it.
    """

    registry: Registry | None = None
    backend: Backend | None = None
    sim: SimAdapter | SimFactory | None = None
    encoder: Encoder | None = None
    reward_model: VlmReward | StateReward | None = None

    def given(self) -> list[str]:
        """The names of the parts passed in, for messages."""
        return [f.name for f in fields(self) if getattr(self, f.name) is not None]


def make_adapter(
    task: TaskSpec,
    camera: CameraSpec,
    image_size: tuple[int, int],
    render_quality: str,
    observation: str,
    goal_observation: str | None = None,
    pybullet_renderer: str | None = None,
    *,
    registry: Registry | None = None,
    entry: Backend | None = None,
    factory: SimFactory | None = None,
) -> SimAdapter:
    """The sim adapter for a task, from the backend table; imports its simulator only now.

    ``registry``, ``entry``: where the suite and the backend entry come from (default: the process-wide
    registry and backend table); ``factory``: what builds the adapter once ``entry`` has checked the options
    (default ``entry``'s adapter class)."""
    suite = (registry or catalog.registry()).suites[task.suite]
    options = SimOptions(render_quality, observation, goal_observation, pybullet_renderer)
    entry = entry or backend(suite.backend)
    if factory is None:
        return entry.build(task, suite, camera, image_size, options)
    entry.check_options(options)
    return factory(task, suite, camera, image_size, options)


def check_backend(entry: Backend | None, suite: SuiteSpec) -> Backend:
    """The backend entry of ``suite``: ``entry`` (:attr:`EnvParts.backend`) once checked, else the table's."""
    if entry is None:
        return backend(suite.backend)
    if not isinstance(entry, Backend):
        raise MarvlInputError(f"parts.backend: expected a marvl_envs.backends.Backend, got {type(entry).__name__}")
    if entry.name != suite.backend:
        raise MarvlInputError(
            f"parts.backend is the {entry.name!r} backend, but suite {suite.name!r} runs on {suite.backend!r}: "
            f"pass the {suite.backend!r} entry, or no backend (the table's)"
        )
    return entry


def check_sim(
    sim: SimAdapter,
    task: TaskSpec,
    suite: SuiteSpec,
    camera: CameraSpec,
    size: tuple[int, int] | None,
    options: SimOptions,
) -> None:
    """Refuse an injected adapter (:attr:`EnvParts.sim`) built for another task, suite, camera, frame size
    (``size``: the one asked for, None for ``"auto"``) or other make options than the env's."""
    wrong = []
    if sim.task != task:
        theirs = "another spec of it" if sim.task.name == task.name else repr(sim.task.name)
        wrong.append(f"its task is {theirs} (the env's: {task.name!r})")
    if sim.suite.name != suite.name:
        wrong.append(f"its suite is {sim.suite.name!r} (the env's: {suite.name!r})")
    if sim.camera != camera:
        wrong.append(f"its camera is {sim.camera.name!r} (the env's: {camera.name!r}; pass camera=... to match)")
    if size is not None and tuple(sim.image_size) != size:
        wrong.append(f"it renders {tuple(sim.image_size)} frames (image_size={size})")
    built_with = getattr(sim, "options", None)
    if isinstance(built_with, SimOptions):  # what a BackendAdapter was built with
        for f in fields(SimOptions):
            if getattr(built_with, f.name) != getattr(options, f.name):
                wrong.append(f"{f.name}={getattr(built_with, f.name)!r} (the env's: {getattr(options, f.name)!r})")
    if wrong:
        raise MarvlInputError(
            f"parts.sim ({type(sim).__name__}) does not fit this env: " + "; ".join(wrong) + ". Build the adapter "
            "with the env's task, suite, camera and options, or pass a factory (e.g. the adapter class's build) "
            "as parts.sim and let the env build it"
        )


def check_encoder(
    encoder: Encoder,
    mode: RewardMode,
    backbone: str | None,
    device: str | None,
    precision: str | None,
    runtime: str | None,
) -> str:
    """Refuse an injected encoder (:attr:`EnvParts.encoder`) a mode does not use, or options it contradicts;
    returns the backbone spec calibration keys name (``backbone``, else the encoder's ``spec``)."""
    if not mode.uses_vlm:
        raise MarvlInputError(
            f"parts.encoder was given, but reward={mode.name!r} encodes no frames: drop the encoder, or use a mode "
            "that encodes them (e.g. reward='marvl')"
        )
    if backbone is not None and backbone.strip() != encoder.spec:
        raise MarvlInputError(
            f"backbone={backbone!r} contradicts parts.encoder, whose spec is {encoder.spec!r}: drop backbone (the "
            "encoder's spec is used), or pass the encoder of that backbone"
        )
    for name, value in (("device", device), ("precision", precision), ("runtime", runtime)):
        has = getattr(encoder, name, "torch" if name == "runtime" else None)
        if value is not None and value != has:
            raise MarvlInputError(
                f"{name}={value!r} contradicts parts.encoder, which has {name}={has!r}: drop {name} (an injected "
                "encoder is used as it was built), or build the encoder with it"
            )
    return encoder.spec


def check_reward_options(model: VlmReward | StateReward, mode: RewardMode, options: Mapping[str, Any]) -> None:
    """Refuse an injected reward model (:attr:`EnvParts.reward_model`) of the wrong kind for ``mode``, or given
    with options (set ones in ``options``) that configure a reward model, which it already is."""
    from marvl_envs.reward.state import StateReward

    kind = VlmReward if mode.uses_vlm else StateReward if mode.from_state else None
    if kind is None:
        raise MarvlInputError(
            f"parts.reward_model was given, but reward={mode.name!r} has no reward model (its reward is the task's "
            "or the backend's): drop it, or use a VLM or state mode"
        )
    if not isinstance(model, kind):
        raise MarvlInputError(
            f"parts.reward_model is a {type(model).__name__}; reward={mode.name!r} takes a {kind.__name__}"
        )
    if model.mode != mode:
        raise MarvlInputError(
            f"parts.reward_model computes reward={model.mode.name!r}, not {mode.name!r}: drop reward=..., or pass a "
            "reward model of that mode"
        )
    set_options = [name for name, value in options.items() if value is not None]
    if set_options:
        raise MarvlInputError(
            f"{', '.join(set_options)}: these configure the reward model, and parts.reward_model is one already "
            "built: drop them, or build the reward model with them"
        )


def check_reward_model(
    model: VlmReward | StateReward, task: TaskSpec, camera: CameraSpec, frames: FrameSetup, encoder: Encoder | None
) -> None:
    """Refuse an injected reward model built for another task, camera, frames or encoder than the env's."""
    if isinstance(model, VlmReward):
        wrong = [
            f"its {what} is {theirs!r} (the env's: {ours!r})"
            for what, theirs, ours in (
                ("task", model.task.name, task.name),
                ("camera", model.camera.name, camera.name),
                ("frame setup", model.frames, frames),
            )
            if theirs != ours
        ]
        for what, theirs, ours in (("task", model.task, task), ("camera", model.camera, camera)):
            if theirs != ours and theirs.name == ours.name:
                wrong.append(f"it was built for another spec of {what} {ours.name!r}")
        if encoder is not None and model.encoder is not encoder:
            wrong.append("its encoder is not parts.encoder")
    else:
        wrong = [f"its task is {model.task!r} (the env's: {task.name!r})"] if model.task not in ("", task.name) else []
    if wrong:
        raise MarvlInputError(
            f"parts.reward_model ({type(model).__name__}) does not fit this env: "
            + "; ".join(wrong)
            + ". Build it for the env's task, camera and frames (see the env's task_spec, camera_spec, image_size)"
        )


def build_encoder(
    backbone: str | None, device: str | None = None, precision: str | None = None, runtime: str | None = None
) -> Encoder:
    """The (process-cached) encoder for a backbone spec; torch is imported only now."""
    from marvl_envs.encoders import get_encoder

    return get_encoder(backbone, device=device, precision=precision, runtime=runtime)


def build_goal_source(
    task: TaskSpec,
    camera: CameraSpec,
    goal_mode: str,
    frames: FrameSetup,
    options: SimOptions,
    *,
    registry: Registry | None = None,
    entry: Backend | None = None,
    factory: SimFactory | None = None,
) -> GoalSource:
    """The goal images of a VLM reward; ``registry``, ``entry``, ``factory``: as for :func:`make_adapter` (what
    builds the scratch simulator of ``goal_mode="episode"``)."""
    if camera.name == "inline" and goal_mode == "fixed":
        goal_mode = "episode"  # no shipped images exist for an inline pose: render them per episode
    if goal_mode == "fixed":
        return FixedGoals(task, camera)

    def scratch() -> SimAdapter:  # captures specs, options and the given builders only: no reference to the env
        return make_adapter(
            task, camera, frames.image_size, options.render_quality, options.observation,
            pybullet_renderer=options.pybullet_renderer, registry=registry, entry=entry, factory=factory,
        )  # fmt: skip

    return EpisodeGoals(task, camera, scratch)


def build_vlm_reward(
    *,
    task: TaskSpec,
    camera: CameraSpec,
    frames: FrameSetup,
    options: SimOptions,
    encoder: Encoder,
    backbone: str | None,
    mode: RewardMode,
    goal_mode: str,
    calibration: str | os.PathLike[str] | None,
    overrides: Mapping[str, Any],
    registry: Registry | None = None,
    entry: Backend | None = None,
    factory: SimFactory | None = None,
) -> VlmReward:
    """The VLM reward for a task x camera: registry reward settings layered under ``overrides``
    (``registry``, ``entry``, ``factory``: as for :func:`build_goal_source`)."""
    from marvl_envs.encoders import resolve_backbone

    spec = resolve_backbone(backbone)  # the spec as the user named it: calibration files are keyed by it
    # a derived backbone (finetuned:<dir>) takes the registry's reward settings of the backbone it came from
    layers = (registry or catalog.registry()).reward_layers(task.name, getattr(encoder, "reward_key", spec))
    params = resolve_params(*layers, overrides)
    goals = build_goal_source(task, camera, goal_mode, frames, options, registry=registry, entry=entry, factory=factory)
    return VlmReward(
        task=task, camera=camera, frames=frames, encoder=encoder, backbone=spec, mode=mode, params=params,
        goals=goals, calibration=calibration,
    )  # fmt: skip


__all__ = [
    "EnvParts",
    "SimFactory",
    "build_encoder",
    "build_goal_source",
    "build_vlm_reward",
    "check_backend",
    "check_encoder",
    "check_reward_model",
    "check_reward_options",
    "check_sim",
    "make_adapter",
]

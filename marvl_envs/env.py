"""MarvlEnv: a backend task + a camera + an encoder + the MARVL reward, as one ``gym.Env``.

Example:
    >>> import gymnasium as gym, marvl_envs
    >>> env = gym.make("MARVL-drawer-open-v0", reward="sparse")
    >>> obs, info = env.reset(seed=0)
    >>> obs.shape
    (39,)
"""

from __future__ import annotations

import dataclasses
import inspect
import os
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from marvl_envs import catalog
from marvl_envs.backends import Backend, SimOptions, backend
from marvl_envs.compose import (
    EnvParts,
    SimFactory,
    build_encoder,
    build_vlm_reward,
    check_backend,
    check_encoder,
    check_reward_model,
    check_reward_options,
    check_sim,
    make_adapter,
)
from marvl_envs.errors import MarvlInputError, unknown_choice, unknown_option
from marvl_envs.registry import REWARD_PARAMS, camera_from_mapping
from marvl_envs.reward.modes import RewardMode, get_mode, resolve_params
from marvl_envs.reward.pipeline import StageEmbeddings
from marvl_envs.reward.shaping import Shaping, check_task_reward, task_reward_of
from marvl_envs.reward.state import StateReward, task_progress
from marvl_envs.reward.vlm import FrameSetup, VlmReward
from marvl_envs.sim.base import SimAdapter
from marvl_envs.specs import GOAL_MODES, GOAL_OBSERVATIONS, LAYOUTS, RENDER_QUALITIES, CameraSpec, SuiteSpec, TaskSpec

if TYPE_CHECKING:
    from marvl_envs.encoders import Encoder

INVALID_ACTION_POLICIES = ("raise", "clip")


@dataclass(frozen=True)
class SimStep:
    """The first half of a step (simulated and rendered, no model yet): what ``finish_step`` takes."""

    obs: Any
    backend_info: dict[str, Any]
    frame: np.ndarray | None  # None when the mode needs no frame

    @property
    def rendered(self) -> np.ndarray:
        """The frame, for a mode that renders one (the encoder's input)."""
        assert self.frame is not None, "this env's reward mode renders no frame"
        return self.frame


MIN_IMAGE_SIDE = 16  # smaller frames carry no picture any encoder can use
AUTO_RENDER_SCALE = 2  # "auto" renders at this multiple of the encoder's input size (see resolve_image_size)
MAX_IMAGE_SIDE = 1024  # one 1024 px software render is already ~0.3 s; beyond it a typo is likelier than intent


def resolve_layout(goal_observation: str, layout: str | None, layout_seed: Any) -> str:
    """The task layout of an env: ``layout`` if given, else ``fixed`` for a hidden goal and ``episode`` otherwise.

    A hidden goal comes with one layout for every episode, as Meta-World's goal-hidden envs (their task
    vector frozen at construction) and the paper's protocol (FuRL's fixed-goal tasks, evaluated on the
    training seed's layout) have it: a policy that cannot see the goal can learn where it is only if it
    stays put. A new hidden goal every episode would leave reach, push, ... unlearnable whatever the reward.

    Example:
        >>> resolve_layout("hidden", None, None), resolve_layout("visible", None, None)
        ('fixed', 'episode')
    """
    if layout is not None and layout not in LAYOUTS:
        raise unknown_choice("layout", layout, LAYOUTS)
    if layout_seed is not None:
        if isinstance(layout_seed, (bool, np.bool_)) or not isinstance(layout_seed, (int, np.integer)):
            raise MarvlInputError(f"layout_seed={layout_seed!r}: expected an integer seed (or None)")
        if not 0 <= int(layout_seed) < 2**31 - 1:
            raise MarvlInputError(f"layout_seed={layout_seed!r}: expected a seed in [0, 2**31 - 1)")
        if layout == "episode":
            raise MarvlInputError(
                f'layout_seed={layout_seed!r} with layout="episode": a new layout is drawn every episode, so there is '
                'no layout to seed; drop layout_seed, or use layout="fixed"'
            )
        return "fixed"
    return layout or ("fixed" if goal_observation == "hidden" else "episode")


def check_image_size(image_size: Any) -> tuple[int, int] | None:
    """``image_size`` as (height, width), or None for ``"auto"``/None; a clear error for anything else."""
    if image_size is None or (isinstance(image_size, str) and image_size == "auto"):
        return None
    what = f"image_size={image_size!r}"
    hint = f'give (height, width) or one side as whole numbers in {MIN_IMAGE_SIDE}..{MAX_IMAGE_SIDE}, or "auto"'
    sides = [image_size, image_size] if isinstance(image_size, (int, np.integer)) else image_size
    if isinstance(sides, (str, bytes)) or not isinstance(sides, (list, tuple, np.ndarray)) or len(sides) != 2:
        raise MarvlInputError(f"{what}: {hint}")
    out = []
    for side in sides:
        # bool is an int subclass and 64.7 would silently truncate: only true integers pass
        if isinstance(side, (bool, np.bool_)) or not isinstance(side, (int, np.integer)):
            raise MarvlInputError(f"{what}: {side!r} is not a whole number; {hint}")
        if not MIN_IMAGE_SIDE <= int(side) <= MAX_IMAGE_SIDE:
            raise MarvlInputError(f"{what}: {int(side)} is outside {MIN_IMAGE_SIDE}..{MAX_IMAGE_SIDE}; {hint}")
        out.append(int(side))
    return out[0], out[1]


def resolve_image_size(
    requested: tuple[int, int] | None, suite_size: tuple[int, int], encoder: Any | None
) -> tuple[int, int]:
    """The frame size to render: the user's, else twice the encoder's input size up to the suite's, else the suite's.

    Measured with ``marvl eval-reward`` (docs/site/reward-quality.md, "Frame size"): frames rendered at
    ``mini``'s 64 px input lose reward fidelity (thin parts alias away; marvl mean Spearman 0.83), frames
    rendered at 2x and downsampled keep it (0.93, as 224 px does), and cost little more than 64 px on MuJoCo's
    geometry-bound renderer. CLIP ViT-B-32 (224 px input) renders at the suite's 224, as the paper does.
    """
    if requested is not None:
        return requested
    height, width = int(suite_size[0]), int(suite_size[1])
    side = getattr(encoder, "input_size", None)
    if side:
        scaled = AUTO_RENDER_SCALE * int(side)
        return min(scaled, height), min(scaled, width)
    return height, width


class MarvlEnv(gym.Env):
    """A manipulation task that renders its own camera and returns the MARVL reward.

    Args:
        task: registry task name, e.g. ``"drawer-open"``, or a :class:`~marvl_envs.specs.TaskSpec` (one the
            registry lacks takes its name's place in this env's registry; its suite must be there).
        camera: a camera name declared for the task's suite, or an inline pose as a dict
            (``{"position": [...], "lookat": [...], "fovy": 45}`` for MuJoCo, ``{"target": [...],
            "distance": 1, "yaw": 90, "pitch": -30}`` for PyBullet). Default: the suite's.
        reward: reward mode, a name in :data:`marvl_envs.reward.modes.MODES` (built-in, or added with
            :func:`marvl_envs.reward.modes.register_reward_mode`); default from the registry (``marvl``).
            ``marvl-state`` and ``progress`` are perfect-perception controls that score the simulator's state
            (``marvl_envs.reward.state``): upper-bound diagnostics, not rewards for real robots.
        backbone: encoder spec (``openclip:ViT-B-32@laion2b_s34b_b79k``, ``mini``, ``tiny-random``,
            ...); default ``$MARVL_BACKBONE`` or the paper's CLIP.
        render_mode: ``"rgb_array"`` returns the frame the reward model sees.
        render_quality: ``full`` | ``no-msaa`` | ``fast`` | ``decimated`` (MuJoCo only; default from the registry).
        image_size: ``(height, width)`` or one int for a square frame, each 16..MAX_IMAGE_SIDE; ``"auto"``
            (default): VLM modes render at twice the encoder's input size, at most the suite's (``mini``: 128,
            CLIP ViT-B-32: 224), other modes at the suite's size (224); see docs/site/reward-quality.md, "Frame size".
        observation: ``"flat"`` (default) or ``"dict"`` (Panda-Gym's own Dict form).
        goal_observation: Meta-World: ``"hidden"`` (default; the goal position entries obs[-3:] are
            zero, the paper's hidden-goal protocol) or ``"visible"``. Panda keeps its desired goal.
        layout: ``"fixed"``: every episode has the same task layout (goal and object positions), drawn
            from ``layout_seed``, or else from the last ``reset(seed=...)`` (an unseeded reset keeps it);
            ``"episode"``: a new layout every episode. Default: ``fixed`` with a hidden goal (Meta-World's
            default, the paper's protocol: see :func:`resolve_layout`), ``episode`` otherwise.
        layout_seed: the seed of a fixed layout (implies ``layout="fixed"``): a training env and its
            evaluation env given the same ``layout_seed`` see the same task whatever their reset seeds.
        pybullet_renderer: Panda: ``"tiny"`` (default, from the registry), ``"tiny-noshadow"`` (Tiny without
            its shadow pass, ~1.9x cheaper frames) or ``"egl"`` (docs/site/performance.md, "Rendering").
        terminate_on_success: end the episode at the first successful step (default False: the
            backend's episode length, as Meta-World's benchmark protocol does).
        invalid_action: non-finite actions always raise; out-of-range actions are clipped to the
            action space (``"clip"``, default) or raise (``"raise"``).
        goal_mode: ``fixed`` (shipped goal images) or ``episode`` (goals rendered for this episode
            by an oracle rollout in a scratch simulator); default from the registry.
        id_camera: set by the env id's registration (``MARVL-<task>-<camera>-v0``); a different
            ``camera`` is refused rather than rendered under the id's name.
        calibration: path of a ``marvl calibrate`` file (the CTS threshold then comes from it), or
            ``"auto"``: the file ``marvl calibrate`` wrote to its default place, if any; else online.
        device, precision: encoder placement and autocast (``fp32`` | ``bf16`` | ``fp16``).
        runtime: what runs an openclip image tower: ``torch`` (default, or env ``MARVL_RUNTIME``) or
            ``openvino`` (CPU, fp32; docs/site/performance.md, "Encoders").
        task_reward: the sparse task reward's convention: ``"success"`` (1 on success, else 0; the paper's
            text) or ``"success-1"`` (-1 on every step, 0 on success; the paper's code, FuRL's). Every shaped
            mode adds ``rho *`` its shaping to it; a mode with ``backend_reward`` (``dense``) starts from the
            backend's own reward instead.
        shaping: ``"absolute"`` (``rho * r_vlm``, the paper's) or ``"potential"`` (``rho * (gamma * r_vlm(t) -
            r_vlm(t-1))``, potential-based: pays nothing for standing still); see ``marvl_envs.reward.shaping``.
        gamma: the learner's discount, for ``shaping="potential"`` (required there, refused otherwise).
        info_embedding: put the frame's image embedding (float32, the backbone's dimension) in ``info["embedding"]``
            at reset and every step (VLM modes; stacked by vector envs), for training-side reward learners;
            the stage texts' and goal images' embeddings are :attr:`stage_embeddings`.
        parts: what the env would otherwise build from process-wide state, passed in
            (:class:`marvl_envs.compose.EnvParts`: a registry, a backend entry, a simulator adapter or factory, an
            encoder, a reward model); each part left out is built as ``gym.make`` builds it. Passed parts are
            borrowed: the env closes what it built (its simulator, reward model, scratch simulators) and never
            what it was given. An env with parts does not pickle.
        **reward_params: ``rho``, ``alpha``, ``quantile``, ``kappa``, ``stage_threshold``,
            ``patience``, ``calibration_steps``.

    Example (parts passed in; nothing process-wide is read for them or changed):
        >>> from marvl_envs.compose import EnvParts, make_adapter
        >>> from marvl_envs import catalog
        >>> reg = catalog.registry()
        >>> sim = make_adapter(reg.tasks["reach"], reg.camera("reach", None), (64, 64), "fast", "flat")
        >>> env = MarvlEnv("reach", reward="sparse", image_size=64, parts=EnvParts(registry=reg, sim=sim))
        >>> env.reset(seed=0)[0].shape
        (39,)
        >>> env.close(); sim.close()  # the env closes what it built, the caller what it passed
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 30}  # noqa: RUF012 - gymnasium's convention
    action_space: spaces.Box

    def __init__(
        self,
        task: str | TaskSpec,
        camera: str | Mapping[str, Any] | None = None,
        *,
        reward: str | None = None,
        backbone: str | None = None,
        render_mode: str | None = None,
        render_quality: str | None = None,
        image_size: tuple[int, int] | int | str | None = "auto",
        observation: str = "flat",
        goal_observation: str | None = None,
        layout: str | None = None,
        layout_seed: int | None = None,
        pybullet_renderer: str | None = None,
        terminate_on_success: bool = False,
        invalid_action: str = "clip",
        goal_mode: str | None = None,
        calibration: str | os.PathLike[str] | None = None,
        device: str | None = None,
        precision: str | None = None,
        runtime: str | None = None,
        task_reward: str = "success",
        shaping: str = "absolute",
        gamma: float | None = None,
        info_embedding: bool = False,
        id_camera: str | None = None,
        parts: EnvParts | None = None,
        **reward_params: Any,
    ) -> None:
        self._parts = check_parts(parts)
        suite = self._resolve_task(task, camera, id_camera)
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise unknown_choice("render_mode", render_mode, self.metadata["render_modes"])
        self.render_mode = render_mode
        quality = render_quality or suite.render_quality
        _check_options(self._backend, render_quality, quality, invalid_action, goal_mode, terminate_on_success,
                       calibration)  # fmt: skip
        _check_reward_params(reward_params)
        # what pickling rebuilds the env from (see __getstate__); a task spec the registry holds pickles by name
        task_arg = task if self._own_task_spec else self.task_spec.name
        self._init_kwargs = dict(
            task=task_arg, camera=camera, reward=reward, backbone=backbone, render_mode=render_mode,
            render_quality=render_quality, image_size=image_size, observation=observation,
            goal_observation=goal_observation, layout=layout, layout_seed=layout_seed,
            pybullet_renderer=pybullet_renderer, terminate_on_success=terminate_on_success,
            invalid_action=invalid_action, goal_mode=goal_mode, calibration=calibration, device=device,
            precision=precision, runtime=runtime, task_reward=task_reward, shaping=shaping, gamma=gamma,
            info_embedding=info_embedding, id_camera=id_camera, **reward_params,
        )  # fmt: skip
        requested_size = check_image_size(image_size)  # before anything is built
        self.terminate_on_success = bool(terminate_on_success)
        self.invalid_action = invalid_action
        self.sim_render_quality, self.observation_form = quality, observation
        self._set_layout(suite, goal_observation, layout, layout_seed)
        self.pybullet_renderer = pybullet_renderer
        self.mode: RewardMode = self._resolve_mode(reward)  # before building a simulator
        self.task_reward = check_task_reward(task_reward)
        self.info_embedding = check_info_embedding(info_embedding, self.mode)
        self.shaping = Shaping.of(shaping, gamma, self.mode)
        if self._parts.reward_model is not None:
            options = dict(backbone=backbone, goal_mode=goal_mode, calibration=calibration, device=device,
                           precision=precision, runtime=runtime, **reward_params)  # fmt: skip
            check_reward_options(self._parts.reward_model, self.mode, options)
        # built first: "auto" renders at the size the encoder consumes
        encoder, backbone = self._resolve_encoder(backbone, device, precision, runtime)
        self._build_adapter(suite, requested_size, encoder, quality, observation)
        self._build_rewards(encoder, backbone, goal_mode, calibration, reward_params)
        self._potential = 0.0  # potential-based shaping: the previous state's r_vlm
        self._frame: np.ndarray | None = None
        self._steps = 0
        self._needs_reset = True

    # --- construction helpers ----------------------------------------------------------------------------------
    def _resolve_task(
        self, task: str | TaskSpec, camera: str | Mapping[str, Any] | None, id_camera: str | None
    ) -> SuiteSpec:
        """Set the registry and backend entry the env reads, :attr:`task_spec` and :attr:`camera_spec`; returns
        the task's suite."""
        reg = self._parts.registry or catalog.registry()
        self._own_task_spec = False  # a task spec of the caller's own, not the registry's
        if isinstance(task, TaskSpec):
            if task.suite not in reg.suites:
                raise MarvlInputError(
                    f"task {task.name!r}: its suite {task.suite!r} is not in the registry; pass "
                    "parts=EnvParts(registry=...) with a registry that declares it"
                )
            if reg.tasks.get(task.name) != task:  # a spec of the caller's own takes its name's place, here only
                reg = dataclasses.replace(reg, tasks=MappingProxyType({**reg.tasks, task.name: task}))
                self._own_task_spec = True
            task = task.name
        if not isinstance(task, str) or task not in reg.tasks:
            raise unknown_choice("task", task, reg.tasks, "see marvl_envs.ENV_IDS or `marvl list`")
        self._registry = reg
        self.task_spec = reg.tasks[task]
        suite = reg.suites[self.task_spec.suite]
        self._backend = check_backend(self._parts.backend, suite)
        if id_camera is not None and camera != id_camera:  # the id names a camera, so must the option
            raise MarvlInputError(
                f"camera={camera!r} conflicts with the env id's camera {id_camera!r}: pass camera=... to the "
                f"default-camera id MARVL-{task}-v0, or use the id of the camera you want"
            )
        self.camera_spec = self._resolve_camera(camera)
        return suite

    def _set_layout(
        self, suite: SuiteSpec, goal_observation: str | None, layout: str | None, layout_seed: int | None
    ) -> None:
        """Set the goal observation and the layout; a fixed layout without ``layout_seed`` is drawn at reset."""
        if goal_observation is not None and goal_observation not in GOAL_OBSERVATIONS:
            raise unknown_choice("goal_observation", goal_observation, GOAL_OBSERVATIONS)
        self.goal_observation = goal_observation
        self.layout = _backend_layout(self._backend, goal_observation, layout, layout_seed)
        self.layout_seed = None if layout_seed is None else int(layout_seed)
        self._fixed_episode_seed: int | None = None  # a fixed layout's backend seed once drawn

    def _build_adapter(
        self,
        suite: SuiteSpec,
        requested_size: tuple[int, int] | None,
        encoder: Encoder | None,
        quality: str,
        observation: str,
    ) -> None:
        """The frame size, the simulator and what it bounds: spaces and the episode length."""
        given = self._parts.sim
        self._owns_sim = not isinstance(given, SimAdapter)  # the env closes what it built, not what it was given
        if isinstance(given, SimAdapter):
            options = SimOptions(quality, observation, self.goal_observation, self.pybullet_renderer)
            check_sim(given, self.task_spec, suite, self.camera_spec, requested_size, options)
            self.image_size = (int(given.image_size[0]), int(given.image_size[1]))
            self.sim = given
        else:
            self.image_size = resolve_image_size(requested_size, suite.image_size, encoder)
            self.sim = self._make_sim(quality, observation)
        self.observation_space = self.sim.observation_space
        self.action_space = self.sim.action_space
        declared = self.task_spec.max_episode_steps or suite.max_episode_steps
        self.max_episode_steps = min(declared or self.sim.max_episode_steps, self.sim.max_episode_steps)

    def _resolve_mode(self, reward: str | None) -> RewardMode:
        """The reward mode: ``reward``, else an injected reward model's, else the registry's default."""
        model = self._parts.reward_model
        default = model.mode.name if model is not None else self._registry.reward.get("mode", "marvl")
        return get_mode(reward or default)

    def _resolve_encoder(
        self, backbone: str | None, device: str | None, precision: str | None, runtime: str | None
    ) -> tuple[Encoder | None, str | None]:
        """The encoder of a VLM mode (None for the others) and the backbone spec it stands for: the injected one
        (:attr:`EnvParts.encoder`, or an injected VLM reward model's), checked, else the encoder cache's."""
        model = self._parts.reward_model
        given = self._parts.encoder or (model.encoder if isinstance(model, VlmReward) else None)
        if given is not None:
            return given, check_encoder(given, self.mode, backbone, device, precision, runtime)
        if not self.mode.uses_vlm:
            return None, backbone
        return build_encoder(backbone, device=device, precision=precision, runtime=runtime), backbone

    def _build_rewards(
        self,
        encoder: Encoder | None,
        backbone: str | None,
        goal_mode: str | None,
        calibration: str | os.PathLike[str] | None,
        reward_params: Mapping[str, Any],
    ) -> None:
        """Set :attr:`reward_model` (VLM modes), :attr:`state_reward` (state modes) and :attr:`params`: the
        injected reward model, checked, or ones built from the registry and the options."""
        given = self._parts.reward_model
        self._owns_reward_model = given is None
        if given is not None:
            try:
                check_reward_model(given, self.task_spec, self.camera_spec, self._frame_setup(), self._parts.encoder)
            except MarvlInputError:
                self.close()  # the simulator it built for this env
                raise
        self.reward_model: VlmReward | None = None
        self.state_reward: StateReward | None = None
        if isinstance(given, VlmReward):
            self.reward_model = given
        elif self.mode.uses_vlm:
            assert encoder is not None
            self.reward_model = self._build_vlm_reward(encoder, backbone, goal_mode, calibration, reward_params)
        if self.reward_model is not None:
            self.params = self.reward_model.params
        elif isinstance(given, StateReward):
            self.params = given.params
        else:  # no backbone here
            self.params = resolve_params(self._registry.reward, self.task_spec.reward, reward_params)
        self.state_reward = given if isinstance(given, StateReward) else self._build_state_reward(calibration)

    def _frame_setup(self) -> FrameSetup:
        """What the frames the reward sees depend on, as this env renders them (part of the calibration key)."""
        renderer = getattr(self.sim, "renderer", "tiny")
        return FrameSetup(self.image_size, self.sim_render_quality, renderer, self._layout_key())

    def _build_vlm_reward(
        self,
        encoder: Encoder,
        backbone: str | None,
        goal_mode: str | None,
        calibration: str | os.PathLike[str] | None,
        reward_params: Mapping[str, Any],
    ) -> VlmReward:
        """The VLM reward for frames as this env renders them (its calibration key includes their layout)."""
        quality = self.sim_render_quality
        return build_vlm_reward(
            task=self.task_spec,
            camera=self.camera_spec,
            frames=self._frame_setup(),
            options=SimOptions(quality, self.observation_form, self.goal_observation, self.pybullet_renderer),
            encoder=encoder,
            backbone=backbone,
            mode=self.mode,
            goal_mode=goal_mode or self.task_spec.goal_mode,
            calibration=calibration,
            overrides=reward_params,
            registry=self._registry,
            entry=self._backend,
            factory=self._sim_factory(),
        )

    def _build_state_reward(self, calibration: str | os.PathLike[str] | None) -> StateReward | None:
        """The reward of a mode computed from the backend's state signals; None for the other modes."""
        if not self.mode.from_state:
            return None
        available = self._backend.signals[self.task_spec.backend_task]
        progress = task_progress(self.task_spec, available)
        return StateReward(self.mode, self.params, progress, self.task_spec.name, calibration)

    def _resolve_camera(self, camera: str | Mapping[str, Any] | None) -> CameraSpec:
        reg = self._registry
        suite = self.task_spec.suite
        if camera is None or isinstance(camera, str):
            names = reg.task_cameras(self.task_spec.name)
            if camera is not None and camera not in names:
                raise unknown_choice(f"camera for task {self.task_spec.name!r}", camera, names)
            return reg.camera(self.task_spec.name, camera)
        if isinstance(camera, Mapping):
            spec = camera_from_mapping(suite, "inline", dict(camera), "gym.make(camera=...)")
            entry = self._backend
            if spec.kind not in entry.camera_kinds:
                raise MarvlInputError(
                    f"camera={dict(camera)!r}: a {spec.kind!r} pose does not exist for {entry.name}; give "
                    + entry.pose_keys
                )
            return spec
        raise MarvlInputError(f"camera: expected a camera name or a pose dict, got {type(camera).__name__}")

    def _layout_key(self) -> str:
        """What the frames' layouts are, for the calibration key: ``episode``, ``fixed:<seed>`` or ``fixed`` (a
        fixed layout that ``reset(seed=...)`` draws: its key, and so its threshold, is chosen at each reset)."""
        if self.layout == "fixed" and self.layout_seed is not None:
            return f"fixed:{self.layout_seed}"
        return self.layout

    @property
    def camera_name(self) -> str:
        return self.camera_spec.name

    def _make_sim(self, quality: str, observation: str) -> SimAdapter:
        # a hook: the worker-backed vector env (marvl_envs.vector_workers) returns a stand-in here whose
        # simulator runs in a worker process, so the main process builds no simulator of its own
        return make_adapter(
            self.task_spec,
            self.camera_spec,
            self.image_size,
            quality,
            observation,
            self.goal_observation,
            self.pybullet_renderer,
            registry=self._registry,
            entry=self._backend,
            factory=self._sim_factory(),
        )

    def _sim_factory(self) -> SimFactory | None:
        """The injected simulator factory (:attr:`EnvParts.sim`, when not an adapter), or None: the backend's."""
        given = self._parts.sim
        return None if given is None or isinstance(given, SimAdapter) else given

    # --- gym API -----------------------------------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        super().reset(seed=seed)
        # one backend seed per episode, drawn from our own RNG: reproducible from reset(seed=...) and
        # lets a scratch simulator rebuild this episode's exact initial state (episode goals). A backend's
        # layout is a function of its seed, so a fixed layout is the same backend seed every episode.
        if self.layout == "fixed" and self.layout_seed is not None:
            episode_seed = self.layout_seed
        elif self.layout == "fixed" and seed is None and self._fixed_episode_seed is not None:
            episode_seed = self._fixed_episode_seed
        else:
            episode_seed = int(self.np_random.integers(0, 2**31 - 1))
            if self.layout == "fixed":
                self._fixed_episode_seed = episode_seed
        obs, _ = self.sim.reset(episode_seed, fresh=seed is not None)
        self.episode_seed = episode_seed
        self._steps, self._needs_reset = 0, False
        info: dict[str, Any] = {"is_success": False, "success": 0.0}
        self._frame = None
        if self.reward_model is not None:
            self._frame = self.sim.render()
            info.update(self.reward_model.reset(self._frame, episode_seed, layout=self._drawn_layout(episode_seed)))
            if self.shaping.gamma is not None:  # only potential-based shaping reads the first frame's value
                self._potential = self.reward_model.start_value()
            if self.info_embedding:
                info["embedding"] = self.reward_model.pipeline.start_of(0).astype(np.float32)
        elif self.state_reward is not None:
            signals = self.sim.signals()
            info.update(self.state_reward.reset(signals, self._drawn_layout(episode_seed)))
            if self.shaping.gamma is not None:
                self._potential = self.state_reward.value(signals)
        info.update(task_reward=self.task_reward, shaping=self.shaping.name)
        return obs, info

    @property
    def stage_embeddings(self) -> StageEmbeddings:
        """What a VLM mode compares frames with (unit-norm float rows): ``texts`` (K, D) (one per stage; the
        instruction for single-stage modes), ``goals`` (K, D) (the goal images, this episode's for
        ``goal_mode="episode"``) and ``baseline`` (D,); copies, so a learner cannot change the env's reward."""
        if self.reward_model is None:
            raise MarvlInputError(
                f"reward={self.mode.name!r} encodes nothing: stage embeddings exist for VLM modes only"
            )
        emb = self.reward_model.pipeline.emb
        return StageEmbeddings(texts=emb.texts.copy(), goals=emb.goals.copy(), baseline=emb.baseline.copy())

    def _drawn_layout(self, episode_seed: int) -> str:
        """The layout this episode shows, as calibration keys name it: ``episode`` (a new one every episode) or
        ``fixed:<backend seed>`` (a fixed layout is its backend seed, whether from ``layout_seed`` or a reset seed)."""
        return "episode" if self.layout == "episode" else f"fixed:{episode_seed}"

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        partial = self.step_simulation(action)
        embedding = None
        if self.reward_model is not None:
            embedding = self.reward_model.encode([partial.rendered])[0]
        return self.finish_step(partial, embedding)

    def step_simulation(self, action: Any) -> SimStep:
        """First half of a step: simulate and render (no model). Vector envs batch the encoder between halves."""
        if self._needs_reset:
            raise gym.error.ResetNeeded("call reset() before step() (and again after an episode ends)")
        action = self._check_action(action)
        obs, backend_info = self.sim.step(action)
        self._steps += 1
        frame = self.sim.render() if self.reward_model is not None else None
        self._frame = frame
        return SimStep(obs, backend_info, frame)

    def finish_step(
        self, partial: SimStep, embedding: np.ndarray | None
    ) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        """Second half of a step: reward from the frame's embedding, termination, info."""
        backend_info = partial.backend_info
        success = self.sim.is_success(backend_info)
        r_task = task_reward_of(success, self.task_reward)
        terminated = self.terminate_on_success and success
        info: dict[str, Any] = {
            "is_success": success,
            "success": float(success),
            "r_task": r_task,
            "dense_reward": self.sim.dense_reward(backend_info),
        }
        # the base reward: the task reward, or the backend's own dense reward (the mode's flag, reward/modes.py)
        base = info["dense_reward"] if self.mode.backend_reward else r_task
        if self.mode.shaped:
            if self.reward_model is not None:
                assert embedding is not None
                r_vlm, diagnostics = self.reward_model.step(embedding)
                if self.info_embedding:  # computed anyway: a learner's own reward model can use it (FuRL, ...)
                    info["embedding"] = np.array(embedding, dtype=np.float32)
            else:
                assert self.state_reward is not None
                r_vlm, diagnostics = self.state_reward.step(self.sim.signals())
            r_shaping = self.shaping.term(self._potential, r_vlm, terminated)
            self._potential = r_vlm
            reward = base + self.params.rho * r_shaping
            info.update(diagnostics, r_vlm=r_vlm, r_shaping=r_shaping)
        else:
            reward = base
        truncated = self._steps >= self.max_episode_steps and not terminated
        self._needs_reset = terminated or truncated
        return partial.obs, float(reward), terminated, truncated, info

    def _check_action(self, action: Any) -> np.ndarray:
        try:
            raw = np.asarray(action)
        except (TypeError, ValueError) as e:  # ragged lists and the like
            raise MarvlInputError(f"action {action!r:.200}: not an array of numbers ({e})") from None
        # bools, strings, complex numbers and objects (a dict) would cast silently or fail deep in numpy
        if raw.dtype.kind not in "iuf":
            raise MarvlInputError(
                f"action {action!r:.200} has dtype {raw.dtype} ({type(action).__name__}); expected real numbers, "
                f"e.g. a float32 array of shape {self.action_space.shape}"
            )
        if raw.shape != self.action_space.shape:
            raise MarvlInputError(f"action has shape {raw.shape}; expected {self.action_space.shape}")
        wide = raw.astype(np.float64)  # checked before the float32 cast, which turns 1e40 into inf
        bad = ~np.isfinite(wide)
        if bad.any():
            raise MarvlInputError(
                f"action has non-finite entries at indices {np.flatnonzero(bad).tolist()} ({wide.tolist()}); "
                "a NaN/inf action usually means the policy diverged"
            )
        huge = np.abs(wide) > np.finfo(np.float32).max
        if huge.any():
            raise MarvlInputError(
                f"action has entries beyond float32's range at indices {np.flatnonzero(huge).tolist()} "
                f"({wide.tolist()}); a policy that far out has usually diverged"
            )
        action = wide.astype(np.float32)
        low, high = self.action_space.low, self.action_space.high
        if self.invalid_action == "raise" and ((action < low) | (action > high)).any():
            raise MarvlInputError(
                f"action {action.tolist()} is outside the action space [{low.tolist()}, {high.tolist()}]"
            )
        return np.clip(action, low, high)

    def render(self) -> np.ndarray | None:
        if self.render_mode != "rgb_array":
            return None
        if self._frame is None:
            self._frame = self.sim.render()
        return self._frame

    def close(self) -> None:
        # what the env built it closes; what it was given (EnvParts) is the caller's to close
        if getattr(self, "sim", None) is not None and getattr(self, "_owns_sim", True):
            self.sim.close()
        model = getattr(self, "reward_model", None)
        if model is not None and getattr(self, "_owns_reward_model", True):
            model.close()

    # --- pickling (async vector envs, multiprocessing) -----------------------------------------------------------
    def __getstate__(self) -> dict[str, Any]:
        # simulators and models don't pickle; rebuild from the constructor arguments instead
        # the layout a fixed-layout env drew, and its RNG: a copy's next unseeded reset shows the same layout
        if self._parts.given() or self._own_task_spec:
            given = self._parts.given() or ["a task spec the registry lacks"]
            raise MarvlInputError(
                f"this env was built with parts passed in ({', '.join(given)}), which are the caller's: it does not "
                "pickle. Build it in the process that uses it (e.g. in the function an AsyncVectorEnv calls), or "
                "make it from its id"
            )
        state: dict[str, Any] = {
            "init_kwargs": self._init_kwargs,
            "fixed_episode_seed": self._fixed_episode_seed,
            "np_random": None if self._np_random is None else self._np_random.bit_generator.state,
        }
        if self.reward_model is not None:
            state["thresholds"] = self.reward_model.thresholds_state()
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(**state["init_kwargs"])  # type: ignore[misc]
        self._fixed_episode_seed = state.get("fixed_episode_seed")
        if state.get("np_random") is not None:
            rng = np.random.Generator(getattr(np.random, state["np_random"]["bit_generator"])())
            rng.bit_generator.state = state["np_random"]
            self._np_random = rng
        if "thresholds" in state and self.reward_model is not None:
            self.reward_model.load_thresholds_state(state["thresholds"])


def check_info_embedding(info_embedding: Any, mode: RewardMode) -> bool:
    if not isinstance(info_embedding, (bool, np.bool_)):
        raise MarvlInputError(f"info_embedding={info_embedding!r}: expected True or False")
    if info_embedding and not mode.uses_vlm:
        raise MarvlInputError(
            f"info_embedding=True needs a reward mode that encodes frames; reward={mode.name!r} encodes none "
            "(use e.g. reward='marvl', or a VLM mode with rho=0 to train on the task reward alone)"
        )
    return bool(info_embedding)


def _check_options(
    entry: Backend,
    render_quality: str | None,
    quality: str,
    invalid_action: str,
    goal_mode: str | None,
    terminate_on_success: Any,
    calibration: Any,
) -> None:
    """Refuse MarvlEnv options of a wrong value or type before anything is built (``quality``: the one used)."""
    if quality not in RENDER_QUALITIES:
        raise unknown_choice("render_quality", quality, RENDER_QUALITIES)
    entry.check_render_quality(render_quality)
    if invalid_action not in INVALID_ACTION_POLICIES:
        raise unknown_choice("invalid_action", invalid_action, INVALID_ACTION_POLICIES)
    if goal_mode is not None and goal_mode not in GOAL_MODES:
        raise unknown_choice("goal_mode", goal_mode, GOAL_MODES)
    if not isinstance(terminate_on_success, (bool, np.bool_)):  # bool("no") is True
        raise MarvlInputError(f"terminate_on_success={terminate_on_success!r}: expected True or False")
    if calibration is not None and not isinstance(calibration, (str, os.PathLike)):
        raise MarvlInputError(
            f'calibration={calibration!r}: expected the path of a `marvl calibrate` file, "auto" or None'
        )


def _check_reward_params(reward_params: Mapping[str, Any]) -> None:
    # **reward_params would swallow any misspelt gym.make option: name them all in the error
    for key in reward_params:
        if key not in REWARD_PARAMS or key == "mode":
            valid = [*sorted(set(REWARD_PARAMS) - {"mode"}), *make_options()]
            raise unknown_option("MarvlEnv.__init__", key, valid, "these are gym.make keyword arguments")


def layout_for(env_id: str, goal_observation: str | None = None, layout: str | None = None) -> str:
    """The layout ``gym.make(env_id, goal_observation=..., layout=...)`` has, without building it (``fixed`` or
    ``episode``; see :func:`resolve_layout`): a training script passes ``layout_seed`` only where it applies.

    Example:
        >>> layout_for("MARVL-reach-v0"), layout_for("MARVL-reach-v0", "visible"), layout_for("MARVL-panda-reach-v0")
        ('fixed', 'episode', 'episode')
    """
    if env_id not in catalog.env_ids():
        raise unknown_choice("env id", env_id, catalog.env_ids(), "see marvl_envs.ENV_IDS or `marvl list`")
    return _backend_layout(backend(catalog.id_backend(env_id)), goal_observation, layout, None)


def _backend_layout(entry: Backend, goal_observation: str | None, layout: str | None, layout_seed: Any) -> str:
    """:func:`resolve_layout` with an unset goal observation read as the backend's default (the first it
    offers: Meta-World hidden, the others visible), for MarvlEnv and :func:`layout_for` alike."""
    return resolve_layout(goal_observation or entry.goal_observations[0], layout, layout_seed)


def check_parts(parts: Any) -> EnvParts:
    """``parts`` (None: no parts) as :class:`EnvParts`; a clear error for anything else."""
    if parts is None:
        return EnvParts()
    if not isinstance(parts, EnvParts):
        raise MarvlInputError(f"parts: expected a marvl_envs.compose.EnvParts, got {type(parts).__name__}")
    if parts.sim is not None and not (isinstance(parts.sim, SimAdapter) or callable(parts.sim)):
        raise MarvlInputError(
            f"parts.sim: expected a SimAdapter or a factory of them (e.g. an adapter class's build), got "
            f"{type(parts.sim).__name__}"
        )
    return parts


def make_options() -> tuple[str, ...]:
    """The gym.make keyword options MarvlEnv takes, read off its signature (so the list cannot drift);
    ``task`` and ``id_camera`` come from the env id, not the user, and ``parts`` are objects, not options."""
    params = inspect.signature(MarvlEnv.__init__).parameters.values()
    return tuple(
        p.name
        for p in params
        if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY) and p.name not in ("self", "task", "id_camera", "parts")
    )


__all__ = ["MarvlEnv", "SimStep", "layout_for", "make_adapter", "resolve_layout"]

"""The backend table: every simulator backend the registry can name, declared once (data only).

A backend entry is data: where its adapter lives (imported only when an env is made), which camera kinds
and make options it has, its episode-length limit, the signal vocabulary its stage conditions may use
(so the registry checks a file without importing a simulator), and the pip extra that installs it.
Adding a backend = one adapter module under ``marvl_envs/sim/`` (a ``SimAdapter`` subclass with the ``build``
classmethod) + one entry in ``BACKENDS`` + registry TOML; a plugin calls :func:`register_backend` instead.
This module imports no simulator, no adapter (``marvl_envs.sim``), no registry and no torch: the registry
validates files against it, and ``marvl_envs.sim`` holds the adapters only (it re-exports these names).
"""

from __future__ import annotations

import importlib
import importlib.util
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

from marvl_envs.errors import MarvlInputError, MissingBackendError, unknown_choice
from marvl_envs.specs import RENDER_QUALITIES

if TYPE_CHECKING:
    from marvl_envs.sim.base import SimAdapter


@dataclass(frozen=True)
class SimOptions:
    """The make options a simulator adapter reads (None: the backend's or the suite's default)."""

    render_quality: str = "fast"
    observation: str = "flat"
    goal_observation: str | None = None
    pybullet_renderer: str | None = None


@dataclass(frozen=True)
class Backend:
    name: str
    label: str  # how messages name it
    adapter: str  # "module:Class" of its SimAdapter; imported only when an env is made
    extra: str  # the pip extra that installs the simulator: pip install 'marvl-envs[<extra>]'
    requires: tuple[str, ...]  # top-level modules the adapter imports; one missing -> that extra's hint
    distributions: tuple[str, ...]  # the packages whose versions data sets record
    camera_kinds: tuple[str, ...]
    pose_keys: str  # the keys of an inline camera pose, for messages
    # backend task id -> the signal names its stage conditions may use
    signals: Mapping[str, frozenset[str]]
    oracle: str  # where the scripted expert (goal images, demos) comes from, for messages and docs
    observations: tuple[str, ...] = ("flat",)
    observation_hint: str = ""  # why only these, for the refusal
    goal_observations: tuple[str, ...] = ("visible",)  # first: the default
    goal_observation_hint: str = ""
    pybullet_renderers: tuple[str, ...] = ()  # () : the option does not apply
    render_qualities: tuple[str, ...] = ()  # MuJoCo's render_quality settings; () : the option does not apply
    max_episode_steps: int | None = None  # the backend's own limit on an episode; None: none

    def check_options(self, options: SimOptions) -> None:
        """Refuse a make option this backend does not have, before its simulator is imported."""
        if options.observation not in self.observations:
            raise MarvlInputError(
                f"observation={options.observation!r}: {self.label} observations are {list(self.observations)}"
                + (f" ({self.observation_hint})" if self.observation_hint else "")
            )
        if options.goal_observation is not None and options.goal_observation not in self.goal_observations:
            raise MarvlInputError(
                f"goal_observation={options.goal_observation!r} is not offered by {self.label}: valid "
                f"{list(self.goal_observations)}"
                + (f"; {self.goal_observation_hint}" if self.goal_observation_hint else "")
            )
        if options.pybullet_renderer is not None and not self.pybullet_renderers:
            raise MarvlInputError(
                f"pybullet_renderer={options.pybullet_renderer!r} is for PyBullet backends (Panda); {self.label} "
                "renders with its own renderer (see render_quality)"
            )
        if options.pybullet_renderer is not None and options.pybullet_renderer not in self.pybullet_renderers:
            raise unknown_choice(f"{self.label} pybullet_renderer", options.pybullet_renderer, self.pybullet_renderers)

    def check_render_quality(self, render_quality: str | None) -> None:
        """Refuse a render_quality the user passed to a backend that does not render with MuJoCo (it would be
        ignored); None (unset) always passes."""
        if render_quality is not None and not self.render_qualities:
            other = f": choose its renderer with pybullet_renderer {list(self.pybullet_renderers)}"
            raise MarvlInputError(
                f"render_quality={render_quality!r} is MuJoCo's option; {self.label} does not have it"
                + (other if self.pybullet_renderers else "")
                + " (leave render_quality unset)"
            )

    def adapter_class(self) -> type[SimAdapter]:
        """Import the adapter (and with it the simulator); a missing simulator names the extra to install."""
        module_name, _, class_name = self.adapter.partition(":")
        # checked up front: adapters import parts of their simulator lazily (Panda builds panda_gym at make)
        for name in self.requires:
            if importlib.util.find_spec(name) is None:
                raise self._missing(name)
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            top = (exc.name or "").split(".")[0]
            if top not in self.requires:
                raise
            raise self._missing(top) from exc
        cls = getattr(module, class_name, None)
        if cls is None:
            raise MarvlInputError(f"backend {self.name!r}: {module_name} has no adapter class {class_name!r}")
        return cls  # type: ignore[no-any-return]

    def _missing(self, module: str) -> MissingBackendError:
        return MissingBackendError(
            f"{self.label} needs the Python package {module!r}, which is not installed: "
            f"pip install 'marvl-envs[{self.extra}]'"
        )

    def build(self, task: Any, suite: Any, camera: Any, image_size: tuple[int, int], options: SimOptions) -> SimAdapter:
        self.check_options(options)
        return self.adapter_class().build(task, suite, camera, image_size, options)


# --- signal vocabularies (numpy-free data; the adapters compute these names) -------------------------------------
# the 50 v3 task names (metaworld.env_dict.ALL_V3_ENVIRONMENTS, metaworld 3.1.1), kept here so a registry
# file can be checked without importing metaworld; tests/test_registry_files.py checks it against metaworld
METAWORLD_TASKS = (
    "assembly-v3",
    "basketball-v3",
    "bin-picking-v3",
    "box-close-v3",
    "button-press-topdown-v3",
    "button-press-topdown-wall-v3",
    "button-press-v3",
    "button-press-wall-v3",
    "coffee-button-v3",
    "coffee-pull-v3",
    "coffee-push-v3",
    "dial-turn-v3",
    "disassemble-v3",
    "door-close-v3",
    "door-lock-v3",
    "door-open-v3",
    "door-unlock-v3",
    "drawer-close-v3",
    "drawer-open-v3",
    "faucet-close-v3",
    "faucet-open-v3",
    "hammer-v3",
    "hand-insert-v3",
    "handle-press-side-v3",
    "handle-press-v3",
    "handle-pull-side-v3",
    "handle-pull-v3",
    "lever-pull-v3",
    "peg-insert-side-v3",
    "peg-unplug-side-v3",
    "pick-out-of-hole-v3",
    "pick-place-v3",
    "pick-place-wall-v3",
    "plate-slide-back-side-v3",
    "plate-slide-back-v3",
    "plate-slide-side-v3",
    "plate-slide-v3",
    "push-back-v3",
    "push-v3",
    "push-wall-v3",
    "reach-v3",
    "reach-wall-v3",
    "shelf-place-v3",
    "soccer-v3",
    "stick-pull-v3",
    "stick-push-v3",
    "sweep-into-v3",
    "sweep-v3",
    "window-close-v3",
    "window-open-v3",
)
# info keys Meta-World v3 fills on every step (see SawyerXYZEnv.evaluate_state)
METAWORLD_INFO_SIGNALS = ("success", "near_object", "grasp_success", "grasp_reward", "in_place_reward", "obj_to_target")
# privileged quantities we add: the 39-d obs is [hand xyz, gripper, obj1 xyz+quat, obj2 xyz+quat, prev frame, goal]
METAWORLD_STATE_SIGNALS = ("tcp_to_obj", "obj_lift", "obj_moved", "gripper_opening", "step")
METAWORLD_SIGNALS = frozenset(METAWORLD_INFO_SIGNALS + METAWORLD_STATE_SIGNALS)

PANDA_TASKS = ("reach", "push", "slide", "pick-and-place", "stack", "flip")
_PANDA_GYM_NAMES = ("Reach", "Push", "Slide", "PickAndPlace", "Stack", "Flip")
PANDA_GYM_IDS: dict[str, str] = {t: f"Panda{n}-v3" for t, n in zip(PANDA_TASKS, _PANDA_GYM_NAMES, strict=True)}
_PANDA_BASE = (
    *("success", "tcp_to_obj", "obj_to_target", "obj_lift", "obj_moved", "gripper_opening", "tcp_height", "step"),
)
PANDA_SIGNALS: dict[str, frozenset[str]] = {t: frozenset(_PANDA_BASE) for t in PANDA_TASKS}
PANDA_SIGNALS["stack"] = frozenset((*_PANDA_BASE, "tcp_to_obj2", "obj1_to_target", "obj2_to_target", "obj2_lift"))
PANDA_SIGNALS["flip"] = frozenset((*_PANDA_BASE, "obj_tilt"))

PYBULLET_RENDERERS = ("tiny", "tiny-noshadow", "egl")  # docs/site/performance.md, "Rendering"

# Gymnasium-Robotics Fetch (MuJoCo): the same privileged quantities as Panda-Gym's arm tasks
FETCH_TASKS = ("reach", "push", "slide", "pick-and-place")
FETCH_GYM_IDS: dict[str, str] = {
    t: f"Fetch{n}-v4" for t, n in zip(FETCH_TASKS, ("Reach", "Push", "Slide", "PickAndPlace"), strict=True)
}
FETCH_SIGNALS = frozenset(_PANDA_BASE)

# Gymnasium-Robotics Franka Kitchen (MuJoCo): its 7 subtasks (kitchen_env.OBS_ELEMENT_GOALS); a backend task is
# one subtask or several joined by "+" (completed in any order, as FrankaKitchen-v1's tasks_to_complete)
KITCHEN_SUBTASKS = (
    "microwave", "kettle", "light switch", "slide cabinet", "hinge cabinet", "bottom burner", "top burner",
)  # fmt: skip
KITCHEN_COMPLETE = ("microwave", "kettle", "light switch", "slide cabinet")  # D4RL's "complete" order


def kitchen_signal_name(subtask: str, what: str) -> str:
    """``light switch`` + ``done`` -> ``light_switch_done`` (condition names are identifiers)."""
    return f"{subtask.replace(' ', '_')}_{what}"


# per subtask: <s>_done (completed this episode: joint error < BONUS_THRESH), <s>_dist (joint-space error to its
# goal), tcp_to_<s> (gripper to the part the arm acts on); success = every subtask of the task done
KITCHEN_SIGNALS = frozenset(
    ("success", "tasks_done", "step")
    + tuple(kitchen_signal_name(s, w) for s in KITCHEN_SUBTASKS for w in ("done", "dist"))
    + tuple(f"tcp_to_{s.replace(' ', '_')}" for s in KITCHEN_SUBTASKS)
)
KITCHEN_BACKEND_TASKS = (*KITCHEN_SUBTASKS, "+".join(KITCHEN_COMPLETE))

_TABLE: dict[str, Backend] = {
    "metaworld": Backend(
        name="metaworld",
        label="Meta-World",
        adapter="marvl_envs.sim.metaworld:MetaWorldAdapter",
        extra="metaworld",
        requires=("metaworld", "mujoco"),
        distributions=("metaworld", "mujoco"),
        camera_kinds=("named", "pose"),
        pose_keys="position/lookat/fovy",
        signals=MappingProxyType(dict.fromkeys(METAWORLD_TASKS, METAWORLD_SIGNALS)),
        oracle="metaworld.policies (the benchmark's scripted policies)",
        observation_hint="its flat 39-d state only",
        goal_observations=("hidden", "visible"),
        render_qualities=RENDER_QUALITIES,
        max_episode_steps=500,  # Meta-World's own max_path_length: it refuses to step further
    ),
    "panda": Backend(
        name="panda",
        label="Panda-Gym",
        adapter="marvl_envs.sim.panda:PandaAdapter",
        extra="panda",
        requires=("panda_gym", "pybullet"),
        distributions=("panda-gym", "pybullet"),
        camera_kinds=("orbit",),
        pose_keys="target/distance/yaw/pitch",
        signals=MappingProxyType({PANDA_GYM_IDS[t]: s for t, s in PANDA_SIGNALS.items()}),
        oracle="marvl_envs.sim.panda_oracles (scripted controllers)",
        observations=("flat", "dict"),
        goal_observation_hint=(
            "Panda-Gym's desired goal is part of its observation as Panda-Gym defines it "
            "(leave goal_observation unset, or 'visible')"
        ),
        pybullet_renderers=PYBULLET_RENDERERS,
    ),
    "fetch": Backend(
        name="fetch",
        label="Gymnasium-Robotics Fetch",
        adapter="marvl_envs.sim.fetch:FetchAdapter",
        extra="robotics",
        requires=("gymnasium_robotics", "mujoco"),
        distributions=("gymnasium-robotics", "mujoco"),
        camera_kinds=("named", "pose"),
        pose_keys="position/lookat/fovy",
        signals=MappingProxyType(dict.fromkeys(FETCH_GYM_IDS.values(), FETCH_SIGNALS)),
        oracle="marvl_envs.sim.fetch_oracles (scripted controllers)",
        observations=("flat", "dict"),
        goal_observation_hint=(
            "Fetch's desired goal is part of its observation as Gymnasium-Robotics defines it "
            "(leave goal_observation unset, or 'visible')"
        ),
        render_qualities=RENDER_QUALITIES,
    ),
    "kitchen": Backend(
        name="kitchen",
        label="Gymnasium-Robotics Franka Kitchen",
        adapter="marvl_envs.sim.kitchen:KitchenAdapter",
        extra="robotics",
        requires=("gymnasium_robotics", "mujoco", "pettingzoo"),  # its package import needs PettingZoo
        distributions=("gymnasium-robotics", "mujoco"),
        camera_kinds=("named", "pose"),
        pose_keys="position/lookat/fovy",
        signals=MappingProxyType(dict.fromkeys(KITCHEN_BACKEND_TASKS, KITCHEN_SIGNALS)),
        oracle="marvl_envs.sim.kitchen (IK to each part, then its joints set to their goal values)",
        observations=("flat", "dict"),
        observation_hint="flat: the 59-d state; dict: observation/achieved_goal/desired_goal",
        render_qualities=RENDER_QUALITIES,
    ),
}


BACKENDS: Mapping[str, Backend] = MappingProxyType(_TABLE)  # read-only, and live: register_backend adds to it


def register_backend(entry: Backend) -> None:
    """Add a backend (a plugin's, or a test's fake): registry files may then declare suites of it.

    Refuses a name already in the table, so a plugin cannot silently replace a built-in backend."""
    if not isinstance(entry, Backend):
        raise MarvlInputError(f"register_backend: expected a marvl_envs.backends.Backend, got {type(entry).__name__}")
    if entry.name in _TABLE:
        raise MarvlInputError(f"register_backend: a backend named {entry.name!r} is already in the table")
    _TABLE[entry.name] = entry


def backend(name: str) -> Backend:
    """The table entry for ``name``; a clear error naming the known backends otherwise."""
    if name not in BACKENDS:
        hint = "add one with marvl_envs.register_backend, or pass it to one env as EnvParts(backend=...)"
        raise unknown_choice("backend", name, BACKENDS, hint)
    return BACKENDS[name]


__all__ = [
    "BACKENDS",
    "FETCH_GYM_IDS",
    "FETCH_SIGNALS",
    "FETCH_TASKS",
    "KITCHEN_BACKEND_TASKS",
    "KITCHEN_COMPLETE",
    "KITCHEN_SIGNALS",
    "KITCHEN_SUBTASKS",
    "METAWORLD_INFO_SIGNALS",
    "METAWORLD_SIGNALS",
    "METAWORLD_STATE_SIGNALS",
    "METAWORLD_TASKS",
    "PANDA_GYM_IDS",
    "PANDA_SIGNALS",
    "PANDA_TASKS",
    "PYBULLET_RENDERERS",
    "Backend",
    "MissingBackendError",
    "SimOptions",
    "backend",
    "kitchen_signal_name",
    "register_backend",
]

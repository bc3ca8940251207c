"""Load and validate registry files (TOML) into the frozen specs of ``marvl_envs.specs``.

A registry file may declare any of four top-level tables; several files merge into one
:class:`Registry`, and a duplicate name across files is an error::

    schema = 1
    [reward]                      # reward defaults (the paper's table), one file only
    [suites.<suite>]              # backend, default camera, image size, ...
    [cameras.<suite>.<camera>]    # named MuJoCo camera, free pose (position/lookat/fovy) or orbit
    [tasks.<task>]                # backend task, instruction, stages (text + end condition)

Every key is checked: errors name the file, the entry (``tasks.drawer-open.stages[1]``) and the
key, and say what was expected. Loading is all or nothing, so a bad file registers nothing.
"""

from __future__ import annotations

import math
import sys
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, fields
from pathlib import Path
from types import MappingProxyType
from typing import Any

from marvl_envs.backends import BACKENDS as BACKEND_TABLE
from marvl_envs.backends import PYBULLET_RENDERERS, Backend
from marvl_envs.conditions import Condition, ConditionError
from marvl_envs.errors import MarvlError, RegistryError, closest_first
from marvl_envs.progress import ProgressTarget
from marvl_envs.reward.modes import MODES, RewardParams
from marvl_envs.specs import (
    CAMERA_KINDS,
    GOAL_MODES,
    GOAL_OBSERVATIONS,
    RENDER_QUALITIES,
    CameraSpec,
    StageSpec,
    SuiteSpec,
    TaskSpec,
)

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on Python 3.10 only
    import tomli as tomllib

SCHEMA_VERSION = 1
# reward parameters a registry (and make()) may set; value = expected type. Derived from RewardParams so a new
# parameter is declared once; ``mode`` is the registry's name for the default reward mode.
REWARD_PARAMS: dict[str, type | tuple[type, ...]] = {
    "mode": str,
    **{f.name: (int if f.type in (int, "int") else float) for f in fields(RewardParams)},
}


@dataclass(frozen=True)
class Registry:
    """Everything declared by a set of registry files. Immutable; :meth:`merge` returns a new one."""

    suites: Mapping[str, SuiteSpec] = field(default_factory=dict)
    cameras: Mapping[str, Mapping[str, CameraSpec]] = field(default_factory=dict)
    tasks: Mapping[str, TaskSpec] = field(default_factory=dict)
    reward: Mapping[str, Any] = field(default_factory=dict)
    reward_by_backbone: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)

    def merge(self, other: Registry, where: str = "") -> Registry:
        for kind, mine, theirs in (("suite", self.suites, other.suites), ("task", self.tasks, other.tasks)):
            for name in theirs:
                if name in mine:
                    raise RegistryError(f"{where}: duplicate {kind} {name!r} (already declared in {mine[name].source})")
        cameras = {suite: dict(cams) for suite, cams in self.cameras.items()}
        for suite, cams in other.cameras.items():
            for name, cam in cams.items():
                if name in cameras.get(suite, {}):
                    raise RegistryError(
                        f"{where}: duplicate camera {suite}.{name} (already declared in {cameras[suite][name].source})"
                    )
                cameras.setdefault(suite, {})[name] = cam
        if self.reward and other.reward:
            raise RegistryError(f"{where}: [reward] defaults are already declared by another registry file")
        if self.reward_by_backbone and other.reward_by_backbone:  # one of them would be dropped without a word
            raise RegistryError(
                f"{where}: [reward.by_backbone.*] defaults are already declared by another registry file (the "
                "package's registry/reward.toml); put per-backbone settings of your tasks under "
                "[tasks.<task>.reward.by_backbone.<spec>]"
            )
        return Registry(
            suites=MappingProxyType({**self.suites, **other.suites}),
            cameras=MappingProxyType({s: MappingProxyType(c) for s, c in cameras.items()}),
            tasks=MappingProxyType({**self.tasks, **other.tasks}),
            reward=MappingProxyType(dict(self.reward or other.reward)),
            reward_by_backbone=MappingProxyType(dict(self.reward_by_backbone or other.reward_by_backbone)),
        )

    def check(self, where: str = "", backends: Mapping[str, Backend] | None = None) -> None:
        """Cross-file checks: every task's suite and cameras exist, every suite's default camera exists.

        ``backends``: the backend table to check against (default: the process-wide one, with what
        ``register_backend`` added), e.g. ``{**BACKENDS, "mine": entry}`` for a plugin backend not registered."""
        table = BACKEND_TABLE if backends is None else backends
        for suite in self.suites.values():
            if suite.default_camera not in self.cameras.get(suite.name, {}):
                raise RegistryError(
                    f"{suite.source}: suites.{suite.name}.default_camera: camera {suite.default_camera!r} is not "
                    f"declared; declared: {sorted(self.cameras.get(suite.name, {}))}"
                )
        for suite_name, cams in self.cameras.items():
            if suite_name not in self.suites:
                cam = next(iter(cams.values()))
                raise RegistryError(f"{cam.source}: cameras.{suite_name}: unknown suite {suite_name!r}")
        for task in self.tasks.values():
            if task.suite not in self.suites:
                raise RegistryError(
                    f"{task.source}: tasks.{task.name}.suite: unknown suite {task.suite!r}; "
                    f"declared: {closest_first(task.suite, self.suites)}"
                )
            for camera_name in task.cameras or ():
                if camera_name not in self.cameras.get(task.suite, {}):
                    declared = closest_first(camera_name, self.cameras.get(task.suite, {}))
                    raise RegistryError(
                        f"{task.source}: tasks.{task.name}.cameras: unknown camera {camera_name!r}; "
                        f"declared for {task.suite}: {declared}"
                    )
            _check_task_signals(task, self.suites[task.suite].backend, table)
            steps = task.max_episode_steps or self.suites[task.suite].max_episode_steps
            entry = table[self.suites[task.suite].backend]
            if steps is not None and entry.max_episode_steps is not None and steps > entry.max_episode_steps:
                raise RegistryError(
                    f"{task.source}: tasks.{task.name}.max_episode_steps: {steps} is more than the backend "
                    f"allows ({entry.max_episode_steps}: {entry.label} refuses to step past it)"
                )
        for suite_name, cams in self.cameras.items():
            kinds = table[self.suites[suite_name].backend].camera_kinds
            for cam in cams.values():
                if cam.kind not in kinds:
                    raise RegistryError(
                        f"{cam.source}: cameras.{suite_name}.{cam.name}.kind: {cam.kind!r} cameras do not exist "
                        f"for {self.suites[suite_name].backend}; expected one of {list(kinds)}"
                    )

    def reward_layers(self, task: str, backbone: str) -> list[Mapping[str, Any]]:
        """Reward parameter layers, later ones winning: defaults, defaults for this backbone, the task's, the
        task's for this backbone (then ``gym.make``'s keyword arguments on top)."""
        spec = self.tasks[task]
        return [
            self.reward,
            self.reward_by_backbone.get(backbone, {}),
            spec.reward,
            spec.reward_by_backbone.get(backbone, {}),
        ]

    def tagged(self, tag: str) -> tuple[str, ...]:
        """Names of the tasks carrying ``tag`` (registry ``tags = [...]``), in registry order."""
        return tuple(name for name, task in self.tasks.items() if tag in task.tags)

    def task_cameras(self, task: str) -> tuple[str, ...]:
        spec = self.tasks[task]
        return spec.cameras or tuple(self.cameras.get(spec.suite, {}))

    def default_camera(self, task: str) -> str:
        """The suite's default camera, or the task's first camera when its list leaves that one out."""
        spec = self.tasks[task]
        default = self.suites[spec.suite].default_camera
        return default if spec.cameras is None or default in spec.cameras else spec.cameras[0]

    def camera(self, task: str, name: str | None) -> CameraSpec:
        spec = self.tasks[task]
        return self.cameras[spec.suite][name or self.default_camera(task)]


def load_file(path: str | Path, backends: Mapping[str, Backend] | None = None) -> Registry:
    """Parse and validate one registry file (no cross-file checks); ``backends`` as for :meth:`Registry.check`."""
    path = Path(path)
    where = str(path)
    try:
        # utf-8-sig: Windows editors (Notepad) save UTF-8 with a byte order mark, which tomllib refuses
        data = tomllib.loads(path.read_text(encoding="utf-8-sig"))
    except FileNotFoundError:
        raise RegistryError(f"{where}: registry file not found") from None
    except UnicodeDecodeError as exc:
        raise RegistryError(f"{where}: not UTF-8 text ({exc}); save the registry file as UTF-8") from None
    except OSError as exc:  # a folder, no permission, ...
        raise RegistryError(f"{where}: cannot read the registry file ({exc.strerror or exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise RegistryError(f"{where}: not valid TOML: {exc}") from None
    _check_keys(data, {"schema": int, "reward": dict, "suites": dict, "cameras": dict, "tasks": dict}, where, "")
    if data.get("schema", SCHEMA_VERSION) != SCHEMA_VERSION:
        raise RegistryError(f"{where}: schema: expected {SCHEMA_VERSION}, got {data['schema']!r}")
    reward_entry = dict(data.get("reward", {}))
    top_by_backbone = reward_entry.pop("by_backbone", {})
    _expect(top_by_backbone, dict, where, "reward.by_backbone", "a table keyed by backbone spec")
    reward = _parse_reward(reward_entry, where, "reward") if "reward" in data else {}
    reward_by_backbone = _parse_by_backbone(top_by_backbone, where, "reward.by_backbone")
    table = BACKEND_TABLE if backends is None else backends
    suites = {name: _parse_suite(name, entry, where, table) for name, entry in data.get("suites", {}).items()}
    cameras: dict[str, dict[str, CameraSpec]] = {}
    for suite, cams in data.get("cameras", {}).items():
        _expect(cams, dict, where, f"cameras.{suite}", "a table of cameras")
        cameras[suite] = {name: _parse_camera(suite, name, entry, where) for name, entry in cams.items()}
    tasks = {name: _parse_task(name, entry, path) for name, entry in data.get("tasks", {}).items()}
    return Registry(suites=suites, cameras=cameras, tasks=tasks, reward=reward, reward_by_backbone=reward_by_backbone)


def load_files(
    paths: Iterable[str | Path], base: Registry | None = None, backends: Mapping[str, Backend] | None = None
) -> Registry:
    """Load several files on top of ``base`` and run the cross-file checks; all or nothing.

    ``backends``: the backend table the files are checked against (default: the process-wide one). A registry of
    a backend kept out of that table (a test's fake, a plugin's) loads with ``backends={**BACKENDS, name: entry}``
    and goes to an env with ``EnvParts(registry=..., backend=entry)`` (:class:`marvl_envs.compose.EnvParts`)."""
    registry = base or Registry()
    last = ""
    for path in paths:
        last = str(path)
        registry = registry.merge(load_file(path, backends), where=last)
    registry.check(last, backends)
    return registry


# --- parsing helpers -------------------------------------------------------------------------------------------------


def _expect(value: Any, kind: type | tuple[type, ...], where: str, entry: str, what: str) -> None:
    # bool is an int in Python; a registry's `true` must not pass as a number
    ok = isinstance(value, kind) and not (isinstance(value, bool) and kind in (int, float, (int, float)))
    if not ok:
        raise RegistryError(f"{where}: {entry}: expected {what}, got {type(value).__name__} {value!r}")


def _check_keys(
    entry: Mapping[str, Any],
    allowed: Mapping[str, type | tuple[type, ...]],
    where: str,
    name: str,
    required: Iterable[str] = (),
) -> None:
    if not isinstance(entry, Mapping):
        raise RegistryError(f"{where}: {name or '<top level>'}: expected a table, got {type(entry).__name__}")
    prefix = f"{name}." if name else ""
    for key in entry:
        if key not in allowed:
            raise RegistryError(f"{where}: {prefix}{key}: unknown key; allowed keys: {closest_first(key, allowed)}")
    for key in required:
        if key not in entry:
            raise RegistryError(f"{where}: {prefix}{key}: missing required key")
    for key, kind in allowed.items():
        if key in entry:
            number = kind is float or kind == (int, float)
            _expect(entry[key], (int, float) if number else kind, where, f"{prefix}{key}", _type_name(kind))
            if number and not math.isfinite(float(entry[key])):
                raise RegistryError(f"{where}: {prefix}{key}: expected a finite number, got {entry[key]!r}")


def _type_name(kind: type | tuple[type, ...]) -> str:
    names = {str: "a string", int: "an integer", float: "a number", dict: "a table", list: "an array"}
    if isinstance(kind, tuple):
        return " or ".join(names.get(k, k.__name__) for k in kind)
    return names.get(kind, kind.__name__)


def _vector(value: Any, n: int, where: str, entry: str) -> tuple[float, ...]:
    ok = isinstance(value, list) and len(value) == n
    ok = ok and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)
    if not ok:
        raise RegistryError(f"{where}: {entry}: expected an array of {n} finite numbers, got {value!r}")
    return tuple(float(v) for v in value)


def _choice(value: str, choices: Iterable[str], where: str, entry: str) -> str:
    if value not in choices:
        raise RegistryError(f"{where}: {entry}: expected one of {closest_first(value, choices)}, got {value!r}")
    return value


def _parse_reward(entry: Mapping[str, Any], where: str, name: str) -> dict[str, Any]:
    _check_keys(entry, REWARD_PARAMS, where, name)
    params: dict[str, Any] = {k: (float(v) if REWARD_PARAMS[k] is float else v) for k, v in entry.items()}
    # the values gym.make would refuse are refused here, so a file that registers also makes
    for key, value in params.items():
        if key == "mode":
            _choice(value, MODES, where, f"{name}.mode")
            continue
        try:
            RewardParams(**{key: value})
        except MarvlError as exc:
            raise RegistryError(f"{where}: {name}.{key}: {exc}") from None
    return params


def _parse_by_backbone(table: Mapping[str, Any], where: str, name: str) -> dict[str, Mapping[str, Any]]:
    """``[...by_backbone.<spec>]`` tables: each key a backbone spec gym.make could be given, each value reward
    parameters."""
    for spec in table:
        _check_backbone_key(spec, where, f"{name}.{spec}")
    return {spec: MappingProxyType(_parse_reward(params, where, f"{name}.{spec}")) for spec, params in table.items()}


def _check_backbone_key(spec: str, where: str, entry: str) -> None:
    # a misspelt spec would otherwise never match a backbone, and its settings would be silently unused
    from marvl_envs.encoders.base import BackboneError, BackboneUnavailable  # both modules are torch-free
    from marvl_envs.encoders.spec import parse_backbone

    try:
        parse_backbone(spec)
    except BackboneUnavailable:  # a plugin kind whose module cannot be imported here: valid, only not usable here
        return
    except BackboneError as exc:
        raise RegistryError(
            f"{where}: {entry}: {exc}\n(a plugin kind must be registered with register_backbone_kind before the "
            "registry file that names it)"
        ) from None


def _parse_suite(name: str, entry: Mapping[str, Any], where: str, backends: Mapping[str, Backend]) -> SuiteSpec:
    entry_name = f"suites.{name}"
    allowed = {
        "backend": str,
        "default_camera": str,
        "image_size": list,
        "render_quality": str,
        "baseline": str,
        "max_episode_steps": int,
        "pybullet_renderer": str,
    }
    _check_keys(entry, allowed, where, entry_name, required=("backend", "default_camera"))
    size = _vector(entry.get("image_size", [224, 224]), 2, where, f"{entry_name}.image_size")
    if any(s < 16 or s != int(s) for s in size):
        raise RegistryError(f"{where}: {entry_name}.image_size: expected two integers >= 16, got {size}")
    return SuiteSpec(
        name=name,
        backend=_choice(entry["backend"], backends, where, f"{entry_name}.backend"),  # the live table: plugins add
        default_camera=entry["default_camera"],
        image_size=(int(size[0]), int(size[1])),
        render_quality=_choice(
            entry.get("render_quality", "fast"), RENDER_QUALITIES, where, f"{entry_name}.render_quality"
        ),
        baseline=entry.get("baseline", "robot arm"),
        max_episode_steps=_positive_int(entry, "max_episode_steps", where, entry_name),
        pybullet_renderer=_choice(
            entry.get("pybullet_renderer", "tiny"), PYBULLET_RENDERERS, where, f"{entry_name}.pybullet_renderer"
        ),
        source=where,
    )


def _positive_int(entry: Mapping[str, Any], key: str, where: str, entry_name: str) -> int | None:
    if key not in entry:
        return None
    if entry[key] < 1:
        raise RegistryError(f"{where}: {entry_name}.{key}: expected an integer >= 1, got {entry[key]}")
    return int(entry[key])


_CAMERA_KEYS: dict[str, dict[str, type | tuple[type, ...]]] = {
    "named": {"kind": str, "model_camera": str, "rotate": int},
    "pose": {"kind": str, "position": list, "lookat": list, "fovy": float, "rotate": int},
    "orbit": {
        "kind": str,
        "target": list,
        "distance": float,
        "yaw": float,
        "pitch": float,
        "roll": float,
        "rotate": int,
    },
}
_CAMERA_REQUIRED = {
    "named": ("model_camera",),
    "pose": ("position", "lookat"),
    "orbit": ("target", "distance", "yaw", "pitch"),
}


def _parse_camera(suite: str, name: str, entry: Mapping[str, Any], where: str) -> CameraSpec:
    entry_name = f"cameras.{suite}.{name}"
    if not isinstance(entry, Mapping):
        raise RegistryError(f"{where}: {entry_name}: expected a table, got {type(entry).__name__}")
    kind = entry.get("kind")
    if kind is None:
        raise RegistryError(f"{where}: {entry_name}.kind: missing required key (one of {list(CAMERA_KINDS)})")
    _expect(kind, str, where, f"{entry_name}.kind", "a string")
    _choice(kind, CAMERA_KINDS, where, f"{entry_name}.kind")
    return camera_from_mapping(suite, name, entry, where)


def camera_from_mapping(suite: str, name: str, entry: Mapping[str, Any], where: str) -> CameraSpec:
    """Build a camera from plain data (registry entries and inline poses passed to ``gym.make``)."""
    entry_name = f"cameras.{suite}.{name}"
    kind = entry.get("kind") or ("pose" if "position" in entry else "orbit" if "target" in entry else "named")
    _choice(kind, CAMERA_KINDS, where, f"{entry_name}.kind")
    _check_keys(entry, _CAMERA_KEYS[kind], where, entry_name, required=_CAMERA_REQUIRED[kind])
    rotate = int(entry.get("rotate", 0))
    if rotate not in (0, 90, 180, 270):
        raise RegistryError(f"{where}: {entry_name}.rotate: expected 0, 90, 180 or 270, got {rotate}")
    fields: dict[str, Any] = {"suite": suite, "name": name, "kind": kind, "rotate": rotate, "source": where}
    if kind == "named":
        fields["model_camera"] = entry["model_camera"]
    elif kind == "pose":
        fields["position"] = _vector(entry["position"], 3, where, f"{entry_name}.position")
        fields["lookat"] = _vector(entry["lookat"], 3, where, f"{entry_name}.lookat")
        if fields["position"] == fields["lookat"]:
            raise RegistryError(f"{where}: {entry_name}: position and lookat must differ")
        if "fovy" in entry:
            fields["fovy"] = float(entry["fovy"])
            if not 1.0 <= fields["fovy"] <= 170.0:
                raise RegistryError(f"{where}: {entry_name}.fovy: expected degrees in [1, 170], got {entry['fovy']}")
    else:
        fields["target"] = _vector(entry["target"], 3, where, f"{entry_name}.target")
        fields.update({k: float(entry[k]) for k in ("distance", "yaw", "pitch")})
        fields["roll"] = float(entry.get("roll", 0.0))
        if fields["distance"] <= 0:
            raise RegistryError(f"{where}: {entry_name}.distance: expected a positive number")
    return CameraSpec(**fields)


def _parse_stage(task: str, index: int, entry: Mapping[str, Any], path: Path) -> StageSpec:
    where, entry_name = str(path), f"tasks.{task}.stages[{index}]"
    keys = {"text": str, "until": str, "goal": str, "progress": str}
    _check_keys(entry, keys, where, entry_name, required=("text", "until"))
    if not entry["text"].strip():
        raise RegistryError(f"{where}: {entry_name}.text: expected a non-empty string")
    try:
        until = Condition.parse(entry["until"])
    except ConditionError as exc:
        raise RegistryError(f"{where}: {entry_name}.until: {exc}") from None
    goal = None
    if "goal" in entry:  # user-supplied goal image, relative to the registry file
        goal = Path(entry["goal"]).expanduser()
        goal = goal if goal.is_absolute() else path.parent / goal
        if not goal.is_file():  # now, not at the first reset of an env that needs it
            raise RegistryError(f"{where}: {entry_name}.goal: no image file at {goal} (relative paths start at the "
                                "registry file's folder)")  # fmt: skip
        _check_goal_image(goal, where, f"{entry_name}.goal")
    progress = None
    if "progress" in entry:  # how a 0/1 end condition's progress is measured: "<signal> -> <target>"
        try:
            progress = ProgressTarget.parse(entry["progress"])
        except ConditionError as exc:
            raise RegistryError(f"{where}: {entry_name}.progress: {exc}") from None
    return StageSpec(text=entry["text"].strip(), until=until, goal=goal, progress=progress)


def _check_goal_image(goal: Path, where: str, entry: str) -> None:
    """Refuse a goal file that is not a readable image now, not at ``gym.make``; cheap: PIL reads the header
    (and checks a PNG's chunks) without decoding the pixels. Any size works: encoders resize their input."""
    from PIL import Image  # lazy: registries without goal images never load PIL

    try:
        with Image.open(goal) as img:
            img.verify()
    except Exception as exc:  # PIL raises OSError, SyntaxError, struct.error, DecompressionBombError, ... here
        raise RegistryError(
            f"{where}: {entry}: {goal} is not a readable image ({type(exc).__name__}: {exc}); give the path of a PNG"
        ) from None


def _parse_task(name: str, entry: Mapping[str, Any], path: Path) -> TaskSpec:
    where, entry_name = str(path), f"tasks.{name}"
    allowed = {
        "suite": str,
        "backend_task": str,
        "instruction": str,
        "baseline": str,
        "stages": list,
        "cameras": list,
        "goal_mode": str,
        "reward": dict,
        "max_episode_steps": int,
        "tags": list,
    }
    _check_keys(entry, allowed, where, entry_name, required=("suite", "backend_task", "instruction", "stages"))
    tags = entry.get("tags", [])
    if not all(isinstance(t, str) and t for t in tags):
        raise RegistryError(f"{where}: {entry_name}.tags: expected an array of non-empty strings, got {tags!r}")
    if not name or not all(c.isalnum() or c == "-" for c in name):
        raise RegistryError(f"{where}: {entry_name}: task names may use letters, digits and '-' only")
    if not entry["stages"]:
        raise RegistryError(f"{where}: {entry_name}.stages: expected at least one stage")
    stages = []
    for i, stage in enumerate(entry["stages"]):
        if not isinstance(stage, Mapping):
            raise RegistryError(f"{where}: {entry_name}.stages[{i}]: expected a table with text and until")
        stages.append(_parse_stage(name, i, stage, path))
    texts = [s.text for s in stages]
    if len(set(texts)) != len(texts):
        raise RegistryError(f"{where}: {entry_name}.stages: stage texts must differ, got {texts}")
    cameras = entry.get("cameras")
    if cameras is not None and (not cameras or not all(isinstance(c, str) for c in cameras)):
        raise RegistryError(f"{where}: {entry_name}.cameras: expected a non-empty array of camera names")
    reward_entry = dict(entry.get("reward", {}))
    by_backbone = reward_entry.pop("by_backbone", {})
    _expect(by_backbone, dict, where, f"{entry_name}.reward.by_backbone", "a table keyed by backbone spec")
    reward_by_backbone = _parse_by_backbone(by_backbone, where, f"{entry_name}.reward.by_backbone")
    return TaskSpec(
        name=name,
        suite=entry["suite"],
        backend_task=entry["backend_task"],
        instruction=entry["instruction"],
        baseline=entry.get("baseline", "robot arm"),
        stages=tuple(stages),
        cameras=tuple(cameras) if cameras is not None else None,
        goal_mode=_choice(entry.get("goal_mode", "fixed"), GOAL_MODES, where, f"{entry_name}.goal_mode"),
        reward=MappingProxyType(_parse_reward(reward_entry, where, f"{entry_name}.reward")),
        reward_by_backbone=MappingProxyType(reward_by_backbone),
        max_episode_steps=_positive_int(entry, "max_episode_steps", where, entry_name),
        source=where,
        tags=tuple(tags),
    )


def _check_task_signals(task: TaskSpec, backend: str, backends: Mapping[str, Backend]) -> None:
    try:
        available = backend_signals(backend, task.backend_task, backends)
    except ConditionError as exc:
        raise RegistryError(f"{task.source}: tasks.{task.name}.backend_task: {exc}") from None
    for i, stage in enumerate(task.stages):
        try:
            stage.until.check_signals(available, f"tasks.{task.name}.stages[{i}].until")
            if stage.progress is not None and stage.progress.signal not in available:
                raise ConditionError(
                    f"tasks.{task.name}.stages[{i}].progress: unknown signal {stage.progress.signal!r}; "
                    f"available signals: {sorted(available)}"
                )
        except ConditionError as exc:
            raise RegistryError(f"{task.source}: {exc}") from None


def backend_signals(backend: str, backend_task: str, backends: Mapping[str, Backend] | None = None) -> frozenset[str]:
    """Signal names a backend reports for a task, from the backend table's data (no simulator is imported)."""
    entry = (BACKEND_TABLE if backends is None else backends)[backend]
    if backend_task not in entry.signals:
        raise ConditionError(
            f"unknown {entry.label} task {backend_task!r}; valid: {closest_first(backend_task, entry.signals)[:8]}"
        )
    return entry.signals[backend_task]


__all__ = [  # the specs are re-exported: ``from marvl_envs.registry import TaskSpec`` keeps working
    "CAMERA_KINDS",
    "GOAL_MODES",
    "GOAL_OBSERVATIONS",
    "PYBULLET_RENDERERS",
    "RENDER_QUALITIES",
    "REWARD_PARAMS",
    "SCHEMA_VERSION",
    "CameraSpec",
    "Registry",
    "StageSpec",
    "SuiteSpec",
    "TaskSpec",
    "backend_signals",
    "camera_from_mapping",
    "load_file",
    "load_files",
]

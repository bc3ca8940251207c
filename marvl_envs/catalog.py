"""The process-wide registry: built-in registry files plus the user's, and the gym ids they make.

Kept apart from ``__init__`` so modules can reach the registry without import cycles.
"""

from __future__ import annotations

import threading
from pathlib import Path

import gymnasium as gym

from marvl_envs.errors import RegistryError
from marvl_envs.paths import cache_dir as _cache_dir
from marvl_envs.registry import Registry, load_files

ENTRY_POINT = "marvl_envs.env:MarvlEnv"
VECTOR_ENTRY_POINT = "marvl_envs.vector:make_vector_env"
_PACKAGE_DIR = Path(__file__).resolve().parent
_lock = threading.Lock()
_registry: Registry | None = None
_env_ids: dict[str, tuple[str, str | None]] = {}  # id -> (task, camera or None for the default)


def data_dir(name: str) -> Path:
    """``registry`` or ``goals``: inside the installed wheel (``marvl_envs/data/``), else at the top of the
    source tree."""
    inside = _PACKAGE_DIR / "data" / name
    if inside.is_dir():
        return inside
    return _PACKAGE_DIR.parent / name


def cache_dir() -> Path:
    """See :func:`marvl_envs.paths.cache_dir`."""
    return _cache_dir()


def is_builtin(source: str) -> bool:
    """Whether a registry entry's ``source`` file is one of the package's own registry files."""
    return bool(source) and Path(source).resolve().parent == data_dir("registry").resolve()


def builtin_files() -> list[Path]:
    files = sorted(data_dir("registry").glob("*.toml"))
    if not files:
        raise RegistryError(f"no registry files found in {data_dir('registry')}; the installation is incomplete")
    return files


def registry() -> Registry:
    global _registry
    with _lock:
        if _registry is None:
            _registry = load_files(builtin_files())
        return _registry


def env_id(task: str, camera: str | None = None) -> str:
    """The Gymnasium id of a task seen from a camera: ``MARVL-<task>-v0`` (default camera) or
    ``MARVL-<task>-<camera>-v0``. Every id the package registers is spelled by this function."""
    return f"MARVL-{task}-v0" if camera is None else f"MARVL-{task}-{camera}-v0"


def env_ids_for(reg: Registry) -> dict[str, tuple[str, str | None]]:
    ids: dict[str, tuple[str, str | None]] = {}
    for task in reg.tasks:
        ids[env_id(task)] = (task, None)
        for camera in reg.task_cameras(task):
            ids[env_id(task, camera)] = (task, camera)
    return ids


def _register_ids(ids: dict[str, tuple[str, str | None]], reg: Registry) -> None:
    for env_id, (task, camera) in ids.items():
        spec = reg.tasks[task]
        steps = spec.max_episode_steps or reg.suites[spec.suite].max_episode_steps
        gym.register(
            id=env_id,
            entry_point=ENTRY_POINT,
            vector_entry_point=VECTOR_ENTRY_POINT,
            max_episode_steps=steps,
            # id_camera: MarvlEnv refuses a camera= option that contradicts the camera the id names
            kwargs={"task": task, "camera": camera, **({"id_camera": camera} if camera else {})},
        )


def register_builtin() -> None:
    reg = registry()
    ids = env_ids_for(reg)
    with _lock:
        new = {k: v for k, v in ids.items() if k not in gym.registry}
        _register_ids(new, reg)
        _env_ids.update(ids)


def register_file(path: str | Path) -> list[str]:
    """Register the tasks and cameras declared in a user's registry file; returns the new ids.

    The file uses the schema of the built-in files (docs/site/registry.md). It may add
    tasks to a built-in suite, cameras to a built-in suite (every task of that suite gets the new
    camera variant), or whole new suites. All or nothing: on any error nothing is registered.
    """
    global _registry
    base = registry()
    with _lock:
        merged = load_files([Path(path)], base=base)
        old_ids = env_ids_for(base)
        new_ids = {k: v for k, v in env_ids_for(merged).items() if k not in old_ids}
        clash = [k for k in new_ids if k in gym.registry]
        if clash:
            raise RegistryError(f"{path}: ids already registered with gymnasium: {clash[:5]}")
        _registry = merged
        _register_ids(new_ids, merged)
        _env_ids.update(new_ids)
        return list(new_ids)


def env_ids() -> tuple[str, ...]:
    return tuple(_env_ids)


def id_target(env_id: str) -> tuple[str, str | None]:
    return _env_ids[env_id]


def id_backend(env_id: str) -> str:
    """The backend name an env id's task runs on (the registry's; nothing is built)."""
    task, _ = id_target(env_id)
    reg = registry()
    return reg.suites[reg.tasks[task].suite].backend


__all__ = [
    "ENTRY_POINT",
    "VECTOR_ENTRY_POINT",
    "builtin_files",
    "cache_dir",
    "data_dir",
    "env_id",
    "env_ids",
    "env_ids_for",
    "id_backend",
    "id_target",
    "is_builtin",
    "register_builtin",
    "register_file",
    "registry",
]

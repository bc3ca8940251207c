"""marvl_envs: Gymnasium environments with MARVL vision-language rewards.

Importing the package registers every id declared by the registry files (no simulator, no torch)::

    import gymnasium as gym, marvl_envs
    env = gym.make("MARVL-drawer-open-v0")          # Meta-World, default camera, MARVL reward
    env = gym.make("MARVL-drawer-open-corner3-v0")  # a camera variant
    env = gym.make("MARVL-panda-push-v0")           # Panda-Gym

``gym.make("marvl_envs:MARVL-drawer-open-v0")`` imports the package for clients that only take an id.
:func:`register_file` adds tasks and cameras, :func:`register_reward_mode` a reward mode,
:func:`register_backend` a simulator backend and :func:`register_backbone_kind` an encoder kind.

The public names are in ``__all__``; :class:`MarvlEnv` (gymnasium and numpy) loads on first access, so this import
stays light. Every error the package raises on purpose is a :class:`MarvlError`: a :class:`MarvlInputError` (also a
ValueError) for bad input, a :class:`MarvlRuntimeError` for what cannot be done here (see :mod:`marvl_envs.errors`).
"""

from __future__ import annotations

import importlib
import os
from typing import TYPE_CHECKING, Any

# Headless rendering defaults, set before any simulator is imported (users never need to).
os.environ.setdefault("MUJOCO_GL", "egl")
if os.environ["MUJOCO_GL"] in ("egl", "osmesa"):
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])

from marvl_envs import catalog
from marvl_envs.backends import Backend, register_backend  # loaded by the catalog anyway (torch-free data)
from marvl_envs.encoders.spec import register_backbone_kind  # loaded by the registry anyway (torch-free)
from marvl_envs.errors import (
    BackboneError,
    BackboneUnavailable,
    CalibrationCorrupt,
    CalibrationError,
    CalibrationNotFound,
    CalibrationStale,
    ConditionError,
    DatasetError,
    FinetuneError,
    GoalError,
    MarvlError,
    MarvlInputError,
    MarvlRuntimeError,
    MissingBackendError,
    RegistryError,
    RenderWorkerError,
    UnknownChoiceError,
    UnknownOptionError,
)
from marvl_envs.reward.modes import RewardMode, register_reward_mode

if TYPE_CHECKING:
    from marvl_envs.compose import EnvParts
    from marvl_envs.env import MarvlEnv

__version__ = "0.1.0"  # the one version source: pyproject.toml reads it ([tool.hatch.version])

catalog.register_builtin()


def register_file(path: str | os.PathLike[str]) -> list[str]:
    """Register tasks/cameras from a user registry file (same schema as ``registry/*.toml``).

    Returns the ids it added. Errors name the file, entry and key; on error nothing is registered.

    Example:
        >>> import marvl_envs
        >>> ids = marvl_envs.register_file("my_tasks.toml")  # doctest: +SKIP
    """
    return catalog.register_file(os.fspath(path))


env_id = catalog.env_id


# names loaded on first access (module to import), so `import marvl_envs` loads no gymnasium env module
_LAZY = {"MarvlEnv": "marvl_envs.env", "EnvParts": "marvl_envs.compose"}


def __getattr__(name: str) -> Any:
    # ENV_IDS is computed on access so it includes ids added by register_file()
    if name == "ENV_IDS":
        return catalog.env_ids()
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value  # later lookups skip __getattr__
        return value
    raise AttributeError(f"module 'marvl_envs' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))


__all__ = [
    "ENV_IDS",
    "BackboneError",
    "BackboneUnavailable",
    "Backend",
    "CalibrationCorrupt",
    "CalibrationError",
    "CalibrationNotFound",
    "CalibrationStale",
    "ConditionError",
    "DatasetError",
    "EnvParts",
    "FinetuneError",
    "GoalError",
    "MarvlEnv",
    "MarvlError",
    "MarvlInputError",
    "MarvlRuntimeError",
    "MissingBackendError",
    "RegistryError",
    "RenderWorkerError",
    "RewardMode",
    "UnknownChoiceError",
    "UnknownOptionError",
    "__version__",
    "env_id",
    "register_backbone_kind",
    "register_backend",
    "register_file",
    "register_reward_mode",
]

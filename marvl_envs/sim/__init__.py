"""The simulator adapters: one module per backend (``metaworld``, ``panda``, ``fetch``, ``kitchen``), their
scripted experts (``*_oracles``) and the shared MuJoCo/PyBullet helpers; :mod:`marvl_envs.sim.base` is the
adapter interface.

The backend table itself (which backends exist, their options and signal vocabularies) is data and lives in
:mod:`marvl_envs.backends`, which the registry reads without importing this package. Its names are re-exported
here so that ``from marvl_envs.sim import BACKENDS, backend, register_backend`` keeps working; new code imports
them from :mod:`marvl_envs.backends`. Importing this package imports no simulator (each adapter module does,
when the backend table builds an env).
"""

from __future__ import annotations

from marvl_envs.backends import (
    BACKENDS,
    FETCH_GYM_IDS,
    FETCH_SIGNALS,
    FETCH_TASKS,
    KITCHEN_BACKEND_TASKS,
    KITCHEN_COMPLETE,
    KITCHEN_SIGNALS,
    KITCHEN_SUBTASKS,
    METAWORLD_INFO_SIGNALS,
    METAWORLD_SIGNALS,
    METAWORLD_STATE_SIGNALS,
    METAWORLD_TASKS,
    PANDA_GYM_IDS,
    PANDA_SIGNALS,
    PANDA_TASKS,
    PYBULLET_RENDERERS,
    Backend,
    MissingBackendError,
    SimOptions,
    backend,
    kitchen_signal_name,
    register_backend,
)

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

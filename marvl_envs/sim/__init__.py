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

# the table's own __all__, so a name added to marvl_envs.backends is re-exported here without a second list
from marvl_envs.backends import *  # noqa: F403
from marvl_envs.backends import __all__ as __all__

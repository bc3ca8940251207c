"""Stage signals of a Meta-World env: its own info entries plus privileged-state distances.

Pure numpy on a raw ``SawyerXYZEnv`` (passed in, never imported here) so the goal generator,
the env and the registry tests compute exactly the same numbers.
"""

from __future__ import annotations

from typing import Any

import numpy as np

# the vocabulary lives in the backend table, so the registry checks files without this module
from marvl_envs.backends import METAWORLD_INFO_SIGNALS as INFO_SIGNALS
from marvl_envs.backends import METAWORLD_SIGNALS as METAWORLD_SIGNALS
from marvl_envs.backends import METAWORLD_TASKS as METAWORLD_TASKS


def metaworld_signals(
    env: Any, obs: np.ndarray, info: dict[str, Any], init_obs: np.ndarray, step: int
) -> dict[str, float]:
    """Signals after ``step`` steps; ``init_obs`` is the observation returned by reset."""
    signals = {key: float(info.get(key, 0.0)) for key in INFO_SIGNALS}
    obj, obj0 = np.asarray(obs[4:7]), np.asarray(init_obs[4:7])
    signals["tcp_to_obj"] = float(np.linalg.norm(np.asarray(env.tcp_center) - obj))
    signals["obj_lift"] = float(obj[2] - obj0[2])
    signals["obj_moved"] = float(np.linalg.norm(obj - obj0))
    signals["gripper_opening"] = float(obs[3])
    signals["step"] = float(step)
    return signals


__all__ = [
    "METAWORLD_SIGNALS",
    "metaworld_signals",
]

"""Stage signals of a Meta-World env: its own info entries plus privileged-state distances.

Pure numpy on a raw ``SawyerXYZEnv`` (passed in, never imported here) so the goal generator,
the env and the registry tests compute exactly the same numbers.
"""

from __future__ import annotations

from typing import Any

import numpy as np

# info keys Meta-World v3 fills on every step (see SawyerXYZEnv.evaluate_state)
INFO_SIGNALS = ("success", "near_object", "grasp_success", "grasp_reward", "in_place_reward", "obj_to_target")
# privileged quantities we add: the 39-d obs is [hand xyz, gripper, obj1 xyz+quat, obj2 xyz+quat, prev frame, goal]
STATE_SIGNALS = ("tcp_to_obj", "obj_lift", "obj_moved", "gripper_opening", "step")
METAWORLD_SIGNALS = frozenset(INFO_SIGNALS + STATE_SIGNALS)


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

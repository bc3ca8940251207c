"""Stage signals of a Meta-World env: its own info entries plus privileged-state distances.

Pure numpy on a raw ``SawyerXYZEnv`` (passed in, never imported here) so the goal generator,
the env and the registry tests compute exactly the same numbers.
"""

from __future__ import annotations

from typing import Any

import numpy as np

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

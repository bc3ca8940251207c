"""Scripted oracles and stage signals for the Gymnasium-Robotics Fetch tasks (numpy only at import).

Both read only the backend's observation dict (gymnasium-robotics 1.4.2 layout): ``observation`` is
``[grip xyz, (object xyz, object - grip, ) finger joints x2, (object euler, object velocity - grip velocity,
object angular velocity, ) grip velocity, finger velocities]`` (the bracketed parts only in the tasks with an
object; velocities are per step, i.e. times dt = 0.04 s), ``desired_goal`` the goal. An action moves the
mocap target by 0.05 m per unit (``a[:3]``); ``a[3]`` opens (+1) or closes (-1) the fingers (ignored by
Reach, Push and Slide, whose gripper is blocked closed).

Oracle success, measured with ``python -m marvl_envs.sim.fetch_oracles`` (seeds 0..19 of the backend env itself,
its 50-step episodes, success = ``info["is_success"]`` at any step; gymnasium-robotics 1.4.2, mujoco 3.3.0):
reach 20/20, push 19/20 (seed 2 ends 3 mm short of the threshold when the episode runs out), pick-and-place 20/20,
slide 10/20 (best effort: see ``_slide_phases``; the goal images use seed 3, the first one it solves).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from marvl_envs.backends import FETCH_GYM_IDS, FETCH_SIGNALS, FETCH_TASKS  # the vocabulary: the backend table

# the module docstring's measurement, successes out of seeds 0..19 (tests/test_fetch.py checks seeds 0..4)
MEASURED_SUCCESS = {"reach": 20, "push": 19, "slide": 10, "pick-and-place": 20}

BLOCKED = frozenset(("reach", "push", "slide"))  # the backend blocks these grippers closed
_DT = 0.04  # seconds per step (20 substeps of 2 ms)
_UP, _XY = np.array([0.0, 0.0, 1.0]), np.array([1.0, 1.0, 0.0])


class View:
    """The privileged quantities of one observation dict."""

    def __init__(self, task: str, obs: dict[str, np.ndarray]) -> None:
        o = np.asarray(obs["observation"], float)
        self.goal = np.asarray(obs["desired_goal"], float)
        self.ee = o[:3]
        if task == "reach":
            self.obj = self.goal  # reach has no object: its "object" is the goal, as Panda's reach signals
            self.fingers, self.ee_vel, self.obj_vel = o[3:5], o[5:8] / _DT, np.zeros(3)
        else:
            self.obj = o[3:6]
            self.fingers, self.ee_vel = o[9:11], o[20:23] / _DT
            self.obj_vel = (o[14:17] + o[20:23]) / _DT  # the backend reports it relative to the grip
        self.width = 0.0 if task in BLOCKED else float(self.fingers.sum())


def fetch_signals(task: str, obs: dict, init_obs: dict, step: int) -> dict[str, float]:
    """Stage signals after ``step`` steps (``init_obs``: what reset returned); Panda's vocabulary and meaning.

    - ``success``: ||achieved_goal - desired_goal|| < 0.05 (the backend's ``is_success``) as 1.0 / 0.0.
    - ``tcp_to_obj``: ||grip - object|| (reach: ||grip - goal||); ``tcp_height``: grip z - object z (reach: goal z).
    - ``obj_to_target``: ||achieved_goal - desired_goal|| (reach: the grip's distance to the goal).
    - ``obj_lift``: object z - its z at reset; ``obj_moved``: xy distance from its reset position (reach: 0).
    - ``gripper_opening``: finger width in metres (sum of the two finger joints; 0.0 where the gripper is blocked).
    - ``step``: the step index as a float.
    """
    v = View(task, obs)
    ach, des = np.asarray(obs["achieved_goal"], float), np.asarray(obs["desired_goal"], float)
    s = dict.fromkeys(FETCH_SIGNALS, 0.0)
    dist = float(np.linalg.norm(ach - des))
    s["success"], s["obj_to_target"], s["step"] = float(dist < 0.05), dist, float(step)
    s["tcp_to_obj"], s["tcp_height"] = float(np.linalg.norm(v.ee - v.obj)), float(v.ee[2] - v.obj[2])
    s["gripper_opening"] = v.width
    if task != "reach":
        p0 = View(task, init_obs).obj
        s["obj_lift"], s["obj_moved"] = float(v.obj[2] - p0[2]), float(np.linalg.norm(v.obj[:2] - p0[:2]))
    return s


# a phase: (name, ee target from (view, memory), gripper command, done predicate (view, memory, steps in phase))
_Target = Callable[[View, dict[str, Any]], np.ndarray]
_Done = Callable[[View, dict[str, Any], int], bool]
_Phase = tuple[str, _Target, float, _Done]
_GAIN = 12.0  # action per metre of error: the mocap moves 0.05 m per unit, so ~0.6 of the error per step
_never: _Done = lambda v, m, t: False  # noqa: E731


def _near(target: _Target, tol: float, max_t: int = 30) -> _Done:
    return lambda v, m, t: bool(np.linalg.norm(target(v, m) - v.ee) < tol or t >= max_t)


class FetchOracle:
    """Phase machine over the observation dict; each call returns the action for the current phase."""

    def __init__(self, task: str, phases: list[_Phase], loop_to: int | None = None) -> None:
        self.task, self.phases, self.loop_to = task, phases, loop_to
        self.reset()

    def reset(self) -> None:
        self.k, self.t, self.mem = 0, 0, dict[str, Any]()

    @property
    def phase(self) -> str:
        return self.phases[self.k][0]

    def __call__(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        v = View(self.task, obs)
        for _ in self.phases:  # skip finished phases (each at most once per call)
            nxt = self.k + 1 if self.k + 1 < len(self.phases) else self.loop_to
            if nxt is None or not self.phases[self.k][3](v, self.mem, self.t):
                break
            self.k, self.t = nxt, 0
        _, target, grip, _ = self.phases[self.k]
        move = _GAIN * (target(v, self.mem) - v.ee)
        move = move / max(1.0, float(np.max(np.abs(move))))  # saturate as a vector: keep the direction
        self.t += 1
        return np.clip(np.append(move, grip), -1.0, 1.0).astype(np.float32)


def _unit(x: np.ndarray) -> np.ndarray:
    return x / max(float(np.linalg.norm(x)), 1e-9)


def _reach_phases() -> list[_Phase]:
    return [("reach", lambda v, m: v.goal, 0.0, _never)]


def _push_phases(back: float = 0.065, z: float = 0.0, clear: float = 0.06) -> list[_Phase]:
    """Above a point ``back`` behind the block on the block->goal line, down, push along the line; when the block
    leaves the line (or the grip is no longer behind it), start over."""
    aim = lambda v: _unit((v.goal - v.obj) * _XY)  # noqa: E731
    behind = lambda h: lambda v, m: v.obj - back * aim(v) + (h + z) * _UP  # noqa: E731

    def push(v: View, m: dict[str, Any]) -> np.ndarray:
        d = aim(v)
        err = (v.obj - 0.6 * back * d - v.ee) * _XY
        lateral = err - np.dot(err, d) * d
        dist = float(np.linalg.norm((v.goal - v.obj) * _XY))
        speed = float(np.clip(2.0 * dist, 0.15, 0.6))  # slow near the goal: the block slides on
        return v.ee + 1.5 * lateral + speed * d / _GAIN + (v.obj[2] + z - v.ee[2]) * _UP

    def lost(v: View, m: dict[str, Any], t: int) -> bool:
        rel = (v.obj - v.ee) * _XY
        cos = float(np.dot(_unit(rel), aim(v)))
        return bool(cos < 0.8 or np.linalg.norm(rel) > 2 * back)

    def over_block(v: View, m: dict[str, Any], t: int) -> bool:
        return bool(v.ee[2] > v.obj[2] + clear - 0.015 or t >= 10)

    return [
        ("rise", lambda v, m: np.array([*v.ee[:2], v.obj[2] + clear]), 0.0, over_block),
        ("above-behind", behind(clear), 0.0, _near(behind(clear), 0.015)),
        ("down-behind", behind(0.0), 0.0, _near(behind(0.0), 0.01, 10)),
        ("push", push, 0.0, lost),
    ]


def _pick_phases() -> list[_Phase]:
    """Open above the block, descend, close, lift it, carry it (grasp offset kept) to the goal."""
    above = lambda v, m: v.obj + 0.07 * _UP  # noqa: E731
    at = lambda v, m: v.obj  # noqa: E731
    hold = lambda v, m: m.setdefault("hold", v.ee.copy())  # noqa: E731

    def carry(v: View, m: dict[str, Any]) -> np.ndarray:
        return v.goal + (v.ee - v.obj)

    def lift(v: View, m: dict[str, Any]) -> np.ndarray:  # straight up first, also when the goal is on the table
        return np.array([*m["hold"][:2], max(v.goal[2], m["hold"][2] + 0.06)])

    return [
        ("above", above, 1.0, lambda v, m, t: _near(above, 0.015)(v, m, t) and v.width > 0.08),
        ("descend", at, 1.0, _near(at, 0.008, 12)),
        ("close", hold, -1.0, lambda v, m, t: t >= 4),
        ("lift", lift, -1.0, lambda v, m, t: v.obj[2] > m["hold"][2] + 0.04 or t >= 8),
        ("carry", carry, -1.0, _never),
    ]


def _slide_phases(decel: float = 1.05, accel: float = 0.2, radius: float = 0.025) -> list[_Phase]:
    """Touch the puck gently from behind on the puck->goal line, accelerate with it (kept on the line), and stop the
    grip once the puck has the speed that glides it to the goal: ``v = sqrt(2 decel d)``, ``decel`` (m/s^2) the
    puck's deceleration on the low-friction table, ``accel`` the speed gained per step (m/s). A strike instead
    (the grip hitting the puck) scatters it by up to 20 degrees. Best effort: the fingers' flat front face pushes the
    puck along its normal (+x), so a goal more than ~15 degrees off that axis is usually missed by 0.1 m sideways
    (the face's corner on the aim line, a slow steering push first and over-aiming were tried: none did better)."""
    aim = lambda v: _unit((v.goal - v.obj) * _XY)  # noqa: E731
    # the closed fingers are a box (half extents 0.014 m in x, 0.016 m in y about the grip): its support along d
    reach = lambda d: radius + 0.014 * abs(d[0]) + 0.016 * abs(d[1])  # noqa: E731
    spot = lambda v, gap=0.0: v.obj - (reach(aim(v)) + gap) * aim(v)  # noqa: E731  (where the grip pushes from)
    behind = lambda gap, h: lambda v, m: spot(v, gap) + h * _UP  # noqa: E731
    left = lambda v: float(np.dot((v.goal - v.obj) * _XY, aim(v)))  # noqa: E731
    wanted = lambda v: float(np.sqrt(2 * decel * max(left(v), 0.0)))  # noqa: E731

    def along(v: View, m: dict[str, Any], speed: float) -> np.ndarray:
        d = aim(v)
        err = (spot(v) - v.ee) * _XY
        lateral = err - np.dot(err, d) * d
        # 0.8 = 1 / 1.25 m/s per unit action: the ee moves ``speed`` along d
        return v.ee + 1.5 * lateral + 0.8 * speed * d / _GAIN + (v.obj[2] + 0.005 - v.ee[2]) * _UP

    def drive(v: View, m: dict[str, Any]) -> np.ndarray:
        # the ee lags its mocap target: command the wanted speed plus the shortfall of the ee's measured speed
        m["u"] = min(m.get("u", 0.2) + accel, wanted(v) + 0.05)
        lag = m["u"] - float(np.dot(v.ee_vel, aim(v)))
        return along(v, m, min(m["u"] + 1.5 * max(lag, 0.0), 1.25))

    def touching(v: View, m: dict[str, Any], t: int) -> bool:
        gap = float(np.dot((spot(v) - v.ee) * _XY, aim(v)))
        return bool(gap < 0.004 or np.linalg.norm(v.obj_vel[:2]) > 0.05 or t >= 15)

    def released(v: View, m: dict[str, Any], t: int) -> bool:
        # one step ahead: the puck gains up to ~0.25 m/s in the next step while it is driven
        return bool(float(np.dot(v.obj_vel, aim(v))) + 0.5 * accel >= wanted(v) or t >= 20)

    return [
        ("rise", lambda v, m: np.array([*v.ee[:2], v.obj[2] + 0.06]), 0.0, lambda v, m, t: v.ee[2] > v.obj[2] + 0.04),
        ("above-behind", behind(0.02, 0.06), 0.0, _near(behind(0.02, 0.06), 0.01)),
        ("down-behind", behind(0.02, 0.005), 0.0, _near(behind(0.02, 0.005), 0.006, 10)),
        ("touch", lambda v, m: along(v, m, 0.25), 0.0, touching),
        ("drive", drive, 0.0, released),
        ("stop", lambda v, m: m.setdefault("stop", v.ee - 0.02 * aim(v)), 0.0, _never),
    ]


def make_fetch_oracle(task: str) -> FetchOracle:
    """The scripted oracle for ``task`` (one of ``FETCH_TASKS``), reset for a new episode."""
    phases: dict[str, Callable[[], list[_Phase]]] = {
        "reach": _reach_phases,
        "push": _push_phases,
        "pick-and-place": _pick_phases,
        "slide": _slide_phases,
    }
    if task not in phases:
        raise KeyError(f"unknown Fetch task {task!r}; expected one of {FETCH_TASKS}")
    return FetchOracle(task, phases[task](), loop_to=1 if task == "push" else None)


def measure(task: str, seeds: range = range(20)) -> tuple[int, list[int]]:
    """(successes, the failing seeds) of the oracle on ``seeds``, 50-step episodes of the backend env itself."""
    import gymnasium as gym
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    env: Any = gym.make(FETCH_GYM_IDS[task])
    failed = []
    for seed in seeds:
        oracle = make_fetch_oracle(task)
        obs, _ = env.reset(seed=seed)
        success = False
        for _ in range(env.spec.max_episode_steps or 50):
            obs, _, terminated, truncated, info = env.step(oracle(obs))
            success |= bool(info["is_success"])
            if terminated or truncated:
                break
        if not success:
            failed.append(seed)
    env.close()
    return len(seeds) - len(failed), failed


if __name__ == "__main__":
    import sys

    for name in sys.argv[1:] or FETCH_TASKS:
        wins, lost = measure(name)
        print(f"{name}: {wins}/20 (failed seeds {lost})", flush=True)


__all__ = [
    "BLOCKED",
    "MEASURED_SUCCESS",
    "FetchOracle",
    "View",
    "fetch_signals",
    "make_fetch_oracle",
    "measure",
]

"""Scripted oracles (phase machines, P control on the ee, privileged state from ``env.unwrapped``) and the stage
signals the stage conditions of registry/panda_tasks.toml are written over, for Panda-Gym 3 tasks. Numpy only at
import."""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Callable
from typing import Any

import numpy as np

from marvl_envs.backends import PANDA_GYM_IDS, PANDA_SIGNALS, PANDA_TASKS  # the vocabulary: the backend table

_NAMES = {"reach": (), "stack": ("object1", "object2")}  # sim body names; other tasks: ("object",)


def panda_signals(task: str, env: Any, obs_dict: dict, init_obs_dict: dict, step: int) -> dict[str, float]:
    """Stage signals after ``step`` steps (``init_obs_dict`` is what reset returned).

    - ``success``: 1.0 if ``task.is_success(achieved_goal, desired_goal)`` else 0.0.
    - ``tcp_to_obj``: ||ee - object|| (reach: ||ee - goal||; stack: object1); ``tcp_to_obj2``: ||ee - object2||.
    - ``tcp_height``: ee z - object z (reach: ee z - goal z), > 0 when the gripper is above it.
    - ``obj_to_target``: ||achieved_goal - desired_goal|| (flip: panda's angle distance 1 - <q, q_goal>^2;
      stack: ||object1 - goal[:3]||, also ``obj1_to_target``); ``obj2_to_target``: ||object2 - goal[3:]||.
    - ``obj_lift``: object z - its z at reset; ``obj2_lift``: object2 z - 0.02 (it spawns in the air).
    - ``obj_moved``: xy distance of the object from its reset position.
    - ``obj_tilt`` (flip): angle (rad) between the cube's body z axis and world z.
    - ``gripper_opening``: finger width in metres (0.0 where the gripper is blocked).
    - ``step``: the step index as a float. Reach has no object: its object-only terms are 0.
    """
    u, ee = env.unwrapped, np.asarray(env.unwrapped.robot.get_ee_position(), float)
    ach, des = np.asarray(obs_dict["achieved_goal"], float), np.asarray(obs_dict["desired_goal"], float)
    s = dict.fromkeys(PANDA_SIGNALS[task], 0.0)
    s["success"], s["step"] = float(bool(u.task.is_success(ach, des))), float(step)
    s["gripper_opening"] = 0.0 if u.robot.block_gripper else float(u.robot.get_fingers_width())
    s["obj_to_target"] = float(np.linalg.norm(ach - des))
    pos = [np.asarray(u.sim.get_base_position(n), float) for n in _NAMES.get(task, ("object",))] or [des]
    s["tcp_to_obj"], s["tcp_height"] = float(np.linalg.norm(ee - pos[0])), float(ee[2] - pos[0][2])
    if task == "reach":
        return s
    # the task part of the observation starts with the first object's position
    p0 = np.asarray(init_obs_dict["observation"], float)[len(u.robot.get_obs()) :][:3]
    s["obj_lift"], s["obj_moved"] = float(pos[0][2] - p0[2]), float(np.linalg.norm(pos[0][:2] - p0[:2]))
    if task == "flip":
        x, y = np.asarray(u.sim.get_base_orientation("object"), float)[:2]
        s["obj_to_target"] = float(1.0 - np.dot(ach, des) ** 2)
        s["obj_tilt"] = float(np.arccos(np.clip(1.0 - 2.0 * (x * x + y * y), -1.0, 1.0)))
    elif task == "stack":
        s["obj1_to_target"] = s["obj_to_target"] = float(np.linalg.norm(pos[0] - des[:3]))
        s["obj2_to_target"] = float(np.linalg.norm(pos[1] - des[3:]))
        s["tcp_to_obj2"], s["obj2_lift"] = float(np.linalg.norm(ee - pos[1])), float(pos[1][2] - 0.02)
    return s


class _Ctx:
    """Privileged state a phase sees; ``t`` counts the calls spent in the phase, ``mem`` persists."""

    def __init__(self, u: Any, names: tuple[str, ...], t: int, mem: dict[str, Any]) -> None:
        self.ee, self.ee_vel = (np.asarray(v, float) for v in (u.robot.get_ee_position(), u.robot.get_ee_velocity()))
        self.width = 0.0 if u.robot.block_gripper else float(u.robot.get_fingers_width())
        self.obj = [np.asarray(u.sim.get_base_position(n), float) for n in names]
        first = names[0] if names else None
        self.quat = np.asarray(u.sim.get_base_orientation(first), float) if first else np.zeros(4)
        self.vel = np.asarray(u.sim.get_base_velocity(first), float) if first else np.zeros(3)
        self.goal, self.t, self.mem = np.asarray(u.task.get_goal(), float), t, mem


# a phase: (name, ee target from state, gripper command (+1 open / -1 close), done predicate)
_Phase = tuple[str, Callable[[_Ctx], np.ndarray], float, Callable[[_Ctx], bool]]
_GAIN = 20.0
_KD = np.array([0.0, 0.0, 0.6])  # D on vertical ee velocity (m/s): gravity makes fast descents overshoot
_UP, _XY = np.array([0.0, 0.0, 1.0]), np.array([1.0, 1.0, 0.0])
_AXES = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0]])  # push faces / roll drag directions
_CONE = np.radians(20.0)  # finger/cube friction 0.5: a push within ~26 deg of a face normal does not slip
_qrot = lambda axis, theta: np.append(np.sin(theta / 2) * axis, np.cos(theta / 2))  # noqa: E731
_never = lambda c: False  # noqa: E731


class PandaOracle:
    """Phase machine: each call moves the ee toward the current phase's target."""

    def __init__(self, task: str, phases: list[_Phase], loop_to: int | None = None) -> None:
        self.task, self.phases, self.loop_to = task, phases, loop_to
        self.reset()

    def reset(self) -> None:
        self.k, self.t, self.mem = 0, 0, dict[str, Any]()

    phase = property(lambda self: self.phases[self.k][0], doc="name of the current phase")

    def __call__(self, env: Any, obs_dict: dict) -> np.ndarray:
        c = _Ctx(u := env.unwrapped, _NAMES.get(self.task, ("object",)), self.t, self.mem)
        # skip finished phases (each at most once) so no phase acts on stale state; after the last
        # one either stay or start over at ``loop_to`` (a lost push, a roll that did not happen)
        for _ in self.phases:
            nxt = self.k + 1 if self.k + 1 < len(self.phases) else self.loop_to
            if nxt is None or not self.phases[self.k][3](c):
                break
            self.k, self.t, c.t = nxt, 0, 0
        _, target, grip, _ = self.phases[self.k]
        move = _GAIN * (target(c) - c.ee) - _KD * c.ee_vel
        move = move / max(1.0, float(np.max(np.abs(move))))  # saturate as a vector: keep the direction
        self.t += 1
        return np.clip(move if u.robot.block_gripper else np.append(move, grip), -1, 1).astype(np.float32)


def _near(target: Callable[[_Ctx], np.ndarray], tol: float, max_t: int = 40) -> Callable[[_Ctx], bool]:
    return lambda c: bool(np.linalg.norm(target(c) - c.ee) < tol or c.t >= max_t)


def _angle(a: np.ndarray, r: np.ndarray) -> float:  # signed angle (rad) from a to r about world z
    return float(np.arctan2(np.cross(a, r)[2], np.dot(a[:2], r[:2])))


def _push_phases(back: float = 0.06, z: float = 0.02) -> list[_Phase]:
    """Above a point ``back`` behind the cube, down to ``z``, push; a new leg when the goal leaves the cone."""

    def leg(c: _Ctx) -> tuple[np.ndarray, np.ndarray]:
        # (face axis, push direction): the closed fingers are an axis-aligned flat pad, so push along the axis
        # nearest to cube->goal, bent toward the goal by at most _CONE (else the pad slips along the face)
        r = (c.goal[:3] - c.obj[0]) * _XY
        axis = c.mem.setdefault("axis", _AXES[int(np.argmax(_AXES @ r))])
        ang = float(np.clip(_angle(axis, r), -_CONE, _CONE))
        return axis, np.cos(ang) * axis + np.sin(ang) * np.cross(_UP, axis)

    behind = lambda h: lambda c: c.obj[0] - back * leg(c)[1] + np.array([0, 0, h - c.obj[0][2]])  # noqa: E731

    def push(c: _Ctx) -> np.ndarray:
        d = leg(c)[1]
        err = c.obj[0] - 0.8 * back * d - c.ee
        err[2] = z - c.ee[2]
        # stay on the line through the cube centre (re-aimed every step), advance; slow near the goal (it slides on)
        speed = float(np.clip(4 * np.linalg.norm(c.goal[:2] - c.obj[0][:2]), 0.15, 0.4))
        return c.ee + 1.2 * (err - np.dot(err, d) * d) + speed * d / _GAIN

    def leg_over(c: _Ctx) -> bool:
        axis, d = leg(c)
        rel = (c.obj[0] - c.ee) * _XY
        cos = float(np.dot(rel, d)) / max(
            float(np.linalg.norm(rel)), 1e-9
        )  # done: beside (not behind) the cube, or the goal is in the next cone
        done = cos < 0.5 or (cos < 0.8 and np.linalg.norm(rel) < 0.08)
        done = bool(done or abs(_angle(axis, c.goal[:3] - c.obj[0])) > np.pi / 2 - _CONE)
        if done:
            c.mem.pop("axis")
        return done

    return [
        ("above-behind", behind(0.1), 0.0, _near(behind(0.1), 0.02)),
        ("down-behind", behind(z), 0.0, _near(behind(z), 0.012, 8)),
        ("push", push, 0.0, leg_over),
        ("retreat", lambda c: c.ee + 0.05 * _UP, 0.0, lambda c: c.ee[2] > c.obj[0][2] + 0.05),
    ]


def _slide_phases(back: float = 0.09, edge_at: tuple[float, float] = (0.0125, 0.022)) -> list[_Phase]:
    """Strike the puck once with the closed fingers' vertical edge (at ``edge_at`` from the ee at puck height,
    calibrated by strikes) aimed at its centre, re-hitting a slow puck until it has the wanted speed; then retreat."""

    def strike(c: _Ctx) -> tuple[np.ndarray, np.ndarray, float, float]:
        # (direction, edge offset, action magnitude, wanted speed). The puck barely rubs on the fingers
        # (friction 0.04) so it leaves along the contact normal: a flat face only shoots it along x or y,
        # the edge shoots it along the aim line. It decelerates at ~0.23 m/s^2: cross the goal at ~0.35 m/s.
        if "strike" not in c.mem:
            r = (c.goal[:3] - c.obj[0]) * _XY
            v0 = float(np.sqrt(2 * 0.23 * np.linalg.norm(r) + 0.35**2))
            edge = np.array([edge_at[0], edge_at[1] if r[1] >= 0 else -edge_at[1], 0.0])
            c.mem["strike"] = (r / np.linalg.norm(r), edge, float(np.clip(v0 / 0.93, 0.2, 1.0)), v0)
        return c.mem["strike"]

    start = lambda h: lambda c: c.obj[0] - back * strike(c)[0] - strike(c)[1] + (h - c.obj[0][2]) * _UP  # noqa: E731

    def hit(c: _Ctx) -> np.ndarray:
        d, edge, mag, _ = strike(c)
        err = c.obj[0] - edge - c.ee
        err[2] = 0.02 - c.ee[2]
        return c.ee + 1.5 * (err - np.dot(err, d) * d) + mag * d / _GAIN  # edge on the aim line, drive along it

    struck = lambda c: bool(np.linalg.norm(c.vel[:2]) > 0.9 * strike(c)[3] or c.t >= 15)  # noqa: E731
    return [
        ("above-start", start(0.08), 0.0, _near(start(0.08), 0.01)),
        ("down-start", start(0.02), 0.0, _near(start(0.02), 0.004, 10)),
        ("strike", hit, 0.0, struck),
        ("retreat", lambda c: c.ee + 0.05 * _UP, 0.0, _never),
    ]


def _pick_phases(i: int, lift_to: float | Callable[[_Ctx], float]) -> list[_Phase]:
    """Open above object ``i``, descend, close in place, lift (to ``lift_to`` m)."""
    above, at = (lambda c: c.obj[i] + 0.06 * _UP), (lambda c: c.obj[i] + 0.003 * _UP)
    z = lift_to if callable(lift_to) else (lambda c: lift_to)
    hold, lift = (lambda c: c.mem.setdefault(f"hold{i}", c.ee.copy())), (lambda c: np.array([*c.ee[:2], z(c)]))
    return [
        (f"above{i}", above, 1.0, lambda c: _near(above, 0.012)(c) and c.width > 0.07),
        (f"descend{i}", at, 1.0, _near(at, 0.007, 10)),
        (f"close{i}", hold, -1.0, lambda c: c.width < 0.042 or c.t >= 4),
        (f"lift{i}", lift, -1.0, lambda c: c.obj[i][2] > z(c) - 0.02 or c.t >= 10),
    ]


def _carry(i: int, dest: Callable[[_Ctx], np.ndarray], tol: float) -> tuple[Callable, float, Callable]:
    # move the ee so the held object (not the ee) lands on dest: keep the grasp offset
    return (lambda c: dest(c) + c.ee - c.obj[i]), -1.0, (lambda c: bool(np.linalg.norm(c.obj[i] - dest(c)) < tol))


def _goal_at(i: int, h: float) -> Callable[[_Ctx], np.ndarray]:
    return lambda c: c.goal[3 * i : 3 * i + 3] + h * _UP  # cube i's goal (stack goal is 6-d), raised by h


def _stack_phases(plan: tuple = ((0.07, 0.05, 0.015, 0.0, 0.008), (0.11, 0.04, 0.012, 0.003, 0.006))) -> list[_Phase]:
    """Blue cube (object1) onto goal[:3], release, rise; then the green one onto goal[3:], on top of it.
    ``plan``: per cube (lift z, carry height above its goal and tolerance, place height and tolerance)."""
    phases: list[_Phase] = []
    for i, (lift, up, tol_up, low, tol) in enumerate(plan):
        phases += [
            *_pick_phases(i, lift),
            (f"carry{i}", *_carry(i, _goal_at(i, up), tol_up)),
            (f"lower{i}", *_carry(i, _goal_at(i, low), tol)),
            (f"release{i}", lambda c: c.ee, 1.0, lambda c: c.width > 0.07),
            (f"rise{i}", lambda c: np.array([*c.ee[:2], 0.12]), 1.0, (lambda c: c.ee[2] > 0.09) if i == 0 else _never),
        ]
    return phases


def _qmul(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product of (x, y, z, w) quaternions; ``_qrot``: rotation by ``theta`` about ``axis``."""
    return np.append(p[3] * q[:3] + q[3] * p[:3] + np.cross(p[:3], q[:3]), p[3] * q[3] - np.dot(p[:3], q[:3]))


def _roll_plan(q: np.ndarray, goal: np.ndarray, depth: int = 3) -> list[np.ndarray]:
    """Fewest 90-degree rolls (drag directions ``d``: a roll about ``z x d``) whose swept path enters the
    success threshold: success is checked every step, so passing through it mid-roll is enough."""
    frontier: list[tuple[np.ndarray, list[np.ndarray]]] = [(q, [])]
    for _ in range(depth):
        best: tuple[float, list[np.ndarray]] = (9.0, [])
        for qq, seq in frontier:
            for d in _AXES:
                for j, t in enumerate(np.radians(np.arange(10, 91, 10))):
                    if 1 - np.dot(_qmul(_qrot(np.cross(_UP, d), t), qq), goal) ** 2 < 0.15:  # panda: 0.2
                        best = min(best, (j, [*seq, d]), key=lambda b: b[0])
                        break
        if best[1]:
            return best[1]
        frontier = [(_qmul(_qrot(np.cross(_UP, d), np.pi / 2), qq), [*seq, d]) for qq, seq in frontier for d in _AXES]
    return [_AXES[0]]


def _flip_phases(off: float = 0.013, press: float = 0.006, speed: float = 0.6, a: float = 0.02) -> list[_Phase]:
    """Press the closed fingers on the top face ``off`` ahead of its centre and drag: the top is pulled over the
    leading bottom edge (a 90-degree roll). The fixed ee orientation rules out grasp-and-turn."""
    drag = lambda c: (c.mem["plan"] if "plan" in c.mem else c.mem.setdefault("plan", _roll_plan(c.quat, c.goal)))[0]  # noqa: E731
    top = lambda h: lambda c: c.obj[0] + off * drag(c) + (a + 0.011 + h) * _UP  # 0.011: fingertips below the ee  # noqa: E731

    def pull(c: _Ctx) -> np.ndarray:
        return np.append((c.ee + speed * drag(c) / _GAIN)[:2], c.obj[0][2] + a + 0.011 - press)

    def rolled(c: _Ctx) -> bool:
        q = _qmul(c.quat, c.mem.setdefault("q_start", c.quat) * np.array([-1, -1, -1, 1.0]))
        done = 2 * np.arctan2(np.dot(q[:3], np.cross(_UP, drag(c))), q[3]) > np.radians(80) and c.obj[0][2] < 0.025
        if done or c.t >= 10:  # rolled: re-plan from the new resting pose; else retry the same roll
            c.mem.pop("q_start")
            c.mem.pop("plan") if done else None
        return bool(done or c.t >= 10)

    return [
        ("above-top", top(0.05), -1.0, _near(top(0.05), 0.004, 15)),
        ("press", top(-press), -1.0, lambda c: c.ee[2] < c.obj[0][2] + a + 0.014 or c.t >= 4),
        ("roll", pull, -1.0, rolled),
        ("lift", lambda c: np.array([c.ee[0], c.ee[1], 0.1]), -1.0, lambda c: c.ee[2] > 0.075),
    ]


def ensure_flip_texture() -> None:
    """The panda-gym 3.0.7 wheel lacks flip's ``colored_cube.png`` (gym.make: "Error loading texture", panda-gym
    #71): point its asset lookup at a temp copy of pybullet_data's colourful, asymmetric ``uvmap.png``."""
    import panda_gym.assets
    import pybullet_data

    folder, name = os.path.join(tempfile.gettempdir(), "marvl_envs_panda_assets"), "colored_cube.png"
    if os.path.exists(os.path.join(panda_gym.assets.get_data_path(), name)):
        return  # the real file is installed
    if not os.path.exists(os.path.join(folder, name)):
        os.makedirs(folder, exist_ok=True)
        shutil.copyfile(os.path.join(pybullet_data.getDataPath(), "uvmap.png"), os.path.join(folder, name))
    panda_gym.assets.get_data_path = lambda: folder


def make_panda_env(task: str, **kwargs: Any) -> Any:
    """``gym.make`` of the task's Panda-Gym id (keeping its TimeLimit). Flip: loadable, and its goal seeded by
    ``reset(seed=...)`` (panda-gym draws it with ``Rotation.random()`` from numpy's global RNG)."""
    import gymnasium as gym
    import panda_gym  # noqa: F401  (registers the ids)
    from scipy.spatial.transform import Rotation

    ensure_flip_texture() if task == "flip" else None
    env: Any = gym.make(PANDA_GYM_IDS[task], **kwargs)
    if task == "flip":  # np_random is re-seeded by every reset, so read it when the goal is drawn
        t = env.unwrapped.task
        t._sample_goal = lambda: Rotation.random(random_state=t.np_random).as_quat()
    return env


def make_panda_oracle(task: str) -> PandaOracle:
    """The scripted oracle for ``task`` (one of ``PANDA_TASKS``); call ``reset()`` per episode."""
    phases: dict[str, Callable[[], list[_Phase]]] = {"push": _push_phases, "slide": _slide_phases}
    phases.update(stack=_stack_phases, flip=_flip_phases, reach=lambda: [("reach", lambda c: c.goal[:3], 0.0, _never)])
    carry = ("carry", *_carry(0, lambda c: c.goal[:3], 0.0))  # pick-and-place: lift, then carry to the goal
    phases["pick-and-place"] = lambda: [*_pick_phases(0, lambda c: max(c.goal[2], 0.07)), carry]
    if task not in phases:
        raise KeyError(f"unknown panda task {task!r}; expected one of {PANDA_TASKS}")
    return PandaOracle(task, phases[task](), loop_to=0 if task in ("push", "flip") else None)


__all__ = [
    "PANDA_GYM_IDS",
    "PANDA_SIGNALS",
    "PANDA_TASKS",
    "PandaOracle",
    "ensure_flip_texture",
    "make_panda_env",
    "make_panda_oracle",
    "panda_signals",
]

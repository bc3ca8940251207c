"""Gymnasium-Robotics Franka Kitchen (``FrankaKitchen-v1``, MuJoCo) adapter: one subtask or several, in stages.

A backend task is one of the 7 subtasks (``microwave``, ``kettle``, ``light switch``, ...) or several joined
by ``+`` (``microwave+kettle+light switch+slide cabinet``, D4RL's "complete" order). Facts about
gymnasium-robotics 1.4.2 this adapter handles:

- The env is held by composition (``KitchenEnv``: it defines ``compute_reward`` on dict goals, which SB3
  would take for a GoalEnv). Its episode end on completion is turned off: the MARVL env decides when an
  episode ends (``terminate_on_success``), as for the other suites.
- Frames come from :class:`~marvl_envs.sim.mujoco_frames.MujocoFrames`, the renderer Meta-World uses, so
  ``render_quality`` applies; the backend's default view (distance 2.2, azimuth 70, elevation -35) is the
  registry's ``default`` pose camera.
- A subtask is complete when its joints are within ``BONUS_THRESH`` (0.3, joint space) of
  ``OBS_ELEMENT_GOALS``; ``<subtask>_done`` is that test, kept once passed in an episode, as the backend's
  ``episode_task_completions`` is.
- The oracle (goal images, ``marvl demo``) is a *goal-set rollout*, not a learned or recorded demonstration
  (no dataset reaches these machines): for each subtask in order it drives the arm by damped-least-squares
  IK to the part's handle through the env's own joint-velocity actions, then sets the part's joints to
  their goal values over a few steps (the last step crosses the completion test), and holds finished parts
  there. Physics runs on every step; only the parts' joints are placed.
"""

from __future__ import annotations

import contextlib
import io
import os
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
from gymnasium import spaces

from marvl_envs.backends import KITCHEN_SIGNALS, KITCHEN_SUBTASKS, kitchen_signal_name
from marvl_envs.errors import MarvlInputError, unknown_choice
from marvl_envs.sim.base import OBSERVATION_FORMS
from marvl_envs.sim.mujoco_frames import MujocoAdapter, exact_state, restore_exact_state

os.environ.setdefault("MUJOCO_GL", "egl")  # headless; before gymnasium_robotics first imports mujoco

import mujoco

with contextlib.redirect_stderr(io.StringIO()):  # its import prints a notice about Adroit envs, which we do not use
    import gymnasium_robotics  # noqa: F401
from gymnasium_robotics.envs.franka_kitchen.kitchen_env import (
    BONUS_THRESH,
    OBS_ELEMENT_GOALS,
    OBS_ELEMENT_INDICES,
    KitchenEnv,
)

ARM_JOINTS = 7  # qpos[:7]: the arm; qpos[7:9]: the fingers; qpos[9:]: the kitchen's parts
# the site each subtask's part is handled by (kitchen_env_model.xml), and where the gripper waits for it:
# an offset from that site towards the robot (-y) or above it
PART_SITES = {
    "microwave": ("microhandle_site", (0.0, -0.06, 0.0)),
    "kettle": ("kettle_site", (0.0, -0.02, 0.06)),
    "light switch": ("light_site", (0.0, -0.06, -0.02)),
    "slide cabinet": ("slide_site", (0.0, -0.07, 0.0)),
    "hinge cabinet": ("hinge_site2", (0.0, -0.07, 0.0)),
    "bottom burner": ("knob2_site", (0.0, -0.06, 0.0)),
    "top burner": ("knob4_site", (0.0, -0.06, 0.0)),
}
APPROACH_TOLERANCE = 0.04  # m: the gripper is "at" the part
APPROACH_STEPS = 40  # the most control steps one approach may take before the part is set anyway
SET_STEPS = 4  # control steps over which a part's joints move to their goal (the last one completes it)


def parse_backend_task(name: str) -> tuple[str, ...]:
    """``"microwave+kettle"`` -> ``("microwave", "kettle")``; each part must be a FrankaKitchen subtask."""
    parts = tuple(p.strip() for p in name.split("+"))
    for part in parts:
        if part not in KITCHEN_SUBTASKS:
            raise unknown_choice("Franka Kitchen subtask", part, KITCHEN_SUBTASKS, "check backend_task")
    if len(set(parts)) != len(parts):
        raise MarvlInputError(f"backend_task {name!r}: a subtask appears twice")
    return parts


class KitchenAdapter(MujocoAdapter):
    def _open(self) -> None:
        super()._open()  # MujocoAdapter: the display, render_quality
        self.subtasks = parse_backend_task(self.task.backend_task)
        self.observation = observation = self.options.observation
        self.env = KitchenEnv(tasks_to_complete=list(self.subtasks), terminate_on_tasks_completed=False)
        self.model, self.data = self.env.model, self.env.data
        self.max_episode_steps = int(self.suite.max_episode_steps or 280)
        self.max_rollout_steps = 2 * self.max_episode_steps  # the unwrapped env has no time limit
        obs_dim = self.env.observation_space["observation"].shape[0]
        goal_dim = sum(len(OBS_ELEMENT_GOALS[s]) for s in self.subtasks)
        if observation == "flat":
            self.observation_space = spaces.Box(-np.inf, np.inf, shape=(obs_dim,), dtype=np.float32)
        elif observation == "dict":
            box = lambda n: spaces.Box(-np.inf, np.inf, shape=(n,), dtype=np.float32)  # noqa: E731
            self.observation_space = spaces.Dict(
                {"observation": box(obs_dim), "achieved_goal": box(goal_dim), "desired_goal": box(goal_dim)}
            )
        else:  # Backend.check_options refuses it first; this is for an adapter constructed directly
            raise unknown_choice("observation form", observation, OBSERVATION_FORMS)
        self.action_space = spaces.Box(-1.0, 1.0, shape=self.env.action_space.shape, dtype=np.float32)
        self.signal_names = KITCHEN_SIGNALS
        self._init_frames(self.model, self.data, self.env.robot_env.fullpath)
        self._site_ids = {
            s: mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, PART_SITES[s][0]) for s in PART_SITES
        }
        self._ee = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SITE, "end_effector")
        self._obs: dict[str, Any] = {}
        self._info: dict[str, Any] = {}
        self._done: set[str] = set()
        self._steps = 0

    # --- episode -------------------------------------------------------------------------------------------------
    def reset(self, seed: int | None, fresh: bool = False) -> tuple[Any, dict[str, Any]]:
        # KitchenEnv.reset re-seeds its noise generator and mj_resetData clears the solver's warm start, so
        # a seeded reset does not depend on earlier episodes
        obs, _ = self.env.reset(seed=None if seed is None else int(seed))
        self._obs = obs
        self._done = set()
        self._update_done()
        self._steps = 0
        self._info = {"tasks_done": float(self._tasks_done()), "dense_reward": 0.0}
        return self._format(obs), dict(self._info)

    def step(self, action: np.ndarray) -> tuple[Any, dict[str, Any]]:
        obs, reward, _, _, info = self.env.step(np.asarray(action, dtype=np.float64))
        self._obs = obs
        self._update_done()
        self._steps += 1
        self._info = {
            "dense_reward": float(reward),  # the backend's: subtasks completed on this step
            "tasks_done": float(self._tasks_done()),
            "step_task_completions": list(info["step_task_completions"]),
        }
        return self._format(obs), self._info

    def _dist(self, subtask: str) -> float:
        return float(np.linalg.norm(self.data.qpos[OBS_ELEMENT_INDICES[subtask]] - OBS_ELEMENT_GOALS[subtask]))

    def _update_done(self) -> None:
        for subtask in KITCHEN_SUBTASKS:
            if self._dist(subtask) < BONUS_THRESH:
                self._done.add(subtask)

    def _tasks_done(self) -> int:
        return sum(s in self._done for s in self.subtasks)

    def _format(self, obs: dict[str, Any]) -> Any:
        flat = np.asarray(obs["observation"], dtype=np.float32)
        if self.observation == "flat":
            return flat
        goal = lambda key: np.concatenate([obs[key][s] for s in self.subtasks]).astype(np.float32)  # noqa: E731
        return {"observation": flat, "achieved_goal": goal("achieved_goal"), "desired_goal": goal("desired_goal")}

    def is_success(self, info: dict[str, Any]) -> bool:
        return self._tasks_done() == len(self.subtasks)

    def signals(self) -> dict[str, float]:
        tcp = self.data.site_xpos[self._ee]
        out = {
            "success": float(self._tasks_done() == len(self.subtasks)),
            "tasks_done": float(self._tasks_done()),
            "step": float(self._steps),
        }
        for subtask in KITCHEN_SUBTASKS:
            out[kitchen_signal_name(subtask, "done")] = float(subtask in self._done)
            out[kitchen_signal_name(subtask, "dist")] = self._dist(subtask)
            out[f"tcp_to_{subtask.replace(' ', '_')}"] = float(np.linalg.norm(tcp - self._part_point(subtask)))
        return out

    def _part_point(self, subtask: str) -> np.ndarray:
        """Where the gripper waits for ``subtask``'s part (its handle site plus the approach offset)."""
        return self.data.site_xpos[self._site_ids[subtask]] + np.asarray(PART_SITES[subtask][1])

    # --- the goal-set oracle ---------------------------------------------------------------------------------------
    def make_oracle(self) -> Callable[[], np.ndarray]:
        return GoalSetOracle(self, self.subtasks)

    # --- state ---------------------------------------------------------------------------------------------------
    def get_state(self) -> dict[str, Any]:
        robot = self.env.robot_env
        return {
            "physics": exact_state(self.model, self.data),
            "last_robot_qpos": np.array(robot._last_robot_qpos),  # the next action's position reference
            "rng": robot.np_random.bit_generator.state,  # observation noise
            "tasks_to_complete": set(self.env.tasks_to_complete),
            "episode_task_completions": list(self.env.episode_task_completions),
            "obs": {k: (dict(v) if isinstance(v, dict) else np.array(v)) for k, v in self._obs.items()},
            "info": dict(self._info),
            "done": set(self._done),
            "steps": self._steps,
        }

    def set_state(self, state: dict[str, Any]) -> None:
        robot = self.env.robot_env
        restore_exact_state(self.model, self.data, state["physics"])
        robot._last_robot_qpos = np.array(state["last_robot_qpos"])
        robot.np_random.bit_generator.state = state["rng"]
        self.env.tasks_to_complete = set(state["tasks_to_complete"])
        self.env.episode_task_completions[:] = list(state["episode_task_completions"])
        self._obs, self._info = dict(state["obs"]), dict(state["info"])
        self._done, self._steps = set(state["done"]), state["steps"]


class GoalSetOracle:
    """IK to each part's handle, then the part's joints set to their goal values (see the module docstring)."""

    def __init__(self, sim: KitchenAdapter, subtasks: Sequence[str]) -> None:
        self.sim = sim
        self.queue = [s for s in subtasks if s not in sim._done]
        self.finished: list[str] = [s for s in subtasks if s in sim._done]
        self.phase_steps = 0
        self.set_from: np.ndarray | None = None
        self.scratch = mujoco.MjData(sim.model)
        robot = sim.env.robot_env
        self.act_mid, self.act_rng, self.dt = np.asarray(robot.act_mid), np.asarray(robot.act_rng), float(robot.dt)
        self.home = np.array(robot.init_qpos[:ARM_JOINTS])
        lo, hi = sim.model.jnt_range[:ARM_JOINTS].T
        self.q_lo, self.q_hi = lo, hi

    def __call__(self) -> np.ndarray:
        sim, data = self.sim, self.sim.data
        self._hold_finished()
        if not self.queue:
            return self._action_towards(np.array(data.qpos[:ARM_JOINTS]))
        subtask = self.queue[0]
        target = self._ik(sim._part_point(subtask))
        near = float(np.linalg.norm(data.site_xpos[sim._ee] - sim._part_point(subtask))) < APPROACH_TOLERANCE
        if self.set_from is None and (near or self.phase_steps >= APPROACH_STEPS):
            self.set_from = np.array(data.qpos[OBS_ELEMENT_INDICES[subtask]])
            self.phase_steps = 0
        if self.set_from is not None:
            self._place(subtask)
        self.phase_steps += 1
        return self._action_towards(target)

    def _place(self, subtask: str) -> None:
        """Move ``subtask``'s joints one step of the way to their goal; the last step passes the completion test
        (every earlier one stays short of it, so the stage's goal image shows the part at its goal)."""
        assert self.set_from is not None
        goal = OBS_ELEMENT_GOALS[subtask]
        start_dist = float(np.linalg.norm(self.set_from - goal))
        k = self.phase_steps + 1
        if k >= SET_STEPS:
            fraction = 1.0
        else:  # stop each intermediate step short of the BONUS_THRESH ball around the goal
            fraction = min(k / SET_STEPS, max(0.0, 1.0 - (BONUS_THRESH + 0.02) / max(start_dist, 1e-9)))
        self._set_joints(subtask, self.set_from + fraction * (goal - self.set_from))
        if k >= SET_STEPS:
            self.finished.append(self.queue.pop(0))
            self.set_from, self.phase_steps = None, -1

    def _hold_finished(self) -> None:
        for subtask in self.finished:
            self._set_joints(subtask, OBS_ELEMENT_GOALS[subtask])

    def _set_joints(self, subtask: str, values: np.ndarray) -> None:
        model, data = self.sim.model, self.sim.data
        index = OBS_ELEMENT_INDICES[subtask]
        values = np.array(values, dtype=np.float64)
        if subtask == "kettle":  # a free joint: position + unit quaternion
            values[3:] /= np.linalg.norm(values[3:])
        data.qpos[index] = values
        for joint in range(model.njnt):  # zero the velocities of the joints whose positions were set
            adr = model.jnt_qposadr[joint]
            if adr in index:
                dof = model.jnt_dofadr[joint]
                width = 6 if model.jnt_type[joint] == mujoco.mjtJoint.mjJNT_FREE else 1
                data.qvel[dof : dof + width] = 0.0
        mujoco.mj_forward(model, data)

    def _ik(self, point: np.ndarray, iterations: int = 60, damping: float = 0.05) -> np.ndarray:
        """Arm joints that put the end effector at ``point`` (damped least squares, position only, with a pull
        towards the home posture in the null space so the arm stays natural)."""
        model, scratch, sim = self.sim.model, self.scratch, self.sim
        scratch.qpos[:] = sim.data.qpos
        jacp = np.zeros((3, model.nv))
        for _ in range(iterations):
            mujoco.mj_kinematics(model, scratch)
            mujoco.mj_comPos(model, scratch)
            err = point - scratch.site_xpos[sim._ee]
            if float(np.linalg.norm(err)) < 1e-3:
                break
            mujoco.mj_jacSite(model, scratch, jacp, None, sim._ee)
            jac = jacp[:, :ARM_JOINTS]
            inv = jac.T @ np.linalg.inv(jac @ jac.T + damping**2 * np.eye(3))
            dq = inv @ err + (np.eye(ARM_JOINTS) - inv @ jac) @ (0.1 * (self.home - scratch.qpos[:ARM_JOINTS]))
            scratch.qpos[:ARM_JOINTS] = np.clip(
                scratch.qpos[:ARM_JOINTS] + np.clip(dq, -0.2, 0.2), self.q_lo, self.q_hi
            )
        return np.array(scratch.qpos[:ARM_JOINTS])

    def _action_towards(self, q_target: np.ndarray) -> np.ndarray:
        """The normalised joint-velocity action that moves the arm to ``q_target`` in one control step (clipped
        to the actuators' range); fingers still."""
        velocity = np.zeros(len(self.act_mid))
        velocity[:ARM_JOINTS] = (q_target - self.sim.data.qpos[:ARM_JOINTS]) / self.dt
        return np.clip((velocity - self.act_mid) / self.act_rng, -1.0, 1.0).astype(np.float32)


__all__ = [
    "APPROACH_STEPS",
    "APPROACH_TOLERANCE",
    "ARM_JOINTS",
    "PART_SITES",
    "SET_STEPS",
    "GoalSetOracle",
    "KitchenAdapter",
    "parse_backend_task",
]

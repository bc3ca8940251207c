"""Meta-World v3 (MuJoCo) adapter: seeding that works, a correct observation space, upright frames.

Facts about metaworld 3.1.1 this adapter exists to handle:
- ``reset(seed=)`` is ignored; seeding goes through ``env.seed(s)`` with ``seeded_rand_vec = True``.
- Its observation_space bounds are wrong (reset observations fall outside), and it defines
  ``compute_reward``, which makes SB3 treat it as a GoalEnv. We hold it by composition instead.
- Two envs rendering through Gymnasium's shared MujocoRenderer corrupt each other's frames, so
  every adapter owns a ``mujoco.Renderer`` of its own.
- The corner cameras render rotated by 180 degrees (declared as ``rotate`` in the registry).
- Its reset observation is computed before ``mj_forward``, so it shows the previous layout.
- The goal is hidden (zeros) by default. The backend runs goal-observable (its scripted experts read
  the goal from obs[-3:]); ``goal_observation="hidden"`` zeroes those three entries in what the agent
  sees, as Meta-World's hidden-goal benchmark (and the paper's FuRL protocol) does.
"""

from __future__ import annotations

import atexit
import contextlib
import importlib.util
import math
import os
import sys
import weakref
from collections.abc import Callable
from typing import Any

import numpy as np
from gymnasium import spaces

from marvl_envs.errors import MarvlError, unknown_choice
from marvl_envs.sim import SimOptions
from marvl_envs.sim.base import SimAdapter, rotate_upright
from marvl_envs.sim.metaworld_signals import METAWORLD_SIGNALS, metaworld_signals
from marvl_envs.specs import GOAL_OBSERVATIONS, CameraSpec, SuiteSpec, TaskSpec

os.environ.setdefault("MUJOCO_GL", "egl")  # headless; must be set before mujoco is first imported

import mujoco
from metaworld.env_dict import ALL_V3_ENVIRONMENTS

# render quality -> (MSAA samples off, shadows off, reflections off); see README "Render quality"
RENDER_SETTINGS = {
    "full": (False, False, False),
    "no-msaa": (True, False, False),
    "fast": (True, True, True),
}


_LIVE_ADAPTERS: weakref.WeakSet[MetaWorldAdapter] = weakref.WeakSet()
_exit_hook_installed = False


def _close_renderers() -> None:
    # free GL contexts while EGL is still initialised; at interpreter teardown their __del__ raises
    for adapter in list(_LIVE_ADAPTERS):
        adapter.close_renderer()


def _install_exit_hook() -> None:
    # installed after mujoco's own EGL atexit (which runs on first context creation): atexit runs
    # hooks last-in first-out, so ours then runs before EGL is terminated
    global _exit_hook_installed
    if not _exit_hook_installed:
        atexit.register(_close_renderers)
        _exit_hook_installed = True


def _preload_triton() -> None:
    """Load triton's native library before the first GL context, if triton is installed.

    Mesa's software EGL (llvmpipe) and triton's libtriton each carry LLVM; loading libtriton after an
    EGL context exists segfaults the process. torch loads triton lazily (open_clip -> torchvision ->
    torch._dynamo), i.e. when a VLM env is made after a frame was rendered, so load it first (0.2 s).
    """
    if "triton" in sys.modules or importlib.util.find_spec("triton") is None:
        return
    with contextlib.suppress(Exception):  # a broken triton install is torch's problem, not rendering's
        importlib.import_module("triton._C.libtriton")


def _match_gl_backend() -> None:
    """Make mujoco's GL backend the headless one MUJOCO_GL names, if mujoco chose another.

    mujoco fixes ``gl_context.GLContext`` from MUJOCO_GL when it is first imported. A client that
    imports mujoco before marvl_envs (``import torchrl.envs`` does, probing for ``mujoco.mjx``) gets
    GLFW, which needs a display, although marvl_envs has set MUJOCO_GL=egl since. ``mujoco.Renderer``
    reads ``gl_context.GLContext`` when it is constructed, so pointing it at the named backend here
    is enough. Any other MUJOCO_GL (glfw, glx, ...) was the user's choice and is left alone.
    """
    backend = os.environ.get("MUJOCO_GL", "").lower().strip()
    if backend not in ("egl", "osmesa"):
        return
    gl_context: Any = mujoco.gl_context
    current = getattr(gl_context, "GLContext", None)  # absent when mujoco was imported with MUJOCO_GL=disable
    if getattr(current, "__module__", None) != f"mujoco.{backend}":
        gl_context.GLContext = importlib.import_module(f"mujoco.{backend}").GLContext


_DISPLAY_BACKENDS = ("glfw", "glx")  # MUJOCO_GL values that open a (hidden) window, so need a display server


def _check_display() -> None:
    """Refuse a windowed GL backend on a machine without a display at make, not at the first frame.

    Without this, mujoco.Renderer fails inside its constructor at the first reset (and its __del__ then
    prints "Exception ignored in Renderer.__del__"), long after the env was made.
    """
    backend = os.environ.get("MUJOCO_GL", "").lower().strip()
    if backend in _DISPLAY_BACKENDS and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise MarvlError(
            f"MUJOCO_GL={os.environ['MUJOCO_GL']!r} renders through a window, and this process has no display "
            "(DISPLAY and WAYLAND_DISPLAY are unset): unset MUJOCO_GL (marvl_envs then renders headless through "
            "EGL) or set MUJOCO_GL=egl (or osmesa) before importing marvl_envs"
        )


class _Renderer(mujoco.Renderer):
    """mujoco.Renderer whose close() also works when its constructor failed half-way (no GL context).

    mujoco's own close() then reads attributes that were never set, so its __del__ prints "Exception
    ignored in Renderer.__del__" under the real error; this one frees what was made and nothing else.
    """

    def close(self) -> None:
        for name in ("_gl_context", "_mjr_context"):
            if not hasattr(self, name):
                setattr(self, name, None)
        super().close()


def metaworld_task_names() -> list[str]:
    return sorted(ALL_V3_ENVIRONMENTS)


class MetaWorldAdapter(SimAdapter):
    @classmethod
    def build(
        cls, task: TaskSpec, suite: SuiteSpec, camera: CameraSpec, image_size: tuple[int, int], options: SimOptions
    ) -> MetaWorldAdapter:
        return cls(task, suite, camera, image_size, options.render_quality, options.goal_observation or "hidden")

    def __init__(
        self,
        task: TaskSpec,
        suite: SuiteSpec,
        camera: CameraSpec,
        image_size: tuple[int, int],
        render_quality: str = "fast",
        goal_observation: str = "hidden",
    ) -> None:
        super().__init__(task, suite, camera, image_size)
        _check_display()
        if goal_observation not in GOAL_OBSERVATIONS:
            raise unknown_choice("goal_observation", goal_observation, GOAL_OBSERVATIONS)
        self.goal_observation = goal_observation
        if task.backend_task not in ALL_V3_ENVIRONMENTS:
            raise unknown_choice("Meta-World task", task.backend_task, ALL_V3_ENVIRONMENTS, "check backend_task")
        self.env: Any = ALL_V3_ENVIRONMENTS[task.backend_task]()
        # Unfreeze per-reset task variation and make it follow env.seed() (Meta-World's own recipe for MT1).
        self.env._freeze_rand_vec = False
        self.env._set_task_called = True
        self.env.seeded_rand_vec = True
        # The backend runs goal-observable: the scripted experts read the goal from obs[-3:], and with it
        # hidden (zeros, then clipped to a zero-width box) push, reach, assembly, sweep, ... never succeed.
        # What the agent sees is masked in _agent_obs instead (goal_observation="hidden").
        self.env._partially_observable = False
        self.env.__dict__.pop("sawyer_observation_space", None)  # cached with the hidden-goal bounds
        self.max_episode_steps = int(self.env.max_path_length)
        self.max_rollout_steps = self.max_episode_steps  # Meta-World refuses to step past max_path_length
        backend_space: Any = self.env.observation_space
        dim = backend_space.shape[0]
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(dim,), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=self.env.action_space.shape, dtype=np.float32)
        self.signal_names = METAWORLD_SIGNALS
        self.render_quality = render_quality
        self._renderer: mujoco.Renderer | None = None
        self._obs = np.zeros(dim)
        self._init_obs = np.zeros(dim)
        self._info: dict[str, Any] = {}
        self._steps = 0
        self._seeded = False
        _LIVE_ADAPTERS.add(self)

    # --- episode -------------------------------------------------------------------------------------------------
    def reset(self, seed: int | None, fresh: bool = False) -> tuple[np.ndarray, dict[str, Any]]:
        if seed is not None:
            self.env.seed(int(seed))
            self._seeded = True
        elif not self._seeded:
            self.env.seed(int(np.random.SeedSequence().generate_state(1)[0] >> 1))
            self._seeded = True
        self.env.reset()
        # Meta-World's reset_model moves bodies via model.body(...).pos without mj_forward, so its
        # reset observation (and a frame rendered now) show the previous layout for several tasks
        # (drawer, dial, faucet, lever, windows). Recompute both from the real state.
        mujoco.mj_forward(self.env.model, self.env.data)
        self.env._prev_obs = self.env._get_curr_obs_combined_no_goal()
        obs = self.env._get_obs()
        self._obs = self._init_obs = np.asarray(obs, dtype=np.float64)
        self._info = {"success": 0.0, "near_object": 0.0, "grasp_success": 0.0, "unscaled_reward": 0.0}
        self._steps = 0
        return self._agent_obs(), dict(self._info)

    def step(self, action: np.ndarray) -> tuple[np.ndarray, dict[str, Any]]:
        obs, reward, _, _, info = self.env.step(np.asarray(action, dtype=np.float64))
        self._obs = np.asarray(obs, dtype=np.float64)
        self._info = dict(info, dense_reward=float(reward))
        self._steps += 1
        return self._agent_obs(), self._info

    def _agent_obs(self) -> np.ndarray:
        obs = self._obs.astype(np.float32)
        if self.goal_observation == "hidden":
            obs[-3:] = 0.0  # the goal position, as Meta-World's partially observable mode zeroes it
        return obs

    def is_success(self, info: dict[str, Any]) -> bool:
        return bool(info.get("success", 0.0) > 0.5)

    def dense_reward(self, info: dict[str, Any]) -> float:
        return float(info.get("dense_reward", 0.0))

    def make_oracle(self) -> Callable[[], np.ndarray]:
        from metaworld.policies import ENV_POLICY_MAP  # Meta-World's scripted expert for every v3 task

        policy: Any = ENV_POLICY_MAP[self.task.backend_task]()  # type: ignore[abstract]
        return lambda: np.clip(policy.get_action(self._obs), -1.0, 1.0).astype(np.float32)

    def signals(self) -> dict[str, float]:
        return metaworld_signals(self.env, self._obs, self._info, self._init_obs, self._steps)

    # --- rendering -----------------------------------------------------------------------------------------------
    def _make_renderer(self) -> mujoco.Renderer:
        msaa_off, _, _ = RENDER_SETTINGS[self.render_quality]
        if msaa_off:  # read when the GL context is made, so set before the renderer exists
            self.env.model.vis.quality.offsamples = 0
        height, width = self.image_size
        # the offscreen buffer bounds the frame size; grow it (model option) rather than fail
        self.env.model.vis.global_.offwidth = max(self.env.model.vis.global_.offwidth, width)
        self.env.model.vis.global_.offheight = max(self.env.model.vis.global_.offheight, height)
        try:
            _match_gl_backend()
            return _Renderer(self.env.model, height, width)
        except Exception as exc:  # pragma: no cover - depends on the machine's GL stack
            backend = getattr(getattr(mujoco.gl_context, "GLContext", None), "__module__", None)
            raise RuntimeError(
                f"MuJoCo could not create an offscreen renderer with MUJOCO_GL={os.environ.get('MUJOCO_GL')!r} "
                f"(GL backend in use: {backend}): {exc}. mujoco picks its GL backend from MUJOCO_GL when it is "
                "first imported, so if mujoco was imported before marvl_envs set MUJOCO_GL, set MUJOCO_GL before "
                "importing either. On a headless machine install Mesa's EGL (apt-get install libegl1 "
                "libgl1-mesa-dri) or set MUJOCO_GL=osmesa (apt-get install libosmesa6) before importing marvl_envs."
            ) from exc

    def render(self, camera: CameraSpec | None = None) -> np.ndarray:
        camera = camera or self.camera
        if self._renderer is None:
            _preload_triton()
            self._renderer = self._make_renderer()
            _install_exit_hook()
        model = self.env.model
        if camera.kind == "named":
            self._renderer.update_scene(self.env.data, camera=camera.model_camera)
        elif camera.kind == "pose":
            saved_fovy = float(model.vis.global_.fovy)
            if camera.fovy is not None:
                model.vis.global_.fovy = camera.fovy
            self._renderer.update_scene(self.env.data, camera=free_camera(camera))
            model.vis.global_.fovy = saved_fovy
        else:
            raise ValueError(f"camera {camera.name!r}: kind {camera.kind!r} is not a MuJoCo camera (named or pose)")
        _, shadows_off, reflections_off = RENDER_SETTINGS[self.render_quality]
        # scene flags are reset by every update_scene, so set them after it
        self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = not shadows_off
        self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = not reflections_off
        frame = self._renderer.render()
        return rotate_upright(frame, camera.rotate)

    # --- state ---------------------------------------------------------------------------------------------------
    def get_state(self) -> dict[str, Any]:
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        state = np.empty(mujoco.mj_stateSize(self.env.model, spec))
        mujoco.mj_getState(self.env.model, self.env.data, state, spec)
        return {"physics": state, "obs": self._obs.copy(), "info": dict(self._info), "steps": self._steps}

    def set_state(self, state: dict[str, Any]) -> None:
        spec = mujoco.mjtState.mjSTATE_INTEGRATION
        mujoco.mj_setState(self.env.model, self.env.data, state["physics"], spec)
        mujoco.mj_forward(self.env.model, self.env.data)
        self._obs, self._info, self._steps = state["obs"].copy(), dict(state["info"]), state["steps"]

    def backend_version(self) -> str:
        from importlib.metadata import version

        return f"metaworld {version('metaworld')}, mujoco {mujoco.__version__}"

    def close_renderer(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    def close(self) -> None:
        self.close_renderer()
        self.env.close()


def free_camera(camera: CameraSpec) -> mujoco.MjvCamera:
    """A MuJoCo free camera at ``camera.position`` looking at ``camera.lookat``."""
    assert camera.position is not None and camera.lookat is not None
    position, lookat = np.asarray(camera.position), np.asarray(camera.lookat)
    forward = lookat - position
    distance = float(np.linalg.norm(forward))
    forward /= distance
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = lookat
    cam.distance = distance
    # MuJoCo places a free camera at lookat - distance * (cos el cos az, cos el sin az, sin el)
    cam.azimuth = math.degrees(math.atan2(forward[1], forward[0]))
    cam.elevation = math.degrees(math.asin(np.clip(forward[2], -1.0, 1.0)))
    return cam

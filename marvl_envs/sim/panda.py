"""Panda-Gym (PyBullet) adapter: headless rendering (Tiny or EGL), flat or dict observations, orbit cameras.

Observations are a flat float32 Box ``[observation, desired_goal]`` by default (what state-based
agents take; a VLM reward cannot be relabelled by HER anyway), or the backend's own Dict form
with ``observation="dict"``.

Renderers (``renderer``; docs/site/performance.md "Rendering" has the measurements):

- ``tiny`` (default): PyBullet's CPU rasteriser, as panda-gym calls it (with its shadow pass). The shipped
  goal images and the ``mini`` backbone's training frames are Tiny pictures.
- ``tiny-noshadow``: the same camera and rasteriser without the shadow pass, which is half of a Tiny frame's
  cost (a second rasterisation of the scene into a shadow map). In these scenes all the pass does is darken
  the lit tabletop by a few levels, so that is the only difference (docs/panda-renderers.png).
- ``egl``: PyBullet's ``eglRenderer`` plugin, OpenGL through EGL (Mesa llvmpipe on a CPU machine, the GPU
  where there is one). Not the same picture: shadows, specular light, a blue-grey sky instead of white and a
  translucent target. Its GL renderer keeps shader state in process globals, so a second live EGL simulator
  in one process blanks both: one is allowed per process (use worker processes for more).
"""

from __future__ import annotations

import dataclasses
import gc
import importlib.util
import logging
import os
import sys
import tempfile
import threading
import weakref
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

from marvl_envs.backends import PYBULLET_RENDERERS, SimOptions
from marvl_envs.errors import MarvlInputError, unknown_choice
from marvl_envs.sim.base import rotate_upright
from marvl_envs.sim.goal_conditioned import GoalConditionedAdapter
from marvl_envs.sim.panda_oracles import (
    PANDA_GYM_IDS,
    PANDA_SIGNALS,
    make_panda_env,
    make_panda_oracle,
    panda_signals,
)
from marvl_envs.specs import CameraSpec, SuiteSpec, TaskSpec

log = logging.getLogger(__name__)

_make_lock = threading.Lock()  # the BulletClient swap below is process-global while an env is built
# the adapter holding this process's one eglRenderer simulator, if any; weak, so an env dropped without
# close() frees the slot once collected (its BulletClient disconnects when it goes)
_egl_owner: list[weakref.ref[Any]] = []


def _egl_holder() -> Any:
    return _egl_owner[0]() if _egl_owner else None


@contextmanager
def _captured_fds() -> Iterator[list[str]]:
    """Send fd 1 and 2 to a temporary file for the block; the yielded list then holds what was printed.

    PyBullet's C code prints straight to the process's stdout (``argv[0]=--background_color_red=...`` on
    every connect, the EGL plugin's GL banner), past ``sys.stdout``: only an fd-level redirect silences it.
    Kept rather than sent to /dev/null so a failed plugin load can say what PyBullet printed.
    """
    import ctypes

    printed: list[str] = []
    libc = ctypes.CDLL(None)
    for stream in (sys.stdout, sys.stderr):
        stream.flush()
    with tempfile.TemporaryFile() as sink:
        saved = [os.dup(1), os.dup(2)]
        try:
            os.dup2(sink.fileno(), 1)
            os.dup2(sink.fileno(), 2)
            yield printed
        finally:
            libc.fflush(None)  # C stdio buffers a piped stdout: flush it into the file, not after the restore
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            for fd in saved:
                os.close(fd)
            sink.seek(0)
            printed.append(sink.read().decode(errors="replace").strip())


def _close_quietly(env: Any) -> None:
    """Disconnect a panda-gym env's PyBullet client, with what the EGL plugin prints on that silenced."""
    with _captured_fds():  # the EGL plugin prints "Destroy EGL OpenGL window." on disconnect
        env.close()


def _build_env(make: Callable[[], Any], egl: bool) -> tuple[Any, str]:
    """``make()`` with PyBullet's connect silenced and, for ``egl``, the plugin loaded on the new client.

    The plugin must be loaded before panda-gym loads the robot and the scene: it builds its GL meshes when
    a body is created, so loaded afterwards it renders an empty sky. panda-gym connects and loads the
    bodies in one constructor, so its BulletClient is swapped for one that does both at connect time.
    Returns the env and the renderer in effect (``tiny`` when the plugin could not load).
    """
    import panda_gym.pybullet as pg_pybullet
    import pybullet_utils.bullet_client as bullet_client

    outcome: dict[str, Any] = {}
    plugin = importlib.util.find_spec("eglRenderer") if egl else None

    class QuietClient(bullet_client.BulletClient):
        def __init__(self, *args: Any, **kwargs: Any) -> None:
            with _captured_fds() as printed:
                super().__init__(*args, **kwargs)
                if plugin is not None and plugin.origin:
                    outcome["plugin"] = self.loadPlugin(plugin.origin, "_eglRendererPlugin")
            outcome["printed"] = "".join(printed)

    class Namespace:  # what panda_gym.pybullet reads as ``bc``
        BulletClient = QuietClient

    with _make_lock:
        saved, pg_pybullet.bc = pg_pybullet.bc, Namespace  # type: ignore[assignment]
        try:
            env = make()
        finally:
            pg_pybullet.bc = saved
    if not egl:
        return env, "tiny"
    if outcome.get("plugin", -1) >= 0:
        return env, "egl"
    why = "the eglRenderer module is not installed with pybullet" if plugin is None else "loadPlugin failed"
    printed = outcome.get("printed", "")
    log.warning(
        "pybullet_renderer='egl': %s; rendering with Tiny instead (same scene, Tiny's picture)%s",
        why,
        f". PyBullet printed: {printed[-800:]}" if printed else "",
    )
    return env, "tiny"


def tiny_frame(client: Any, camera: CameraSpec, width: int, height: int, shadow: bool) -> np.ndarray:
    """An RGB frame the way panda-gym's ``PyBullet.render`` draws it (the same view and projection matrices
    and renderer flag), with the shadow pass on or off; panda-gym's own call always has it on. No
    segmentation mask: nothing here reads it."""
    import pybullet

    view = client.computeViewMatrixFromYawPitchRoll(
        cameraTargetPosition=np.asarray(camera.target),
        distance=camera.distance,
        yaw=camera.yaw,
        pitch=camera.pitch,
        roll=camera.roll,
        upAxisIndex=2,
    )
    projection = client.computeProjectionMatrixFOV(fov=60, aspect=float(width) / height, nearVal=0.1, farVal=100.0)
    _, _, rgba, _, _ = client.getCameraImage(
        width=width,
        height=height,
        viewMatrix=view,
        projectionMatrix=projection,
        shadow=shadow,
        renderer=pybullet.ER_BULLET_HARDWARE_OPENGL,
        flags=pybullet.ER_NO_SEGMENTATION_MASK,
    )
    return np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[..., :3]


class PandaAdapter(GoalConditionedAdapter):
    def __init__(
        self,
        task: TaskSpec,
        suite: SuiteSpec,
        camera: CameraSpec,
        image_size: tuple[int, int],
        options: SimOptions | None = None,
        *,
        renderer: str | None = None,
    ) -> None:
        """``renderer``: the ``pybullet_renderer`` option, for an adapter constructed directly (tests, benchmarks)."""
        if renderer is not None:
            options = dataclasses.replace(options or SimOptions(), pybullet_renderer=renderer)
        super().__init__(task, suite, camera, image_size, options)

    def _open(self) -> None:
        renderer = self.options.pybullet_renderer or self.suite.pybullet_renderer  # unset: the suite's
        # Backend.check_options checks a value the caller passed; the suite's registry default is checked here
        if renderer not in PYBULLET_RENDERERS:
            raise unknown_choice("pybullet_renderer", renderer, PYBULLET_RENDERERS)
        with _captured_fds():  # pybullet prints its build time on import
            import pybullet  # noqa: F401

        self.panda_task = self._task_name(PANDA_GYM_IDS, "Panda-Gym task")
        self.requested_renderer = renderer
        self.renderer = renderer  # the one in effect: "tiny" when the EGL plugin could not load
        self.env = self._make_env()  # panda_gym's RobotTaskEnv
        self._init_goal_env()
        self.signal_names = PANDA_SIGNALS[self.panda_task]
        self._dirty = False  # stepped or reset since the simulator was built

    def _make_env(self) -> Any:
        height, width = self.image_size
        egl = self.requested_renderer == "egl"
        if egl and _egl_holder() not in (None, self):
            gc.collect()  # a dropped env in a reference cycle still holds the slot until collected
        if egl and _egl_holder() not in (None, self):
            raise MarvlInputError(
                "pybullet_renderer='egl': this process already has a live EGL Panda simulator, and PyBullet's "
                "eglRenderer keeps its GL state in process globals (a second one blanks both frames). Close the "
                "other env first, use pybullet_renderer='tiny' here, or give each EGL env its own worker process"
            )
        # panda-gym's "Tiny" is its DIRECT (headless) connection; it renders with ER_BULLET_HARDWARE_OPENGL,
        # which a DIRECT client draws with Tiny unless the eglRenderer plugin is loaded on it. make_panda_env
        # also repairs flip (its texture is missing from the panda-gym 3.0.7 wheel; its goal ignores reset(seed=)).
        env, in_effect = _build_env(
            lambda: (
                make_panda_env(
                    self.panda_task, render_mode="rgb_array", renderer="Tiny", render_width=width, render_height=height
                ).unwrapped
            ),
            egl,
        )
        self.renderer = in_effect if egl else self.requested_renderer  # EGL may fall back to Tiny
        # Closed once: by close(), when this adapter is collected, or at interpreter exit (finalizers run from
        # atexit, before modules are torn down). Left to BulletClient.__del__, an env still referenced at exit
        # disconnects after pybullet's module is cleared: its ``except pybullet.error`` raises a TypeError, and
        # the EGL plugin prints its goodbye past our fd redirect.
        self._closer = weakref.finalize(self, _close_quietly, env)
        if self.renderer == "egl":
            _egl_owner[:] = [weakref.ref(self)]
            # the plugin draws its first two frames of a new simulator without shadows (its shadow map is not
            # ready yet); render them here so every frame the env returns is the settled picture
            with _captured_fds():  # (the first frames also print the GL vendor)
                for _ in range(2):
                    env.sim.render(width=16, height=16)
        return env

    def _release(self) -> None:
        self._closer()  # idempotent: a second close() does nothing
        if _egl_holder() is self:
            _egl_owner.clear()

    def reset(self, seed: int | None, fresh: bool = False) -> tuple[Any, dict[str, Any]]:
        if fresh and self._dirty:
            # PyBullet keeps solver/contact caches across panda-gym's resets (neither zeroing velocities
            # nor restoreState clears them), so an episode after another one drifts ~5e-4 from a fresh
            # env's. An explicitly seeded reset rebuilds the simulator to be exactly reproducible.
            self._release()
            self.env = self._make_env()
        self._dirty = True
        obs, info = self.env.reset(seed=None if seed is None else int(seed))
        return self._start_episode(obs, info.get("is_success", False))

    def _reward_env(self) -> Any:
        return self.env.task  # panda-gym's task computes the reward

    def make_oracle(self) -> Callable[[], np.ndarray]:
        oracle = make_panda_oracle(self.panda_task)
        oracle.reset()
        return lambda: oracle(self.env, self._obs)

    def signals(self) -> dict[str, float]:
        return panda_signals(self.panda_task, self.env, self._obs, self._init_obs, self._steps)

    def render(self, camera: CameraSpec | None = None) -> np.ndarray:
        camera = camera or self.camera
        if camera.kind != "orbit":
            raise MarvlInputError(f"camera {camera.name!r}: Panda-Gym cameras are orbits (target/distance/yaw/pitch)")
        height, width = self.image_size
        if self.renderer == "tiny-noshadow":
            frame = tiny_frame(self.env.sim.physics_client, camera, width, height, shadow=False)
        else:
            frame = self.env.sim.render(
                width=width,
                height=height,
                target_position=np.asarray(camera.target),
                distance=camera.distance,
                yaw=camera.yaw,
                pitch=camera.pitch,
                roll=camera.roll,
            )
        return rotate_upright(np.ascontiguousarray(frame[..., :3], dtype=np.uint8), camera.rotate)

    def get_state(self) -> dict[str, Any]:
        return {
            "state_id": self.env.save_state(),
            "obs": {k: v.copy() for k, v in self._obs.items()},
            "info": dict(self._info),
            "steps": self._steps,
        }

    def set_state(self, state: dict[str, Any]) -> None:
        self.env.restore_state(state["state_id"])
        self._obs, self._info, self._steps = dict(state["obs"]), dict(state["info"]), state["steps"]

    def close(self) -> None:
        self._release()


__all__ = [
    "PandaAdapter",
    "tiny_frame",
]

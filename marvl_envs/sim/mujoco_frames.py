"""Headless MuJoCo frames for every MuJoCo backend (Meta-World, Gymnasium-Robotics): one renderer path, and
:class:`MujocoAdapter`, the base of those backends' adapters.

Each adapter owns a :class:`MujocoFrames` (its own ``mujoco.Renderer``: two envs rendering through
Gymnasium's shared MujocoRenderer corrupt each other's frames). ``render_quality`` switches MSAA, shadows
and reflections, which dominate Mesa's software render (docs/site/performance.md, "Rendering"). Cameras are the
registry's ``named`` model cameras or free ``pose`` cameras (position, look-at, fovy), turned upright by
their declared ``rotate``.
"""

from __future__ import annotations

import atexit
import contextlib
import importlib
import importlib.util
import math
import os
import sys
import weakref
from typing import Any

import numpy as np

from marvl_envs.errors import MarvlInputError, MarvlRuntimeError
from marvl_envs.sim.base import BackendAdapter, rotate_upright
from marvl_envs.specs import CameraSpec

os.environ.setdefault("MUJOCO_GL", "egl")  # headless; must be set before mujoco is first imported

import mujoco

# render quality -> (MSAA samples off, shadows off, reflections off); see docs/site/performance.md, "Rendering"
RENDER_SETTINGS = {
    "full": (False, False, False),
    "no-msaa": (True, False, False),
    "fast": (True, True, True),
    "decimated": (True, True, True),  # fast, drawn with render-only decimated meshes (sim/render_meshes.py)
}

_LIVE: weakref.WeakSet[MujocoFrames] = weakref.WeakSet()
_exit_hook_installed = False


def _close_renderers() -> None:
    # free GL contexts while EGL is still initialised; at interpreter teardown their __del__ raises
    for frames in list(_LIVE):
        frames.close()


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


def check_display() -> None:
    """Refuse a windowed GL backend on a machine without a display at make, not at the first frame.

    Without this, mujoco.Renderer fails inside its constructor at the first reset (and its __del__ then
    prints "Exception ignored in Renderer.__del__"), long after the env was made.
    """
    backend = os.environ.get("MUJOCO_GL", "").lower().strip()
    if backend in _DISPLAY_BACKENDS and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise MarvlRuntimeError(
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


class MujocoFrames:
    """Upright frames of one MuJoCo model/data pair; the GL context is made at the first frame.

    ``xml_path``: the model's XML, which ``render_quality="decimated"`` compiles a render-only copy from."""

    def __init__(
        self,
        model: Any,
        data: Any,
        image_size: tuple[int, int],
        render_quality: str = "fast",
        xml_path: str | None = None,
    ) -> None:
        if render_quality not in RENDER_SETTINGS:
            raise MarvlInputError(f"render_quality={render_quality!r}: valid {list(RENDER_SETTINGS)}")
        if render_quality == "decimated" and xml_path is None:
            raise MarvlInputError(
                "render_quality='decimated': this backend does not say which XML its model comes from"
            )
        self.model, self.data = model, data
        self.image_size = image_size
        self.render_quality = render_quality
        self.xml_path = xml_path
        self._draw_model: Any = None  # the model frames are drawn from: the simulated one, or its decimated copy
        self._renderer: mujoco.Renderer | None = None
        _LIVE.add(self)

    def _make_renderer(self) -> mujoco.Renderer:
        if self.render_quality == "decimated":
            from marvl_envs.sim.render_meshes import render_model

            assert self.xml_path is not None
            self._draw_model = render_model(self.model, self.xml_path)
        else:
            self._draw_model = self.model
        draw = self._draw_model
        msaa_off, _, _ = RENDER_SETTINGS[self.render_quality]
        if msaa_off:  # read when the GL context is made, so set before the renderer exists
            self.model.vis.quality.offsamples = 0
            draw.vis.quality.offsamples = 0
        height, width = self.image_size
        # the offscreen buffer bounds the frame size; grow it (model option) rather than fail
        for m in {id(self.model): self.model, id(draw): draw}.values():
            m.vis.global_.offwidth = max(m.vis.global_.offwidth, width)
            m.vis.global_.offheight = max(m.vis.global_.offheight, height)
        try:
            _match_gl_backend()
            return _Renderer(draw, height, width)
        except Exception as exc:  # pragma: no cover - depends on the machine's GL stack
            backend = getattr(getattr(mujoco.gl_context, "GLContext", None), "__module__", None)
            raise MarvlRuntimeError(
                f"MuJoCo could not create an offscreen renderer with MUJOCO_GL={os.environ.get('MUJOCO_GL')!r} "
                f"(GL backend in use: {backend}): {exc}. mujoco picks its GL backend from MUJOCO_GL when it is "
                "first imported, so if mujoco was imported before marvl_envs set MUJOCO_GL, set MUJOCO_GL before "
                "importing either. On a headless machine install Mesa's EGL (apt-get install libegl1 "
                "libgl1-mesa-dri) or set MUJOCO_GL=osmesa (apt-get install libosmesa6) before importing marvl_envs."
            ) from exc

    def render(self, camera: CameraSpec) -> np.ndarray:
        if self._renderer is None:
            _preload_triton()
            self._renderer = self._make_renderer()
            _install_exit_hook()
        model = self._draw_model
        if model is not self.model:
            from marvl_envs.sim.render_meshes import sync_visuals

            sync_visuals(model, self.model)
        if camera.kind == "named":
            self._renderer.update_scene(self.data, camera=camera.model_camera)
        elif camera.kind == "pose":
            saved_fovy = float(model.vis.global_.fovy)
            if camera.fovy is not None:
                model.vis.global_.fovy = camera.fovy
            self._renderer.update_scene(self.data, camera=free_camera(camera))
            model.vis.global_.fovy = saved_fovy
        else:
            raise MarvlInputError(
                f"camera {camera.name!r}: kind {camera.kind!r} is not a MuJoCo camera (named or pose)"
            )
        _, shadows_off, reflections_off = RENDER_SETTINGS[self.render_quality]
        # scene flags are reset by every update_scene, so set them after it
        self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = not shadows_off
        self._renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = not reflections_off
        frame = self._renderer.render()
        return rotate_upright(frame, camera.rotate)

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def physics_state(model: Any, data: Any) -> np.ndarray:
    """The full integration state (``mj_getState``); :func:`exact_state` adds what keeps a restore exact."""
    spec = mujoco.mjtState.mjSTATE_INTEGRATION
    state = np.empty(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, state, spec)
    return state


# what a frame (and a backend's observation) is read from besides the integration state: after mj_step these
# describe the state before the last substep; restoring them as saved, rather than recomputing them with
# mj_forward (which also re-solves the constraints and so overwrites the solver's warm start), keeps the warm
# start, so a restored episode continues bit for bit (Fetch Slide drifted 0.1 m in 20 steps with mj_forward;
# Franka Kitchen by 1e-13 within 8)
KINEMATICS = (
    *("xpos", "xquat", "xmat", "xipos", "ximat", "geom_xpos", "geom_xmat", "site_xpos", "site_xmat"),
    *("cam_xpos", "cam_xmat", "light_xpos", "light_xdir", "mocap_pos", "mocap_quat"),
)


def exact_state(model: Any, data: Any) -> dict[str, Any]:
    """The integration state and the kinematics a frame is drawn from; :func:`restore_exact_state` puts them back."""
    return {"physics": physics_state(model, data), "kinematics": {k: np.array(getattr(data, k)) for k in KINEMATICS}}


def restore_exact_state(model: Any, data: Any, state: dict[str, Any]) -> None:
    mujoco.mj_setState(model, data, state["physics"], mujoco.mjtState.mjSTATE_INTEGRATION)
    for name, value in state["kinematics"].items():
        getattr(data, name)[:] = value


class MujocoAdapter(BackendAdapter):
    """The base of the MuJoCo adapters (Meta-World, Fetch, Franka Kitchen): the display is checked at make (before
    the backend env is built), the backend env (``self.env``) is drawn by a :class:`MujocoFrames` of the adapter's
    own (:meth:`_init_frames`, once the env is built) at the make option ``render_quality``, and closing closes
    both."""

    env: Any
    frames: MujocoFrames

    def _open(self) -> None:
        """What a subclass's ``_open`` does first (``super()._open()``)."""
        check_display()
        self.render_quality = self.options.render_quality

    def _init_frames(self, model: Any, data: Any, xml_path: str | None) -> None:
        self.frames = MujocoFrames(model, data, self.image_size, self.render_quality, xml_path)

    def render(self, camera: CameraSpec | None = None) -> np.ndarray:
        return self.frames.render(camera or self.camera)

    def close_renderer(self) -> None:
        self.frames.close()

    def close(self) -> None:
        self.close_renderer()
        self.env.close()


__all__ = [
    "KINEMATICS",
    "RENDER_SETTINGS",
    "MujocoAdapter",
    "MujocoFrames",
    "check_display",
    "exact_state",
    "free_camera",
    "physics_state",
    "restore_exact_state",
]

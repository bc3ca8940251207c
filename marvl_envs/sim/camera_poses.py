"""Random camera poses around a suite's workspace, for the data collectors (``mini`` training, fine-tuning).

Pure numpy on :class:`~marvl_envs.registry.CameraSpec`: no simulator is imported; the adapters render
the specs. A Meta-World pose whose viewing direction lies within ``exclude_deg`` of a held-out camera's
is rejected, so held-out views stay unseen by training.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from marvl_envs.specs import CameraSpec

# Held-out camera view directions (unit forward vectors), measured from Meta-World's model after mj_forward;
# used only to keep random poses away from them. corner3: position (0.9, 0, 1.5), fovy 45.
HELD_OUT_FORWARD = {"metaworld": {"corner3": (-0.427, 0.317, -0.847)}}


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    c = float(np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b)))
    return math.degrees(math.acos(max(-1.0, min(1.0, c))))


def random_mujoco_pose(rng: np.random.Generator, suite: str, held_out: Sequence[str], exclude_deg: float) -> CameraSpec:
    """A free camera around Meta-World's table, away from the held-out views."""
    banned = [np.asarray(HELD_OUT_FORWARD.get(suite, {})[c]) for c in held_out if c in HELD_OUT_FORWARD.get(suite, {})]
    while True:
        # azimuth of the viewing direction: everything but a 60-degree cone looking back at the robot's base
        az = math.radians(rng.uniform(-60.0, 240.0))
        el = math.radians(rng.uniform(-80.0, -10.0))
        forward = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        if all(_angle_deg(forward, b) > exclude_deg for b in banned):
            break
    lookat = np.array([rng.uniform(-0.25, 0.25), rng.uniform(0.45, 0.85), rng.uniform(0.0, 0.2)])
    distance = rng.uniform(0.8, 1.8)
    position = lookat - distance * forward
    return CameraSpec(
        suite=suite, name="random-pose", kind="pose",
        position=(float(position[0]), float(position[1]), float(position[2])),
        lookat=(float(lookat[0]), float(lookat[1]), float(lookat[2])), fovy=float(rng.uniform(40.0, 65.0)),
    )  # fmt: skip


def random_orbit_pose(rng: np.random.Generator, suite: str) -> CameraSpec:
    """A PyBullet orbit camera around panda-gym's table."""
    return CameraSpec(
        suite=suite, name="random-pose", kind="orbit",
        target=(float(rng.uniform(-0.15, 0.15)), float(rng.uniform(-0.15, 0.15)), 0.0),
        distance=float(rng.uniform(0.8, 1.4)), yaw=float(rng.uniform(-30.0, 210.0)),
        pitch=float(rng.uniform(-80.0, -15.0)),
    )  # fmt: skip


def random_pose(
    rng: np.random.Generator, suite: str, camera_kinds: Sequence[str], held_out: Sequence[str], exclude_deg: float
) -> CameraSpec:
    """A random free camera of a kind the suite's backend renders (its backend-table ``camera_kinds``):
    a MuJoCo free camera (``pose``) away from the held-out views, or a PyBullet ``orbit`` camera."""
    if "pose" in camera_kinds:
        return random_mujoco_pose(rng, suite, held_out, exclude_deg)
    if "orbit" in camera_kinds:
        return random_orbit_pose(rng, suite)
    raise ValueError(f"suite {suite!r}: its backend has no free camera kind to sample (kinds {list(camera_kinds)})")

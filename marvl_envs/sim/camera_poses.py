"""Random camera poses around a suite's workspace, for the data collectors (``mini`` training, fine-tuning).

Pure numpy on :class:`~marvl_envs.registry.CameraSpec`: no simulator is imported; the adapters render
the specs. A pose whose viewing direction lies within ``exclude_deg`` of a held-out camera's is rejected,
so held-out views stay unseen by training. Meta-World's poses are drawn around its table (measured
bounds); any other MuJoCo suite's around its declared ``pose`` cameras (their look-at points, directions
and distances, jittered), so a new backend needs no numbers here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from marvl_envs.errors import MarvlInputError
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
        forward = _direction(az, el)
        if all(_angle_deg(forward, b) > exclude_deg for b in banned):
            break
    lookat = np.array([rng.uniform(-0.25, 0.25), rng.uniform(0.45, 0.85), rng.uniform(0.0, 0.2)])
    distance = rng.uniform(0.8, 1.8)
    return _free_pose(suite, lookat, distance, forward, float(rng.uniform(40.0, 65.0)))


def random_pose_near(
    rng: np.random.Generator, suite: str, declared: Sequence[CameraSpec], held_out: Sequence[str], exclude_deg: float
) -> CameraSpec:
    """A free camera near one of the suite's declared ``pose`` cameras (look-at moved up to 0.2 m, direction
    turned up to 40 degrees in azimuth and 20 in elevation, distance x0.7-1.2), away from the held-out ones."""
    poses = [c for c in declared if c.kind == "pose" and c.name not in held_out]
    if not poses:
        raise MarvlInputError(f"suite {suite!r}: no declared pose camera (other than held-out ones) to sample around")
    banned = [_forward(c) for c in declared if c.kind == "pose" and c.name in held_out]
    base = poses[int(rng.integers(len(poses)))]
    f0 = _forward(base)
    az0, el0 = math.atan2(f0[1], f0[0]), math.asin(float(np.clip(f0[2], -1.0, 1.0)))
    while True:
        az = az0 + math.radians(rng.uniform(-40.0, 40.0))
        el = float(np.clip(el0 + math.radians(rng.uniform(-20.0, 20.0)), math.radians(-80.0), math.radians(-5.0)))
        forward = _direction(az, el)
        if all(_angle_deg(forward, b) > exclude_deg for b in banned):
            break
    assert base.lookat is not None and base.position is not None
    lookat = np.asarray(base.lookat, float) + rng.uniform(-0.2, 0.2, 3)
    distance = float(np.linalg.norm(np.subtract(base.lookat, base.position))) * rng.uniform(0.7, 1.2)
    return _free_pose(suite, lookat, distance, forward, float(rng.uniform(40.0, 60.0)))


def _direction(az: float, el: float) -> np.ndarray:
    """The unit viewing direction of azimuth ``az`` and elevation ``el`` (radians)."""
    return np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])


def _free_pose(suite: str, lookat: np.ndarray, distance: float, forward: np.ndarray, fovy: float) -> CameraSpec:
    """A ``pose`` camera ``distance`` back from ``lookat`` along ``-forward``."""
    position = lookat - distance * forward
    return CameraSpec(
        suite=suite, name="random-pose", kind="pose",
        position=(float(position[0]), float(position[1]), float(position[2])),
        lookat=(float(lookat[0]), float(lookat[1]), float(lookat[2])), fovy=fovy,
    )  # fmt: skip


def _forward(camera: CameraSpec) -> np.ndarray:
    assert camera.position is not None and camera.lookat is not None
    f = np.subtract(camera.lookat, camera.position).astype(float)
    return f / np.linalg.norm(f)


def random_orbit_pose(rng: np.random.Generator, suite: str) -> CameraSpec:
    """A PyBullet orbit camera around panda-gym's table."""
    return CameraSpec(
        suite=suite, name="random-pose", kind="orbit",
        target=(float(rng.uniform(-0.15, 0.15)), float(rng.uniform(-0.15, 0.15)), 0.0),
        distance=float(rng.uniform(0.8, 1.4)), yaw=float(rng.uniform(-30.0, 210.0)),
        pitch=float(rng.uniform(-80.0, -15.0)),
    )  # fmt: skip


def random_pose(
    rng: np.random.Generator,
    suite: str,
    camera_kinds: Sequence[str],
    held_out: Sequence[str],
    exclude_deg: float,
    declared: Sequence[CameraSpec] = (),
) -> CameraSpec:
    """A random free camera of a kind the suite's backend renders (its backend-table ``camera_kinds``):
    a MuJoCo free camera (``pose``) away from the held-out views (around Meta-World's table, else around the
    suite's ``declared`` pose cameras), or a PyBullet ``orbit`` camera."""
    if "pose" in camera_kinds:
        if suite in HELD_OUT_FORWARD or not any(c.kind == "pose" for c in declared):
            return random_mujoco_pose(rng, suite, held_out, exclude_deg)
        return random_pose_near(rng, suite, declared, held_out, exclude_deg)
    if "orbit" in camera_kinds:
        return random_orbit_pose(rng, suite)
    raise MarvlInputError(
        f"suite {suite!r}: its backend has no free camera kind to sample (kinds {list(camera_kinds)})"
    )


__all__ = [
    "HELD_OUT_FORWARD",
    "random_mujoco_pose",
    "random_orbit_pose",
    "random_pose",
    "random_pose_near",
]

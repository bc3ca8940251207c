"""Rendering: every camera renders, frames are upright and not mirrored, envs don't disturb each other's frames.

The orientation tests render MuJoCo's segmentation for the same camera on a separate renderer and read where
geoms of known world position land in the image, so they fail if a corner camera lost its ``rotate = 180``
in the registry or the rotation mirrored the frame; a pixel comparison ties those renders to the adapter's.
"""

from __future__ import annotations

import itertools
import os

import gymnasium as gym
import numpy as np
import pytest
from conftest import sampled, unique_name

import marvl_envs
from marvl_envs import catalog
from marvl_envs.registry import CameraSpec
from marvl_envs.sim.base import rotate_upright

REG = catalog.registry()


def tasks_of(backend: str) -> list[str]:
    return [t for t, spec in REG.tasks.items() if REG.suites[spec.suite].backend == backend]


MW_TASKS = tasks_of("metaworld")
PANDA_TASKS = tasks_of("panda")
SUITE_TASKS = {"metaworld": MW_TASKS, "panda": PANDA_TASKS}
FAST_TASKS = list({spec.suite: name for name, spec in reversed(REG.tasks.items())}.values())[::-1]  # first per suite
FAST_MW = "drawer-open"
needs_panda = pytest.mark.skipif(not PANDA_TASKS, reason="no Panda-Gym task is registered")


def frame_shape(task: str) -> tuple[int, int, int]:
    return (*REG.suites[REG.tasks[task].suite].image_size, 3)


# --- every camera ------------------------------------------------------------------------------------------------


def check_every_camera(task: str, through_ids: bool) -> None:
    env = gym.make(f"MARVL-{task}-v0", reward="sparse")
    try:
        env.reset(seed=0)
        frames = {}
        for cam in REG.task_cameras(task):
            frame = env.unwrapped.sim.render(REG.camera(task, cam))
            assert frame.dtype == np.uint8 and frame.shape == frame_shape(task), (cam, frame.dtype, frame.shape)
            assert frame.flags.c_contiguous
            assert frame.std() > 5, f"{task}/{cam}: blank frame"
            frames[cam] = frame
        for a, b in itertools.combinations(frames, 2):
            assert not np.array_equal(frames[a], frames[b]), f"{task}: cameras {a} and {b} render the same frame"
        if not through_ids:  # (test_envs renders every camera id in its expensive set)
            return
        for cam in frames:
            variant = gym.make(f"MARVL-{task}-{cam}-v0", reward="sparse", render_mode="rgb_array")
            try:
                assert variant.unwrapped.camera_spec == REG.camera(task, cam)
                variant.reset(seed=0)  # the id's own env renders what the registry camera shows, for the same state
                assert np.array_equal(variant.render(), frames[cam]), cam
            finally:
                variant.close()
    finally:
        env.close()


@pytest.mark.parametrize("task", FAST_TASKS)
def test_every_camera_renders_one_task_per_suite(task):
    check_every_camera(task, through_ids=True)


@pytest.mark.expensive
@pytest.mark.parametrize("task", [t for suite in SUITE_TASKS.values() for t in sampled(suite, every=3)])
def test_every_camera_renders_every_task(task):  # sampled: every 3rd Meta-World task, all with MARVL_FULL_SWEEP=1
    check_every_camera(task, through_ids=False)


def test_image_size_option(make_env):
    env = make_env("MARVL-drawer-open-corner3-v0", render_mode="rgb_array", image_size=(96, 128))
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (96, 128, 3) and frame.dtype == np.uint8


# --- upright and not mirrored: Meta-World ------------------------------------------------------------------------


def _update_scene(renderer, model, data, spec: CameraSpec) -> None:
    """Point ``renderer`` at ``spec`` exactly as MetaWorldAdapter.render does."""
    import mujoco  # noqa: F401  (imported after marvl_envs set MUJOCO_GL)

    from marvl_envs.sim.metaworld import free_camera

    if spec.kind == "named":
        renderer.update_scene(data, camera=spec.model_camera)
        return
    saved = float(model.vis.global_.fovy)
    if spec.fovy is not None:
        model.vis.global_.fovy = spec.fovy
    renderer.update_scene(data, camera=free_camera(spec))
    model.vis.global_.fovy = saved


def _displayed_axes(right: np.ndarray, up: np.ndarray, degrees: int) -> tuple[np.ndarray, np.ndarray]:
    """World directions of the image's right and up after ``rotate_upright(frame, degrees)`` (counter-clockwise)."""
    theta = np.radians(degrees)
    return np.cos(theta) * right - np.sin(theta) * up, np.sin(theta) * right + np.cos(theta) * up


def _per_geom(ids: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Visible geoms of moderate size (a few pixels up to 10% of the frame) and their mean pixel ``values``."""
    geoms, counts = np.unique(ids[ids >= 0], return_counts=True)
    keep = geoms[(counts >= 20) & (counts < 0.1 * ids.size)]
    return keep, np.array([values[ids == g].mean() for g in keep])


def check_metaworld_orientation(task: str) -> None:
    import mujoco

    from marvl_envs.sim.metaworld import RENDER_SETTINGS

    env = gym.make(f"MARVL-{task}-v0", reward="sparse")
    renderer = None
    try:
        env.reset(seed=0)
        sim = env.unwrapped.sim
        model, data = sim.env.model, sim.env.data
        height, width = sim.image_size
        sim.render()  # the adapter's renderer exists first (it sets the model's render options)
        renderer = mujoco.Renderer(model, height, width)
        _, shadows_off, reflections_off = RENDER_SETTINGS[sim.render_quality]
        geom_pos = data.geom_xpos.copy()
        rows, cols = np.indices((height, width))
        for cam in REG.task_cameras(task):
            spec = REG.camera(task, cam)
            where = f"{task}/{cam}"

            # 1. the adapter's frame is a plain render of this camera, rotated by the registry's rotate
            _update_scene(renderer, model, data, spec)
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = not shadows_off
            renderer.scene.flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = not reflections_off
            reference = rotate_upright(renderer.render(), spec.rotate)
            frame = sim.render(spec)
            assert frame.shape == reference.shape
            assert np.abs(frame.astype(np.int16) - reference).mean() < 1.0, f"{where}: adapter frame differs"

            # 2. segmentation of the same view, same rotation
            renderer.enable_segmentation_rendering()
            try:
                _update_scene(renderer, model, data, spec)
                seg = rotate_upright(renderer.render(), spec.rotate)
            finally:
                renderer.disable_segmentation_rendering()
            ids = np.where(seg[..., 1] == mujoco.mjtObj.mjOBJ_GEOM, seg[..., 0], -1)
            camera = renderer.scene.camera[0]
            forward, up = np.array(camera.forward), np.array(camera.up)
            if spec.kind == "named":  # the GL camera is the model camera (xmat columns: right, up, backward)
                xmat = data.cam(spec.model_camera).xmat.reshape(3, 3)
                assert np.allclose(forward, -xmat[:, 2], atol=1e-4) and np.allclose(up, xmat[:, 1], atol=1e-4)
            shown_right, _ = _displayed_axes(np.cross(forward, up), up, spec.rotate)

            z = np.where(ids >= 0, geom_pos[np.clip(ids, 0, None), 2], np.nan)
            if forward[2] < -0.9:  # looking straight down: world +y (away from the robot) is up in the image
                keep, mean_rows = _per_geom(ids, rows)
                assert len(keep) >= 5, where
                corr = np.corrcoef(mean_rows, geom_pos[keep, 1])[0, 1]
                assert corr < -0.5, f"{where}: world +y is not up in the frame (corr(row, y) = {corr:.2f})"
            else:  # high geoms (the arm's upper links) above low ones (the table top and what is on it)
                high, low = (ids >= 0) & (z > 0.45), (ids >= 0) & (z < 0.05)
                assert high.sum() > 100 and low.sum() > 100, where
                gap = rows[low].mean() - rows[high].mean()
                assert gap > 0.1 * height, f"{where}: frame is not upright (high geoms {gap:.0f} rows above low)"

            # 3. not mirrored: regressing each geom's mean column on its world position gives the direction
            # in which columns grow; it must be the camera's right vector (after the rotation), and in
            # particular world +x must go right or left as that vector's x component says
            keep, mean_cols = _per_geom(ids, cols)
            assert len(keep) >= 5, where
            fit = np.linalg.lstsq(np.c_[geom_pos[keep], np.ones(len(keep))], mean_cols, rcond=None)[0][:3]
            agreement = fit @ shown_right / np.linalg.norm(fit)
            assert agreement > 0.7, f"{where}: columns run against the camera's right vector (cos {agreement:.2f})"
            if abs(shown_right[0]) > 0.3:
                assert np.sign(fit[0]) == np.sign(shown_right[0]), f"{where}: world x is mirrored"
    finally:
        if renderer is not None:
            renderer.close()
        env.close()


def test_metaworld_frames_upright_and_not_mirrored():
    check_metaworld_orientation(FAST_MW)


# the cameras are the same in every task's model; a spread of tasks checks them against different scenes
@pytest.mark.expensive
@pytest.mark.parametrize("task", MW_TASKS[1::5])
def test_metaworld_frames_upright_and_not_mirrored_more_tasks(task):
    check_metaworld_orientation(task)


def test_corner_cameras_need_their_rotation():
    """The registry's rotate is what makes the corner cameras upright: without it the arm is below the table."""
    import mujoco

    env = gym.make(f"MARVL-{FAST_MW}-v0", reward="sparse")
    env.reset(seed=0)
    sim = env.unwrapped.sim
    model, data = sim.env.model, sim.env.data
    renderer = mujoco.Renderer(model, 96, 96)
    try:
        renderer.enable_segmentation_rendering()
        corners = [c for c in REG.task_cameras(FAST_MW) if c.startswith("corner")]
        assert corners
        for cam in corners:
            spec = REG.camera(FAST_MW, cam)
            assert spec.rotate == 180, cam
            renderer.update_scene(data, camera=spec.model_camera)
            seg = renderer.render()  # no rotation
            ids = np.where(seg[..., 1] == mujoco.mjtObj.mjOBJ_GEOM, seg[..., 0], -1)
            z = np.where(ids >= 0, data.geom_xpos[np.clip(ids, 0, None), 2], np.nan)
            rows = np.indices(ids.shape)[0]
            assert rows[(ids >= 0) & (z > 0.45)].mean() > rows[(ids >= 0) & (z < 0.05)].mean(), cam
    finally:
        renderer.close()
        env.close()


# --- upright: Panda-Gym ------------------------------------------------------------------------------------------


@needs_panda
@pytest.mark.parametrize("task", PANDA_TASKS[:1])
def test_panda_frames_match_pybullet_and_are_upright(task):
    import pybullet as p

    env = gym.make(f"MARVL-{task}-v0", reward="sparse")
    try:
        env.reset(seed=0)
        sim = env.unwrapped.sim
        bullet = sim.env.sim
        client = bullet.physics_client
        height, width = sim.image_size
        checked_upright = 0
        for cam in REG.task_cameras(task):
            spec = REG.camera(task, cam)
            view = client.computeViewMatrixFromYawPitchRoll(
                cameraTargetPosition=list(spec.target),
                distance=spec.distance,
                yaw=spec.yaw,
                pitch=spec.pitch,
                roll=spec.roll,
                upAxisIndex=2,
            )
            proj = client.computeProjectionMatrixFOV(fov=60, aspect=width / height, nearVal=0.1, farVal=100.0)
            _, _, rgba, _, seg = client.getCameraImage(
                width=width,
                height=height,
                viewMatrix=view,
                projectionMatrix=proj,
                shadow=True,
                renderer=p.ER_BULLET_HARDWARE_OPENGL,
            )
            rgb = rotate_upright(np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[..., :3], spec.rotate)
            seg = rotate_upright(np.asarray(seg).reshape(height, width), spec.rotate)
            frame = sim.render(spec)
            assert frame.dtype == np.uint8 and frame.shape == (height, width, 3)
            assert np.abs(frame.astype(np.int16) - rgb).mean() < 1.0, f"{task}/{cam}: adapter frame differs"
            if spec.pitch > -60:
                rows = np.indices(seg.shape)[0]
                robot, table = seg == bullet._bodies_idx["panda"], seg == bullet._bodies_idx["table"]
                assert robot.sum() > 100 and table.sum() > 100, cam
                assert rows[robot].mean() < rows[table].mean(), f"{task}/{cam}: robot below the table"
                checked_upright += 1
        assert checked_upright > 0
    finally:
        env.close()


# --- several envs in one process ---------------------------------------------------------------------------------


def test_interleaved_rendering_across_envs():
    ids = ["MARVL-drawer-open-v0", "MARVL-reach-corner3-v0", "MARVL-door-open-topview-v0"]
    if PANDA_TASKS:
        ids.append(f"MARVL-{PANDA_TASKS[0]}-v0")
    envs = []
    try:
        first = gym.make(ids[0], reward="sparse", render_mode="rgb_array")
        envs.append(first)
        first.reset(seed=0)
        alone = first.render().copy()  # before any other env (and GL context) exists
        for env_id in ids[1:]:
            envs.append(gym.make(env_id, reward="sparse", render_mode="rgb_array"))
            envs[-1].reset(seed=0)
        rounds = [[env.unwrapped.sim.render() for env in envs] for _ in range(2)]
        assert np.array_equal(rounds[0][0], alone) and np.array_equal(rounds[1][0], alone)
        for i in range(len(envs)):
            assert np.array_equal(rounds[0][i], rounds[1][i]), ids[i]
        for i, j in itertools.combinations(range(len(envs)), 2):
            assert not np.array_equal(rounds[0][i], rounds[0][j]), (ids[i], ids[j])
        # stepping one env changes its frame only
        envs[0].action_space.seed(0)
        for _ in range(10):
            envs[0].step(envs[0].action_space.sample())
        after = [env.unwrapped.sim.render() for env in envs]
        assert not np.array_equal(after[0], alone)
        for i in range(1, len(envs)):
            assert np.array_equal(after[i], rounds[0][i]), ids[i]
    finally:
        for env in envs:
            env.close()


# --- render options ----------------------------------------------------------------------------------------------


def test_render_qualities(make_env):
    frames = {}
    for quality in ("full", "no-msaa", "fast"):
        env = make_env(f"MARVL-{FAST_MW}-v0", render_quality=quality, render_mode="rgb_array")
        assert env.unwrapped.sim_render_quality == quality
        env.reset(seed=0)
        frames[quality] = env.render().astype(np.int16)
        assert frames[quality].shape == frame_shape(FAST_MW)
    # fast drops shadows and reflections: a visible change; no-msaa only smooths edges less
    assert np.abs(frames["fast"] - frames["full"]).mean() > 2.0
    assert np.abs(frames["fast"] - frames["no-msaa"]).mean() > 2.0
    assert not np.array_equal(frames["no-msaa"], frames["full"])


def test_decimated_quality_draws_fewer_faces_and_leaves_physics_alone(make_env):
    from marvl_envs.sim.render_meshes import face_counts

    fast = make_env(f"MARVL-{FAST_MW}-v0", render_quality="fast", render_mode="rgb_array")
    dec = make_env(f"MARVL-{FAST_MW}-v0", render_quality="decimated", render_mode="rgb_array")
    faces = face_counts(dec.unwrapped.sim.frames.xml_path)
    assert faces["faces_after"] < 0.3 * faces["faces_before"]
    obs_f, _ = fast.reset(seed=0)
    obs_d, _ = dec.reset(seed=0)
    fast.action_space.seed(0)
    for _ in range(5):
        action = fast.action_space.sample()
        obs_f, *_ = fast.step(action)
        obs_d, *_ = dec.step(action)
    np.testing.assert_array_equal(obs_f, obs_d)  # physics runs on the original meshes
    a, b = fast.render().astype(np.int16), dec.render().astype(np.int16)
    assert 0.0 < np.abs(a - b).mean() < 4.0  # the same scene, with coarser arm meshes
    # colours a backend changes at run time reach the render-only model
    sim = dec.unwrapped.sim
    biggest = int(np.argmax(sim.env.model.geom_size[:, 0] * (sim.env.model.geom_type == 7)))
    sim.env.model.geom_rgba[biggest] = (0.0, 0.0, 1.0, 1.0)
    assert np.abs(sim.render().astype(np.int16) - b).mean() > 0.5


def test_render_mode_rgb_array_returns_the_frame(make_env):
    env = make_env("MARVL-drawer-open-corner-v0", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.shape == frame_shape(FAST_MW)
    assert np.array_equal(frame, env.unwrapped.sim.render())
    env.action_space.seed(0)
    for _ in range(15):
        env.step(env.action_space.sample())
    moved = env.render()
    assert not np.array_equal(moved, frame)  # the frame follows the state
    assert np.array_equal(moved, env.unwrapped.sim.render())

    quiet = make_env("MARVL-drawer-open-corner-v0")
    quiet.reset(seed=0)
    assert quiet.render() is None


def test_record_video(make_env, tmp_path):
    pytest.importorskip("moviepy")
    from gymnasium.wrappers import RecordVideo

    env = RecordVideo(make_env(f"MARVL-{FAST_MW}-v0", render_mode="rgb_array"), str(tmp_path), disable_logger=True)
    env.reset(seed=0)
    for _ in range(5):
        env.step(env.action_space.sample())
    env.close()
    assert any(name.endswith(".mp4") for name in os.listdir(tmp_path))


# --- pose cameras ------------------------------------------------------------------------------------------------


def test_inline_pose_camera(make_env):
    oblique = REG.camera(FAST_MW, "oblique")
    assert oblique.kind == "pose"
    pose = {"position": list(oblique.position), "lookat": list(oblique.lookat), "fovy": oblique.fovy}
    inline = make_env(f"MARVL-{FAST_MW}-v0", camera=pose, render_mode="rgb_array")
    declared = make_env(f"MARVL-{FAST_MW}-oblique-v0", render_mode="rgb_array")
    narrow = make_env(f"MARVL-{FAST_MW}-v0", camera={**pose, "fovy": 35}, render_mode="rgb_array")
    frames = []
    for env in (inline, declared, narrow):
        env.reset(seed=0)
        frames.append(env.render())
        assert frames[-1].dtype == np.uint8 and frames[-1].shape == frame_shape(FAST_MW)
    assert np.array_equal(frames[0], frames[1])  # the same pose renders the same frame
    assert not np.array_equal(frames[0], frames[2])  # and fovy is honoured

    moved = make_env(f"MARVL-{FAST_MW}-v0", camera={"position": [0.0, 1.6, 0.9], "lookat": [0, 0.6, 0.1], "fovy": 45})
    moved.unwrapped.reset(seed=0)
    assert not np.array_equal(moved.unwrapped.sim.render(), frames[0])


def test_user_pose_camera_gets_an_id_per_metaworld_task(write_registry):
    cam = unique_name("cam")
    path = write_registry(
        f"""
        schema = 1
        [cameras.metaworld.{cam}]
        kind = "pose"
        position = [0.0, 1.6, 0.9]
        lookat = [0.0, 0.6, 0.1]
        fovy = 45.0
        """
    )
    reg = catalog.registry()  # at test time: other tests may have added tasks
    every = [t for t, spec in reg.tasks.items() if reg.suites[spec.suite].backend == "metaworld" and not spec.cameras]
    new = marvl_envs.register_file(path)
    expected = {f"MARVL-{t}-{cam}-v0" for t in every}
    assert set(new) == expected and len(new) == len(expected)
    assert expected <= set(marvl_envs.ENV_IDS) and expected <= set(gym.registry)
    assert catalog.registry().camera(FAST_MW, cam).kind == "pose"

    env = gym.make(f"MARVL-{FAST_MW}-{cam}-v0", reward="sparse", render_mode="rgb_array")
    inline = gym.make(
        f"MARVL-{FAST_MW}-v0",
        reward="sparse",
        render_mode="rgb_array",
        camera={"position": [0.0, 1.6, 0.9], "lookat": [0.0, 0.6, 0.1], "fovy": 45.0},
    )
    try:
        env.reset(seed=0)
        inline.reset(seed=0)
        frame = env.render()
        assert frame.dtype == np.uint8 and frame.shape == frame_shape(FAST_MW) and frame.std() > 5
        assert np.array_equal(frame, inline.render())
    finally:
        env.close()
        inline.close()

"""Shipped stage goal images: complete for every task x camera, hash-checked, reproducible from the oracles,
and broken inputs (tampered, missing, stale, user-supplied paths) refused with an error that says what to do.

The shipped sets are one ``frames.webp`` each (see :mod:`marvl_envs.goals`); their manifests' sha256 of every
frame's pixels are the ones the PNGs they replaced decoded to (the manifests' hashes did not change), so a frame
that decodes to its manifest's hash is the pixel-for-pixel frame the encoders saw before."""

from __future__ import annotations

import dataclasses
import io
import itertools
import json
import os
import shutil
import textwrap
import uuid
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from PIL import Image

import marvl_envs
from marvl_envs import catalog
from marvl_envs.cli import main
from marvl_envs.goal_generation import generate
from marvl_envs.goals import (
    FRAMES,
    MANIFEST,
    GoalError,
    frames_bytes,
    goals_dir,
    image_sha256,
    load_fixed_goals,
    png_bytes,
    read_frames,
)

REG = catalog.registry()
TASKS = list(REG.tasks)
PANDA_TASKS = [t for t, spec in REG.tasks.items() if REG.suites[spec.suite].backend == "panda"]
PAPER_TASKS = ["drawer-open", "push", "reach", *PANDA_TASKS[:1]]
TINY = "tiny-random"
MIN_DIFF = 0.5  # mean |pixel difference| between a stage goal and the frame before it (0..255 scale)
_counter = itertools.count()


pytestmark = pytest.mark.usefixtures("torch_first")


def unique_task_name() -> str:
    return f"gi-{os.getpid()}-{next(_counter)}-{uuid.uuid4().hex[:6]}"


def shipped_manifest(task: str, camera: str, root: Path | None = None) -> dict:
    return json.loads(((root or goals_dir()) / task / camera / MANIFEST).read_text())


def copy_goal_set(tmp_path: Path, task: str = "drawer-open", camera: str = "corner2") -> Path:
    dest = tmp_path / task / camera
    shutil.copytree(goals_dir() / task / camera, dest)
    return dest


def shipped_frames(task: str = "drawer-open", camera: str = "corner2") -> list[np.ndarray]:
    """start, stage 0, stage 1, ... of a shipped set."""
    m = shipped_manifest(task, camera)
    return read_frames(goals_dir() / task / camera / FRAMES, 1 + len(m["stages"]), m["image_shape"], "test")


def write_pngs(folder: Path, task: str = "drawer-open", camera: str = "corner2") -> list[Path]:
    """A shipped set's stage goals as PNG files in ``folder`` (a user's own goal images), stage-<i>.png."""
    folder.mkdir(parents=True, exist_ok=True)
    paths = []
    for i, image in enumerate(shipped_frames(task, camera)[1:]):
        paths.append(folder / f"stage-{i}.png")
        paths[-1].write_bytes(png_bytes(image))
    return paths


# --- completeness --------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("task", TASKS)
def test_every_task_and_camera_has_a_valid_goal_set(task):
    spec = REG.tasks[task]
    shape = (*REG.suites[spec.suite].image_size, 3)
    cameras = REG.task_cameras(task)
    assert cameras
    for cam in cameras:
        camera = REG.camera(task, cam)
        where = f"{task}/{cam}"
        assert (goals_dir() / task / cam / MANIFEST).is_file(), f"{where}: no shipped goal set"
        goals = load_fixed_goals(spec, camera)  # raises on a missing, unreadable or tampered image
        assert len(goals.stages) == len(spec.stages) == goals.reached, where
        manifest = shipped_manifest(task, cam)
        assert (manifest["task"], manifest["camera"]) == (task, cam), where
        assert manifest["camera_pose"] == camera.pose_dict(), f"{where}: made for another camera pose"
        assert [s["until"] for s in manifest["stages"]] == [s.until.text for s in spec.stages], where
        assert manifest["image_shape"] == list(shape), where
        steps = [s["step"] for s in manifest["stages"]]
        assert list(goals.steps) == steps and steps == sorted(steps) and steps[0] >= 1, where
        # the decoded pixels are the ones the manifest hashed when the set was rendered (load_fixed_goals checks
        # this too; asserted here so the test does not rest on the loader's own check)
        hashes = [manifest["start"]["sha256"], *(s["sha256"] for s in manifest["stages"])]
        assert [image_sha256(i) for i in [goals.start, *goals.stages]] == hashes, where
        previous = goals.start
        for i, image in enumerate([goals.start, *goals.stages]):
            assert image.dtype == np.uint8 and image.shape == shape, f"{where}: image {i} is {image.shape}"
            if i:
                diff = np.abs(image.astype(np.int16) - previous.astype(np.int16)).mean()
                assert diff > MIN_DIFF, f"{where}: stage {i - 1} goal is the previous frame (diff {diff:.2f})"
                previous = image


def test_goal_folders_match_the_registry():
    """No stray goal sets: every folder is a declared (task, camera) (catches renamed tasks/cameras)."""
    declared = {(t, c) for t in TASKS for c in REG.task_cameras(t)}
    shipped = {(p.parent.parent.name, p.parent.name) for p in goals_dir().glob(f"*/*/{MANIFEST}")}
    assert shipped == declared


def test_every_shipped_set_is_one_frames_file_and_its_manifest():
    """The layout the wheel ships: ``frames.webp`` + ``manifest.json`` per set, no PNG per frame, nothing else."""
    for manifest in goals_dir().glob(f"*/*/{MANIFEST}"):
        m = json.loads(manifest.read_text())
        assert m["frames"] == FRAMES and "file" not in m["start"], manifest
        assert all("file" not in s for s in m["stages"]), manifest
        assert sorted(p.name for p in manifest.parent.iterdir()) == [FRAMES, MANIFEST], manifest.parent
        with Image.open(manifest.parent / FRAMES) as img:  # start + stages stacked top to bottom, lossless WebP
            height, width = m["image_shape"][:2]
            assert img.format == "WEBP" and img.size == (width, (1 + len(m["stages"])) * height), manifest


# --- reproducibility ---------------------------------------------------------------------------------------------


def assert_same_goal_set(task: str, camera: str, root: Path) -> None:
    new, old = shipped_manifest(task, camera, root), shipped_manifest(task, camera)
    where = f"{task}/{camera}"
    assert (new["seed"], new["camera_pose"]) == (old["seed"], old["camera_pose"]), where
    assert new["start"]["sha256"] == old["start"]["sha256"], f"{where}: start frame differs"
    assert [(s["step"], s["sha256"]) for s in new["stages"]] == [(s["step"], s["sha256"]) for s in old["stages"]], where
    goals = load_fixed_goals(REG.tasks[task], REG.camera(task, camera), root=root)  # the frames match their hashes
    assert [image_sha256(g) for g in goals.stages] == [s["sha256"] for s in old["stages"]]
    assert new["frames"] == FRAMES and sorted(p.name for p in (root / task / camera).iterdir()) == [FRAMES, MANIFEST]
    # deterministic: encoding the same frames again gives the file's bytes (so one Pillow build regenerates the
    # shipped files byte for byte; another may write other bytes of the same pixels, which the hashes check)
    again = frames_bytes([goals.start, *goals.stages])
    assert (root / task / camera / FRAMES).read_bytes() == again, f"{task}/{camera}: frames.webp not reproducible"


def test_cli_goals_regenerates_one_set_identically(tmp_path, capsys):
    assert main(["goals", "reach", "--camera", "corner2", "--out", str(tmp_path)]) == 0
    assert "wrote 1 goal sets" in capsys.readouterr().out
    assert [p.name for p in tmp_path.iterdir()] == ["reach"]
    assert [p.name for p in (tmp_path / "reach").iterdir()] == ["corner2"]
    assert_same_goal_set("reach", "corner2", tmp_path)


@pytest.mark.expensive
@pytest.mark.parametrize("task", PAPER_TASKS)
def test_generate_reproduces_the_shipped_images(task, tmp_path):
    folders = generate([task], root=tmp_path)
    assert sorted(f.name for f in folders) == sorted(REG.task_cameras(task))
    for cam in REG.task_cameras(task):
        assert_same_goal_set(task, cam, tmp_path)


# --- broken inputs -----------------------------------------------------------------------------------------------


def drawer():
    return REG.tasks["drawer-open"], REG.camera("drawer-open", "corner2")


def test_tampered_image_is_refused(tmp_path):
    folder = copy_goal_set(tmp_path)
    start, stage0, stage1 = shipped_frames()
    noise = np.random.default_rng(0).integers(0, 256, stage0.shape, dtype=np.uint8)
    (folder / FRAMES).write_bytes(frames_bytes([start, noise, stage1]))
    task, camera = drawer()
    with pytest.raises(GoalError) as exc:
        load_fixed_goals(task, camera, root=tmp_path)
    message = str(exc.value)
    assert str(folder / FRAMES) in message and "manifest hash" in message
    assert "stage 0" in message and "marvl goals drawer-open --camera corner2" in message
    # one flipped pixel is enough
    one = stage0.copy()
    one[0, 0, 0] ^= 1
    (folder / FRAMES).write_bytes(frames_bytes([start, one, stage1]))
    with pytest.raises(GoalError, match="manifest hash"):
        load_fixed_goals(task, camera, root=tmp_path)
    # the start frame is checked too
    (folder / FRAMES).write_bytes(frames_bytes([noise, stage0, stage1]))
    with pytest.raises(GoalError, match=r"start frame.*manifest hash"):
        load_fixed_goals(task, camera, root=tmp_path)
    # the same frames encoded otherwise (other bytes, a PNG strip even) are accepted: the hash is of the pixels
    buf = io.BytesIO()
    Image.fromarray(np.concatenate([start, stage0, stage1])).save(buf, format="PNG")
    (folder / FRAMES).write_bytes(buf.getvalue())
    goals = load_fixed_goals(task, camera, root=tmp_path)
    np.testing.assert_array_equal(goals.stages[1], stage1)


def test_unreadable_missing_and_misshapen_frames_are_refused(tmp_path):
    folder = copy_goal_set(tmp_path)
    task, camera = drawer()
    start, stage0, _ = shipped_frames()
    (folder / FRAMES).write_bytes(frames_bytes([start, stage0]))  # a frame short
    with pytest.raises(GoalError, match="not 3 frames of 224x224") as exc:
        load_fixed_goals(task, camera, root=tmp_path)
    assert str(folder / FRAMES) in str(exc.value)
    (folder / FRAMES).write_bytes(b"not a webp")
    with pytest.raises(GoalError, match="cannot be read as an image") as exc:
        load_fixed_goals(task, camera, root=tmp_path)
    assert str(folder / FRAMES) in str(exc.value)
    (folder / FRAMES).unlink()
    with pytest.raises(GoalError, match="does not exist") as exc:
        load_fixed_goals(task, camera, root=tmp_path)
    assert str(folder / FRAMES) in str(exc.value)


def write_png_per_frame_set(root: Path, task: str = "drawer-open", camera: str = "corner2") -> Path:
    """The shipped set as marvl-envs 0.1.0 wrote it: start.png, stage-<i>.png, a ``file`` per manifest entry."""
    folder = root / task / camera
    folder.mkdir(parents=True)
    m = shipped_manifest(task, camera)
    del m["frames"]
    for name, entry, image in zip(
        ["start.png", *(f"stage-{i}.png" for i in range(len(m["stages"])))],
        [m["start"], *m["stages"]],
        shipped_frames(task, camera),
        strict=True,
    ):
        entry["file"] = name
        (folder / name).write_bytes(png_bytes(image))
    (folder / MANIFEST).write_text(json.dumps(m, indent=2) + "\n")
    return folder


def test_a_goal_set_of_one_png_per_frame_still_loads(tmp_path):
    """Sets an earlier version wrote (a user's cache, a folder beside a registry file) keep working."""
    folder = write_png_per_frame_set(tmp_path)
    task, camera = drawer()
    old, new = load_fixed_goals(task, camera, root=tmp_path), load_fixed_goals(task, camera)
    for a, b in zip([old.start, *old.stages], [new.start, *new.stages], strict=True):
        np.testing.assert_array_equal(a, b)
    assert old.steps == new.steps
    (folder / "stage-1.png").write_bytes(png_bytes(np.zeros_like(old.stages[1])))
    with pytest.raises(GoalError, match="manifest hash") as exc:
        load_fixed_goals(task, camera, root=tmp_path)
    assert str(folder / "stage-1.png") in str(exc.value) and "stage 1" in str(exc.value)
    (folder / "stage-1.png").unlink()
    with pytest.raises(GoalError, match="does not exist"):
        load_fixed_goals(task, camera, root=tmp_path)


def test_frames_bytes_is_lossless_and_deterministic():
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (24, 32, 3), dtype=np.uint8) for _ in range(3)]
    frames[2][:12] = frames[1][:12]  # repeats, as between consecutive goal frames
    data = frames_bytes(frames)
    assert data == frames_bytes(frames) and data[:4] == b"RIFF" and data[8:12] == b"WEBP"
    with Image.open(io.BytesIO(data)) as img:
        np.testing.assert_array_equal(np.asarray(img.convert("RGB")), np.concatenate(frames))
    with pytest.raises(GoalError, match="differ in shape"):
        frames_bytes([frames[0], frames[1][:10]])


def test_missing_or_broken_manifest_names_the_command(tmp_path):
    folder = copy_goal_set(tmp_path)
    task, camera = drawer()
    (folder / MANIFEST).write_text("{not json")
    with pytest.raises(GoalError, match="not valid JSON") as exc:
        load_fixed_goals(task, camera, root=tmp_path)
    assert "marvl goals drawer-open --camera corner2" in str(exc.value)
    (folder / MANIFEST).unlink()
    with pytest.raises(GoalError) as exc:
        load_fixed_goals(task, camera, root=tmp_path)
    message = str(exc.value)
    assert "missing manifest.json" in message and str(folder) in message
    assert "marvl goals drawer-open --camera corner2" in message


def test_manifest_for_other_stage_texts_is_refused():
    task, camera = drawer()
    renamed = dataclasses.replace(
        task, stages=(dataclasses.replace(task.stages[0], text="reach for the handle"), *task.stages[1:])
    )
    with pytest.raises(GoalError) as exc:
        load_fixed_goals(renamed, camera)
    message = str(exc.value)
    assert "reach for the handle" in message and task.stages[0].text in message
    assert "marvl goals drawer-open --camera corner2" in message
    fewer = dataclasses.replace(task, stages=task.stages[:1])
    with pytest.raises(GoalError, match="was made for stages"):
        load_fixed_goals(fewer, camera)


def test_manifest_for_other_stage_conditions_is_refused():
    task, camera = drawer()
    until = type(task.stages[0].until).parse("tcp_to_obj < 0.2")
    moved = dataclasses.replace(task, stages=(dataclasses.replace(task.stages[0], until=until), *task.stages[1:]))
    with pytest.raises(GoalError):
        load_fixed_goals(moved, camera)


def test_goal_set_for_another_camera_pose_is_refused():
    task = REG.tasks["drawer-open"]
    camera = dataclasses.replace(REG.camera("drawer-open", "oblique"), position=(1.2, 0.3, 0.9))
    with pytest.raises(GoalError):
        load_fixed_goals(task, camera)


def register_user_goal_task(tmp_path: Path, goals: list[str]) -> str:
    name = unique_task_name()
    stages = REG.tasks["drawer-open"].stages
    text = textwrap.dedent(f"""\
        schema = 1
        [tasks.{name}]
        suite = "metaworld"
        backend_task = "drawer-open-v3"
        instruction = "open the drawer"
        """)
    for stage, goal in zip(stages, goals, strict=True):
        text += f'\n[[tasks.{name}.stages]]\ntext = "{stage.text}"\nuntil = "{stage.until.text}"\ngoal = "{goal}"\n'
    path = tmp_path / "user.toml"
    path.write_text(text, encoding="utf-8")
    marvl_envs.register_file(path)
    return name


def test_user_goal_images_are_used(tmp_path):
    folder = tmp_path / "mine" / "drawer-open" / "corner2"
    write_pngs(folder)
    name = register_user_goal_task(tmp_path, ["mine/drawer-open/corner2/stage-0.png", str(folder / "stage-1.png")])
    env = gym.make(f"MARVL-{name}-v0", backbone=TINY)
    try:
        model = env.unwrapped.reward_model
        _, info = env.reset(seed=0)
        assert info["goal_source"] == "fixed" and info["episode_goals_reached"] == 2
        images = np.stack([np.asarray(Image.open(folder / f"stage-{i}.png").convert("RGB")) for i in range(2)])
        assert np.allclose(model.pipeline.emb.goals, model.encoder.encode_images(images), atol=1e-6)
        assert model.goals.frames.steps == (-1, -1)
    finally:
        env.close()


def test_missing_user_goal_image_is_refused_at_register_time(tmp_path):
    folder = tmp_path / "drawer-open" / "corner2"
    write_pngs(folder)
    with pytest.raises(marvl_envs.RegistryError) as exc:
        register_user_goal_task(tmp_path, ["missing.png", str(folder / "stage-1.png")])
    message = str(exc.value)
    assert str(tmp_path / "user.toml") in message and ".stages[0].goal" in message
    assert str(tmp_path / "missing.png") in message


def test_missing_user_goal_image_names_path_task_and_stage(tmp_path):
    folder = tmp_path / "drawer-open" / "corner2"
    write_pngs(folder)
    (tmp_path / "missing.png").write_bytes((folder / "stage-0.png").read_bytes())
    name = register_user_goal_task(tmp_path, ["missing.png", str(folder / "stage-1.png")])
    (tmp_path / "missing.png").unlink()  # deleted after registering: the env still names it
    with pytest.raises(GoalError) as exc:
        gym.make(f"MARVL-{name}-v0", backbone=TINY)
    message = str(exc.value)
    assert str(tmp_path / "missing.png") in message and "does not exist" in message
    assert f"task {name!r}" in message and "stage 0" in message and "user goal" in message


# --- marvl render ------------------------------------------------------------------------------------------------


def test_cli_render_writes_a_contact_sheet(tmp_path, capsys):
    out = tmp_path / "sheet.png"
    assert main(["render", "drawer-open", "--out", str(out)]) == 0
    assert str(out) in capsys.readouterr().out
    with Image.open(out) as img:
        assert img.format == "PNG" and img.width > 200 and img.height > 200
        sheet = np.asarray(img.convert("RGB"))
    assert sheet.std() > 10  # not blank


def test_cli_render_with_a_tampered_goals_folder_fails_cleanly(tmp_path, capsys):
    for cam in REG.task_cameras("drawer-open"):
        copy_goal_set(tmp_path, camera=cam)
    start, stage0, stage1 = shipped_frames()
    (tmp_path / "drawer-open" / "corner2" / FRAMES).write_bytes(frames_bytes([start, stage0, np.zeros_like(stage1)]))
    assert main(["render", "drawer-open", "--out", str(tmp_path / "x.png"), "--goals", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "manifest hash" in err and "stage 1" in err and FRAMES in err
    assert not (tmp_path / "x.png").exists()

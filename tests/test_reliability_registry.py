"""Registry and goal-image reliability: user goal PNGs of any size, per-camera goal roots, and register-time
checks (a BOM, by_backbone specs, goal files that are no image, reward numbers passed to gym.make).

The registry is process-global, so every test uses task names of its own (``unique_name``).
"""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from conftest import assert_rejected, unique_name
from PIL import Image

import marvl_envs
from marvl_envs import catalog, goals
from marvl_envs.errors import MarvlError, RegistryError
from marvl_envs.goals import GoalFrames, load_fixed_goals, png_bytes, read_png, write_goal_set
from marvl_envs.registry import load_file
from marvl_envs.reward.modes import resolve_params

TINY = "tiny-random"


def shipped_stage(i: int) -> np.ndarray:
    reg = catalog.registry()
    return load_fixed_goals(reg.tasks["drawer-open"], reg.camera("drawer-open", "corner2")).stages[i]


def shipped_pngs(folder: Path) -> list[Path]:
    """The shipped drawer-open/corner2 stage goals as PNG files (a user's own goal images)."""
    paths = [folder / f"stage-{i}.png" for i in range(2)]
    for i, path in enumerate(paths):
        path.write_bytes(png_bytes(shipped_stage(i)))
    return paths


def task_toml(name: str, *, goals: tuple[str, str] | None = None, extra: str = "") -> str:
    """A drawer-open variant; ``goals``: a user goal image per stage (paths as written in the file)."""
    stages = [("grab the drawer handle", "tcp_to_obj < 0.03"), ("pull the drawer all the way out", "success > 0.5")]
    text = (
        f'schema = 1\n[tasks.{name}]\nsuite = "metaworld"\nbackend_task = "drawer-open-v3"\n'
        f'instruction = "pull the drawer out"\n{extra}'
    )
    for i, (stage, until) in enumerate(stages):
        goal = f'goal = "{goals[i]}"\n' if goals else ""
        text += f'[[tasks.{name}.stages]]\ntext = "{stage}"\nuntil = "{until}"\n{goal}'
    return text


def write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


# --- bug 5: user goal images of differing sizes ------------------------------------------------------------------
@pytest.mark.usefixtures("torch_first")
def test_user_goal_images_of_differing_sizes_make_and_are_encoded_like_frames(tmp_path: Path) -> None:
    stage0, stage1 = shipped_pngs(tmp_path)
    small = Image.fromarray(read_png(stage1, "test")).resize((160, 120), Image.BILINEAR)
    small.save(tmp_path / "small.png")
    name = unique_name("rr")
    registry = write(tmp_path / "user.toml", task_toml(name, goals=(str(stage0), "small.png")))
    marvl_envs.register_file(registry)
    env = gym.make(f"MARVL-{name}-v0", backbone=TINY)  # was numpy's "all input arrays must have the same shape"
    try:
        model = env.unwrapped.reward_model
        images = [read_png(stage0, "test"), read_png(tmp_path / "small.png", "test")]
        assert [i.shape for i in images] == [(224, 224, 3), (120, 160, 3)]
        one_by_one = np.concatenate([model.encoder.encode_images(i[None]) for i in images])
        np.testing.assert_array_equal(model.pipeline.emb.goals, one_by_one)
        env.reset(seed=0)
        _, reward, *_ = env.step(env.action_space.sample())
        assert np.isfinite(reward)
    finally:
        env.close()


@pytest.mark.usefixtures("torch_first")
def test_shipped_goal_embeddings_stay_one_batch_bit_for_bit() -> None:
    from marvl_envs.encoders import get_encoder
    from marvl_envs.reward.vlm import encode_goal_images

    reg = catalog.registry()
    frames = load_fixed_goals(reg.tasks["drawer-open"], reg.camera("drawer-open", "corner2"))
    encoder = get_encoder(TINY, device="cpu")
    batched = encoder.encode_images(np.stack(frames.stages))  # what _encode_goals did for every shipped set
    np.testing.assert_array_equal(encode_goal_images(encoder, list(frames.stages)), batched)


# --- bug 6: a goal set cached for one camera leaves the task's other cameras alone ---------------------------------
def test_a_cached_goal_set_for_one_camera_leaves_the_others_on_the_wheels(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    reg = catalog.registry()
    task, corner2, corner3 = (
        reg.tasks["drawer-open"],
        reg.camera("drawer-open", "corner2"),
        reg.camera("drawer-open", "corner3"),
    )
    wheel = tmp_path / "lib" / "site-packages" / "marvl_envs" / "goals"
    for camera in ("corner2", "corner3"):
        shutil.copytree(goals.goals_dir() / "drawer-open" / camera, wheel / "drawer-open" / camera)
    monkeypatch.setattr(goals, "goals_dir", lambda: wheel)
    monkeypatch.setenv("MARVL_CACHE", str(tmp_path / "cache"))
    # what `marvl goals drawer-open --camera corner2` leaves in the cache: that camera's set only
    black = np.zeros((224, 224, 3), np.uint8)
    frames = GoalFrames(black, (black, black), (5, 10), 2)
    write_goal_set(task, corner2, frames, 0, "test", goals.cache_goals_dir())
    assert not load_fixed_goals(task, corner2).stages[0].any()  # the regenerated set
    shipped = load_fixed_goals(task, corner3, root=wheel).stages[0]
    assert shipped.any()
    np.testing.assert_array_equal(load_fixed_goals(task, corner3).stages[0], shipped)  # was GoalError
    assert goals.goals_root_for(task, "corner3") == wheel
    assert goals.goals_root_for(task, "corner2") == goals.cache_goals_dir()


def test_a_half_written_cached_set_does_not_hide_the_wheels(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    task = catalog.registry().tasks["drawer-open"]
    wheel = tmp_path / "lib" / "site-packages" / "marvl_envs" / "goals"
    monkeypatch.setattr(goals, "goals_dir", lambda: wheel)
    monkeypatch.setenv("MARVL_CACHE", str(tmp_path / "cache"))
    partial = goals.cache_goals_dir() / "drawer-open" / "corner2"
    partial.mkdir(parents=True)
    (partial / goals.FRAMES).write_bytes(goals.frames_bytes([np.zeros((8, 8, 3), np.uint8)]))  # manifest last
    assert goals.goals_root_for(task, "corner2") == wheel


def test_a_user_task_without_goal_sets_is_pointed_at_its_registry_folder(tmp_path: Path) -> None:
    name = unique_name("rr")
    registry = write(tmp_path / "user.toml", task_toml(name))
    marvl_envs.register_file(registry)
    task = catalog.registry().tasks[name]
    assert goals.goals_root_for(task, "corner2") == tmp_path / "goals"  # where `marvl goals --registry` writes
    with pytest.raises(goals.GoalError, match=re.escape(str(tmp_path / "goals" / name / "corner2"))):
        load_fixed_goals(task, catalog.registry().camera(name, "corner2"))


# --- register-time checks ----------------------------------------------------------------------------------------
def test_a_utf8_bom_at_the_start_of_a_registry_file_is_accepted(tmp_path: Path) -> None:
    name = unique_name("rr")
    path = tmp_path / "bom.toml"
    path.write_bytes(b"\xef\xbb\xbf" + task_toml(name).encode())  # what Windows Notepad saves
    assert f"MARVL-{name}-v0" in marvl_envs.register_file(path)


@pytest.mark.parametrize(
    ("spec", "fragment"),
    [
        ("bogus-kind", "unknown backbone kind 'bogus-kind'"),
        ('"openclip:ViT-B-32"', "expected 'openclip:<arch>@"),
        ('"tiny-random:x"', "takes no argument"),
    ],
    ids=["unknown-kind", "openclip-without-weights", "argument-to-tiny"],
)
def test_a_bad_by_backbone_spec_is_refused_at_register_time(tmp_path: Path, spec: str, fragment: str) -> None:
    name = unique_name("rr")
    path = write(tmp_path / "x.toml", task_toml(name, extra=f"[tasks.{name}.reward.by_backbone.{spec}]\nrho = 0.1\n"))
    assert_rejected(path, f"tasks.{name}.reward.by_backbone.", fragment)
    top = write(tmp_path / "top.toml", f"schema = 1\n[reward.by_backbone.{spec}]\nrho = 0.1\n")
    with pytest.raises(RegistryError, match=r"reward\.by_backbone\.") as exc:
        load_file(top)
    assert fragment in str(exc.value) and str(top) in str(exc.value)


def test_valid_by_backbone_specs_register(tmp_path: Path) -> None:
    name = unique_name("rr")
    specs = ["mini", '"mini:/some/weights-dir"', "tiny-random", '"openclip:ViT-B-32@laion2b_s34b_b79k"']
    extra = "".join(f"[tasks.{name}.reward.by_backbone.{spec}]\nrho = 0.1\n" for spec in specs)
    marvl_envs.register_file(write(tmp_path / "x.toml", task_toml(name, extra=extra)))
    assert set(catalog.registry().tasks[name].reward_by_backbone) == {s.strip('"') for s in specs}


NOISE_PNG = png_bytes(np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8))


@pytest.mark.parametrize("content", [b"not a png", NOISE_PNG[:200]], ids=["text", "cut"])
def test_a_goal_file_that_is_no_image_is_refused_at_register_time(tmp_path: Path, content: bytes) -> None:
    (tmp_path / "goal.png").write_bytes(content)
    _, stage1 = shipped_pngs(tmp_path)
    name = unique_name("rr")
    path = write(tmp_path / "x.toml", task_toml(name, goals=("goal.png", str(stage1))))
    assert_rejected(path, f"tasks.{name}.stages[0].goal", str(tmp_path / "goal.png"), "not a readable image")


# --- reward numbers passed to gym.make ---------------------------------------------------------------------------
def test_a_reward_number_given_as_a_string_is_refused_at_make() -> None:
    with pytest.raises(MarvlError, match=r"reward parameter rho='0.1': expected a number \(int or float\), got str"):
        gym.make("MARVL-drawer-open-v0", reward="sparse", rho="0.1")


@pytest.mark.parametrize(
    ("option", "fragment"),
    [
        ({"patience": "4"}, "patience='4': expected an integer, got str"),
        ({"kappa": None}, "kappa=None: expected a number (int or float), got NoneType"),
        ({"alpha": [0.5]}, "alpha=[0.5]: expected a number"),
        ({"calibration_steps": True}, "calibration_steps=True: expected an integer, got a bool"),
    ],
)
def test_reward_numbers_must_be_numbers_of_the_right_kind(option: dict, fragment: str) -> None:
    with pytest.raises(MarvlError) as exc:
        resolve_params({"rho": 0.05}, option)
    assert fragment in str(exc.value)


def test_numpy_and_integral_numbers_still_pass() -> None:
    params = resolve_params({"patience": np.int64(3), "calibration_steps": 50.0, "alpha": np.float32(0.5), "rho": 1})
    assert (params.patience, params.calibration_steps, params.alpha, params.rho) == (3, 50, 0.5, 1.0)
    assert type(params.patience) is int and type(params.rho) is float


def test_a_user_files_top_level_by_backbone_defaults_are_refused_not_dropped(tmp_path):
    """The package's reward.toml declares [reward.by_backbone.mini]; a user file's top-level by_backbone table used
    to be silently ignored (its settings never applied)."""
    import marvl_envs
    from marvl_envs.registry import RegistryError

    path = tmp_path / "by_backbone.toml"
    path.write_text("schema = 1\n[reward.by_backbone.mini]\nstage_threshold = 0.9\n")
    with pytest.raises(RegistryError, match=r"tasks\.<task>\.reward\.by_backbone"):
        marvl_envs.register_file(path)

"""Bad input a new user gives (issue 11): each is refused at once with a message that says what was wrong
and what to do, instead of a hang, a silently wrong reward or a confusing failure later."""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import subprocess
import sys
import textwrap
import threading
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from conftest import REPO, run_fresh_python, unique_name

import marvl_envs
from marvl_envs import catalog, goals
from marvl_envs.cli import main
from marvl_envs.errors import MarvlError, RegistryError, UnknownChoiceError

TINY = "tiny-random"
DRAWER = "MARVL-drawer-open-v0"

pytestmark = pytest.mark.usefixtures("torch_first")


# --- bug 1: a fine-tuned run whose base leads back to itself --------------------------------------------------
def fake_finetuned_run(folder: Path, base: str) -> Path:
    """A finished-looking run folder: checked files, but weights nobody reads before the base is built."""
    from marvl_envs.encoders.finetuned import CHECKSUM_KEY, FORMAT, config_sha256

    folder.mkdir(parents=True)
    weights = b"never loaded: the base backbone is built first"
    (folder / "model.safetensors").write_bytes(weights)
    config = {
        "format": FORMAT,
        "version": 1,
        "base_backbone": base,
        "weights_sha256": hashlib.sha256(weights).hexdigest(),
    }
    config[CHECKSUM_KEY] = config_sha256(config)
    (folder / "config.json").write_text(json.dumps(config, indent=1))
    return folder


def build_error(spec: str) -> BaseException | None:
    """get_encoder(spec) in a thread, so a hang fails the test instead of stalling the suite."""
    from marvl_envs.encoders import get_encoder

    outcome: dict[str, BaseException] = {}

    def build() -> None:
        try:
            get_encoder(spec, device="cpu")
        except BaseException as exc:
            outcome["error"] = exc

    thread = threading.Thread(target=build, daemon=True)
    thread.start()
    thread.join(60)
    assert not thread.is_alive(), f"get_encoder({spec!r}) hung"
    return outcome.get("error")


def test_finetuned_run_that_is_its_own_base_is_refused_not_hung(tmp_path: Path) -> None:
    pytest.importorskip("safetensors")
    from marvl_envs.encoders import BackboneError

    own = tmp_path / "own"
    fake_finetuned_run(own, f"finetuned:{own}")
    error = build_error(f"finetuned:{own}")
    assert isinstance(error, BackboneError) and "its own base" in str(error) and str(own) in str(error)
    # a chain back to itself, one folder named relatively
    a, b = tmp_path / "a", tmp_path / "b"
    fake_finetuned_run(a, f"finetuned:{b}")
    fake_finetuned_run(b, f"finetuned:{os.path.relpath(a)}")
    error = build_error(f"finetuned:{a}")
    assert isinstance(error, BackboneError) and "its own base" in str(error), error
    assert str(a) in str(error) and str(b) in str(error)
    assert build_error(TINY) is None  # the per-thread record of builds in progress is cleared again


def test_finetuned_config_edited_after_the_run_is_refused(tmp_path: Path) -> None:
    from marvl_envs.encoders import BackboneError

    run = fake_finetuned_run(tmp_path / "run", TINY)
    config = json.loads((run / "config.json").read_text())
    config["base_backbone"] = "mini"
    (run / "config.json").write_text(json.dumps(config))
    error = build_error(f"finetuned:{run}")
    assert isinstance(error, BackboneError) and "config_sha256" in str(error) and "edited" in str(error)
    del config["config_sha256"]
    (run / "config.json").write_text(json.dumps(config))
    error = build_error(f"finetuned:{run}")
    assert isinstance(error, BackboneError) and "no config_sha256" in str(error) and "--overwrite" in str(error)


# --- bug 2, and other make options -------------------------------------------------------------------------------
def test_unknown_goal_mode_is_refused_at_make() -> None:
    for reward in ("sparse", "marvl"):  # checked before any model is built, whatever the mode
        with pytest.raises(UnknownChoiceError, match="unknown goal_mode 'bogus'") as exc:
            gym.make(DRAWER, reward=reward, backbone=TINY, goal_mode="bogus")
        assert "episode" in str(exc.value) and "fixed" in str(exc.value)


@pytest.mark.parametrize(
    ("option", "fragment"),
    [
        ({"rho": -1}, "rho=-1"),
        ({"rho": True}, "rho=True"),
        ({"patience": True}, "patience=True"),
        ({"kappa": True}, "kappa=True"),
        ({"alpha": np.True_}, "parameter alpha="),
    ],
    ids=["negative-rho", "bool-rho", "bool-patience", "bool-kappa", "numpy-bool-alpha"],
)
def test_reward_numbers_must_be_numbers_in_range(option: dict, fragment: str) -> None:
    with pytest.raises(MarvlError, match="reward parameter") as exc:
        gym.make(DRAWER, reward="sparse", **option)
    assert fragment in str(exc.value)


def test_terminate_on_success_and_calibration_must_have_their_types() -> None:
    with pytest.raises(MarvlError, match="terminate_on_success='no': expected True or False"):
        gym.make(DRAWER, reward="sparse", terminate_on_success="no")
    with pytest.raises(MarvlError, match="calibration=123: expected the path"):
        gym.make(DRAWER, reward="sparse", calibration=123)


def test_actions_must_be_real_numbers_in_float32_range(make_env) -> None:
    env = make_env(DRAWER)
    env.reset(seed=0)
    for action, fragment in [
        (np.ones(4, dtype=bool), "dtype bool"),
        (["0.1"] * 4, "dtype <U3"),
        (np.full(4, 1j), "dtype complex128"),
        ({"x": 1.0}, "(dict)"),
        ([[0.0, 0.0], [0.0]], "not an array of numbers"),
        (np.array([1e40, 0.0, 0.0, 0.0]), "beyond float32's range at indices [0]"),
    ]:
        with pytest.raises(MarvlError) as exc:
            env.step(action)
        assert fragment in str(exc.value), (action, str(exc.value))
    with pytest.raises(MarvlError, match="non-finite entries at indices \\[1\\]"):
        env.step(np.array([0.0, np.nan, 0.0, 0.0]))
    env.step(np.zeros(4, dtype=np.int64))  # integers are real numbers
    env.step([0.5, -0.5, 0.0, 1.0])


def test_camera_option_conflicting_with_the_ids_camera_is_refused(make_env) -> None:
    with pytest.raises(MarvlError, match="conflicts with the env id's camera 'corner3'") as exc:
        gym.make("MARVL-drawer-open-corner3-v0", reward="sparse", camera="topview")
    assert "MARVL-drawer-open-v0" in str(exc.value)
    with pytest.raises(MarvlError, match="conflicts"):
        gym.make("MARVL-drawer-open-corner3-v0", reward="sparse", camera={"position": [1, 1, 1], "lookat": [0, 0, 0]})
    same = make_env("MARVL-drawer-open-corner3-v0", camera="corner3")
    assert same.unwrapped.camera_name == "corner3"
    assert pickle.loads(pickle.dumps(same.unwrapped)).camera_name == "corner3"
    assert make_env(DRAWER, camera="topview").unwrapped.camera_name == "topview"  # the default id takes any


# --- bug 4 --------------------------------------------------------------------------------------------------------
def test_calibrate_refuses_zero_steps(capsys: pytest.CaptureFixture[str]) -> None:
    from marvl_envs.calibrate import calibrate

    for steps in (0, -5, True):
        with pytest.raises(MarvlError, match=f"steps={steps!r}: calibration needs a whole number of steps >= 1"):
            calibrate(DRAWER, steps=steps, backbone=TINY)
    assert main(["calibrate", DRAWER, "--steps", "0", "--backbone", TINY]) == 2
    assert "steps=0" in capsys.readouterr().err


# --- registry files -----------------------------------------------------------------------------------------------
def user_task(name: str, reward: str = "") -> str:
    """A one-stage reach task seen from corner2, with optional reward tables (TOML)."""
    return "\n".join([
        "schema = 1", f"[tasks.{name}]", 'suite = "metaworld"', 'backend_task = "reach-v3"',
        'instruction = "reach the red target"', 'cameras = ["corner2"]', reward,
        f"[[tasks.{name}.stages]]", 'text = "reach the red target"', 'until = "success > 0.5"', "",
    ])  # fmt: skip


@pytest.mark.parametrize(
    ("reward", "fragment"),
    [
        ("[tasks.NAME.reward]\nquantile = 3.0", "tasks.NAME.reward.quantile: reward parameter quantile=3.0"),
        ('[tasks.NAME.reward]\nmode = "marvel"', "tasks.NAME.reward.mode: expected one of ['marvl'"),
        ("[tasks.NAME.reward.by_backbone.mini]\nrho = -1.0", "tasks.NAME.reward.by_backbone.mini.rho"),
    ],
    ids=["quantile", "mode", "by-backbone-rho"],
)
def test_register_file_refuses_reward_values_make_would_refuse(tmp_path: Path, reward: str, fragment: str) -> None:
    name = unique_name("rel")
    path = tmp_path / "x.toml"
    path.write_text(user_task(name, reward.replace("NAME", name)), encoding="utf-8")
    ids = marvl_envs.ENV_IDS
    with pytest.raises(RegistryError) as exc:
        marvl_envs.register_file(path)
    assert str(path) in str(exc.value) and fragment.replace("NAME", name) in str(exc.value), str(exc.value)
    assert ids == marvl_envs.ENV_IDS


def test_register_file_names_a_non_utf8_file(tmp_path: Path) -> None:
    path = tmp_path / "latin1.toml"
    path.write_bytes(user_task(unique_name("rel")).replace("reach the", "reach the caf\xe9").encode("latin-1"))
    with pytest.raises(RegistryError, match="not UTF-8") as exc:
        marvl_envs.register_file(path)
    assert str(path) in str(exc.value)
    with pytest.raises(RegistryError, match="cannot read the registry file"):
        marvl_envs.register_file(tmp_path)  # a folder


# --- calibration files --------------------------------------------------------------------------------------------
def test_edited_calibration_file_says_what_was_edited(tmp_path: Path) -> None:
    from marvl_envs.reward.calibration import CalibrationCorrupt, CalibrationKey, read_calibration, save_calibration

    path = tmp_path / "c.json"
    save_calibration(path, CalibrationKey("drawer-open", "corner2", TINY, "marvl", {"alpha": 0.8}), [0.2, 0.3], 10)
    rec = json.loads(path.read_text())
    rec["theta"][0] = 0.5
    path.write_text(json.dumps(rec))
    with pytest.raises(CalibrationCorrupt, match="checksum mismatch: its theta, n_steps, extra or created entries"):
        read_calibration(path)
    rec["theta"][0] = 0.2
    rec["key"]["camera"] = "corner3"
    path.write_text(json.dumps(rec))
    with pytest.raises(CalibrationCorrupt, match="its key \\(the setup it was made for\\) was edited"):
        read_calibration(path)


def test_auto_calibration_file_is_keyed_by_the_whole_setup(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    from marvl_envs.calibrate import calibrate

    monkeypatch.setenv("MARVL_CACHE", str(tmp_path))
    default = calibrate(DRAWER, steps=8, backbone=TINY)
    other = calibrate(DRAWER, steps=8, backbone=TINY, alpha=0.5)  # `marvl calibrate --option alpha=0.5`
    assert other != default and default.is_file() and other.is_file()
    for alpha, path in ((None, default), (0.5, other)):
        env = gym.make(DRAWER, backbone=TINY, calibration="auto", **({"alpha": alpha} if alpha else {}))
        try:  # each setup finds its own file (before: the second overwrote the first, then refused as stale)
            theta = json.loads(path.read_text())["theta"]
            env.reset(seed=0)  # the layout `marvl calibrate` measured (its default --seed): chosen at reset
            assert np.array_equal(env.unwrapped.reward_model.calibrator.theta, theta)
        finally:
            env.close()
    env = gym.make(DRAWER, backbone=TINY, calibration="auto", alpha=0.3)
    with pytest.warns(UserWarning, match="no calibration file for this setup") as record:  # a third setup
        env.reset(seed=0)
    env.close()
    assert "params.alpha: 0.8 -> 0.3" in str(record[0].message) and "params.alpha: 0.5 -> 0.3" in str(record[0].message)
    assert env.unwrapped.reward_model.calibrator.theta is None  # online


def test_auto_calibration_still_finds_a_file_under_the_old_name(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path
) -> None:
    from marvl_envs.calibrate import calibrate

    monkeypatch.setenv("MARVL_CACHE", str(tmp_path))
    written = calibrate(DRAWER, steps=8, backbone=TINY)
    legacy = written.rename(written.with_name(written.name.rsplit("--", 1)[0] + ".json"))  # before the digest
    env = gym.make(DRAWER, backbone=TINY, calibration="auto")
    try:
        env.reset(seed=0)
        assert np.array_equal(env.unwrapped.reward_model.calibrator.theta, json.loads(legacy.read_text())["theta"])
    finally:
        env.close()


# --- data collection ----------------------------------------------------------------------------------------------
def test_dead_collect_partials_are_removed_by_the_next_collect(tmp_path: Path) -> None:
    import fcntl

    from marvl_envs.training.finetune.collect import CollectConfig, collect_multiview

    out = tmp_path / "data"
    killed = tmp_path / "data.partial-killed"  # what a SIGKILLed collect leaves: its lock file, unlocked
    (killed / "images").mkdir(parents=True)
    (killed / ".collect.lock").touch()
    old = tmp_path / "data.partial-old"  # an older version's leftover: no lock file, long untouched
    old.mkdir()
    os.utime(old, (0, 0))
    alive = tmp_path / "data.partial-alive"  # a collect still writing: its lock is held
    alive.mkdir()
    fd = os.open(alive / ".collect.lock", os.O_RDWR | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX)
    try:
        collect_multiview(CollectConfig(tasks=("reach",), images=4, views=2, image_size=64), out, progress=False)
        assert not killed.exists() and not old.exists() and alive.is_dir()
        assert (out / "manifest.json").is_file() and not (out / ".collect.lock").exists()
    finally:
        os.close(fd)


# --- command line -------------------------------------------------------------------------------------------------
def test_cli_list_into_a_closed_pipe_is_quiet() -> None:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.Popen(
        [sys.executable, "-m", "marvl_envs.cli", "list", "--ids"], cwd=REPO, env=env,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )  # fmt: skip
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.close()  # `| head -0`: the reader is gone before the first write
    err = proc.stderr.read().decode()
    assert proc.wait(120) == 141 and "Traceback" not in err and "BrokenPipeError" not in err, err


def test_cli_list_unknown_suite(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["list", "--suite", "bogus"]) == 2
    err = capsys.readouterr().err
    assert "unknown suite 'bogus'" in err and "metaworld" in err and "panda" in err


def test_cli_evaluate_missing_model(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["evaluate", str(tmp_path / "missing.zip"), DRAWER]) == 2
    err = capsys.readouterr().err
    assert f"no model file at {tmp_path / 'missing.zip'}" in err and ".zip.zip" not in err


def test_cli_goals_of_a_user_task_go_beside_its_registry_file(tmp_path: Path) -> None:
    name = unique_name("rel")
    registry = tmp_path / "mine.toml"
    registry.write_text(user_task(name), encoding="utf-8")
    marvl_envs.register_file(registry)
    with pytest.raises(goals.GoalError) as exc:  # no goal images yet: told the command that writes them
        gym.make(f"MARVL-{name}-v0", backbone=TINY)
    assert f"`marvl goals {name} --camera corner2 --registry {registry}`" in str(exc.value)
    # what a new shell runs: `marvl goals` registers the file itself, and writes beside it by default
    script = (
        f"from marvl_envs.cli import main; raise SystemExit(main(['goals', {name!r}, '--registry', {str(registry)!r}]))"
    )
    done = run_fresh_python(script)
    assert done.returncode == 0, done.stderr
    assert str(tmp_path / "goals") in done.stdout
    assert (tmp_path / "goals" / name / "corner2" / "manifest.json").is_file()
    env = gym.make(f"MARVL-{name}-v0", backbone=TINY)
    try:
        assert env.reset(seed=0)[1]["goal_source"] == "fixed"
    finally:
        env.close()


def test_goals_are_never_written_into_an_installed_package(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    task = catalog.registry().tasks["drawer-open"]
    assert goals.default_goals_root(task) == goals.goals_dir()  # a source checkout regenerates its own
    installed = tmp_path / "lib" / "site-packages" / "marvl_envs" / "goals"
    (installed / "drawer-open").mkdir(parents=True)
    monkeypatch.setattr(goals, "goals_dir", lambda: installed)
    monkeypatch.setenv("MARVL_CACHE", str(tmp_path / "cache"))
    assert goals.default_goals_root(task) == tmp_path / "cache" / "goals"
    assert goals.goals_root_for(task, "corner2") == installed  # nothing regenerated yet: the wheel's images
    (tmp_path / "cache" / "goals" / "drawer-open" / "corner2").mkdir(parents=True)
    (tmp_path / "cache" / "goals" / "drawer-open" / "corner2" / goals.MANIFEST).write_text("{}")
    assert goals.goals_root_for(task, "corner2") == tmp_path / "cache" / "goals"  # then the regenerated ones


def test_cli_goals_refuses_an_out_folder_inside_an_installed_package(tmp_path: Path, capsys) -> None:
    out = tmp_path / "lib" / "site-packages" / "marvl_envs" / "goals"
    assert main(["goals", "reach", "--out", str(out)]) == 2
    assert "inside an installed package" in capsys.readouterr().err and not out.exists()


# --- rendering set-up ---------------------------------------------------------------------------------------------
def test_mujoco_gl_glfw_without_a_display_fails_at_make() -> None:
    code = textwrap.dedent("""\
        import os
        os.environ["MUJOCO_GL"] = "glfw"
        os.environ.pop("DISPLAY", None); os.environ.pop("WAYLAND_DISPLAY", None)
        import gymnasium as gym, marvl_envs
        try:
            gym.make("MARVL-drawer-open-v0", reward="sparse")
        except marvl_envs.MarvlError as exc:
            print("REFUSED", exc)
        """)
    done = run_fresh_python(code)
    assert "REFUSED MUJOCO_GL='glfw'" in done.stdout and "unset MUJOCO_GL" in done.stdout, done.stdout + done.stderr
    assert "Exception ignored" not in done.stderr, done.stderr


def test_failed_renderer_leaves_no_del_noise() -> None:
    code = textwrap.dedent("""\
        import os
        os.environ["MUJOCO_GL"] = "glfw"
        os.environ["DISPLAY"] = ":99"  # a display that is not there: glfw opens no window, the renderer fails
        import gymnasium as gym, marvl_envs
        env = gym.make("MARVL-drawer-open-v0", reward="sparse", render_mode="rgb_array")
        env.reset(seed=0)
        try:
            env.render()
        except RuntimeError as exc:
            print("FAILED", str(exc)[:60])
        env.close()
        """)
    done = run_fresh_python(code)
    assert "FAILED MuJoCo could not create an offscreen renderer" in done.stdout, done.stdout + done.stderr
    assert "Exception ignored" not in done.stderr, done.stderr


def test_a_closed_vlm_env_is_freed_without_waiting_for_the_garbage_collector():
    """bench/soak.py: make/close cycles grew ~10 MiB each while the env <-> reward cycle waited for a full GC."""
    import gc
    import weakref

    from marvl_envs.env import MarvlEnv

    MarvlEnv("drawer-open", backbone="tiny-random").close()  # the first make imports the simulator (warm-up)
    env = MarvlEnv("drawer-open", backbone="tiny-random")
    env.reset(seed=0)
    env.step(env.action_space.sample())
    gc.collect()
    ref = weakref.ref(env)
    gc.disable()
    try:
        env.close()
        del env
        assert ref() is None, "a closed env must be freed by reference counting alone"
    finally:
        gc.enable()

"""``marvl calibrate`` end to end: the file it writes, envs that load it (or refuse it), ``calibration="auto"``,
and the CLI entry point. Backbone ``tiny-random`` throughout (offline, deterministic)."""

from __future__ import annotations

import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from marvl_envs.calibrate import calibrate, default_calibration_path
from marvl_envs.cli import main
from marvl_envs.reward.calibration import CalibrationCorrupt, CalibrationStale, read_calibration

TINY = "tiny-random"
DRAWER = "MARVL-drawer-open-v0"
STEPS = 30


pytestmark = pytest.mark.usefixtures("torch_first")


@pytest.fixture(scope="module")
def cal_file(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("cal") / "c.json"
    assert calibrate(DRAWER, steps=STEPS, backbone=TINY, out=out) == out
    return out


def first_step(env_id: str = DRAWER, **kwargs):
    env = gym.make(env_id, backbone=TINY, **kwargs)
    try:
        _, reset_info = env.reset(seed=0)
        env.action_space.seed(0)
        step_info = env.step(env.action_space.sample())[4]
        return env.unwrapped, reset_info, step_info
    finally:
        env.close()


def test_calibrate_writes_a_keyed_file(cal_file):
    rec = read_calibration(cal_file)  # format, version, checksum verified
    key = rec["key"]
    assert (key.task, key.camera, key.backbone, key.mode) == ("drawer-open", "corner2", TINY, "marvl")
    params = dict(key.params)
    # image_size "auto": twice the tiny tower's 64 px input
    assert params["alpha"] == 0.8 and params["quantile"] == 0.97 and params["image_size"] == "128x128"
    assert rec["n_steps"] == STEPS and len(rec["theta"]) == 2 and all(np.isfinite(rec["theta"]))
    assert rec["extra"] == {"env_id": DRAWER, "seed": 0}


def test_calibrate_equals_online_calibration_with_the_same_actions(cal_file):
    """The file's theta is what the same env would have calibrated online (same seed, same random actions)."""
    env = gym.make(DRAWER, backbone=TINY, calibration_steps=STEPS)
    try:
        env.action_space.seed(0)
        env.reset(seed=0)
        for _ in range(STEPS):
            env.step(env.action_space.sample())
        online = env.unwrapped.reward_model.calibrator.theta
    finally:
        env.close()
    assert np.array_equal(online, np.asarray(json.loads(cal_file.read_text())["theta"]))


def test_env_starts_calibrated_from_the_file(cal_file):
    theta = json.loads(cal_file.read_text())["theta"]
    base, reset_info, info = first_step(calibration=cal_file)
    assert np.array_equal(base.reward_model.calibrator.theta, theta)
    assert reset_info["theta"] == theta[0]
    assert not info["calibrating"] and info["theta"] == theta[info["stage"]]
    assert info["r_vlm"] > 0.0  # the gate is open from the first step
    _, _, online = first_step()  # without the file: the online window
    assert online["calibrating"] and online["theta"] is None and online["r_vlm"] == 0.0


@pytest.mark.parametrize(
    ("env_id", "kwargs", "field"),
    [
        ("MARVL-drawer-open-corner3-v0", {}, "camera: 'corner2' -> 'corner3'"),
        (DRAWER, {"alpha": 0.5}, "params.alpha: 0.8 -> 0.5"),
        (DRAWER, {"quantile": 0.9}, "params.quantile: 0.97 -> 0.9"),
        (DRAWER, {"backbone": "openclip:marvl-tiny@random"}, "backbone: 'tiny-random' -> 'openclip:marvl-tiny@random'"),
        (DRAWER, {"reward": "tdp+cts"}, "mode: 'marvl' -> 'tdp+cts'"),
        (DRAWER, {"render_quality": "full"}, "params.render_quality: 'fast' -> 'full'"),
        (DRAWER, {"goal_mode": "episode"}, "params.goal_mode: 'fixed' -> 'episode'"),
        ("MARVL-push-v0", {}, "task: 'drawer-open' -> 'push'"),
    ],
    ids=["camera", "alpha", "quantile", "backbone", "mode", "render_quality", "goal_mode", "task"],
)
def test_file_for_another_setup_is_refused_naming_the_field(cal_file, env_id, kwargs, field):
    kwargs = {"backbone": TINY, **kwargs}
    with pytest.raises(CalibrationStale) as exc:
        gym.make(env_id, calibration=cal_file, **kwargs)
    message = str(exc.value)
    assert field in message and str(cal_file) in message and "marvl calibrate" in message


def test_hand_edited_theta_is_refused(cal_file, tmp_path):
    rec = json.loads(cal_file.read_text())
    rec["theta"][0] += 0.01
    edited = tmp_path / "edited.json"
    edited.write_text(json.dumps(rec, indent=2))
    with pytest.raises(CalibrationCorrupt, match="checksum mismatch") as exc:
        gym.make(DRAWER, backbone=TINY, calibration=edited)
    assert str(edited) in str(exc.value)
    truncated = tmp_path / "truncated.json"
    truncated.write_text(cal_file.read_text()[:100])
    with pytest.raises(CalibrationCorrupt, match="not JSON"):
        gym.make(DRAWER, backbone=TINY, calibration=truncated)


def test_auto_finds_the_default_path(monkeypatch, tmp_path):
    monkeypatch.setenv("MARVL_CACHE", str(tmp_path))
    _, _, before = first_step(calibration="auto")  # nothing there yet: online calibration
    assert before["calibrating"] and before["theta"] is None
    written = calibrate(DRAWER, steps=12, backbone=TINY)
    assert written.is_relative_to(tmp_path / "calibration") and written.is_file()
    theta = json.loads(written.read_text())["theta"]
    base, _, info = first_step(calibration="auto")
    assert written == default_calibration_path(base.reward_model.calibration_key())
    assert written.name.startswith(f"drawer-open--corner2--{TINY}--marvl--")
    assert np.array_equal(base.reward_model.calibrator.theta, theta)
    assert not info["calibrating"] and info["theta"] == theta[info["stage"]]
    _, _, other = first_step("MARVL-drawer-open-corner3-v0", calibration="auto")  # another camera: other file
    assert other["calibrating"] and other["theta"] is None


def test_cli_calibrate_writes_the_file(tmp_path, capsys):
    out = tmp_path / "cli.json"
    args = ["calibrate", DRAWER, "--steps", "12", "--backbone", TINY, "--out", str(out), "--seed", "3"]
    assert main(args) == 0
    assert str(out) in capsys.readouterr().out
    rec = read_calibration(out)
    assert rec["n_steps"] == 12 and rec["extra"]["seed"] == 3 and rec["key"].backbone == TINY


def test_cli_calibrate_unknown_id_lists_close_ids(capsys):
    assert main(["calibrate", "MARVL-nope-v0", "--backbone", TINY]) == 2
    err = capsys.readouterr().err
    assert err.startswith("marvl calibrate: error:") and "MARVL-nope-v0" in err
    assert err.count("MARVL-") >= 4  # the unknown id and a few close ones

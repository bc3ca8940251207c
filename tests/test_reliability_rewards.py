"""Rewards must come from the signal, threshold and precision they were measured with (the reliability issue,
round 3, items 1-4). Real simulators and real (offline) encoders."""

from __future__ import annotations

import numpy as np
import pytest

from marvl_envs import catalog
from marvl_envs.compose import make_adapter


def metaworld_adapter(task: str):
    reg = catalog.registry()
    return make_adapter(reg.tasks[task], reg.camera(task, None), (32, 32), "fast", "flat")


@pytest.mark.parametrize("task", ["door-open", "door-close"])
def test_asking_the_scripted_expert_for_an_action_changes_no_signal(task):
    """door-open's expert does ``pos_door[0] -= 0.05`` on the observation it is given, door-close's edits
    obs[4:7] too: given the adapter's own array, they moved tcp_to_obj (and the obj_moved baseline)."""
    sim = metaworld_adapter(task)
    try:
        sim.reset(3, fresh=True)
        before = sim.signals()
        sim.make_oracle()()
        assert sim.signals() == before
    finally:
        sim.close()


def test_door_open_obj_moved_reads_zero_while_the_door_is_still():
    """The reset observation is obj_moved's baseline; the expert's edit of it read +0.05 from the first step."""
    sim = metaworld_adapter("door-open")
    try:
        sim.reset(3, fresh=True)
        sim.make_oracle()()
        sim.step(np.zeros(4, np.float32))  # the arm at rest: the door does not move
        assert sim.signals()["obj_moved"] < 1e-3
    finally:
        sim.close()


# --- item 1: a threshold is used only on the layout it was measured on -----------------------------------------------
TINY = "tiny-random"
DRAWER = "MARVL-drawer-open-v0"


def reset_info(env, seed=None) -> dict:
    return env.reset(seed=seed)[1]


@pytest.fixture
def calibrated_seed_0(monkeypatch, tmp_path):
    """A `marvl calibrate` file for drawer-open's layout drawn by seed 0, in a fresh cache."""
    from marvl_envs.calibrate import calibrate

    monkeypatch.setenv("MARVL_CACHE", str(tmp_path))
    return calibrate(DRAWER, steps=12, backbone=TINY, seed=0)


@pytest.mark.usefixtures("torch_first")
def test_auto_uses_a_file_only_on_the_layout_it_was_made_on(calibrated_seed_0):
    import gymnasium as gym

    from marvl_envs.reward.calibration import read_calibration

    theta = read_calibration(calibrated_seed_0)["theta"]
    env = gym.make(DRAWER, backbone=TINY, calibration="auto", calibration_steps=50)
    try:
        first = reset_info(env, seed=0)
        assert first["theta_source"] == f"file:{calibrated_seed_0}" and first["theta"] == theta[0]
        other = reset_info(env, seed=1)  # another fixed layout: the file's theta does not apply to it
        assert other["theta_source"] == "online" and other["theta"] is None
        assert other["layout"] != first["layout"] and other["layout"].startswith("fixed:")
        step = env.step(env.action_space.sample())[4]
        assert step["calibrating"] and step["r_vlm"] == 0.0 and step["theta_source"] == "online"
        assert reset_info(env)["layout"] == other["layout"]  # an unseeded reset keeps the layout and its threshold
        again = reset_info(env, seed=0)
        assert again["theta_source"] == first["theta_source"] and again["theta"] == theta[0]
    finally:
        env.close()


@pytest.mark.usefixtures("torch_first")
def test_an_explicit_file_is_refused_on_another_layout(calibrated_seed_0):
    import gymnasium as gym

    from marvl_envs.reward.calibration import CalibrationStale

    env = gym.make(DRAWER, backbone=TINY, calibration=calibrated_seed_0)
    try:
        assert reset_info(env, seed=0)["theta_source"] == f"file:{calibrated_seed_0}"
        with pytest.raises(CalibrationStale, match=r"params\.layout: 'fixed:\d+' -> 'fixed:\d+'") as exc:
            env.reset(seed=1)
        assert "--backbone tiny-random --option layout_seed=" in str(exc.value)
    finally:
        env.close()


@pytest.mark.usefixtures("torch_first")
def test_a_file_keyed_fixed_without_its_layout_is_refused_at_make(calibrated_seed_0, tmp_path):
    """Files made before the drawn layout was keyed say only "fixed": their theta may be any layout's."""
    import gymnasium as gym

    from marvl_envs.reward.calibration import CalibrationKey, CalibrationStale, read_calibration, save_calibration

    rec = read_calibration(calibrated_seed_0)
    old_key = CalibrationKey.from_json(rec["key"].to_json() | {"params": dict(rec["key"].params) | {"layout": "fixed"}})
    old = tmp_path / "old.json"
    save_calibration(old, old_key, rec["theta"], n_steps=rec["n_steps"])
    with pytest.raises(CalibrationStale, match="without saying which"):
        gym.make(DRAWER, backbone=TINY, calibration=old)


@pytest.mark.usefixtures("torch_first")
def test_a_vector_env_gives_each_layout_its_own_threshold():
    import gymnasium as gym

    envs = gym.make_vec(DRAWER, num_envs=2, backbone=TINY, calibration_steps=3)
    try:
        envs.reset(seed=[4, 4])
        for _ in range(3):
            envs.step(envs.action_space.sample())
        calibrators = [e.reward_model.calibrator for e in envs.unwrapped.envs]
        assert calibrators[0] is calibrators[1] and calibrators[0].ready  # one layout: one threshold, shared
        envs.reset(seed=[4, 5])
        a, b = (e.reward_model.calibrator for e in envs.unwrapped.envs)
        assert a is calibrators[0] and b is not a and not b.ready  # seed 5's layout is measured on its own
    finally:
        envs.close()


# --- item 3: precision is part of the key ---------------------------------------------------------------------------
@pytest.mark.usefixtures("torch_first")
def test_a_file_made_in_fp32_is_refused_in_bf16(calibrated_seed_0):
    import gymnasium as gym

    from marvl_envs.reward.calibration import CalibrationStale

    with pytest.raises(CalibrationStale, match=r"params\.precision: '<missing>' -> 'bf16'") as exc:
        gym.make(DRAWER, backbone=TINY, precision="bf16", calibration=calibrated_seed_0)
    assert "--option precision=bf16" in str(exc.value)
    env = gym.make(DRAWER, backbone=TINY, precision="bf16", calibration="auto")  # auto: no file for bf16, online
    try:
        assert reset_info(env, seed=0)["theta_source"] == "online"
    finally:
        env.close()


# --- pickling keeps the fixed layout --------------------------------------------------------------------------------
@pytest.mark.parametrize("how", ["deepcopy", "pickle"])
def test_a_copied_env_keeps_its_fixed_layout(how):
    import copy
    import pickle

    import gymnasium as gym

    env = gym.make(DRAWER, reward="sparse").unwrapped
    try:
        env.reset(seed=7)
        twin = copy.deepcopy(env) if how == "deepcopy" else pickle.loads(pickle.dumps(env))
        try:
            assert np.array_equal(twin.reset()[0], env.reset()[0])
            assert twin.episode_seed == env.episode_seed
        finally:
            twin.close()
    finally:
        env.close()


# --- item 4: a thread budget for encodes -----------------------------------------------------------------------------
def threads_seen_by_the_tower(encoder, tower) -> list[int]:
    import torch

    seen: list[int] = []
    handle = tower.register_forward_hook(lambda *_: seen.append(torch.get_num_threads()))
    try:
        encoder.encode_images(np.zeros((2, 64, 64, 3), np.uint8))
    finally:
        handle.remove()
    return seen


@pytest.mark.usefixtures("torch_first")
def test_encodes_run_on_their_thread_budget_and_restore_torchs(monkeypatch):
    """torch's process-wide count (one per core, or whatever the learner set) is not what an encode runs on:
    on a busy machine it made one frame 10-100x slower."""
    import torch

    from marvl_envs.encoders.openclip import OpenClipEncoder
    from marvl_envs.encoders.tiny import TinyRandomEncoder

    monkeypatch.delenv("MARVL_ENCODER_THREADS", raising=False)
    encoder = TinyRandomEncoder()
    assert isinstance(encoder, OpenClipEncoder) and encoder.threads == 1  # the default budget
    torch.set_num_threads(2)
    assert threads_seen_by_the_tower(encoder, encoder.model.visual) == [1]
    assert torch.get_num_threads() == 2  # restored after the call
    encoder.threads = None  # torch's own count
    assert threads_seen_by_the_tower(encoder, encoder.model.visual) == [2]
    monkeypatch.setenv("MARVL_ENCODER_THREADS", "torch")
    assert TinyRandomEncoder().threads is None
    monkeypatch.setenv("MARVL_ENCODER_THREADS", "2")
    assert TinyRandomEncoder().threads == 2


@pytest.mark.parametrize("bad", ["0", "-1", "two", "1.5"])
def test_a_bad_thread_budget_is_refused_naming_the_variable(monkeypatch, bad):
    from marvl_envs.encoders.torch_base import encoder_threads_from_env
    from marvl_envs.errors import MarvlError

    monkeypatch.setenv("MARVL_ENCODER_THREADS", bad)
    with pytest.raises(MarvlError, match="MARVL_ENCODER_THREADS"):
        encoder_threads_from_env()


@pytest.mark.parametrize("bad", ["2", True, 1.0])
def test_sb3_vec_env_refuses_a_num_workers_that_is_not_an_integer(bad):
    from marvl_envs.errors import MarvlError
    from marvl_envs.sb3 import make_sb3_vec_env

    with pytest.raises(MarvlError, match="num_workers must be an integer"):
        make_sb3_vec_env("MARVL-reach-v0", n_envs=2, num_workers=bad, reward="sparse")


@pytest.mark.parametrize("content", ['{"weights": [1, 2]}', "name,value\n", b"\x89PNG\r\n\x1a\n\x00\xff"])
def test_a_file_that_is_not_a_calibration_file_is_not_called_corrupt(tmp_path, content):
    """Someone else's file given as calibration=: say what it is not, never "delete it"."""
    from marvl_envs.reward.calibration import CalibrationCorrupt, read_calibration

    path = tmp_path / "other"
    path.write_bytes(content if isinstance(content, bytes) else content.encode())
    with pytest.raises(CalibrationCorrupt, match="is not a `marvl calibrate` file") as exc:
        read_calibration(path, "MARVL-reach-v0")
    assert "delete" not in str(exc.value)
    with pytest.raises(CalibrationCorrupt, match="it is a directory"):
        read_calibration(tmp_path)


@pytest.mark.usefixtures("torch_first")
def test_the_demo_calibrates_on_the_layout_it_shows():
    """`marvl demo` calibrates CTS on random actions first; on another layout than its rollout's, the rollout
    would now (rightly) calibrate anew and show a gated reward of 0 throughout."""
    from marvl_envs.demo import rollout

    run = rollout(DRAWER, 0, reward="marvl", backbone=TINY, calibration_steps=20)
    try:
        records = run["records"]
        assert not any(r["calibrating"] for r in records) and all(r["theta"] is not None for r in records)
        assert {r["theta_source"] for r in records} == {"online"}
    finally:
        run["env"].close()

"""Reward evaluation harness: metric functions on hand-built sequences, pipeline parity with the env, a small run."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest

import marvl_envs  # noqa: F401  (registers the ids)
from marvl_envs.errors import MarvlError
from marvl_envs.training.evaluation import evaluate_reward, summary_table
from marvl_envs.training.evaluation import metrics as M


# --- metrics -----------------------------------------------------------------------------------------------------
def test_time_progress_is_step_over_first_success_then_one() -> None:
    np.testing.assert_allclose(M.time_progress(6, 4), [0.25, 0.5, 0.75, 1.0, 1.0, 1.0])
    assert M.time_progress(6, None) is None


def test_monotone_reward_has_spearman_one_and_no_drops() -> None:
    progress = M.time_progress(20, 15)
    assert progress is not None
    reward = np.sqrt(progress)  # same ranks as progress, ties included
    assert M.spearman(reward, progress) == pytest.approx(1.0)
    assert M.drop_fraction(reward, progress) == 0.0
    strictly = np.linspace(0.1, 0.2, 15)
    assert M.spearman(strictly, np.arange(15.0)) == pytest.approx(1.0)


def test_reversed_reward_has_spearman_minus_one_and_always_drops() -> None:
    progress = np.arange(10.0)
    reward = -(np.linspace(0, 3, 10) ** 2)
    assert M.spearman(reward, progress) == pytest.approx(-1.0)
    assert M.drop_fraction(reward, progress) == 1.0


def test_spearman_conventions() -> None:
    assert M.spearman(np.zeros(8), np.arange(8.0)) == 0.0  # flat reward: no signal, not NaN
    assert math.isnan(M.spearman(np.arange(8.0), np.ones(8)))  # flat progress: undefined


def test_drop_fraction_counts_only_steps_where_progress_rises() -> None:
    reward = [0.0, 1.0, 0.5, 2.0, 1.5]
    progress = [0.0, 1.0, 2.0, 3.0, 3.0]  # rises on steps 1-3; the last drop is on a plateau
    assert M.drop_fraction(reward, progress) == pytest.approx(1 / 3)


def test_false_positive_rate_of_a_known_sequence() -> None:
    dense = [1.0, 0.5, 2.0, 1.0, 0.8]
    success = [False, False, False, False, True]
    mask = M.no_progress_mask(dense, success)
    assert mask.tolist() == [True, True, False, True, False]  # above start or success = progress
    values = [0.9, 0.2, 0.99, 0.6, 0.7]
    assert M.false_positive_rate(values, mask) == pytest.approx(2 / 3)
    assert M.false_positive_rate([0.5, 0.5], [True, True]) == 0.0  # strictly above 0.5


def test_switch_variation() -> None:
    fixed = np.sin(np.linspace(0, 3, 30))
    same = M.switch_variation(fixed.copy(), fixed)
    assert same["mean_abs_diff"] == 0.0 and same["max_abs_diff"] == 0.0 and same["relative"] == 0.0
    assert same["correlation"] == 1.0
    shifted = M.switch_variation(fixed + 0.1, fixed)
    assert shifted["mean_abs_diff"] == pytest.approx(0.1)
    assert shifted["relative"] == pytest.approx(0.1 / np.ptp(fixed))
    assert shifted["correlation"] == pytest.approx(1.0)
    assert M.switch_variation(-fixed, fixed)["correlation"] == pytest.approx(-1.0)


def test_top1_accuracy_both_directions() -> None:
    acc = M.top1_accuracy([[0.9, 0.1], [0.8, 0.3]])
    assert acc == {"image_to_text": 0.5, "text_to_image": 1.0}


# --- the harness's pipelines give the env's reward ----------------------------------------------------------------
# multi- and single-stage embeddings, both gated; the state modes replay the recorded signals, gated and not
@pytest.mark.parametrize("mode", ["marvl", "tdp+cts", "marvl-state", "progress"])
def test_replayed_pipeline_matches_the_env_reward(mode: str) -> None:
    import gymnasium as gym

    from marvl_envs import catalog
    from marvl_envs.encoders import get_encoder
    from marvl_envs.reward.gating import OnlineCalibrator
    from marvl_envs.training.evaluation.rollouts import CameraReward, run_episode

    env: Any = gym.make("MARVL-reach-v0", reward=mode, backbone="tiny-random", calibration_steps=8)
    base = env.unwrapped
    encoder = get_encoder("tiny-random")
    cam = catalog.registry().camera("reach", None)
    ours = CameraReward(encoder, base.task_spec, cam, [mode], base.params)
    cal = run_episode(base, encoder, 7, "random", lambda t: [cam], 8)
    ours.calibrate([cal])
    theta = ours.theta(mode)
    assert theta is not None
    env.reset(seed=100)  # a new fixed layout: it gets its threshold at this reset, so ours is set after it
    if base.state_reward is not None:
        base.state_reward.calibrator = OnlineCalibrator.from_theta(theta)
    else:
        base.reward_model.pipeline.calibrator = OnlineCalibrator.from_theta(theta)
    oracle = base.sim.make_oracle()
    env_rewards = [env.step(oracle())[4]["r_vlm"] for _ in range(25)]
    ep = run_episode(base, encoder, 100, "oracle", lambda t: [cam], 25)
    np.testing.assert_allclose(ours.curve(mode, ours.inputs(mode, ep)).r_vlm, env_rewards, atol=1e-6)
    assert np.ptp(env_rewards) > 0  # the expert's reward moves: the comparison is not of two flat lines
    env.close()


# --- a small end-to-end run ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def small_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path]:
    out = tmp_path_factory.mktemp("eval")
    result = evaluate_reward(
        "tiny-random",
        ["reach"],
        ["corner2", "corner3"],
        [100],
        out,
        calibration_steps=30,
        random_steps=30,
        held_out_cameras=["corner3"],
        progress=False,
    )
    return result, out


def _numbers(obj: Any) -> list[float]:
    if isinstance(obj, dict):
        return [x for v in obj.values() for x in _numbers(v)]
    if isinstance(obj, list):
        return [x for v in obj for x in _numbers(v)]
    return [float(obj)] if isinstance(obj, int | float) and not isinstance(obj, bool) else []


def test_small_run_writes_eval_json_and_figures(small_run: tuple[dict[str, Any], Path]) -> None:
    _, out = small_run
    data = json.loads((out / "eval.json").read_text())
    for key in ("backbone", "tasks", "cameras", "seeds", "modes", "versions", "per_task", "separability", "summary"):
        assert key in data
    assert data["backbone"] == "tiny-random" and data["seeds"] == [100] and data["cameras"] == ["corner2", "corner3"]
    assert "numpy" in data["versions"] and "scipy" in data["versions"]
    assert all(math.isfinite(x) for x in _numbers(data))  # NaN is written as null, never as NaN
    for name in ("curves-reach.png", "switch-reach.png", "spearman.png", "similarity-corner2.png"):
        assert (out / name).stat().st_size > 1000, name


def test_small_run_numbers_are_in_range(small_run: tuple[dict[str, Any], Path]) -> None:
    result, _ = small_run
    task = result["per_task"]["reach"]
    (oracle_ep,) = task["episodes"]["oracle"]
    assert oracle_ep["first_success"] is not None
    assert task["frame_size"] == [224, 224]  # the suite's frame by default
    assert oracle_ep["steps"] == oracle_ep["first_success"] + 10  # first success + 10 steps
    for cam in ("corner2", "corner3"):
        res = task["cameras"][cam]
        assert res["held_out"] == (cam == "corner3")
        for mode in [*result["modes"], "dense"]:
            o = res["oracle"][mode]
            for key in ("spearman_time", "spearman_dense"):
                assert -1.0 <= o[key] <= 1.0, (cam, mode, key)
            assert 0.0 <= o["drop_fraction_time"] <= 1.0
            fpr = res["random"][mode]["false_positive_rate"]
            assert fpr is None or math.isnan(fpr) or 0.0 <= fpr <= 1.0
        # the backend's dense reward of the expert rises with time: catches a misaligned or reversed progress
        assert res["oracle"]["dense"]["spearman_time"] > 0.9
        for mode in ("tdp+cts", "marvl"):
            assert res["theta"][mode] is not None and res["random"][mode]["above_theta_rate"] == pytest.approx(
                res["random"][mode]["false_positive_rate"]
            )
    trace = task["traces"]["corner2"]
    assert trace["switch_cameras"][:6] == ["corner2"] * 5 + ["corner"]  # every 5 steps, from the fixed camera
    for curve in trace["modes"].values():  # same camera for the first 5 steps: identical rewards there
        np.testing.assert_allclose(curve["r_switch"][:5], curve["r_vlm"][:5])
        assert curve["r_switch"] != curve["r_vlm"]


def test_summary_table_has_tasks_modes_and_held_out_row(small_run: tuple[dict[str, Any], Path]) -> None:
    result, out = small_run
    table = summary_table(result)
    lines = table.splitlines()
    assert lines[0].startswith("| task (corner2) |") and all(m in lines[0] for m in [*result["modes"], "dense"])
    assert any(line.startswith("| reach |") for line in lines)
    assert any(line.startswith("| **mean** |") for line in lines)
    assert any("held-out camera (corner3)" in line for line in lines)
    assert summary_table(json.loads((out / "eval.json").read_text())) == table  # works on the saved file


def test_bad_arguments_fail_fast(tmp_path: Path) -> None:
    with pytest.raises(MarvlError, match="overlap"):
        evaluate_reward("tiny-random", ["reach"], None, [1_000_000], tmp_path)
    with pytest.raises(MarvlError, match="sparse"):
        evaluate_reward("tiny-random", ["reach"], None, [100], tmp_path, modes=["sparse"])


def test_render_quality_reaches_the_envs(tmp_path: Path) -> None:
    # `marvl eval-reward --render-quality decimated` scores the frames of that render, so a bad value must
    # reach the env and be refused there by name (not silently scored on the default render)
    with pytest.raises(MarvlError, match="render_quality"):
        evaluate_reward("tiny-random", ["reach"], None, [100], tmp_path, render_quality="nope", progress=False)


def test_image_size_auto_scores_the_rl_envs_frame(tmp_path: Path) -> None:
    # the frame an RL env with this backbone renders (image_size="auto": twice tiny-random's 64 px input)
    result = evaluate_reward(
        "tiny-random", ["reach"], ["corner2"], [100], tmp_path, calibration_steps=10, random_steps=10,
        held_out_cameras=[], image_size="auto", figures=False, progress=False,
    )  # fmt: skip
    env = gym.make("MARVL-reach-v0", backbone="tiny-random", calibration_steps=1)
    try:
        assert result["per_task"]["reach"]["frame_size"] == list(env.unwrapped.image_size) == [128, 128]
    finally:
        env.close()
    assert result["image_size"] == "auto"
    for bad in (0, "big"):
        with pytest.raises(MarvlError, match="image_size"):
            evaluate_reward("tiny-random", ["reach"], None, [100], tmp_path, image_size=bad, progress=False)


def test_eval_reward_cli_reads_a_side_or_auto_and_refuses_the_rest(capsys: pytest.CaptureFixture[str]) -> None:
    from marvl_envs.cli import build_parser

    parser = build_parser()
    assert parser.parse_args(["eval-reward", "--image-size", "auto"]).image_size == "auto"
    assert parser.parse_args(["eval-reward", "--image-size", "128"]).image_size == 128
    for bad in ("0", "12px"):
        with pytest.raises(SystemExit):
            parser.parse_args(["eval-reward", "--image-size", bad])
        assert f"{bad!r}: expected a side in pixels" in capsys.readouterr().err

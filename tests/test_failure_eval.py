"""Failure-aware reward evaluation: the new metrics on hand-built arrays, the failure rollouts, a small run."""

from __future__ import annotations

import json
import math
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pytest

import marvl_envs  # noqa: F401  (registers the ids)
from marvl_envs.errors import MarvlError
from marvl_envs.training.evaluation import evaluate_reward
from marvl_envs.training.evaluation import failures as F
from marvl_envs.training.evaluation import metrics as M
from marvl_envs.training.evaluation.rollouts import Curve, Episode


# --- metrics on hand-built arrays ----------------------------------------------------------------------------------
def test_video_voc_of_rising_falling_and_flat_rewards() -> None:
    assert M.video_voc([0.1, 0.2, 0.4, 0.9]) == pytest.approx(1.0)
    assert M.video_voc([0.9, 0.4, 0.2, 0.1]) == pytest.approx(-1.0)  # a reversed video of a good reward
    assert M.video_voc(np.full(6, 0.7)) == 0.0  # a static video scored frame by frame: flat


def test_hover_gate_is_the_ratio_of_means() -> None:
    assert M.hover_gate([0.1, 0.3], [0.8, 1.0]) == pytest.approx(0.2 / 0.9)
    assert M.hover_gate([0.9, 1.0], [0.9, 1.0]) == pytest.approx(1.0)  # hovering pays as much as finishing
    assert math.isnan(M.hover_gate([], [1.0]))
    assert math.isnan(M.hover_gate([0.5], [0.0, 0.0]))  # nothing paid once done: undefined


def test_saturation_ratio_uses_the_episode_range() -> None:
    reward = np.array([0.0, 0.2, 0.5, 0.96, 1.0, 1.0])
    assert M.saturation_step(reward) == 4  # 0.96 >= 0 + 0.95 * (1 - 0)
    assert M.saturation_ratio(reward, first_success=5) == pytest.approx(4 / 5)
    assert M.saturation_ratio(reward + 10.0, first_success=5) == pytest.approx(4 / 5)  # offsets do not matter
    assert M.saturation_ratio(reward, first_success=2) == pytest.approx(2.0)  # saturates after success
    assert math.isnan(M.saturation_ratio(np.ones(5), 3))  # flat: undefined
    assert math.isnan(M.saturation_ratio(reward, None))  # no success


def test_kendall_order_by_hand() -> None:
    ranks = [0, 1, 2, 3]
    assert M.kendall_order([1.0, 2.0, 3.0, 4.0], ranks) == pytest.approx(1.0)
    assert M.kendall_order([4.0, 3.0, 2.0, 1.0], ranks) == pytest.approx(-1.0)
    # pairs: (0,1)+ (0,2)+ (0,3)+ (1,2)- (1,3)+ (2,3)+ -> (5 - 1) / 6
    assert M.kendall_order([0.1, 0.3, 0.2, 0.4], ranks) == pytest.approx(4 / 6)
    # tied ranks (two episodes per kind): 4 concordant of 6 pairs, 2 tied in rank -> tau-b 4 / sqrt(4 * 6)
    assert M.kendall_order([1.0, 2.0, 3.0, 4.0], [0, 0, 1, 1]) == pytest.approx(4 / math.sqrt(24))
    assert M.kendall_order([0.5] * 4, ranks) == 0.0  # a flat reward ranks nothing
    assert math.isnan(M.kendall_order([1.0, 2.0], [3, 3]))  # one kind only


def test_average_precision_by_hand() -> None:
    # ranked 1, 0, 1, 0: precision 1 at recall 0.5, 2/3 at recall 1
    assert M.average_precision([0.9, 0.8, 0.7, 0.6], [1, 0, 1, 0]) == pytest.approx(0.5 * 1 + 0.5 * 2 / 3)
    # a tie is one threshold: at 0.5 both frames come in together (2 of 3 positive)
    assert M.average_precision([0.9, 0.5, 0.5, 0.1], [1, 1, 0, 0]) == pytest.approx(0.5 + 0.5 * 2 / 3)
    assert M.average_precision([0.1, 0.2, 0.3], [0, 0, 1]) == pytest.approx(1.0)
    assert M.average_precision([0.3, 0.2, 0.1], [0, 0, 1]) == pytest.approx(1 / 3)
    assert math.isnan(M.average_precision([0.3, 0.2], [0, 0]))


def test_average_precision_matches_scikit_learn() -> None:
    metrics = pytest.importorskip("sklearn.metrics")
    rng = np.random.default_rng(0)
    for _ in range(5):
        labels = rng.random(200) < 0.3
        scores = np.round(rng.random(200) + 0.5 * labels, 2)  # rounded: ties included
        assert M.average_precision(scores, labels) == pytest.approx(metrics.average_precision_score(labels, scores))


def test_stage_advance_precision_and_recall_by_hand() -> None:
    stage = [0, 0, 0, 1, 1, 1, 2, 2]
    after = [0, 0, 1, 1, 1, 2, 2, 2]  # out of 0 after step 3, out of 1 after 6
    holds = np.zeros((8, 3), dtype=bool)
    holds[2, 0] = True  # stage 0's condition holds at step 3 only: that advance is right
    holds[6:, 1] = True  # stage 1's from step 7: the advance after step 6 came too early
    counts = M.stage_advance_counts(stage, after, holds)
    assert counts == [  # lags: the advance after step 3 when the condition first held at step 3; after 6 vs 7
        {"advances": 1, "correct": 1, "reached": 1, "recalled": 1, "lags": [0]},
        {"advances": 1, "correct": 0, "reached": 1, "recalled": 0, "lags": [-1]},
    ]
    pooled = M.precision_recall([counts])
    assert (pooled["precision"], pooled["recall"], pooled["median_lag"]) == (0.5, 0.5, -0.5)
    never = M.precision_recall([M.stage_advance_counts([0, 0], [0, 0], np.zeros((2, 2), bool))])
    assert math.isnan(never["precision"]) and math.isnan(never["recall"]) and math.isnan(never["median_lag"])
    # a lookahead tracker jumps 0 -> 2 after step 2: one advance out of stage 0 and one out of stage 1
    holds = np.zeros((4, 3), dtype=bool)
    holds[1, 0] = True  # stage 0's condition held at step 2, stage 1's never: the jump out of 1 is wrong
    jump = M.stage_advance_counts([0, 0, 2, 2], [0, 2, 2, 2], holds)
    assert [(c["advances"], c["correct"], c["reached"]) for c in jump] == [(1, 1, 1), (1, 0, 0)]


# --- per-mode scoring on hand-built curves -------------------------------------------------------------------------
def _episode(policy: str, holds_final: list[bool], **meta: Any) -> Episode:
    n = len(holds_final)
    holds = np.zeros((n, 2), dtype=bool)
    holds[:, 1] = holds_final
    return Episode(1, policy, np.arange(n, dtype=float), holds[:, 1].copy(), {}, holds=holds, meta=dict(meta))


def _curve(stage_scores: list[float], multi_stage: bool = True) -> Curve:
    """A curve whose frames score ``stage_scores`` against the last stage (and 0 against stage 0)."""
    n = len(stage_scores)
    z = np.zeros(n)
    last = np.asarray(stage_scores, dtype=float)
    scores = np.stack([z, last], axis=1) if multi_stage else last[:, None]
    return Curve(z, z, z, z.astype(int), z.astype(bool), z, scores)


def test_hover_gate_reads_the_hovered_stage_after_the_freeze() -> None:
    reward: Any = SimpleNamespace(theta=lambda mode: np.array([0.5, 0.5]), params=SimpleNamespace(kappa=1e6))
    task: Any = SimpleNamespace(stages=[None, None])
    expert = _episode("oracle", [False, False, False, False, True, True])
    hover = _episode("hover", [False, False, False, False, False, True], stage=0, freeze_step=2)
    episodes = {"expert": [expert], "hover": [hover]}
    # gated (CTS with a near-step gate at 0.5): done frames pay 1; after the freeze (steps 3..6) the hover pays
    # 1, 0, 0 and its last step is excluded (the stage's condition held there: not hovering any more)
    curves = F.KindCurves({"expert": [_curve([0, 0, 0, 0, 1, 1])], "hover": [_curve([0, 0, 1, 0, 0, 1])]}, [], [])
    gated = F.hover_gates(reward, "marvl", task, curves, episodes)
    assert gated == {1: {"gate": pytest.approx(1 / 3), "hovering": pytest.approx(1 / 3), "done": 1.0}}
    # ungated: the score scaled by its range over the expert's frames ([0, 2] here), then the same ratio
    scaled = F.KindCurves({"expert": [_curve([0, 0, 0, 0, 2, 2])], "hover": [_curve([0, 0, 1, 1, 1, 2])]}, [], [])
    assert F.hover_gates(reward, "marvl-no-cts", task, scaled, episodes)[1]["gate"] == pytest.approx(0.5)
    # single-stage modes: one stage, ended by the final condition (the same condition here: the same gate)
    single = F.KindCurves(
        {"expert": [_curve([0, 0, 0, 0, 1, 1], False)], "hover": [_curve([0, 0, 1, 0, 0, 1], False)]}, [], []
    )
    assert F.hover_gates(reward, "tdp+cts", task, single, episodes)[1]["gate"] == pytest.approx(1 / 3)
    # the dense reference: dense = step index - 1 here; hovering steps 3..5 (dense 2, 3, 4), done steps 5, 6
    assert F.dense_hover_gates(episodes)[1] == {"gate": pytest.approx(3.0 / 4.5), "hovering": 3.0, "done": 4.5}


def test_kind_means_use_the_experts_horizon_and_rank_the_kinds() -> None:
    expert = _episode("oracle", [False, False, True])
    hover = _episode("hover", [False] * 6, stage=0, freeze_step=1)
    episodes = {"expert": [expert], "hover": [hover]}
    rewards = {"expert": [np.array([0.2, 0.6, 1.0])], "hover": [np.array([0.1, 0.2, 0.3, 9.0, 9.0, 9.0])]}
    means = F.kind_means(rewards, episodes)
    assert means == {"expert": [pytest.approx(0.6)], "hover": [pytest.approx(0.2)]}  # first 3 steps only
    assert F.kendall_of(means) == pytest.approx(1.0)


def test_reversed_and_static_sequences() -> None:
    seq = np.arange(12.0).reshape(4, 3)
    np.testing.assert_array_equal(F.reversed_sequence(seq), seq[::-1])
    static = F.static_sequence(seq)
    assert static.shape == seq.shape and (static == seq[0]).all()


@pytest.mark.parametrize("lookahead", [0, 2])
def test_tracker_replay_is_the_pipelines_tracker(lookahead: int) -> None:
    from marvl_envs.reward.modes import MODES, RewardParams
    from marvl_envs.reward.pipeline import RewardPipeline, StageEmbeddings

    rng = np.random.default_rng(3)
    goals = rng.normal(size=(3, 8))
    # frames drift from noise to goal 0, then to goal 1: the tracker must advance twice, with or without lookahead
    path = [rng.normal(size=8) for _ in range(3)] + [goals[0] + 0.01 * rng.normal(size=8) for _ in range(6)]
    path += [goals[1] + 0.01 * rng.normal(size=8) for _ in range(6)]
    seq = np.stack(path)
    params = RewardParams(stage_threshold=0.99, patience=2, stage_lookahead=lookahead)
    pipeline = RewardPipeline(MODES["marvl-no-cts"], params, StageEmbeddings(goals, goals, rng.normal(size=8)))
    pipeline.reset(seq[0])
    diags = [pipeline.step(row)[1] for row in seq[1:]]
    stage, after = F.tracker_replay(goals, seq, params.stage_threshold, params.patience, lookahead)
    assert stage.tolist() == [d["stage"] for d in diags]
    assert after.tolist() == [d["next_stage"] for d in diags]
    assert (after != stage).sum() == 2


def test_tracker_replay_with_lookahead_skips_to_the_goal_it_sees() -> None:
    from marvl_envs.reward.modes import MODES, RewardParams
    from marvl_envs.reward.pipeline import RewardPipeline, StageEmbeddings

    rng = np.random.default_rng(4)
    goals = rng.normal(size=(3, 8))
    # a reversed video: the final goal from the first frame on; the paper's tracker waits in stage 0
    seq = np.stack([goals[2] + 0.01 * rng.normal(size=8) for _ in range(6)])
    params = RewardParams(stage_threshold=0.99, patience=2, stage_lookahead=2)
    pipeline = RewardPipeline(MODES["marvl-no-cts"], params, StageEmbeddings(goals, goals, rng.normal(size=8)))
    pipeline.reset(seq[0])
    diags = [pipeline.step(row)[1] for row in seq[1:]]
    _, after = F.tracker_replay(goals, seq, 0.99, 2, lookahead=2)
    assert after.tolist() == [d["next_stage"] for d in diags] == [0, 2, 2, 2, 2]
    assert F.tracker_replay(goals, seq, 0.99, 2)[1].tolist() == [0, 0, 0, 0, 0]


def test_failure_kinds_are_parsed_and_checked() -> None:
    assert F.parse_kinds(["all"]) == F.KINDS
    assert F.parse_kinds(["none"]) == ()
    assert F.parse_kinds(["static", "hover"]) == ("hover", "static")  # in KINDS order
    with pytest.raises(MarvlError, match="failure kind"):
        F.parse_kinds(["hovering"])
    with pytest.raises(MarvlError, match="noise"):
        F.FailureConfig(sigmas=(0.0,))
    with pytest.raises(MarvlError, match="hover_steps"):
        F.FailureConfig(hover_steps=0)


# --- rollouts ------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def reach_rollouts() -> tuple[Episode, dict[str, list[Episode]]]:
    """The expert and its failure rollouts on reach, physics only (no camera: nothing rendered or encoded)."""
    from marvl_envs.env import MarvlEnv
    from marvl_envs.training.evaluation.rollouts import run_episode

    env = MarvlEnv("reach", reward="sparse")
    try:
        expert = run_episode(env, None, 100, "oracle", lambda t: [], env.max_episode_steps, 10)
        config = F.FailureConfig(kinds=("noisy", "hover", "stop-short"), sigmas=(0.5,), hover_steps=15)
        rolled = F.failure_rollouts(env, None, [expert], [], config, lambda: None)
        again = F.failure_rollouts(env, None, [expert], [], config, lambda: None)
    finally:
        env.close()
    assert [e.n_steps for k in rolled for e in rolled[k]] == [e.n_steps for k in again for e in again[k]]
    np.testing.assert_array_equal(rolled["noisy"][0].dense, again["noisy"][0].dense)  # seeded noise
    return expert, rolled


def test_hover_replays_the_expert_then_stalls(reach_rollouts: tuple[Episode, dict[str, list[Episode]]]) -> None:
    expert, rolled = reach_rollouts
    assert expert.first_success is not None
    (hover,) = rolled["hover"]  # reach has two stages: one hover kind
    freeze = hover.meta["freeze_step"]
    assert freeze == expert.first_hold(0) and hover.meta["stage"] == 0
    np.testing.assert_allclose(hover.dense[:freeze], expert.dense[:freeze])  # the replay is the expert
    assert hover.holds[freeze - 1, 0] and not hover.holds[: freeze - 1, 0].any()
    assert (hover.actions[freeze:] == 0).all()
    assert hover.n_steps == max(freeze + 15, expert.n_steps)


def test_stop_short_never_reaches_the_final_condition(reach_rollouts: tuple[Episode, dict[str, list[Episode]]]) -> None:
    expert, rolled = reach_rollouts
    (stop,) = rolled["stop-short"]
    final = expert.first_hold(1)
    assert final is not None
    assert stop.meta["stop_step"] == final - 1 - stop.meta["backed_off"] >= 0
    assert not stop.holds[:, 1].any() and stop.first_success is None
    np.testing.assert_allclose(stop.dense[: stop.meta["stop_step"]], expert.dense[: stop.meta["stop_step"]])


def test_noisy_expert_runs_at_least_the_experts_length(
    reach_rollouts: tuple[Episode, dict[str, list[Episode]]],
) -> None:
    expert, rolled = reach_rollouts
    (noisy,) = rolled["noisy"]
    assert noisy.meta["sigma"] == 0.5
    assert expert.n_steps <= noisy.n_steps <= expert.n_steps + 15
    assert not np.allclose(noisy.actions[: expert.n_steps], expert.actions)
    assert np.abs(noisy.actions).max() <= 1.0  # clipped to the action space


# --- a small end-to-end run ----------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def failure_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], Path]:
    out = tmp_path_factory.mktemp("failures")
    result = evaluate_reward(
        "tiny-random", ["reach"], ["corner2"], [100], out, modes=["marvl", "clip"], calibration_steps=10,
        random_steps=10, held_out_cameras=[], image_size=64, progress=False, failure_kinds=F.KINDS,
        noise_sigmas=[0.5], hover_steps=5, figures=False,
    )  # fmt: skip
    return result, out


def test_failure_run_writes_metrics_and_definitions(failure_run: tuple[dict[str, Any], Path]) -> None:
    _, out = failure_run
    data = json.loads((out / "eval.json").read_text())
    assert data["failures"] == {"kinds": list(F.KINDS), "sigmas": [0.5], "hover_steps": 5}
    for key in ("hover_gate", "saturation_ratio", "kendall_tau", "reversed_voc", "auprc", "failure_kinds"):
        assert key in data["definitions"]
    task = data["per_task"]["reach"]["failures"]
    assert sorted(task["episodes"]) == ["hover", "noisy", "random", "stop-short"]
    cam = task["cameras"]["corner2"]
    for mode in ("marvl", "clip", "dense"):
        metrics = cam["modes"][mode]
        assert set(F.MODE_METRICS) <= set(metrics)
        assert metrics["voc"] == data["per_task"]["reach"]["cameras"]["corner2"]["oracle"][mode]["spearman_time"]
        for key in ("spearman_dense_pooled", "kendall_tau", "reversed_voc"):
            assert metrics[key] is None or -1.0 <= metrics[key] <= 1.0, (mode, key)
        assert set(metrics["kind_means"]) == {"expert", "random", "noisy", "hover", "stop-short"}
    assert cam["modes"]["dense"]["spearman_dense_pooled"] == pytest.approx(1.0)
    assert cam["modes"]["dense"]["static_voc"] is None  # the reset frame has no dense reward
    assert 0.0 <= cam["stages"]["auprc"] <= 1.0
    lines = task["traces"]["corner2"]["lines"]
    assert {"expert", "noisy σ=0.5", "hover after stage 0", "stop-short", "reversed", "static", "random"} == set(lines)
    # clip scores each frame on its own: the reversed video's rewards (frames N-1..0) are the expert's backwards
    reversed_clip, expert_clip = lines["reversed"]["modes"]["clip"], lines["expert"]["modes"]["clip"]
    np.testing.assert_allclose(reversed_clip[:-1], expert_clip[::-1][1:])


def test_failure_figure_has_a_line_per_kind(failure_run: tuple[dict[str, Any], Path]) -> None:
    from marvl_envs.training.evaluation.figures import failure_curves

    result, out = failure_run
    trace = result["per_task"]["reach"]["failures"]["traces"]["corner2"]
    path = failure_curves("reach", "corner2", trace, "tiny-random", out / "failures-reach.png")
    assert path.stat().st_size > 1000


def test_failure_summary_counts_targets(failure_run: tuple[dict[str, Any], Path]) -> None:
    from marvl_envs.training.evaluation.report import failure_table, meets, stage_table

    result, _ = failure_run
    summary = result["failure_summary"]
    value = summary["tasks"]["reach"]["seen"]["marvl"]["hover_gate"]
    assert summary["targets"]["hover_gate"]["modes"]["marvl"] == {
        "met": int(meets("hover_gate", value)), "of": 1, "tasks_met": ["reach"] if meets("hover_gate", value) else []
    }  # fmt: skip
    assert "metaworld" in summary["suites"]
    table = failure_table(result, "hover_gate").splitlines()
    assert table[0] == "| task | marvl | clip | dense |" and table[2].startswith("| reach |")
    assert table[-1].startswith("| **meets <= 0.3**")
    assert stage_table(result).splitlines()[2].startswith("| reach |")
    assert meets("reversed_voc", -0.1) and not meets("reversed_voc", 0.0) and not meets("hover_gate", None)


def test_eval_reward_cli_failure_flags() -> None:
    from marvl_envs.cli import build_parser

    parser = build_parser()
    args = parser.parse_args(["eval-reward"])
    assert args.failures == ["none"] and args.modes is None and args.hover_steps is None
    args = parser.parse_args(
        ["eval-reward", "--failures", "hover", "static", "--noise-sigmas", "0.2", "--modes", "marvl"]
    )
    assert args.failures == ["hover", "static"] and args.noise_sigmas == [0.2] and args.modes == ["marvl"]
    args = parser.parse_args(["eval-reward", "--param", "kappa=10", "--param", "quantile=0.9"])
    from marvl_envs.cli import _parse_options

    assert _parse_options(args.param, "--param") == {"kappa": 10, "quantile": 0.9}
    with pytest.raises(MarvlError, match="--param"):
        _parse_options(["kappa"], "--param")


# --- the state modes (perfect perception) scored by the same evaluation ----------------------------------------------
@pytest.fixture(scope="module")
def state_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    out = tmp_path_factory.mktemp("state-modes")
    return evaluate_reward(
        "tiny-random", ["button-press-topdown"], ["corner2", "corner3"], [100], out,
        modes=["marvl-state", "progress", "clip"], calibration_steps=50, random_steps=10, held_out_cameras=[],
        image_size=64, progress=False,
        failure_kinds=("hover", "reversed"), hover_steps=5, figures=False,
    )  # fmt: skip


def test_state_modes_read_no_camera(state_run: dict[str, Any]) -> None:
    traces = state_run["per_task"]["button-press-topdown"]["failures"]["traces"]
    for kind in ("expert", "hover after stage 0", "reversed"):
        for mode in ("marvl-state", "progress"):
            assert traces["corner2"]["lines"][kind]["modes"][mode] == traces["corner3"]["lines"][kind]["modes"][mode]
    # while a frame mode on random weights sees two different pictures
    clip = [traces[c]["lines"]["expert"]["modes"]["clip"] for c in ("corner2", "corner3")]
    assert clip[0] != clip[1]


def test_progress_mode_on_the_expert_and_its_failures(state_run: dict[str, Any]) -> None:
    cam = state_run["per_task"]["button-press-topdown"]["failures"]["cameras"]["corner2"]["modes"]["progress"]
    assert cam["voc"] > 0.9  # the expert's progress rises with time
    assert cam["reversed_voc"] < 0  # and falls when the episode is played backwards
    # frozen above the button once stage 0's condition holds, the button has not moved: no progress in stage 1
    # (on reach a frozen arm drifts on toward the goal, Meta-World's mocap lag, and does make progress)
    assert cam["hover_gate_per_stage"]["1"]["hovering"] == pytest.approx(0.0, abs=0.02)
    assert cam["hover_gate"] == pytest.approx(0.0, abs=0.02)


def test_marvl_state_hover_pays_the_cts_gate_of_no_progress(state_run: dict[str, Any]) -> None:
    # perfect perception: a step hovering above the button scores 0 on stage 1 (press), so it earns what CTS
    # pays a score of 0, sigmoid(kappa * (0 - theta_1)), theta_1 calibrated on the random episodes (0.5 if it is 0)
    from marvl_envs.reward.gating import cts_gate

    task = state_run["per_task"]["button-press-topdown"]
    theta = task["cameras"]["corner2"]["theta"]["marvl-state"]
    gate = task["failures"]["cameras"]["corner2"]["modes"]["marvl-state"]["hover_gate_per_stage"]["1"]
    expected = cts_gate(0.0, theta[1], task["params"]["kappa"])
    assert gate["hovering"] == pytest.approx(expected, abs=0.02)
    assert gate["done"] == pytest.approx(1.0)  # the condition holds: progress 1, far above any threshold


def test_state_modes_alone_render_nothing_and_score_the_same(
    state_run: dict[str, Any], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from marvl_envs.training.evaluation import rollouts

    frames = []
    add = rollouts.Embedder.add
    monkeypatch.setattr(rollouts.Embedder, "add", lambda self, *a: (frames.append(a[0]), add(self, *a))[1])
    alone = evaluate_reward(
        "tiny-random", ["button-press-topdown"], ["corner2"], [100], tmp_path, modes=["marvl-state", "progress"],
        calibration_steps=50, random_steps=10, held_out_cameras=[], image_size=64, progress=False,
        failure_kinds=("hover", "reversed"), hover_steps=5, figures=False, reward_params={"kappa": 10},
    )  # fmt: skip
    assert frames == []  # the signals were enough: not one frame rendered and encoded
    task, before = alone["per_task"]["button-press-topdown"], state_run["per_task"]["button-press-topdown"]
    assert task["params"]["kappa"] == 10 != before["params"]["kappa"] and alone["reward_params"] == {"kappa": 10}
    cam = task["failures"]["cameras"]["corner2"]
    assert math.isnan(cam["stages"]["auprc"])  # no frames: no goal-image stage detection
    # the ungated progress mode reads no kappa: its curves are the rendering run's
    lines, lines_before = (
        task["failures"]["traces"]["corner2"]["lines"],
        before["failures"]["traces"]["corner2"]["lines"],
    )
    assert lines["expert"]["modes"]["progress"] == lines_before["expert"]["modes"]["progress"]
    # the gated one pays CTS's gate of a zero score at kappa 10 while hovering, on the same threshold
    from marvl_envs.reward.gating import cts_gate

    theta = task["cameras"]["corner2"]["theta"]["marvl-state"]
    assert theta == before["cameras"]["corner2"]["theta"]["marvl-state"]
    hovering = cam["modes"]["marvl-state"]["hover_gate_per_stage"]["1"]["hovering"]
    assert hovering == pytest.approx(cts_gate(0.0, theta[1], 10.0), abs=0.02)


def test_gate_floor_and_lookahead_reach_the_failure_metrics(state_run: dict[str, Any], tmp_path: Path) -> None:
    """The evaluation scores each episode with the thresholds its gate applied: with gate_floor 0.5 a hovering step
    of marvl-state (progress 0 in the press stage) earns sigmoid(kappa * (0 - max(theta, 0.5))), about nothing,
    where the paper's gate pays it sigmoid(-kappa * theta); with a lookahead the reversed video starts in the final
    stage, so the tracker's reward falls as it plays back."""
    from marvl_envs.reward.gating import cts_gate

    run = evaluate_reward(
        "tiny-random", ["button-press-topdown"], ["corner2"], [100], tmp_path, modes=["marvl-state", "progress"],
        calibration_steps=50, random_steps=10, held_out_cameras=[], image_size=64, progress=False,
        failure_kinds=("hover", "reversed"), hover_steps=5, figures=False,
        reward_params={"gate_floor": 0.5, "stage_lookahead": 1},
    )  # fmt: skip
    task, before = run["per_task"]["button-press-topdown"], state_run["per_task"]["button-press-topdown"]
    theta = task["cameras"]["corner2"]["theta"]["marvl-state"]
    assert theta == before["cameras"]["corner2"]["theta"]["marvl-state"]  # the calibrated theta is the same
    modes = task["failures"]["cameras"]["corner2"]["modes"]
    hovering = modes["marvl-state"]["hover_gate_per_stage"]["1"]["hovering"]
    assert hovering == pytest.approx(float(cts_gate(0.0, max(theta[1], 0.5), 100.0)), abs=0.02)
    paper = before["failures"]["cameras"]["corner2"]["modes"]["marvl-state"]["hover_gate_per_stage"]["1"]["hovering"]
    assert hovering < 0.01 and paper == pytest.approx(float(cts_gate(0.0, theta[1], 100.0)), abs=0.02)
    assert paper > 0.4  # random actions never press the button: theta_1 is 0 and the paper's gate pays half
    for mode in ("marvl-state", "progress"):
        assert modes[mode]["reversed_voc"] < 0


def test_reward_params_are_checked_before_anything_runs(tmp_path: Path) -> None:
    from marvl_envs.errors import UnknownChoiceError

    with pytest.raises(UnknownChoiceError, match="kapa"):
        evaluate_reward("tiny-random", ["reach"], None, [100], tmp_path, reward_params={"kapa": 10})
    with pytest.raises(MarvlError, match="kappa"):
        evaluate_reward("tiny-random", ["reach"], None, [100], tmp_path, reward_params={"kappa": "steep"})
    with pytest.raises(MarvlError, match="--calibration-steps"):
        evaluate_reward("tiny-random", ["reach"], None, [100], tmp_path, reward_params={"calibration_steps": 9})
    assert not (tmp_path / "eval.json").exists()

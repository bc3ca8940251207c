"""Numerics of the MARVL reward core: TDP projection, CTS gating/calibration, stage tracking."""

from __future__ import annotations

import json
import pickle
import warnings

import numpy as np
import pytest

from marvl_envs.reward import (
    OnlineCalibrator,
    StageTracker,
    cosine,
    cts_gate,
    cts_threshold,
    progress_coordinate,
    project_image,
    project_onto_direction,
    project_text,
    staged_reward,
    tdp_score,
    vlmrm_score,
)

D = 16


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


@pytest.fixture
def strict():
    """Any numpy floating-point event or Python warning fails the test."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with np.errstate(all="raise"):
            yield


# ---------------------------------------------------------------- TDP projection


@pytest.mark.parametrize("alpha", [0.0, 0.3, 0.8, 1.0])
def test_projection_keeps_direction_and_scales_orthogonal(rng, alpha):
    d = rng.normal(size=D)
    x = rng.normal(size=(5, D))
    u = d / np.linalg.norm(d)
    along = (x @ u)[:, None] * u
    ortho = x - along
    p = project_onto_direction(x, d, alpha)
    np.testing.assert_allclose(p, along + (1 - alpha) * ortho, atol=1e-12)
    # Component along d is untouched, orthogonal norm shrinks by exactly (1 - alpha).
    np.testing.assert_allclose(p @ u, x @ u, atol=1e-12)
    np.testing.assert_allclose(
        np.linalg.norm(p - (p @ u)[:, None] * u, axis=1), (1 - alpha) * np.linalg.norm(ortho, axis=1), atol=1e-12
    )
    # Scale of d does not matter; a 1-D x gives the same row.
    np.testing.assert_allclose(project_onto_direction(x[0], 7.5 * d, alpha), p[0], atol=1e-12)


def test_projection_hand_values():
    np.testing.assert_allclose(project_onto_direction([3.0, 4.0], [0.0, 2.0], 0.5), [1.5, 4.0])
    np.testing.assert_allclose(project_text([1.0, 1.0], [0.0, 1.0], 0.5), [1.0, 0.5])  # d_text = [1, 0]
    # rel = [0.5, 1], d_img = [1, 0] -> P = [0.5, 0.2]; + start [0, 1]
    np.testing.assert_allclose(project_image([0.5, 2.0], [0.0, 1.0], [1.0, 1.0], 0.8), [0.5, 1.2])


@pytest.mark.parametrize("alpha", [0.0, 0.5, 0.8, 1.0])
def test_appendix_d_identity(rng, alpha):
    """e'(o_t) = e(o_start) + c_t d_img + (1 - alpha) eps_t with eps_t orthogonal to d_img."""
    start, goal = rng.normal(size=D), rng.normal(size=D)
    obs = start + rng.normal(size=(20, D))
    d = goal - start
    c = progress_coordinate(obs, start, goal)
    eps = (obs - start) - c[:, None] * d
    np.testing.assert_allclose(eps @ d, 0.0, atol=1e-10)
    np.testing.assert_allclose(
        project_image(obs, start, goal, alpha), start + c[:, None] * d + (1 - alpha) * eps, atol=1e-12
    )


def test_progress_coordinate_endpoints_and_noise_invariance(rng):
    start, goal = rng.normal(size=D), rng.normal(size=D)
    d = goal - start
    assert progress_coordinate(start, start, goal) == pytest.approx(0.0, abs=1e-12)
    assert progress_coordinate(goal, start, goal) == pytest.approx(1.0)
    noise = rng.normal(size=D)
    noise -= (noise @ d) / (d @ d) * d  # orthogonal to the task direction
    assert progress_coordinate(start + 0.25 * d + 3 * noise, start, goal) == pytest.approx(0.25)
    assert isinstance(progress_coordinate(goal, start, goal), float)
    assert progress_coordinate(np.stack([start, goal]), start, goal).shape == (2,)


def test_alpha_zero_is_raw_cosine(rng):
    obs = rng.normal(size=(8, D)).astype(np.float32)
    start, goal, text, base = (rng.normal(size=D).astype(np.float32) for _ in range(4))
    raw = cosine(obs, text)
    np.testing.assert_allclose(tdp_score(obs, start, goal, text, base, 0.0), raw, rtol=0, atol=1e-12)
    np.testing.assert_allclose(vlmrm_score(obs, text, base, 0.0), raw, rtol=0, atol=1e-12)
    assert tdp_score(obs, start, goal, text, base, 0.0).dtype == np.float64
    assert isinstance(tdp_score(obs[0], start, goal, text, base, 0.8), float)


def _proj_matrix(d: np.ndarray, alpha: float) -> np.ndarray:
    return alpha * np.outer(d, d) / (d @ d) + (1 - alpha) * np.eye(d.size)


def test_tdp_score_matches_paper_formula(rng):
    """r~ = cos(P_img(e_o - e_start) + e_start, P_text(e_l)), both projections built as explicit matrices."""
    alpha = 0.8
    obs = rng.normal(size=(6, D))
    start, goal, text, base = (rng.normal(size=D) for _ in range(4))
    e_o = (obs - start) @ _proj_matrix(goal - start, alpha).T + start
    e_l = _proj_matrix(text - base, alpha) @ text
    expected = (e_o @ e_l) / (np.linalg.norm(e_o, axis=1) * np.linalg.norm(e_l))
    np.testing.assert_allclose(tdp_score(obs, start, goal, text, base, alpha), expected, atol=1e-12)
    assert not np.allclose(expected, cosine(e_o, text), atol=1e-3)  # the text side really is projected


@pytest.mark.parametrize("alpha", [0.3, 1.0])
def test_vlmrm_matches_goal_baseline_formula(rng, alpha):
    obs, text, base = rng.normal(size=(6, D)), rng.normal(size=D), rng.normal(size=D)
    x = obs / np.linalg.norm(obs, axis=1, keepdims=True)
    g, b = text / np.linalg.norm(text), base / np.linalg.norm(base)
    d = g - b
    expected = 1 - 0.5 * np.sum(((x - g) @ _proj_matrix(d, alpha).T) ** 2, axis=1)
    np.testing.assert_allclose(vlmrm_score(obs, text, base, alpha), expected, atol=1e-12)
    # Unlike alpha = 0, the result depends on the baseline.
    assert not np.allclose(vlmrm_score(obs, text, base, alpha), cosine(obs, text))


def test_tdp_restores_monotonicity_under_orthogonal_noise(rng):
    """Appendix D, Theorem 3 limit: alpha = 1 and d_text parallel to d_img -> reward increasing in c_t."""
    start, d = rng.normal(size=D), rng.normal(size=D)
    goal = start + d
    text, base = start + 2 * d, start  # d_text = 2 d_img
    c = np.linspace(0, 1, 30)
    noise = rng.normal(size=(30, D)) * 2.0
    noise -= np.outer(noise @ d / (d @ d), d)
    obs = start + c[:, None] * d + noise
    assert np.all(np.diff(tdp_score(obs, start, goal, text, base, 1.0)) > 0)
    assert np.any(np.diff(tdp_score(obs, start, goal, text, base, 0.0)) < 0)  # raw cosine is not monotone here


def test_zero_direction_returns_input_without_warnings(rng, strict):
    x, e = rng.normal(size=(3, D)), rng.normal(size=D)
    np.testing.assert_array_equal(project_onto_direction(x, np.zeros(D), 0.8), x)
    np.testing.assert_array_equal(project_image(x, e, e, 0.8), x)
    np.testing.assert_array_equal(project_image(x, e, e + 1e-12, 0.8), x)  # float noise is not a direction
    np.testing.assert_array_equal(project_text(e, e, 0.8), e)
    np.testing.assert_array_equal(progress_coordinate(x, e, e), np.zeros(3))
    t = rng.normal(size=D)
    np.testing.assert_allclose(tdp_score(x, e, e, t, t, 0.8), cosine(x, t), atol=1e-12)
    np.testing.assert_allclose(vlmrm_score(x, t, t, 0.8), cosine(x, t), atol=1e-12)


def test_cosine_broadcast_zero_and_extreme_scale(strict):
    a = np.array([[1.0, 0.0], [0.0, 0.0], [-2.0, 0.0]])
    np.testing.assert_allclose(cosine(a, [3.0, 0.0]), [1.0, 0.0, -1.0])
    assert cosine([0.0, 0.0], [0.0, 0.0]) == 0.0
    assert isinstance(cosine([1.0, 2.0], [2.0, 1.0]), float)
    assert cosine([1e200, 1e200], [1e-200, 1e-200]) == pytest.approx(1.0)
    np.testing.assert_allclose(cosine(a, a), [1.0, 0.0, 1.0])  # row-wise, not a matrix


def test_projection_rejects_bad_arguments():
    with pytest.raises(ValueError, match="alpha"):
        project_onto_direction([1.0, 0.0], [1.0, 0.0], 1.5)
    with pytest.raises(ValueError, match="shape"):
        project_onto_direction([1.0, 0.0, 0.0], [1.0, 0.0], 0.5)


# ---------------------------------------------------------------- CTS


def test_cts_threshold_is_the_m_quantile():
    scores = np.arange(101, dtype=np.float64) / 100.0  # 0.00 .. 1.00
    assert cts_threshold(scores, 0.97) == pytest.approx(0.97)
    assert cts_threshold(scores, 1.0) == 1.0
    rng = np.random.default_rng(0)
    window = rng.normal(size=(1000, 3)) + np.array([0.0, 1.0, 2.0])
    theta = cts_threshold(window, 0.9)
    np.testing.assert_allclose(theta, np.quantile(window, 0.9, axis=0))
    np.testing.assert_allclose(np.mean(window <= theta, axis=0), 0.9, atol=0.002)


@pytest.mark.parametrize(
    ("scores", "q", "match"),
    [([], 0.9, "empty"), ([0.1, 0.2], 0.0, "quantile"), ([0.1], 1.5, "quantile"), ([0.1, np.nan], 0.9, "non-finite")],
)
def test_cts_threshold_rejects_bad_input(scores, q, match):
    with pytest.raises(ValueError, match=match):
        cts_threshold(scores, q)


def test_cts_gate_midpoint_monotone_and_saturating(strict):
    assert cts_gate(0.3, 0.3, 100.0) == 0.5
    grid = np.linspace(-1, 1, 2001)
    g = cts_gate(grid, 0.2, 100.0)
    assert np.all(np.diff(g) >= 0) and np.all((g >= 0) & (g <= 1))
    assert g[0] < 1e-30 and g[-1] == pytest.approx(1.0)
    np.testing.assert_allclose(g, 1 / (1 + np.exp(-100.0 * (grid - 0.2))), rtol=1e-12)
    np.testing.assert_allclose(cts_gate(0.2 + grid, 0.2, 7.0) + cts_gate(0.2 - grid, 0.2, 7.0), 1.0)
    assert cts_gate(1.0, 0.0, 1e308) == 1.0 and cts_gate(-1.0, 0.0, 1e308) == 0.0
    assert cts_gate(1e300, -1e300, 1e6) == 1.0
    np.testing.assert_allclose(
        cts_gate([0.5, 0.5], np.array([0.4, 0.6]), 10.0), [1 / (1 + np.exp(-1)), 1 / (1 + np.exp(1))]
    )
    assert isinstance(cts_gate(0.1, 0.0, 1.0), float)
    with pytest.raises(ValueError, match="kappa"):
        cts_gate(0.1, 0.0, 0.0)


def test_online_calibrator_freezes_after_exactly_n_steps():
    rng = np.random.default_rng(5)
    rows = rng.uniform(size=(7, 3))
    cal = OnlineCalibrator(n_steps=7, quantile=0.8, n_stages=3)
    window_id = id(cal._window)
    for i, r in enumerate(rows[:6]):
        cal.add(r)
        assert not cal.ready and cal.theta is None and cal.n_seen == i + 1
    assert id(cal._window) == window_id and cal._window.shape == (7, 3) and cal._window.dtype == np.float32
    cal.add(rows[6])
    assert cal.ready and cal.n_seen == 7
    expected = np.quantile(rows.astype(np.float32).astype(np.float64), 0.8, axis=0)
    np.testing.assert_allclose(cal.theta, expected, rtol=1e-12)
    cal.add([100.0, 100.0, 100.0])  # ignored once frozen
    assert cal.n_seen == 7
    np.testing.assert_allclose(cal.theta, expected, rtol=1e-12)
    with pytest.raises(ValueError, match="3 scores"):
        OnlineCalibrator(2, 0.5, 3).add([0.1, 0.2])
    with pytest.raises(ValueError, match="non-finite"):
        OnlineCalibrator(2, 0.5, 1).add([np.inf])


def test_online_calibrator_state_roundtrip_mid_collection_and_pickle():
    rows = np.random.default_rng(9).uniform(size=(5, 2))
    ref = OnlineCalibrator(5, 0.5, 2)
    for r in rows:
        ref.add(r)
    part = OnlineCalibrator(5, 0.5, 2)
    for r in rows[:3]:
        part.add(r)
    resumed = OnlineCalibrator(5, 0.5, 2)
    resumed.load_state_dict(json.loads(json.dumps(part.state_dict())))
    assert resumed.n_seen == 3 and not resumed.ready
    for r in rows[3:]:
        resumed.add(r)
    np.testing.assert_array_equal(resumed.theta, ref.theta)
    done = OnlineCalibrator(1, 0.5, 2)
    done.load_state_dict(json.loads(json.dumps(ref.state_dict())))
    assert done.ready and done.n_steps == 5
    np.testing.assert_array_equal(done.theta, ref.theta)
    np.testing.assert_array_equal(pickle.loads(pickle.dumps(part)).state_dict()["window"], part.state_dict()["window"])
    with pytest.raises(ValueError, match="stages"):
        OnlineCalibrator(5, 0.5, 3).load_state_dict(ref.state_dict())
    ready = OnlineCalibrator.from_theta([0.2, 0.3])
    assert ready.ready and ready.n_stages == 2 and ready.theta.tolist() == [0.2, 0.3]


# ---------------------------------------------------------------- stages


def test_stage_needs_exactly_patience_consecutive_steps():
    t = StageTracker(n_stages=3, threshold=0.9, patience=3)
    assert [t.update(s) for s in (0.95, 0.95, 0.5, 0.95, 0.95)] == [0, 0, 0, 0, 0]  # patience-1, then a dip
    assert t.streak == 2
    assert t.update(0.9) == 0 and t.streak == 0  # at threshold is not above it
    assert [t.update(0.95) for _ in range(2)] == [0, 0] and not t.just_advanced
    assert t.update(0.95) == 1 and t.just_advanced and t.streak == 0
    assert t.update(0.95) == 1 and not t.just_advanced  # counter restarted for the new stage
    t.reset()
    assert (t.stage, t.streak, t.just_advanced) == (0, 0, False)


def test_stage_never_decreases_and_final_stage_stays():
    t = StageTracker(n_stages=3, threshold=0.5, patience=2)
    sims = np.random.default_rng(3).uniform(size=200)
    stages = [t.update(float(s)) for s in sims]
    assert np.all(np.diff(stages) >= 0) and stages[-1] == 2
    assert [t.update(1.0) for _ in range(5)] == [2] * 5 and not t.just_advanced
    single = StageTracker(n_stages=1, threshold=0.0, patience=1)
    assert [single.update(1.0) for _ in range(3)] == [0, 0, 0]


@pytest.mark.parametrize(("kw", "match"), [({"patience": 0}, "patience"), ({"n_stages": 0}, "n_stages")])
def test_stage_tracker_validates(kw, match):
    args = {"n_stages": 2, "threshold": 0.9, "patience": 2} | kw
    with pytest.raises(ValueError, match=match):
        StageTracker(**args)


def test_staged_reward_never_drops_at_transition():
    n = 3
    rewards = [staged_reward(k, n, r) for k in range(n) for r in np.linspace(0.0, 1.0, 5)]
    assert np.all(np.diff(rewards) >= 0) and rewards[0] == 0.0 and rewards[-1] == 1.0
    assert staged_reward(0, n, 1.0) <= staged_reward(1, n, 0.0)  # last of stage 0 vs first of stage 1
    assert staged_reward(1, 4, 0.5) == pytest.approx(0.375)
    with pytest.raises(ValueError, match="stage"):
        staged_reward(3, 3, 0.5)


def test_coordinate_mode_pays_nothing_at_a_stage_start_where_tdp_pays_most(rng):
    """marvl-coordinate scores stage k by c_t from its start (the last goal image) to its goal: a frame that still
    looks like stage k's start (hovering after stage k-1) earns stage k nothing, where the TDP score of the same
    frame is its cosine with the stage text, the hover credit the failure evaluation measures."""
    from marvl_envs.reward.modes import MODES, RewardParams
    from marvl_envs.reward.pipeline import RewardPipeline, StageEmbeddings

    texts, goals, base = rng.normal(size=(2, D)), rng.normal(size=(2, D)), rng.normal(size=D)
    # as with real encoders, a stage's goal image is close to its start and its text to both
    goals[1] = goals[0] + 0.4 * rng.normal(size=D)
    texts[1] = goals[1] + 0.2 * rng.normal(size=D)
    emb = StageEmbeddings(texts, goals, base)
    params = RewardParams(stage_threshold=0.999, patience=2)
    rewards = {}
    for name in ("marvl-coordinate", "marvl-no-cts"):
        pipe = RewardPipeline(MODES[name], params, emb)
        pipe.reset(rng.normal(size=D))
        for _ in range(2):  # stage 0's goal held for `patience` steps: the tracker enters stage 1
            pipe.step(goals[0])
        assert pipe.tracker.stage == 1, name
        hover = pipe.step(goals[0])[1]["r_stage"]
        halfway = pipe.step(0.5 * (goals[0] + goals[1]))[1]["r_stage"]
        done = pipe.step(goals[1])[1]["r_stage"]
        rewards[name] = (hover, halfway, done)
    assert rewards["marvl-coordinate"] == pytest.approx((0.0, 0.5, 1.0))
    hover, _, done = rewards["marvl-no-cts"]
    assert hover > 0.5 * done > 0  # the TDP score of the start frame: most of the stage's reward


def _hover_setup(rng):
    texts, goals, base = rng.normal(size=(2, D)), rng.normal(size=(2, D)), rng.normal(size=D)
    goals[1] = goals[0] + 0.4 * rng.normal(size=D)  # as with real encoders: stage 1's goal near its start
    texts[1] = goals[1] + 0.2 * rng.normal(size=D)
    from marvl_envs.reward.pipeline import StageEmbeddings

    return StageEmbeddings(texts, goals, base)


@pytest.mark.parametrize("floor", [0.0, 0.5])
def test_gate_floor_closes_the_gate_at_a_stage_start_and_opens_it_toward_the_goal(rng, floor):
    """With gate_floor f, stage k's threshold is at least its score f of the way from its start's score to its goal
    image's: a frame at stage 1's start (stage 0's goal: hovering) clears a low random-frame theta, so the paper's
    gate (f = 0) pays it the stage, and the floor pays it nothing; the goal frame is paid either way."""
    from marvl_envs.reward.gating import OnlineCalibrator
    from marvl_envs.reward.modes import MODES, RewardParams
    from marvl_envs.reward.pipeline import RewardPipeline
    from marvl_envs.reward.projection import tdp_score

    emb = _hover_setup(rng)
    params = RewardParams(stage_threshold=0.999, patience=2, gate_floor=floor)
    theta = np.array([-1.0, -1.0])  # a noise floor every frame clears
    pipe = RewardPipeline(MODES["marvl"], params, emb, OnlineCalibrator.from_theta(theta))
    pipe.reset(rng.normal(size=D))
    for _ in range(2):
        pipe.step(emb.goals[0])
    assert pipe.tracker.stage == 1
    at_start, at_goal = (tdp_score(x, emb.goals[0], emb.goals[1], emb.texts[1], emb.baseline, 0.8) for x in emb.goals)
    assert at_goal > at_start  # the fixture's stage-1 goal is more like its text than its start is
    hover = pipe.step(emb.goals[0])[1]
    done = pipe.step(emb.goals[1])[1]
    if floor == 0:
        assert hover["r_stage"] > 0.99 and done["r_stage"] > 0.99 and hover["theta"] == -1.0
    else:
        assert hover["theta"] == pytest.approx(at_start + 0.5 * (at_goal - at_start))
        half_gap = 0.5 * (at_goal - at_start)  # both frames sit this far from the floor, on either side
        assert done["r_stage"] == pytest.approx(1 / (1 + np.exp(-100 * half_gap)))
        assert hover["r_stage"] == pytest.approx(1 - done["r_stage"])
        assert pipe.value(emb.goals[0]) == pytest.approx(0.5 + 0.5 * hover["r_stage"])  # the potential agrees
    assert pipe.theta.tolist() == theta.tolist()  # the calibrated theta itself is untouched


def test_gate_floor_of_the_state_control_is_the_progress_fraction():
    """The perfect-perception control's stage progress is 0 at the start and 1 at the goal, so its floor is f:
    with theta 0 a stage at progress 0.3 earns most of its stage without a floor and almost nothing with f = 0.5."""
    from marvl_envs.conditions import Condition
    from marvl_envs.progress import StageProgress, TaskProgress
    from marvl_envs.reward.gating import OnlineCalibrator
    from marvl_envs.reward.modes import MODES, RewardParams
    from marvl_envs.reward.state import StateReward

    paid = {}
    for floor in (0.0, 0.5):
        tp = TaskProgress([StageProgress.of(Condition.parse("d < 0.1"), {"d"})])
        reward = StateReward(
            MODES["marvl-state"], RewardParams(gate_floor=floor), tp, calibrator=OnlineCalibrator.from_theta([0.0])
        )
        reward.reset({"d": 0.5})
        paid[floor] = [reward.step({"d": d})[1]["r_stage"] for d in (0.38, 0.14)]  # progress 0.3, then 0.9
    assert paid[0.0][0] > 0.99 and paid[0.5][0] < 0.01
    assert min(paid[0.0][1], paid[0.5][1]) > 0.99


@pytest.mark.parametrize("bad", [-0.1, 1.5, float("nan")])
def test_gate_floor_outside_zero_one_is_refused_naming_the_parameter(bad):
    from marvl_envs.reward.modes import RewardParams

    with pytest.raises(ValueError, match="gate_floor"):
        RewardParams(gate_floor=bad)


def test_stage_lookahead_finishes_every_stage_up_to_the_goal_held():
    """lookahead n: the next n goal images are watched too, each with its own streak; the furthest one held for
    `patience` steps moves the tracker past it (to the final stage when it is the final goal); 0 is the paper's."""
    t = StageTracker(n_stages=4, threshold=0.9, patience=2, lookahead=2)
    assert t.watched == 3
    assert t.update(0.1, [0.95, 0.1]) == 0
    assert t.update(0.1, [0.95, 0.95]) == 2 and t.just_advanced  # stage 1's goal held twice: past stage 1
    assert t.watched == 2 and t.streak == 0  # streaks start anew; only stage 3 is left ahead
    assert [t.update(0.1, [s]) for s in (0.95, float("nan"), 0.95, 0.95)] == [2, 2, 2, 3]  # NaN breaks the streak
    assert t.final and t.watched == 1 and t.update(0.99) == 3
    paper = StageTracker(n_stages=3, threshold=0.9, patience=1)
    assert paper.update(0.1, [0.99, 0.99]) == 0  # no lookahead: later goals are not read
    with pytest.raises(ValueError, match="watches 3 goal images, got 2"):
        StageTracker(n_stages=3, threshold=0.9, patience=1, lookahead=2).update(0.1, [0.2])
    with pytest.raises(ValueError, match="lookahead"):
        StageTracker(n_stages=3, threshold=0.9, patience=1, lookahead=-1)


def test_stage_lookahead_scores_a_reversed_video_from_the_final_stage():
    """A video that starts at the final goal (a reversed expert): with the paper's tracker it is scored in stage 0
    and its reward rises as it plays back through stage 0's goal; with a lookahead it jumps to the final stage at
    the start and its reward falls from there."""
    from marvl_envs.reward.gating import OnlineCalibrator
    from marvl_envs.reward.modes import MODES, RewardParams
    from marvl_envs.reward.pipeline import RewardPipeline, StageEmbeddings

    e = np.eye(D)
    emb = StageEmbeddings(texts=e[[1, 2]], goals=e[[1, 2]], baseline=e[0])
    video = [e[2]] * 4 + [e[1]] * 4 + [e[3]] * 4  # success, then stage 0's goal, then the start
    curves = {}
    for n in (0, 1):
        params = RewardParams(stage_threshold=0.99, patience=2, stage_lookahead=n)
        pipe = RewardPipeline(MODES["marvl-no-cts"], params, emb, OnlineCalibrator.from_theta([0.0, 0.0]))
        pipe.reset(video[0])
        curves[n] = [pipe.step(f)[0] for f in video]
    assert curves[0][-1] > curves[0][0]  # the stage-0 tracker advances late: the reward rises as the video plays back
    assert curves[1][3] > curves[1][-1] and max(curves[1][2:]) == curves[1][2]  # the final stage from step 2 on


def test_state_progress_lookahead_passes_a_later_condition_that_holds():
    from marvl_envs.conditions import Condition
    from marvl_envs.progress import StageProgress, TaskProgress

    stages = [StageProgress.of(Condition.parse(c), {"d", "lift"}) for c in ("d < 0.1", "lift > 0.2", "d > 9")]
    paper, ahead = TaskProgress(stages), TaskProgress(stages, lookahead=1)
    for tp in (paper, ahead):
        tp.reset({"d": 0.5, "lift": 0.0})
        tp.update({"d": 0.5, "lift": 0.3})  # lifted without the approach stage's condition ever holding
    assert (paper.stage, ahead.stage) == (0, 2)


@pytest.mark.parametrize("bad", [-1, 1.5])
def test_stage_lookahead_must_be_a_count(bad):
    from marvl_envs.reward.modes import RewardParams

    with pytest.raises(ValueError, match="stage_lookahead"):
        RewardParams(stage_lookahead=bad)

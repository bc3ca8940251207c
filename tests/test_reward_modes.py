"""Reward modes at the env level: every mode runs, MARVL's invariants hold along rollouts, parameters,
multi-stage tracking, calibration state, registry overrides, episode goals, vector envs, backbones.

Everything uses the ``tiny-random`` backbone (a real, small, deterministic open_clip model: CLIP weights
cannot be downloaded here). With a random model every frame embeds close to every goal image
(cosine ~0.998), so with the paper's stage threshold (0.997) the stages advance after ``patience``
steps; the tests rely on that only where they say so.
"""

from __future__ import annotations

import dataclasses
import functools
import itertools
import math
import os
import pickle
import textwrap
import time
import uuid
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from conftest import sampled_by_suite

import marvl_envs
from marvl_envs import catalog
from marvl_envs.errors import MarvlError
from marvl_envs.goals import GoalError
from marvl_envs.reward.modes import MODES, RewardParams

TINY = "tiny-random"
ORACLE_ID = "MARVL-reach-v0"  # its oracle succeeds within 60 steps (step ~53), so r_task is not all zeros
MW_ID = "MARVL-drawer-open-v0"
THREE_STAGE_ID = "MARVL-door-open-v0"
N_ORACLE = 60
CAL = 10  # calibration_steps for the gated rollouts
ALL_IDS = list(marvl_envs.ENV_IDS)
PANDA_IDS = [i for i in ALL_IDS if i.startswith("MARVL-panda-")]
VLM_KEYS = {"r_vlm", "score", "r_stage", "stage", "next_stage", "stage_advanced", "goal_similarity", "theta"}
STEP_KEYS = {"is_success", "success", "r_task", "dense_reward"}
_counter = itertools.count()


def unique_task_name() -> str:
    return f"rm-{os.getpid()}-{next(_counter)}-{uuid.uuid4().hex[:6]}"


pytestmark = pytest.mark.usefixtures("torch_first")


def n_stages_of(env_id: str) -> int:
    task, _ = catalog.id_target(env_id)
    return len(catalog.registry().tasks[task].stages)


@dataclasses.dataclass(frozen=True)
class Rollout:
    reset_info: dict[str, Any]
    actions: tuple[np.ndarray, ...]
    rewards: tuple[float, ...]
    infos: tuple[dict[str, Any], ...]
    params: RewardParams | None

    def key(self, name: str) -> list[Any]:
        return [info.get(name) for info in self.infos]


def run(
    env_id: str, n: int = N_ORACLE, seed: int = 0, actions: tuple[np.ndarray, ...] | None = None, **kwargs: Any
) -> Rollout:
    """Reset with ``seed`` and step ``n`` times with the scripted oracle (or the given actions)."""
    kwargs.setdefault("backbone", TINY)
    env = gym.make(env_id, **kwargs)
    try:
        _, reset_info = env.reset(seed=seed)
        oracle = env.unwrapped.sim.make_oracle() if actions is None else None
        taken, rewards, infos = [], [], []
        for t in range(n):
            action = np.array(oracle() if oracle is not None else actions[t], dtype=np.float32)
            _, reward, terminated, truncated, info = env.step(action)
            assert not terminated and not truncated
            assert isinstance(reward, float) and math.isfinite(reward)
            taken.append(action)
            rewards.append(reward)
            infos.append(info)
        params = getattr(env.unwrapped, "params", None)
    finally:
        env.close()
    return Rollout(reset_info, tuple(taken), tuple(rewards), tuple(infos), params)


@functools.cache
def oracle_rollout(reward: str, **kwargs: Any) -> Rollout:
    """The 60-step oracle rollout of ORACLE_ID (seed 0), cached: several tests read the same one."""
    return run(ORACLE_ID, reward=reward, **kwargs)


# --- every mode runs ---------------------------------------------------------------------------------------------


MODE_IDS = [MW_ID, *([PANDA_IDS[0]] if PANDA_IDS else [])]


@pytest.mark.parametrize("env_id", MODE_IDS)
@pytest.mark.parametrize("mode", list(MODES))
def test_every_mode_makes_resets_and_steps(mode, env_id):
    spec = MODES[mode]
    env = gym.make(env_id, reward=mode, backbone=TINY, calibration_steps=2)
    try:
        assert env.unwrapped.mode.name == mode
        _, info = env.reset(seed=0)
        if spec.uses_vlm:
            expected_stages = n_stages_of(env_id) if spec.multi_stage else 1
            assert info["n_stages"] == expected_stages
            assert info["goal_source"] == "fixed" and info["episode_goals_reached"] == expected_stages
        else:
            assert env.unwrapped.reward_model is None
        env.action_space.seed(0)
        for _ in range(3):
            _, reward, _, _, info = env.step(env.action_space.sample())
            assert isinstance(reward, float) and math.isfinite(reward)
            assert info.keys() >= STEP_KEYS
            if spec.uses_vlm:
                assert info.keys() >= VLM_KEYS
                assert reward == info["r_task"] + env.unwrapped.params.rho * info["r_vlm"]
            elif mode == "dense":
                assert reward == info["dense_reward"]
            elif spec.from_state:  # the perfect-perception controls: scored from the state, no frame
                assert reward == info["r_task"] + env.unwrapped.params.rho * info["r_vlm"] and "progress" in info
            else:
                assert reward == info["r_task"] and "r_vlm" not in info
    finally:
        env.close()


def sweep_ids() -> list[str]:
    """Every 3rd task's default id (all Panda's) + every camera of two tasks (~30 ids; every default id with
    MARVL_FULL_SWEEP=1). MARVL_TEST_ALL_IDS=1: all 350 ids, which
    took 3.6 to 8.5 min here (0.6 to 1.4 s per id, mostly MuJoCo model + renderer creation): over the budget."""
    if os.environ.get("MARVL_TEST_ALL_IDS") == "1":
        return ALL_IDS
    defaults = sampled_by_suite([i for i in ALL_IDS if catalog.id_target(i)[1] is None], every=3)
    extra = [i for i in ALL_IDS if catalog.id_target(i)[0] in ("drawer-open", "push") and i not in defaults]
    panda_extra = [i for i in PANDA_IDS if catalog.id_target(i)[0] == catalog.id_target(PANDA_IDS[0])[0]]
    return list(dict.fromkeys([*defaults, *extra, *panda_extra]))


@pytest.mark.expensive
@pytest.mark.parametrize("env_id", sweep_ids())
def test_default_mode_on_every_id(env_id):
    env = gym.make(env_id, backbone=TINY)
    try:
        assert env.unwrapped.mode.name == "marvl"
        _, info = env.reset(seed=0)
        assert info["n_stages"] == n_stages_of(env_id) and info["goal_source"] == "fixed"
        env.action_space.seed(0)
        for _ in range(2):
            _, reward, _, _, info = env.step(env.action_space.sample())
            assert math.isfinite(reward) and info["calibrating"] and info["r_vlm"] == 0.0
            assert -1.0 <= info["score"] <= 1.0 and -1.0 <= info["goal_similarity"] <= 1.0
    finally:
        env.close()


# --- invariants along an oracle rollout -------------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["marvl", "tdp+cts", "marvl-no-tdp"])
def test_gated_rollout_invariants(mode):
    ro = oracle_rollout(mode, calibration_steps=CAL)
    k = n_stages_of(ORACLE_ID) if MODES[mode].multi_stage else 1
    assert ro.reset_info["n_stages"] == k and ro.reset_info["stage"] == 0 and ro.reset_info["theta"] is None
    stages, nxt = ro.key("stage"), ro.key("next_stage")
    assert all(b >= a for a, b in itertools.pairwise(stages)), stages
    assert all(n >= s for s, n in zip(stages, nxt, strict=True))
    assert stages[1:] == nxt[:-1], "a step's next_stage is the following step's stage"
    assert ro.key("stage_advanced") == [n != s for s, n in zip(stages, nxt, strict=True)]
    assert all(0 <= s < k for s in stages)
    for t, (reward, info) in enumerate(zip(ro.rewards, ro.infos, strict=True)):
        assert reward == info["r_task"] + ro.params.rho * info["r_vlm"], t  # exactly, no other term
        assert 0.0 <= info["r_vlm"] <= 1.0 and 0.0 <= info["r_stage"] <= 1.0, t
        if info["calibrating"]:  # no reward while calibrating, not even a finished stage's offset
            assert info["r_vlm"] == 0.0, t
        else:
            assert info["r_vlm"] == (info["stage"] + info["r_stage"]) / k, t  # staged offset, exactly
            assert info["r_vlm"] >= info["stage"] / k
        assert info["r_task"] == float(info["is_success"]) == info["success"]
    # the calibration window is the first CAL steps, then theta is frozen
    calibrating = ro.key("calibrating")
    assert calibrating == [True] * CAL + [False] * (N_ORACLE - CAL)
    thetas = [info["theta"] for info in ro.infos[CAL:]]
    assert all(th is not None for th in thetas)
    for s in range(k):  # one threshold per stage, constant after the window
        assert len({th for th, st in zip(thetas, stages[CAL:], strict=True) if st == s}) <= 1
    assert any(info["r_vlm"] > 0 for info in ro.infos[CAL:])
    assert sum(ro.key("r_task")) > 0, "the oracle succeeds in this rollout (sanity for the sparse comparisons)"
    if MODES[mode].multi_stage:
        assert stages[-1] > 0, "with tiny-random and the paper's threshold the stage advances (sanity)"


def test_calibrating_steps_have_no_theta_and_no_reward_single_stage():
    ro = oracle_rollout("tdp+cts", calibration_steps=CAL)
    for t, info in enumerate(ro.infos):
        if info["calibrating"]:
            assert info["theta"] is None and info["r_vlm"] == 0.0 and ro.rewards[t] == info["r_task"], t


def test_calibrating_steps_have_no_stage_offset_reward():
    ro = oracle_rollout("marvl", calibration_steps=CAL)
    window = ro.infos[: CAL - 1]  # the last window step is the other bug's (see the test above)
    assert any(info["stage"] > 0 for info in window), "a stage advances inside the window (precondition)"
    assert [info["r_vlm"] for info in window] == [0.0] * len(window)


def test_rho_zero_is_exactly_the_sparse_reward():
    marvl = oracle_rollout("marvl", calibration_steps=CAL)
    zero = run(ORACLE_ID, reward="marvl", rho=0.0, calibration_steps=CAL, actions=marvl.actions)
    sparse = run(ORACLE_ID, reward="sparse", actions=marvl.actions)
    assert zero.rewards == sparse.rewards
    assert sparse.rewards == tuple(info["r_task"] for info in sparse.infos)
    assert 0 < sum(sparse.rewards) < N_ORACLE
    assert marvl.rewards != sparse.rewards  # rho = 0.05 does add something


def test_tdp_alpha_zero_is_exactly_clip():
    clip = oracle_rollout("clip")
    tdp0 = run(ORACLE_ID, reward="tdp", alpha=0.0, actions=clip.actions)
    assert tdp0.rewards == clip.rewards
    assert tdp0.key("r_vlm") == clip.key("r_vlm") and tdp0.key("score") == clip.key("score")
    tdp = oracle_rollout("tdp+cts", calibration_steps=CAL)  # same oracle actions; the paper's alpha = 0.8
    assert [np.array_equal(a, b) for a, b in zip(tdp.actions, clip.actions, strict=True)] == [True] * N_ORACLE
    assert not np.allclose(tdp.key("score"), clip.key("score"), atol=1e-4)
    for info in clip.infos:  # ungated single-stage: r_vlm is the raw cosine, never stage-offset
        assert info["theta"] is None and not info["calibrating"] and info["stage"] == 0
        assert info["r_vlm"] == info["r_stage"] == info["score"]


def test_dense_reward_is_the_backends_dense_reward():
    dense = oracle_rollout("dense")
    assert dense.rewards == tuple(info["dense_reward"] for info in dense.infos)
    assert len(set(dense.rewards)) > 10  # a shaped reward, not a constant or the sparse one
    sparse = run(ORACLE_ID, reward="sparse", actions=dense.actions)
    assert [i["dense_reward"] for i in sparse.infos] == [i["dense_reward"] for i in dense.infos]


# --- parameters -----------------------------------------------------------------------------------------------------


OVERRIDES = {
    "rho": 0.2,
    "alpha": 0.3,
    "quantile": 0.9,
    "kappa": 50.0,
    "stage_threshold": 0.9,
    "patience": 3,
    "calibration_steps": 7,
}


@pytest.mark.parametrize("name", list(OVERRIDES))
def test_make_kwarg_overrides_one_parameter(name):
    value = OVERRIDES[name]
    defaults = RewardParams()
    for reward in ("marvl", "sparse") if name == "rho" else ("marvl",):  # sparse: the non-VLM resolution path
        env = gym.make(MW_ID, reward=reward, backbone=TINY, **{name: value})
        try:
            params = env.unwrapped.params
            assert getattr(params, name) == value and type(getattr(params, name)) is type(value)
            others = {k: v for k, v in params.as_dict().items() if k != name}
            assert others == {k: v for k, v in defaults.as_dict().items() if k != name}
            model = env.unwrapped.reward_model
            if model is not None:  # the value reaches the parts that use it
                assert model.params == params
                pipe = model.pipeline
                used = {
                    "quantile": pipe.calibrator.quantile,
                    "calibration_steps": pipe.calibrator.n_steps,
                    "stage_threshold": pipe.tracker.threshold,
                    "patience": pipe.tracker.patience,
                }
                if name in used:
                    assert used[name] == value
        finally:
            env.close()


BAD_VALUES = [
    {"alpha": 2.0},
    {"patience": 0},
    {"quantile": 0.0},
    {"kappa": 0.0},
    {"stage_threshold": 1.5},
    {"calibration_steps": 0},
    {"rho": float("nan")},
    {"patience": 2.5},
]


@pytest.mark.parametrize(
    ("kwargs", "reward"),
    [*((kw, "marvl") for kw in BAD_VALUES), *((kw, "sparse") for kw in BAD_VALUES[:3])],
    ids=lambda v: v if isinstance(v, str) else "-".join(f"{k}={x}" for k, x in v.items()),
)
def test_bad_parameter_value_is_refused_by_name(kwargs, reward):
    (name,) = kwargs
    with pytest.raises(MarvlError, match=rf"\b{name}="):
        gym.make(MW_ID, reward=reward, backbone=TINY, **kwargs)


# --- multi-stage -----------------------------------------------------------------------------------------------


def test_stage_advances_exactly_after_patience_steps():
    k = n_stages_of(THREE_STAGE_ID)
    assert k == 3
    env = gym.make(THREE_STAGE_ID, backbone=TINY, stage_threshold=-1.0, patience=2, calibration_steps=2)
    try:
        env.reset(seed=0)
        env.action_space.seed(0)
        infos = [env.step(env.action_space.sample())[4] for _ in range(8)]
    finally:
        env.close()
    assert [i["stage"] for i in infos] == [0, 0, 1, 1, 2, 2, 2, 2]
    assert [i["next_stage"] for i in infos] == [0, 1, 1, 2, 2, 2, 2, 2]
    assert [i["stage_advanced"] for i in infos] == [False, True, False, True, False, False, False, False]
    for i in infos[2:]:  # past the calibration window: the staged offset holds, in [k/K, (k+1)/K]
        assert i["stage"] / k <= i["r_vlm"] <= (i["stage"] + 1) / k
        assert i["r_vlm"] == (i["stage"] + i["r_stage"]) / k


def test_stage_threshold_one_never_advances():
    default = oracle_rollout("marvl", calibration_steps=CAL)
    assert any(default.key("stage_advanced"))  # same rollout, the paper's threshold: it does advance
    never = run(ORACLE_ID, reward="marvl", stage_threshold=1.0, calibration_steps=CAL, actions=default.actions)
    assert set(never.key("stage")) == {0} and set(never.key("next_stage")) == {0}
    assert not any(never.key("stage_advanced"))
    assert all(0.0 <= r <= 1 / n_stages_of(ORACLE_ID) for r in never.key("r_vlm"))


# --- calibration state -----------------------------------------------------------------------------------------


def test_calibration_survives_reset():
    env = gym.make(MW_ID, backbone=TINY, calibration_steps=5)
    try:
        env.reset(seed=0)
        env.action_space.seed(0)
        for _ in range(6):
            *_, info = env.step(env.action_space.sample())
        cal = env.unwrapped.reward_model.calibrator
        assert cal.ready and not info["calibrating"]
        theta = cal.theta.copy()
        _, reset_info = env.reset()  # the same (fixed) layout: its threshold (another layout gets its own)
        assert reset_info["theta"] == float(theta[0])
        assert env.unwrapped.reward_model.calibrator is cal and np.array_equal(cal.theta, theta)
        *_, info = env.step(env.action_space.sample())
        assert not info["calibrating"] and info["theta"] == float(theta[info["stage"]])
        assert np.array_equal(cal.theta, theta) and cal.n_seen == 5
    finally:
        env.close()


def test_calibration_survives_pickling():
    env = gym.make(MW_ID, backbone=TINY, calibration_steps=5)
    clone = partial = None
    try:
        env.reset(seed=0)
        env.action_space.seed(0)
        for _ in range(3):
            env.step(env.action_space.sample())
        partial = pickle.loads(pickle.dumps(env.unwrapped))  # mid-window: the collected scores travel
        assert partial.reward_model.calibrator.state_dict() == env.unwrapped.reward_model.calibrator.state_dict()
        assert partial.reward_model.calibrator.n_seen == 3 and not partial.reward_model.calibrator.ready
        for _ in range(3):
            env.step(env.action_space.sample())
        theta = env.unwrapped.reward_model.calibrator.theta.copy()
        clone = pickle.loads(pickle.dumps(env.unwrapped))
        assert np.array_equal(clone.reward_model.calibrator.theta, theta)
        _, reset_info = clone.reset()  # the copy keeps the layout, and so its threshold
        assert reset_info["theta"] == float(theta[0]) and reset_info["layout"] == f"fixed:{env.unwrapped.episode_seed}"
        *_, info = clone.step(clone.action_space.sample())
        assert not info["calibrating"] and info["theta"] == float(theta[info["stage"]])
    finally:
        for e in (env, clone, partial):
            if e is not None:
                e.close()


# --- registry overrides ----------------------------------------------------------------------------------------


def register_user_task(tmp_path: Path) -> str:
    name = unique_task_name()
    stages = catalog.registry().tasks["drawer-open"].stages
    stage_tables = "".join(f'[[tasks.{name}.stages]]\ntext = "{s.text}"\nuntil = "{s.until.text}"\n\n' for s in stages)
    text = (
        textwrap.dedent(f"""\
        schema = 1
        [tasks.{name}]
        suite = "metaworld"
        backend_task = "drawer-open-v3"
        instruction = "open the drawer"
        baseline = "robot arm"

        [tasks.{name}.reward]
        rho = 0.5

        [tasks.{name}.reward.by_backbone.tiny-random]
        stage_threshold = 0.5

        """)
        + stage_tables
    )
    path = tmp_path / f"{name}.toml"
    path.write_text(text, encoding="utf-8")
    new_ids = marvl_envs.register_file(path)
    assert f"MARVL-{name}-v0" in new_ids
    return name


def test_registry_per_task_and_per_backbone_overrides(tmp_path):
    name = register_user_task(tmp_path)
    env_id = f"MARVL-{name}-v0"
    defaults = RewardParams()
    cases = [
        ({"backbone": TINY}, {"rho": 0.5, "stage_threshold": 0.5}),  # task + task-by-backbone layers
        ({"backbone": "openclip:marvl-tiny@random"}, {"rho": 0.5, "stage_threshold": defaults.stage_threshold}),
        ({"backbone": TINY, "rho": 0.1}, {"rho": 0.1, "stage_threshold": 0.5}),  # make() wins over the registry
        ({"backbone": TINY, "stage_threshold": 0.8}, {"rho": 0.5, "stage_threshold": 0.8}),
        ({"backbone": TINY, "reward": "sparse"}, {"rho": 0.5}),
    ]
    for kwargs, expected in cases:
        # a user task has no shipped goal images, and envs read fixed goals from the package folder only
        env = gym.make(env_id, goal_mode="episode", calibration_steps=1, **kwargs)
        try:
            params = env.unwrapped.params
            for key, value in expected.items():
                assert getattr(params, key) == value, (kwargs, key)
            assert params.alpha == defaults.alpha and params.patience == defaults.patience
            if env.unwrapped.reward_model is not None:
                assert env.unwrapped.reward_model.pipeline.tracker.threshold == expected["stage_threshold"]
                _, info = env.reset(seed=0)
                assert info["goal_source"] == "episode" and info["episode_goals_reached"] == 2
                for _ in range(2):  # the second step is past the 1-step calibration window: r_vlm > 0
                    _, reward, *_, info = env.step(env.action_space.sample())
                assert info["r_vlm"] > 0 and reward == info["r_task"] + expected["rho"] * info["r_vlm"]
        finally:
            env.close()
    # fixed goals for the user task: refused, with the command that makes them
    with pytest.raises(GoalError, match=rf"marvl goals {name}"):
        gym.make(env_id, backbone=TINY)


# --- goal modes -------------------------------------------------------------------------------------------------


def test_episode_goals_follow_the_episode():
    env = gym.make(MW_ID, backbone=TINY, goal_mode="episode")
    try:
        base = env.unwrapped
        model = base.reward_model
        goals: dict[int, np.ndarray] = {}
        for seed in (0, 1):
            _, info = env.reset(seed=seed)
            assert info["goal_source"] == "episode" and info["episode_goals_reached"] == info["n_stages"] == 2
            goals[seed] = model.pipeline.emb.goals.copy()
        assert not np.allclose(goals[0], goals[1], atol=1e-4), "different layouts give different goal images"
        _, info = env.reset(seed=0)
        assert np.array_equal(model.pipeline.emb.goals, goals[0])  # reproducible from the seed
        rollouts = model.goals.rollouts
        assert rollouts == 3
        env.reset()  # a fixed layout (the hidden goal's default) keeps its layout: no new oracle rollout
        assert model.goals.rollouts == rollouts and np.array_equal(model.pipeline.emb.goals, goals[0])
        # the stage-0 goal is this episode's own oracle frame: replay the oracle on the env's simulator
        sim, until = base.sim, base.task_spec.stages[0].until
        oracle = sim.make_oracle()
        for _ in range(base.max_episode_steps):
            sim.step(oracle())
            if until.holds(sim.signals()):
                break
        else:
            pytest.fail("oracle never reached stage 0")
        frame_emb = model.encode([sim.render()])[0]
        assert np.allclose(frame_emb, goals[0][0], atol=1e-5)
        fixed = gym.make(MW_ID, backbone=TINY)
        try:
            assert not np.allclose(fixed.unwrapped.reward_model.pipeline.emb.goals, goals[0], atol=1e-4)
        finally:
            fixed.close()
    finally:
        env.close()


def test_episode_goals_of_a_per_episode_layout_are_rolled_out_at_every_reset():
    env = gym.make(MW_ID, backbone=TINY, goal_mode="episode", layout="episode")
    try:
        model = env.unwrapped.reward_model
        env.reset(seed=0)
        first = model.pipeline.emb.goals.copy()
        env.reset()  # a new layout: new goals
        assert model.goals.rollouts == 2 and not np.allclose(model.pipeline.emb.goals, first, atol=1e-4)
    finally:
        env.close()


def test_inline_camera_uses_episode_goals():
    camera = {"position": [0.0, 0.2, 0.9], "lookat": [0.0, 0.7, 0.1], "fovy": 45.0}
    env = gym.make(MW_ID, backbone=TINY, camera=camera, calibration_steps=2)
    try:
        assert env.unwrapped.camera_name == "inline"
        _, info = env.reset(seed=0)
        assert info["goal_source"] == "episode" and info["episode_goals_reached"] == 2
        env.action_space.seed(0)
        for _ in range(3):
            _, reward, *_, info = env.step(env.action_space.sample())
            assert math.isfinite(reward) and info.keys() >= VLM_KEYS
    finally:
        env.close()


# --- backbones ------------------------------------------------------------------------------------------------------


def test_env_var_picks_the_backbone(monkeypatch):
    monkeypatch.setenv("MARVL_BACKBONE", TINY)
    env = gym.make(ORACLE_ID)
    try:
        model = env.unwrapped.reward_model
        assert model.backbone == TINY and model.encoder.spec == TINY
    finally:
        env.close()


def test_id_only_client_trains_sac(monkeypatch):
    from stable_baselines3 import SAC

    monkeypatch.setenv("MARVL_BACKBONE", TINY)
    model = SAC(
        "MlpPolicy", ORACLE_ID, learning_starts=50, batch_size=64, buffer_size=1000, seed=0, device="cpu", verbose=0
    )
    try:
        base = model.get_env().envs[0].unwrapped
        assert base.reward_model.backbone == TINY
        model.learn(total_timesteps=200)
        assert model.num_timesteps == 200 and model.replay_buffer.pos == 200
        assert np.isfinite(model.replay_buffer.rewards[:200]).all()
        assert model._n_updates > 0
    finally:
        model.get_env().close()


def test_offline_default_backbone_fails_fast_with_fixes(monkeypatch, tmp_path):
    from marvl_envs.encoders import DEFAULT_BACKBONE, BackboneUnavailable

    for var in ("MARVL_BACKBONE", "HF_HUB_CACHE", "HUGGINGFACE_HUB_CACHE"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))
    start = time.monotonic()
    with pytest.raises(BackboneUnavailable) as exc:
        gym.make(MW_ID)
    assert time.monotonic() - start < 60
    message = str(exc.value)
    assert DEFAULT_BACKBONE in message and str(tmp_path / "hf") in message
    assert "mini" in message and "/path/to/" in message and "MARVL_BACKBONE" in message


# --- vector env -----------------------------------------------------------------------------------------------------


def test_vector_env_matches_single_envs_across_autoreset():
    n, seed, steps, horizon = 3, 7, 30, 10
    # layout="episode": one threshold for all sub-envs (fixed layouts drawn by seed + i would each get their own)
    kw = {"backbone": TINY, "calibration_steps": 5, "max_episode_steps": horizon, "layout": "episode"}
    envs = gym.make_vec(MW_ID, num_envs=n, **kw)
    singles = [gym.make(MW_ID, **kw) for _ in range(n)]
    try:
        vec = envs.unwrapped
        subs = [e.reward_model for e in vec.envs]
        assert all(m.encoder is vec.encoder for m in subs)  # one encoder instance ...
        assert all(s.unwrapped.reward_model.encoder is vec.encoder for s in singles)  # ... per process
        assert all(m.calibrator is subs[0].calibrator for m in subs)  # one threshold for all sub-envs
        # the reference: single envs stepped in sub-env order, sharing one calibrator like the vector env
        shared = singles[0].unwrapped.reward_model.calibrator
        for s in singles[1:]:
            s.unwrapped.reward_model.pipeline.calibrator = shared

        obs, infos = envs.reset(seed=seed)
        ref = [s.reset(seed=seed + i) for i, s in enumerate(singles)]
        assert np.array_equal(obs, np.stack([o for o, _ in ref]))
        assert list(infos["stage"]) == [0] * n
        rng = np.random.default_rng(0)
        done = np.zeros(n, dtype=bool)
        scores = []  # stage-0 ungated scores in the order the shared calibrator saw them
        for t in range(steps):
            actions = rng.uniform(-1, 1, size=(n, *envs.single_action_space.shape)).astype(np.float32)
            obs, rewards, terminated, truncated, infos = envs.step(actions)
            for i, single in enumerate(singles):
                where = f"step {t + 1}, sub-env {i}"
                if done[i]:  # NEXT_STEP autoreset: the reset observation, reward 0, not done
                    ref_obs, ref_info = single.reset()
                    assert np.array_equal(obs[i], ref_obs), where
                    assert rewards[i] == 0.0 and not terminated[i] and not truncated[i], where
                    assert infos["_stage"][i] and infos["stage"][i] == 0, where
                    assert not infos.get("_r_vlm", np.zeros(n, dtype=bool))[i], where  # a reset info: no reward
                    assert (infos["theta"][i] is None) == (ref_info["theta"] is None), where
                    if ref_info["theta"] is not None:
                        assert np.isclose(infos["theta"][i], ref_info["theta"], atol=1e-5), where
                    continue
                ref_obs, ref_reward, ref_term, ref_trunc, ref_info = single.step(actions[i])
                assert np.allclose(obs[i], ref_obs, atol=1e-6), where
                assert np.isclose(rewards[i], ref_reward, atol=1e-5), where
                assert (terminated[i], truncated[i]) == (ref_term, ref_trunc), where
                assert infos["stage"][i] == ref_info["stage"], where
                assert infos["calibrating"][i] == ref_info["calibrating"], where
                assert (infos["theta"][i] is None) == (ref_info["theta"] is None), where
                if ref_info["theta"] is not None:
                    assert np.isclose(infos["theta"][i], ref_info["theta"], atol=1e-5), where
                assert np.isclose(infos["score"][i], ref_info["score"], atol=1e-5), where
                assert np.isclose(infos["r_vlm"][i], ref_info["r_vlm"], atol=1e-5), where
                if len(scores) < 5:
                    scores.append(ref_info["score"])
            assert list(truncated) == [(t + 1) % (horizon + 1) == horizon] * n, f"step {t + 1}"
            done = terminated | truncated
        # the shared threshold is the quantile of the first 5 scores over all sub-envs (2 vector steps)
        theta0 = subs[0].calibrator.theta[0]
        assert np.isclose(theta0, np.quantile(np.float32(scores), subs[0].params.quantile), atol=1e-6)
    finally:
        envs.close()
        for s in singles:
            s.close()


# --- process-level regression ---------------------------------------------------------------------------------

_CRASH_SCRIPT = """
import gymnasium as gym, marvl_envs
env = gym.make("MARVL-drawer-open-v0", reward="sparse", render_mode="rgb_array")
env.reset(seed=0)
env.render()
maps = open("/proc/self/maps").read()
print("mesa-llvm=" + ("yes" if "libLLVM" in maps else "no"), flush=True)
vlm = gym.make("MARVL-drawer-open-v0", backbone="tiny-random")
vlm.reset(seed=0)
vlm.step(vlm.action_space.sample())
print("ok", flush=True)
"""


def test_vlm_env_after_a_rendered_env_does_not_crash():
    import subprocess
    import sys

    repo = Path(__file__).resolve().parents[1]
    env = dict(os.environ, PYTHONPATH=str(repo) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    proc = subprocess.run(
        [sys.executable, "-c", _CRASH_SCRIPT], capture_output=True, text=True, timeout=300, cwd=repo, env=env
    )
    if "mesa-llvm=no" in proc.stdout and proc.returncode == 0:
        pytest.skip("EGL here is not Mesa llvmpipe: the crash's precondition is absent")
    assert proc.returncode == 0 and proc.stdout.rstrip().endswith("ok"), (proc.returncode, proc.stderr[-2000:])

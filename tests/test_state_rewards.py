"""The task reward's convention, the perfect-perception controls (``marvl-state``, ``progress``) and
potential-based shaping, on the real simulator (the RL issue, round 2, items 1-3)."""

from __future__ import annotations

import textwrap

import gymnasium as gym
import numpy as np
import pytest

import marvl_envs
from marvl_envs.errors import MarvlError
from marvl_envs.registry import RegistryError

DRAWER = "MARVL-drawer-open-v0"


def expert_rollout(env, steps: int, seed: int = 0) -> list[dict]:
    """The scripted expert's infos, each with the step's reward under "reward"."""
    env.reset(seed=seed)
    oracle = env.unwrapped.sim.make_oracle()
    out = []
    for _ in range(steps):
        _, reward, _, _, info = env.step(oracle())
        out.append(info | {"reward": reward})
    return out


# --- the task reward's convention -----------------------------------------------------------------------------------
@pytest.mark.parametrize(("convention", "fail", "succeed"), [("success", 0.0, 1.0), ("success-1", -1.0, 0.0)])
def test_sparse_task_reward_follows_the_convention(convention, fail, succeed):
    env = gym.make(DRAWER, reward="sparse", task_reward=convention)
    try:
        _, info = env.reset(seed=0)
        assert info["task_reward"] == convention
        rollout = expert_rollout(env, 120)
        rewards = {i["is_success"]: i["reward"] for i in rollout}
        assert rewards == {False: fail, True: succeed}
        assert all(i["r_task"] == i["reward"] for i in rollout)
    finally:
        env.close()


def test_dense_stays_the_backends_reward_and_bad_conventions_are_refused():
    env = gym.make(DRAWER, reward="dense", task_reward="success-1")
    try:
        env.reset(seed=0)
        _, reward, _, _, info = env.step(env.action_space.sample())
        assert reward == info["dense_reward"] and info["r_task"] == -1.0
    finally:
        env.close()
    with pytest.raises(MarvlError, match="task_reward"):
        gym.make(DRAWER, reward="sparse", task_reward="-1/0")


# --- the perfect-perception controls --------------------------------------------------------------------------------
def test_progress_control_renders_nothing_and_rises_to_one_at_success():
    env = gym.make(DRAWER, reward="progress", task_reward="success-1")
    try:
        base = env.unwrapped
        rollout = expert_rollout(env, 120)
        assert base.reward_model is None and base._frame is None  # no encoder, no frame
        first = next(t for t, i in enumerate(rollout) if i["is_success"])
        r = np.array([i["r_vlm"] for i in rollout])
        assert r[first] == 1.0 and r.min() >= 0.0 and r[: first - 20].max() < 0.75
        assert [i["reward"] for i in rollout[:3]] == pytest.approx([-1 + base.params.rho * x for x in r[:3]])
        stages = [i["stage"] for i in rollout]
        assert stages == sorted(stages) and stages[0] == 0 and stages[-1] == 1  # never decreases
    finally:
        env.close()


def test_marvl_state_advances_when_the_condition_holds_and_gates_after_calibration():
    env = gym.make(DRAWER, reward="marvl-state", calibration_steps=40)
    try:
        base = env.unwrapped
        reach = base.task_spec.stages[0].until
        env.reset(seed=0)
        env.action_space.seed(0)
        calibrating = [env.step(env.action_space.sample())[4] for _ in range(40)]
        assert all(i["calibrating"] and i["r_vlm"] == 0.0 and i["theta"] is None for i in calibrating)
        env.reset(seed=0)
        oracle = base.sim.make_oracle()
        for _ in range(120):
            info = env.step(oracle())[4]
            assert not info["calibrating"] and 0.0 <= info["r_vlm"] <= 1.0
            if info["stage_advanced"]:
                assert info["stage"] == 0 and reach.holds(base.sim.signals())
                break
        else:
            pytest.fail("the expert never finished the approach stage")
    finally:
        env.close()


def test_gate_floor_option_stops_paying_the_stage_start_on_the_real_env():
    """gym.make(gate_floor=0.5): the expert's first step of the drawer-pull stage (progress ~0 there) earns the stage
    under the paper's gate (theta from random steps is ~0 progress) and nothing with the floor; info["theta"] is the
    threshold the gate applied."""
    first_pull = {}
    for floor in (0.0, 0.5):
        env = gym.make(DRAWER, reward="marvl-state", calibration_steps=40, gate_floor=floor)
        try:
            env.reset(seed=0)
            env.action_space.seed(0)
            for _ in range(40):
                env.step(env.action_space.sample())
            env.reset(seed=0)
            oracle = env.unwrapped.sim.make_oracle()
            infos = [env.step(oracle())[4] for _ in range(120)]
            first_pull[floor] = next(i for i in infos if i["stage"] == 1)
        finally:
            env.close()
    assert first_pull[0.5]["theta"] == 0.5 and first_pull[0.0]["theta"] < 0.5
    assert first_pull[0.5]["score"] < 0.5 and first_pull[0.5]["r_stage"] < 0.01
    assert first_pull[0.0]["r_stage"] > first_pull[0.5]["r_stage"] + 0.4


def test_metaworld_reset_reports_the_real_distance_to_target():
    """Progress starts from obj_to_target at reset; it used to be reported as 0 there (and progress saturated)."""
    env = gym.make(DRAWER, reward="sparse")
    try:
        env.reset(seed=0)
        start = env.unwrapped.sim.signals()["obj_to_target"]
        after = env.step(np.zeros(4, np.float32))[4]
        assert start > 0.05 and start == pytest.approx(env.unwrapped.sim.signals()["obj_to_target"], abs=1e-3)
        assert not after["is_success"]
    finally:
        env.close()


# --- potential-based shaping ----------------------------------------------------------------------------------------
def test_potential_shaping_telescopes_and_pays_nothing_for_standing_still():
    gamma = 0.9
    env = gym.make(DRAWER, reward="progress", shaping="potential", gamma=gamma)
    try:
        _, info = env.reset(seed=0)
        assert info["shaping"] == "potential"
        start = env.unwrapped._potential
        rollout = expert_rollout(env, 60)
        terms = np.array([i["r_shaping"] for i in rollout])
        values = np.array([i["r_vlm"] for i in rollout])
        discounts = gamma ** np.arange(len(terms))
        # sum_t gamma^t (gamma * phi_{t+1} - phi_t) = gamma^T phi_T - phi_0
        assert np.sum(discounts * terms) == pytest.approx(gamma ** len(terms) * values[-1] - start)
        for _ in range(5):  # stand still: the potential stays, the shaping is (gamma - 1) * phi <= 0
            info = env.step(np.zeros(4, np.float32))[4]
        assert info["r_shaping"] == pytest.approx((gamma - 1) * info["r_vlm"])
    finally:
        env.close()


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"reward": "progress", "shaping": "potential"}, "needs gamma"),
        ({"reward": "progress", "shaping": "potential", "gamma": 1.5}, "needs gamma"),
        ({"reward": "progress", "gamma": 0.99}, 'only with shaping="potential"'),
        ({"reward": "sparse", "shaping": "potential", "gamma": 0.99}, "needs a shaped reward mode"),
        ({"reward": "progress", "shaping": "relative"}, "shaping"),
    ],
)
def test_bad_shaping_options_are_refused(kwargs, match):
    with pytest.raises(MarvlError, match=match):
        gym.make(DRAWER, **kwargs)


# --- the registry's progress declaration ----------------------------------------------------------------------------
def user_registry(tmp_path, progress: str) -> str:
    name = f"state-test-{abs(hash(progress)) % 10**8}"
    path = tmp_path / "tasks.toml"
    path.write_text(
        textwrap.dedent(f"""\
        schema = 1
        [tasks.{name}]
        suite = "metaworld"
        backend_task = "drawer-open-v3"
        instruction = "open the drawer"
        baseline = "robot arm"
        [[tasks.{name}.stages]]
        text = "pull the drawer open"
        until = "success > 0.5"
        progress = "{progress}"
        """)
    )
    return str(path)


def test_a_declared_progress_signal_is_used_and_checked(tmp_path):
    from marvl_envs import catalog

    marvl_envs.register_file(user_registry(tmp_path, "obj_moved -> 0.1"))
    task = next(t for n, t in catalog.registry().tasks.items() if n.startswith("state-test"))
    assert task.stages[0].progress is not None and task.stages[0].progress.signal == "obj_moved"
    with pytest.raises(RegistryError, match="unknown signal 'drawer_gap'"):
        marvl_envs.register_file(user_registry(tmp_path / "..", "drawer_gap -> 0.1"))
    with pytest.raises(RegistryError, match="progress target like"):
        marvl_envs.register_file(user_registry(tmp_path / "../..", "obj_moved > 0.1"))


def test_marvl_state_thresholds_come_from_marvl_calibrate_for_their_layout(monkeypatch, tmp_path):
    from marvl_envs.calibrate import calibrate
    from marvl_envs.reward.calibration import read_calibration

    monkeypatch.setenv("MARVL_CACHE", str(tmp_path))
    path = calibrate(DRAWER, steps=30, reward="marvl-state", layout_seed=3)
    theta = read_calibration(path)["theta"]
    env = gym.make(DRAWER, reward="marvl-state", calibration="auto", layout_seed=3)
    try:
        _, info = env.reset(seed=0)
        assert info["theta_source"] == f"file:{path}" and info["theta"] == theta[0]
        assert not env.step(env.action_space.sample())[4]["calibrating"]
    finally:
        env.close()
    other = gym.make(DRAWER, reward="marvl-state", calibration="auto", layout_seed=4)  # another layout: online
    try:
        assert other.reset(seed=0)[1]["theta_source"] == "online"
    finally:
        other.close()


@pytest.mark.parametrize("task", ["bin-picking", "door-lock", "drawer-open"])
def test_reading_the_reset_distance_changes_no_rollout(task, monkeypatch):
    """The reset's obj_to_target comes from Meta-World's evaluate_state, which bin-picking caches a scalar from and
    door-lock reads a live view of the simulator in: the rollout must stay what it was without the call."""
    from marvl_envs.sim.metaworld import MetaWorldAdapter

    actions = np.random.default_rng(1).uniform(-1, 1, (8, 4)).astype(np.float32)

    def rollout() -> np.ndarray:
        env = gym.make(f"MARVL-{task}-v0", reward="sparse")
        try:
            env.reset(seed=1)
            for a in actions:  # another layout's episode first: nothing of it may leak
                env.step(a)
            out = [env.reset(seed=5)[0]]
            for a in actions:
                obs, _, _, _, info = env.step(a)
                out += [obs, [info["dense_reward"]]]
            return np.concatenate([np.ravel(x) for x in out])
        finally:
            env.close()

    with_distance = rollout()
    monkeypatch.setattr(MetaWorldAdapter, "_reset_info", lambda self: {"success": 0.0, "obj_to_target": 0.0})
    assert np.array_equal(with_distance, rollout())


def test_a_given_calibrator_serves_every_layout() -> None:
    from marvl_envs.conditions import Condition
    from marvl_envs.progress import StageProgress, TaskProgress
    from marvl_envs.reward.gating import OnlineCalibrator
    from marvl_envs.reward.modes import MODES, RewardParams
    from marvl_envs.reward.state import StateReward

    def progress() -> TaskProgress:
        return TaskProgress([StageProgress.of(Condition.parse("d < 0.1"), {"d"})])

    given = OnlineCalibrator.from_theta([0.2])
    reward = StateReward(MODES["marvl-state"], RewardParams(), progress(), calibrator=given)
    for layout in ("episode", "fixed:3", "fixed:4"):  # an own calibrator would start empty on each new layout
        info = reward.reset({"d": 0.5}, layout=layout)
        assert reward.calibrator is given and info["theta"] == pytest.approx(0.2)
        r, diag = reward.step({"d": 0.5})
        assert not diag["calibrating"] and r == pytest.approx(float(1 / (1 + np.exp(100 * 0.2))))
    with pytest.raises(MarvlError, match="not both"):
        StateReward(MODES["marvl-state"], RewardParams(), progress(), calibration="auto", calibrator=given)

"""Every registered MARVL id behaves as a Gymnasium env: API checkers, seeding, episodes, errors, pickling.

Ids come from ``marvl_envs.ENV_IDS`` at collection time, so the tests cover whatever the registry files
declare (Meta-World and, once registered, Panda-Gym). The full sweeps are ``expensive``; one id per suite
(or a few tasks) runs in the fast set. ``reward="sparse"``/``"dense"`` need no encoder and no goal images.
"""

from __future__ import annotations

import pickle
import warnings
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from conftest import (
    assert_same,
    backend_of,
    ids_by_suite,
    is_default_camera,
    one_id_per_suite,
    run_fresh_python,
    sampled_by_suite,
)

import marvl_envs
from marvl_envs import catalog
from marvl_envs.errors import MarvlError, UnknownChoiceError

ALL_IDS = list(marvl_envs.ENV_IDS)
DEFAULT_IDS = [i for i in ALL_IDS if is_default_camera(i)]
# the per-id sweeps below run on a fixed sample (every 3rd Meta-World task, every Panda task; every 8th camera
# variant) to keep CI under its time budget; MARVL_FULL_SWEEP=1 runs them on every id
SWEEP_IDS = sampled_by_suite(DEFAULT_IDS, every=3)
SWEEP_CAMERA_IDS = sampled_by_suite([i for i in ALL_IDS if not is_default_camera(i)], every=8)
FAST_IDS = one_id_per_suite()
DRAWER = "MARVL-drawer-open-v0"

# Panda-Gym tasks where, after an episode with another layout, reset(seed=s) + step(a) does not repeat a fresh
# env's first step exactly (the object's state differs by ~5e-4; measured: reach and slide are exact), which
# gymnasium's check_step_determinism (run after its other checks have stepped the env) also detects.
PANDA_HISTORY_DEPENDENT: set[str] = set()  # fixed: a seeded reset rebuilds the PyBullet simulator


def backend_task(env_id: str) -> str:
    task, _ = catalog.id_target(env_id)
    return catalog.registry().tasks[task].backend_task


def history_params(ids: list[str]) -> list[Any]:
    params = []
    for env_id in ids:
        marks = []
        if backend_task(env_id) in PANDA_HISTORY_DEPENDENT:
            marks.append(
                pytest.mark.xfail(
                    reason="PandaAdapter.reset: reset(seed=s) after an episode with another layout is not "
                    "history-independent (the first step's object state differs by ~5e-4 from a fresh env's)",
                    strict=True,
                )
            )
        params.append(pytest.param(env_id, marks=marks))
    return params


def rollout(env: gym.Env, seed: int, actions: list[np.ndarray]) -> list[Any]:
    out: list[Any] = [env.reset(seed=seed)]
    for action in actions:
        out.append(env.step(action))
        if out[-1][2] or out[-1][3]:
            break
    return out


def seeded_actions(env: gym.Env, n: int, seed: int = 0) -> list[np.ndarray]:
    env.action_space.seed(seed)
    return [env.action_space.sample() for _ in range(n)]


def error_choices(message: str) -> list[str]:
    """The choices of an ``unknown_choice`` message, in the order it lists them."""
    assert "valid choices (closest first): " in message, message
    listed = message.split("valid choices (closest first): ", 1)[1].split(". ")[0]
    return [c.strip() for c in listed.split(",")]


# --- API checkers ------------------------------------------------------------------------------------------------


def check_basics(env: gym.Env, env_id: str) -> None:
    """dtype/space of observations, info keys, and the TimeLimit's agreement with the env."""
    base = env.unwrapped
    assert gym.spec(env_id).max_episode_steps == base.max_episode_steps == env.spec.max_episode_steps
    obs, info = env.reset(seed=0)
    assert info["is_success"] is False and info["success"] == 0.0
    env.action_space.seed(0)
    for _ in range(20):
        assert obs.dtype == np.float32, obs.dtype
        assert base.observation_space.contains(obs), obs
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert isinstance(reward, float) and np.isfinite(reward)
        assert isinstance(info["is_success"], bool)
        assert info["success"] == float(info["is_success"]) and isinstance(info["success"], float)
        assert terminated is False and truncated is False


def run_gym_checker(env_id: str) -> None:
    from gymnasium.utils.env_checker import check_env

    env = gym.make(env_id, reward="sparse", render_mode="rgb_array")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the +-inf Box bounds warnings are expected
            check_env(env.unwrapped, skip_render_check=False)
        check_basics(env, env_id)
        frame = env.render()
        suite = catalog.registry().suites[env.unwrapped.task_spec.suite]
        assert frame.dtype == np.uint8 and frame.shape == (*suite.image_size, 3)
    finally:
        env.close()


def run_sb3_checker(env_id: str) -> None:
    from stable_baselines3.common.env_checker import check_env

    env = gym.make(env_id, reward="sparse")
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # SB3 warns (does not raise) on most problems
            warnings.filterwarnings("ignore", message=".*infinity.*")
            warnings.filterwarnings("ignore", category=DeprecationWarning)
            check_env(env.unwrapped, warn=True)
    finally:
        env.close()


@pytest.mark.parametrize("env_id", history_params(FAST_IDS))
def test_gym_checker_one_per_suite(env_id):
    run_gym_checker(env_id)


@pytest.mark.parametrize("env_id", FAST_IDS)
def test_sb3_checker_one_per_suite(env_id):
    run_sb3_checker(env_id)


# Both checkers on all 350 Meta-World ids took ~8 min on 2 CPU cores (~1.3 s an id, mostly gymnasium's render
# and determinism checks), and a render of every camera id another ~2.5-5 min. A camera variant differs from its
# task's default id only in the CameraSpec its adapter renders, so: the full checkers on the sampled default-camera
# ids (SWEEP_IDS; all with MARVL_FULL_SWEEP=1), the sampled camera ids made/reset/stepped with their camera checked
# against the registry here, and every camera of the sampled tasks rendered once in test_rendering.py.
@pytest.mark.expensive
@pytest.mark.parametrize("env_id", history_params(SWEEP_IDS))
def test_gym_checker_every_default_id(env_id):
    run_gym_checker(env_id)


@pytest.mark.expensive
@pytest.mark.parametrize("env_id", SWEEP_IDS)
def test_sb3_checker_every_default_id(env_id):
    run_sb3_checker(env_id)


def check_camera_id(env_id: str, render: bool) -> None:
    task, camera = catalog.id_target(env_id)
    reg = catalog.registry()
    env = gym.make(env_id, reward="sparse", render_mode="rgb_array")
    try:
        assert env.unwrapped.camera_spec == reg.camera(task, camera) and env.unwrapped.camera_name == camera
        assert env.spec.max_episode_steps == env.unwrapped.max_episode_steps
        obs, _ = env.reset(seed=0)
        assert env.unwrapped.observation_space.contains(obs)
        env.step(env.action_space.sample())
        if render:
            frame = env.render()
            assert frame.dtype == np.uint8 and frame.shape == (*reg.suites[reg.tasks[task].suite].image_size, 3)
            assert frame.std() > 5  # not a blank frame
    finally:
        env.close()


@pytest.mark.parametrize(
    "env_id", [next(i for i in ids if not is_default_camera(i)) for ids in ids_by_suite().values()]
)
def test_camera_id_one_per_suite(env_id):
    check_camera_id(env_id, render=True)


@pytest.mark.expensive
@pytest.mark.parametrize("env_id", SWEEP_CAMERA_IDS)
def test_camera_id_every_id(env_id):
    check_camera_id(env_id, render=False)


# --- seeding -----------------------------------------------------------------------------------------------------


def check_same_seed_same_episode(make_env, env_id: str) -> None:
    a, b = make_env(env_id), make_env(env_id)
    actions = seeded_actions(a, 50)
    first, second = rollout(a, 0, actions), rollout(b, 0, actions)
    assert len(first) == 51
    assert_same(first, second)
    # and it is not trivially constant: the actions moved the state
    assert not np.array_equal(first[0][0], first[-1][0])


@pytest.mark.parametrize("env_id", [DRAWER, "MARVL-reach-corner3-v0", *FAST_IDS[1:]])
def test_same_seed_same_episode(make_env, env_id):
    check_same_seed_same_episode(make_env, env_id)


@pytest.mark.expensive
@pytest.mark.parametrize("env_id", SWEEP_IDS)
def test_same_seed_same_episode_every_task(make_env, env_id):
    check_same_seed_same_episode(make_env, env_id)


@pytest.mark.parametrize("env_id", [DRAWER, "MARVL-reach-v0", "MARVL-push-v0", *FAST_IDS[1:]])
def test_different_seeds_different_initial_observation(make_env, env_id):
    env = make_env(env_id)
    obs0, obs1 = env.reset(seed=0)[0], env.reset(seed=1)[0]
    assert not np.array_equal(obs0, obs1)
    assert np.array_equal(env.reset(seed=0)[0], obs0)
    if backend_of(env_id) == "metaworld":  # the goal (obs[-3:]) is hidden by default, the paper's protocol
        assert np.array_equal(obs0[-3:], np.zeros(3, np.float32))
        visible = make_env(env_id, goal_observation="visible")
        assert np.allclose(visible.reset(seed=0)[0][-3:], visible.unwrapped.sim.env._target_pos, atol=1e-6)


@pytest.mark.expensive
@pytest.mark.parametrize("env_id", SWEEP_IDS)
def test_different_seeds_different_initial_observation_every_task(make_env, env_id):
    # with the goal visible: some tasks (assembly, plate-slide, ...) randomise only the goal, which the default
    # hidden-goal observation zeroes, so their hidden initial observations are equal by design
    env = make_env(env_id, **({"goal_observation": "visible"} if backend_of(env_id) == "metaworld" else {}))
    assert not np.array_equal(env.reset(seed=0)[0], env.reset(seed=1)[0])


def check_seeded_reset_ignores_history(make_env, env_id: str) -> None:
    used, fresh = make_env(env_id), make_env(env_id)
    actions = seeded_actions(used, 10, seed=1)
    rollout(used, 1, actions)  # another episode (another layout) first
    assert_same(rollout(used, 123, actions[:3]), rollout(fresh, 123, actions[:3]))


@pytest.mark.parametrize("env_id", history_params(FAST_IDS))
def test_seeded_reset_ignores_history(make_env, env_id):
    check_seeded_reset_ignores_history(make_env, env_id)


@pytest.mark.expensive
@pytest.mark.parametrize("env_id", history_params(SWEEP_IDS))
def test_seeded_reset_ignores_history_every_task(make_env, env_id):
    check_seeded_reset_ignores_history(make_env, env_id)


@pytest.mark.parametrize("env_id", [DRAWER, *FAST_IDS[1:]])
def test_unseeded_resets_continue_the_seeded_sequence(make_env, env_id):
    a, b = make_env(env_id), make_env(env_id)
    actions = seeded_actions(a, 5)
    runs = []
    for env in (a, b):
        seq = [env.reset(seed=3)[0]]
        for _ in range(2):
            for action in actions:
                env.step(action)
            seq.append(env.reset()[0])
        runs.append(seq)
    assert_same(runs[0], runs[1])
    if a.unwrapped.layout == "episode":  # the unseeded resets start new episodes on new layouts
        assert not np.array_equal(runs[0][0], runs[0][1]) and not np.array_equal(runs[0][1], runs[0][2])
    else:  # a fixed layout (Meta-World's hidden goal): every episode starts on the seeded layout again
        assert_same([runs[0][0]] * 3, runs[0])


# --- episodes ----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", FAST_IDS)
def test_truncates_at_max_episode_steps(make_env, env_id):
    env = make_env(env_id).unwrapped  # the env itself truncates, not only gymnasium's TimeLimit
    n = env.max_episode_steps
    assert n == gym.spec(env_id).max_episode_steps
    if backend_of(env_id) == "metaworld":
        assert n == 500
    env.reset(seed=0)
    zeros = np.zeros(env.action_space.shape, dtype=np.float32)
    for step in range(1, n + 1):
        _, _, terminated, truncated, _ = env.step(zeros)
        assert terminated is False
        assert truncated is (step == n), step
    with pytest.raises(gym.error.ResetNeeded):
        env.step(zeros)
    env.reset(seed=1)
    env.step(zeros)  # usable again after reset


def oracle_episode(env: gym.Env, max_steps: int) -> list[tuple[bool, bool, dict]]:
    oracle = env.unwrapped.sim.make_oracle()
    out = []
    for _ in range(max_steps):
        _, _, terminated, truncated, info = env.step(oracle())
        out.append((terminated, truncated, info))
        if terminated or truncated:
            break
    return out


def test_terminate_on_success_ends_at_first_success(make_env):
    env = make_env(DRAWER, terminate_on_success=True)
    env.reset(seed=0)
    steps = oracle_episode(env, 500)
    terminated, truncated, info = steps[-1]
    assert terminated is True and truncated is False and info["is_success"] is True
    assert not any(s[2]["is_success"] for s in steps[:-1]) and not any(s[0] for s in steps[:-1])
    with pytest.raises(gym.error.ResetNeeded):
        env.unwrapped.step(env.action_space.sample())

    # default: the episode goes on after success, to the full episode length
    cont = make_env(DRAWER)
    cont.reset(seed=0)
    full = oracle_episode(cont, 1000)
    first = next(i for i, s in enumerate(full) if s[2]["is_success"])
    assert first == len(steps) - 1  # same seed, same oracle: success at the same step
    assert not any(s[0] for s in full)
    assert len(full) == cont.unwrapped.max_episode_steps and full[-1][1] is True


@pytest.mark.parametrize("task", ["reach", "push", "pick-place"])
def test_metaworld_oracle_solves_goal_tasks(make_env, task):
    # regression: the scripted experts read the goal from the observation, so it must not be hidden
    env = make_env(f"MARVL-{task}-v0", terminate_on_success=True)
    env.reset(seed=0)
    assert oracle_episode(env, 500)[-1][0] is True


@pytest.mark.parametrize("env_id", FAST_IDS)
def test_dense_reward_is_the_backends(make_env, env_id):
    dense, sparse = make_env(env_id, reward="dense"), make_env(env_id, reward="sparse")
    actions = seeded_actions(dense, 30)
    d_out, s_out = rollout(dense, 0, actions), rollout(sparse, 0, actions)
    d_rewards, s_rewards = [], []
    for (_, rd, _, _, info_d), (_, rs, _, _, info_s) in zip(d_out[1:], s_out[1:], strict=True):
        assert rd == info_d["dense_reward"] == info_s["dense_reward"]
        assert rs == float(info_s["is_success"]) == info_s["r_task"]
        d_rewards.append(rd)
        s_rewards.append(rs)
    if backend_of(env_id) == "kitchen":
        # Franka Kitchen's own reward counts the subtasks completed on a step: 0 under random actions
        # (tests/test_kitchen.py checks it on the oracle's rollout)
        assert set(d_rewards) == {0.0}
        return
    assert d_rewards != s_rewards
    assert len(set(d_rewards)) > 1  # shaped, not a constant


# --- bad input ---------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "named", "closest"),
    [
        ({"task": "drawer-opn"}, "drawer-opn", "drawer-open"),
        ({"camera": "corner5"}, "corner5", "corner"),
        ({"rewrd": "sparse"}, "rewrd", "reward"),
        ({"reward": "sprase"}, "sprase", "sparse"),
        ({"render_mode": "rgb"}, "rgb", "rgb_array"),
        ({"render_quality": "fsat"}, "fsat", "fast"),
        ({"invalid_action": "clp"}, "clp", "clip"),
    ],
)
def test_unknown_choices_list_valid_ones_closest_first(kwargs, named, closest):
    kwargs = {"reward": "sparse", **kwargs}
    with pytest.raises(UnknownChoiceError) as exc, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gymnasium warns about an undeclared render_mode first
        gym.make(DRAWER, **kwargs)
    message = str(exc.value)
    assert repr(named) in message
    choices = error_choices(message)
    assert choices[0] == closest, message
    assert isinstance(exc.value, MarvlError) and isinstance(exc.value, ValueError)


def test_unknown_camera_lists_the_tasks_cameras():
    with pytest.raises(UnknownChoiceError) as exc:
        gym.make(DRAWER, reward="sparse", camera="corner5")
    choices = error_choices(str(exc.value))
    assert set(choices) == set(catalog.registry().task_cameras("drawer-open"))
    assert choices.index("corner") < choices.index("topview") and choices.index("corner") < choices.index("oblique")


@pytest.mark.parametrize("env_id", FAST_IDS)
def test_non_finite_actions_raise_and_env_stays_usable(make_env, env_id):
    env, twin = make_env(env_id), make_env(env_id)
    env.reset(seed=0)
    twin.reset(seed=0)
    bad = np.zeros(env.action_space.shape, dtype=np.float32)
    bad[0], bad[-1] = np.nan, np.inf
    with pytest.raises(MarvlError, match=rf"indices \[0, {bad.size - 1}\]"):
        env.step(bad)
    with pytest.raises(MarvlError, match=r"indices \[1\]"):
        env.step(np.array([0.0, -np.inf, *[0.0] * (bad.size - 2)], dtype=np.float32))
    # nothing was simulated: the env continues exactly like one that never got the bad actions
    for action in seeded_actions(env, 3):
        assert_same(env.step(action), twin.step(action))


@pytest.mark.parametrize("env_id", FAST_IDS)
def test_out_of_range_actions_are_clipped_or_raise(make_env, env_id):
    env, twin = make_env(env_id), make_env(env_id)
    env.reset(seed=0)
    twin.reset(seed=0)
    n = env.action_space.shape[0]
    wild = np.array([2.0, -3.0, 0.5, 1.5, -0.2, 7.0][:n] + [0.0] * max(0, n - 6), dtype=np.float32)
    clipped = np.clip(wild, env.action_space.low, env.action_space.high)
    assert not np.array_equal(wild, clipped)
    for _ in range(3):
        assert_same(env.step(wild), twin.step(clipped))

    strict = make_env(env_id, invalid_action="raise")
    strict.reset(seed=0)
    with pytest.raises(MarvlError, match="outside the action space"):
        strict.step(wild)
    strict.step(clipped)  # in-range actions still work


@pytest.mark.parametrize("env_id", FAST_IDS)
def test_wrong_action_shape_and_step_before_reset_raise(make_env, env_id):
    env = make_env(env_id).unwrapped
    n = env.action_space.shape[0]
    with pytest.raises(gym.error.ResetNeeded):
        env.step(np.zeros(n, dtype=np.float32))
    env.reset(seed=0)
    for shape in [(n - 1,), (1, n), (n + 1,), ()]:
        with pytest.raises(MarvlError, match="shape"):
            env.step(np.zeros(shape, dtype=np.float32))
    env.step(np.zeros(n, dtype=np.float32))


# --- pickling and vector envs ------------------------------------------------------------------------------------


def test_pickled_env_matches_a_fresh_one(make_env):
    kwargs = {"camera": "corner3", "reward": "dense", "terminate_on_success": True, "invalid_action": "raise"}
    env = make_env(DRAWER, **kwargs)
    env.reset(seed=5)
    env.step(env.action_space.sample())  # mid-episode: the clone still rebuilds from its constructor arguments
    clone = pickle.loads(pickle.dumps(env.unwrapped))
    fresh = make_env(DRAWER, **kwargs).unwrapped
    try:
        assert (clone.camera_name, clone.mode.name, clone.terminate_on_success, clone.invalid_action) == (
            "corner3",
            "dense",
            True,
            "raise",
        )
        actions = seeded_actions(fresh, 10)
        assert_same(rollout(clone, 0, actions), rollout(fresh, 0, actions))
    finally:
        clone.close()


@pytest.mark.parametrize("env_id", FAST_IDS)
def test_vector_envs_sync_and_async_agree(env_id):
    envs = {
        mode: gym.make_vec(env_id, num_envs=2, vectorization_mode=mode, reward="sparse") for mode in ("sync", "async")
    }
    try:
        results = {}
        for mode, venv in envs.items():
            obs, _ = venv.reset(seed=0)
            assert obs.shape == (2, *venv.single_observation_space.shape) and obs.dtype == np.float32
            assert not np.array_equal(obs[0], obs[1])  # the two sub-envs get different seeds
            venv.action_space.seed(0)
            steps = [venv.step(venv.action_space.sample()) for _ in range(3)]
            results[mode] = (obs, [(s[0], s[1], s[2], s[3]) for s in steps])
        assert_same(results["sync"], results["async"])
    finally:
        for venv in envs.values():
            venv.close()


# --- imports -----------------------------------------------------------------------------------------------------


def test_module_prefixed_id_imports_the_package():
    code = (
        "import sys, gymnasium as gym\n"
        "assert 'marvl_envs' not in sys.modules\n"
        "env = gym.make('marvl_envs:MARVL-drawer-open-v0', reward='sparse')\n"
        "obs, info = env.reset(seed=0)\n"
        "env.step(env.action_space.sample())\n"
        "print('OK', obs.shape, type(env.unwrapped).__name__)\n"
    )
    result = run_fresh_python(code)
    assert result.returncode == 0, result.stderr
    assert "OK (39,) MarvlEnv" in result.stdout


def test_import_is_light():
    heavy = ["torch", "mujoco", "metaworld", "pybullet", "panda_gym"]
    code = (
        "import sys\n"
        "import marvl_envs\n"
        "assert len(marvl_envs.ENV_IDS) > 0\n"
        f"print(sorted(m for m in {heavy!r} if m in sys.modules))\n"
    )
    result = run_fresh_python(code)
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "[]", result.stdout

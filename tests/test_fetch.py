"""Gymnasium-Robotics Fetch: what the generic id sweeps (test_envs, test_goal_images) do not cover.

Oracle success per task, flat vs dict observations, upright frames with the goal marker where the goal is,
exact get_state/set_state, seeded resets, and the install hint when gymnasium_robotics is missing. ~15 s.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import pytest
from conftest import assert_same, run_fresh_python

pytest.importorskip("gymnasium_robotics")

from marvl_envs import catalog
from marvl_envs.compose import make_adapter
from marvl_envs.sim import FETCH_SIGNALS
from marvl_envs.sim.fetch import FetchAdapter

TASKS = ("fetch-reach", "fetch-push", "fetch-slide", "fetch-pick-and-place")
SEEDS = range(5)
# measured on seeds 0..19 (marvl_envs.sim.fetch_oracles.MEASURED_SUCCESS); on seeds 0..4: reach, pick-and-place 5/5,
# push 4/5, slide 2/5. Bars: the 0..4 rates minus a margin
MIN_SUCCESS = {"fetch-reach": 0.8, "fetch-push": 0.6, "fetch-slide": 0.2, "fetch-pick-and-place": 0.8}


def adapter(
    task: str, observation: str = "flat", size: tuple[int, int] = (224, 224), quality: str = "fast"
) -> FetchAdapter:
    reg = catalog.registry()
    sim = make_adapter(reg.tasks[task], reg.camera(task, None), size, quality, observation)
    assert isinstance(sim, FetchAdapter)
    return sim


@pytest.mark.parametrize("task", TASKS)
def test_oracle_solves_its_task_and_passes_the_stages_in_order(task):
    sim = adapter(task, size=(32, 32))
    stages = catalog.registry().tasks[task].stages
    wins = 0
    try:
        for seed in SEEDS:
            sim.reset(seed, fresh=True)
            oracle = sim.make_oracle()
            fired, success = 0, False
            for _ in range(sim.max_episode_steps):  # the env's own 50-step episode
                action = oracle()
                assert action.dtype == np.float32 and action.shape == (4,) and np.all(np.abs(action) <= 1.0)
                _, info = sim.step(action)
                signals = sim.signals()
                assert set(signals) == FETCH_SIGNALS
                assert signals["success"] == float(sim.is_success(info))
                assert sim.dense_reward(info) == pytest.approx(-signals["obj_to_target"])
                while fired < len(stages) and stages[fired].until.holds(signals):
                    fired += 1
                success |= sim.is_success(info)
            if success:
                assert fired == len(stages), f"seed {seed}: success, but only {fired} stages passed"
            wins += success
    finally:
        sim.close()
    assert wins / len(SEEDS) >= MIN_SUCCESS[task], f"{task}: {wins}/{len(SEEDS)}"


def test_flat_is_the_dict_observation_concatenated():
    flat, as_dict = adapter("fetch-push"), adapter("fetch-push", "dict")
    try:
        assert isinstance(as_dict.observation_space, gym.spaces.Dict)
        assert flat.observation_space.shape == (25 + 3,)
        rng = np.random.default_rng(0)
        pairs = [(flat.reset(7)[0], as_dict.reset(7)[0])]
        for action in rng.uniform(-1, 1, (10, 4)).astype(np.float32):
            pairs.append((flat.step(action)[0], as_dict.step(action)[0]))
        for f, d in pairs:
            assert f.dtype == np.float32 and all(v.dtype == np.float32 for v in d.values())
            assert flat.observation_space.contains(f) and as_dict.observation_space.contains(d)
            assert np.array_equal(f, np.concatenate([d["observation"], d["desired_goal"]]))
            assert np.array_equal(d["achieved_goal"], d["observation"][3:6])  # the block
    finally:
        flat.close()
        as_dict.close()


def test_dict_observation_through_gym_make(make_env):
    env = make_env("MARVL-fetch-reach-v0", observation="dict")
    obs, _ = env.reset(seed=0)
    assert set(obs) == {"observation", "achieved_goal", "desired_goal"} and obs["observation"].shape == (10,)
    assert env.observation_space.contains(obs)


def project(camera, point: np.ndarray, size: tuple[int, int]) -> tuple[float, float]:
    """(row, col) of a world point in an upright frame of a free camera (z up)."""
    position, lookat = np.asarray(camera.position), np.asarray(camera.lookat)
    forward = (lookat - position) / np.linalg.norm(lookat - position)
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, forward)
    d = point - position
    focal = (size[0] / 2) / math.tan(math.radians(camera.fovy) / 2)
    return size[0] / 2 - focal * (d @ up) / (d @ forward), size[1] / 2 + focal * (d @ right) / (d @ forward)


@pytest.mark.parametrize(("task", "seed"), [("fetch-reach", 1), ("fetch-push", 0), ("fetch-slide", 0)])
def test_frames_are_upright_and_show_the_goal_where_it_is(task, seed):
    # the red goal sphere must be drawn at the goal (the backend only moves it in its own render()), and an
    # upside-down or mirrored frame would put it elsewhere
    reg = catalog.registry()
    sim = adapter(task)
    try:
        sim.reset(seed)
        goal = np.asarray(sim.env.goal, float)
        off_centre = 0
        for name in reg.task_cameras(task):
            camera = reg.camera(task, name)
            frame = sim.render(camera).astype(int)
            red = (frame[..., 0] > 150) & (frame[..., 1] < 60) & (frame[..., 2] < 60)
            expected = project(camera, goal, sim.image_size)
            # only red near the goal's projection: the robot has a red part of its own (seen from the top)
            rows, cols = np.mgrid[: red.shape[0], : red.shape[1]]
            near = red & (np.hypot(rows - expected[0], cols - expected[1]) < 10)
            assert near.sum() >= 4, f"{name}: no goal marker at the goal's place in the frame {expected}"
            centroid = rows[near].mean(), cols[near].mean()
            assert np.hypot(centroid[0] - expected[0], centroid[1] - expected[1]) < 3, (name, expected, centroid)
            off_centre += np.hypot(expected[0] - sim.image_size[0] / 2, expected[1] - sim.image_size[1] / 2) > 25
    finally:
        sim.close()
    assert off_centre >= 2  # so a frame turned by 180 degrees (or mirrored) would have put the marker elsewhere


@pytest.mark.parametrize("task", TASKS)
def test_set_state_restores_the_episode_exactly(task):
    sim = adapter(task, size=(64, 64))
    try:
        sim.reset(3)
        oracle = sim.make_oracle()
        for _ in range(12):
            sim.step(oracle())
        state, frame = sim.get_state(), sim.render()
        actions = np.random.default_rng(0).uniform(-1, 1, (15, 4)).astype(np.float32)

        def run() -> list:
            return [(*sim.step(a), sim.signals()) for a in actions] + [sim.render()]

        first = run()
        sim.reset(4)  # another episode (another goal) in between
        sim.set_state(state)
        assert np.array_equal(sim.render(), frame)
        assert_same(run(), first)
    finally:
        sim.close()


@pytest.mark.parametrize("task", TASKS[1:])
def test_seeded_reset_ignores_history_and_seeds_differ(task):
    used, fresh = adapter(task, size=(32, 32)), adapter(task, size=(32, 32))
    actions = np.random.default_rng(1).uniform(-1, 1, (10, 4)).astype(np.float32)
    try:
        used.reset(1)
        for a in actions:
            used.step(a)
        runs = []
        for sim in (used, fresh):
            runs.append([sim.reset(123, fresh=True)] + [sim.step(a) for a in actions[:5]])
        assert_same(runs[0], runs[1])
        other = fresh.reset(124)[0]
        assert not np.array_equal(runs[0][0][0][-3:], other[-3:])  # another goal
        assert not np.array_equal(runs[0][0][0][3:6], other[3:6])  # another object position
    finally:
        used.close()
        fresh.close()


def test_a_missing_gymnasium_robotics_names_the_robotics_extra():
    out = run_fresh_python(
        "import sys\n"
        "sys.modules['gymnasium_robotics'] = None\n"
        "import gymnasium as gym, marvl_envs\n"
        "from marvl_envs.sim import MissingBackendError\n"
        "try:\n"
        "    gym.make('MARVL-fetch-push-v0', reward='sparse')\n"
        "except MissingBackendError as e:\n"
        "    print('refused:', e)\n"
    )
    assert out.returncode == 0, out.stderr
    assert "refused:" in out.stdout and "pip install 'marvl-envs[robotics]'" in out.stdout
    assert "'gymnasium_robotics'" in out.stdout


def test_backend_version_names_both_packages():
    sim = adapter("fetch-reach", size=(16, 16))
    try:
        version = sim.backend_version()
    finally:
        sim.close()
    assert version.startswith("gymnasium-robotics 1.") and ", mujoco 3." in version


def test_goal_generation_reproduces_the_shipped_fetch_images(tmp_path):
    import json

    from marvl_envs.goal_generation import generate
    from marvl_envs.goals import MANIFEST, default_goals_root

    task, camera = "fetch-push", "front"
    generate([task], cameras=[camera], root=tmp_path)
    roots = (tmp_path, default_goals_root(catalog.registry().tasks[task]))
    new, old = (json.loads((root / task / camera / MANIFEST).read_text()) for root in roots)
    assert new["seed"] == old["seed"] and new["start"]["sha256"] == old["start"]["sha256"]
    assert [(s["step"], s["sha256"]) for s in new["stages"]] == [(s["step"], s["sha256"]) for s in old["stages"]]


def test_episodes_are_the_backends_whether_or_not_frames_are_drawn():
    # the backend's own render() runs mj_forward, which changes the next step's warm start; ours must not
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    sim, backend = adapter("fetch-pick-and-place", "dict", size=(32, 32)), gym.make("FetchPickAndPlace-v4").unwrapped
    try:
        sim.reset(5)
        backend.reset(seed=5)
        for action in np.random.default_rng(0).uniform(-1, 1, (30, 4)).astype(np.float32):
            sim.render()
            ours, theirs = sim.step(action)[0], backend.step(action)[0]
            assert np.array_equal(ours["observation"], theirs["observation"].astype(np.float32))
    finally:
        sim.close()
        backend.close()


def test_decimated_render_quality_draws_the_same_scene():
    pytest.importorskip("fast_simplification")
    fast, dec = adapter("fetch-push", size=(96, 96)), adapter("fetch-push", size=(96, 96), quality="decimated")
    try:
        fast.reset(0)
        dec.reset(0)
        a, b = fast.render().astype(np.int16), dec.render().astype(np.int16)
        assert 0.0 < np.abs(a - b).mean() < 4.0  # the arm's meshes coarser, the goal sphere where it was
        red = lambda f: (f[..., 0] > 150) & (f[..., 1] < 60) & (f[..., 2] < 60)  # noqa: E731
        assert red(a).sum() >= 2 and abs(int(red(a).sum()) - int(red(b).sum())) <= 2
    finally:
        fast.close()
        dec.close()

"""Render workers (``num_workers=W``) against the in-process vector env: same results, clean failure, clean close.

Few worker start-ups (each imports Meta-World and MuJoCo): one W=2 vector env for the module, one SB3 env.
"""

from __future__ import annotations

import os
import signal
import time
from typing import Any

import gymnasium as gym
import numpy as np
import psutil
import pytest
from conftest import assert_same

import marvl_envs  # noqa: F401 - registers the ids
from marvl_envs.vector_workers import RenderWorkerError

ENV_ID = "MARVL-drawer-open-v0"
# a VLM reward whose CTS gate opens after 3 steps, so frames, embeddings and rewards are really compared;
# 5-step episodes, so 12 steps cross two autoresets; a non-default simulator option (goal_observation),
# so an option the workers' adapters did not get shows up as different observations
OPTIONS: dict[str, Any] = dict(
    backbone="mini",
    reward="marvl",
    calibration_steps=3,
    render_mode="rgb_array",
    max_episode_steps=5,
    goal_observation="visible",
)
N_ENVS, N_STEPS = 3, 12


def actions(n_steps: int, n_envs: int) -> list[np.ndarray]:
    rng = np.random.default_rng(7)
    return [rng.uniform(-1, 1, size=(n_envs, 4)).astype(np.float32) for _ in range(n_steps)]


@pytest.fixture(scope="module")
def workers() -> Any:
    envs = gym.make_vec(ENV_ID, num_envs=N_ENVS, num_workers=2, **OPTIONS)
    yield envs
    envs.close()


def test_workers_match_in_process_across_autoresets(workers: Any) -> None:
    local = gym.make_vec(ENV_ID, num_envs=N_ENVS, **OPTIONS)
    try:
        assert_same(workers.reset(seed=11), local.reset(seed=11), "reset")
        assert_same(workers.render(), local.render(), "reset frames")
        ended, rewarded = 0, False
        for t, action in enumerate(actions(N_STEPS, N_ENVS)):
            got, want = workers.step(action), local.step(action)
            assert_same(got, want, f"step {t}")
            assert_same(workers.render(), local.render(), f"frames at step {t}")
            ended += int(np.sum(want[3]))
            rewarded |= bool(np.any(want[4].get("r_vlm", 0) != 0))
        assert ended == 2 * N_ENVS, "the steps must cross autoresets"
        assert rewarded, "the gate never opened: the VLM rewards were not compared"
        # a second seeded reset, mid-episode, gives the same episodes again
        assert_same(workers.reset(seed=12), local.reset(seed=12), "second reset")
    finally:
        local.close()


def test_workers_hold_the_simulators_and_no_torch(workers: Any) -> None:
    # a sub-env's spec is what gym.make takes: the vector-only num_workers is not in it
    assert "num_workers" not in workers.get_attr("spec")[0].kwargs
    for pid in workers.unwrapped.pool.pids:
        modules = psutil.Process(pid).memory_maps()
        paths = " ".join(m.path for m in modules)
        assert "mujoco" in paths, "the worker should have loaded MuJoCo"
        assert "libtorch" not in paths, f"render worker {pid} loaded torch"


def test_sb3_workers_match_in_process() -> None:
    from marvl_envs.sb3 import make_sb3_vec_env

    options = {k: v for k, v in OPTIONS.items() if k != "max_episode_steps"}
    with_workers = make_sb3_vec_env(ENV_ID, n_envs=2, seed=5, monitor=False, num_workers=1, **options)
    local = make_sb3_vec_env(ENV_ID, n_envs=2, seed=5, monitor=False, **options)
    try:
        for venv in (with_workers, local):
            venv.set_attr("max_episode_steps", 4)  # SB3 resets in the same step: terminal_observation
        assert_same(with_workers.reset(), local.reset(), "reset")
        ended = 0
        for t, action in enumerate(actions(6, 2)):
            got, want = with_workers.step(action), local.step(action)
            assert_same(list(got), list(want), f"step {t}")
            ended += sum("terminal_observation" in info for info in want[3])
        assert ended == 2, "the steps must cross an SB3 reset"
    finally:
        with_workers.close()
        local.close()


def test_a_killed_worker_raises_and_close_leaves_no_process(workers: Any) -> None:
    pool = workers.unwrapped.pool
    pids = list(pool.pids)
    workers.reset(seed=0)
    os.kill(pids[1], signal.SIGKILL)
    start = time.monotonic()
    with pytest.raises(RenderWorkerError, match=r"render worker 1 .*SIGKILL"):
        for action in actions(3, N_ENVS):
            workers.step(action)
    assert time.monotonic() - start < 10
    with pytest.raises(RenderWorkerError, match="make a new vector env"):
        workers.step(actions(1, N_ENVS)[0])
    workers.close()
    for pid in pids:
        assert not psutil.pid_exists(pid) or psutil.Process(pid).status() == psutil.STATUS_ZOMBIE, pid


def test_num_workers_errors() -> None:
    with pytest.raises(ValueError, match="num_workers"):
        gym.make_vec(ENV_ID, num_envs=2, num_workers=-1, reward="sparse")
    with pytest.raises(ValueError, match="more than num_envs"):
        gym.make_vec(ENV_ID, num_envs=1, num_workers=2, reward="sparse")

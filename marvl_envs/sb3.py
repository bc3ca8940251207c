"""Stable-Baselines3 integration: a VecEnv that encodes all sub-env frames in one batch.

Example:
    >>> from stable_baselines3 import SAC
    >>> from marvl_envs.sb3 import make_sb3_vec_env
    >>> venv = make_sb3_vec_env("MARVL-drawer-open-v0", n_envs=4, backbone="mini")  # doctest: +SKIP
    >>> SAC("MlpPolicy", venv).learn(10_000)  # doctest: +SKIP

SB3's own ``make_vec_env("MARVL-drawer-open-v0", n_envs=4)`` works too (one encoder forward per
sub-env per step); this one batches the forward and shares one CTS threshold, as ``gym.make_vec`` does.
SB3 semantics: a finished sub-env is reset in the same step, its last observation is in
``info["terminal_observation"]`` and ``info["TimeLimit.truncated"]`` marks truncation.
``num_workers=W`` simulates and renders in W worker processes (see ``marvl_envs.vector_workers``).
"""

from __future__ import annotations

from collections.abc import Callable
from copy import deepcopy
from typing import Any

import numpy as np
from stable_baselines3.common.vec_env import DummyVecEnv, VecEnv, VecMonitor

from marvl_envs import catalog
from marvl_envs.env import MarvlEnv, SimStep
from marvl_envs.vector import share_calibrator


class MarvlBatchedVecEnv(DummyVecEnv):
    """DummyVecEnv over raw :class:`MarvlEnv` sub-envs with one batched encoder forward per step."""

    envs: list[MarvlEnv]  # type: ignore[assignment]

    def __init__(self, n_envs: int, **env_kwargs: Any) -> None:
        super().__init__(self._env_makers(n_envs, env_kwargs))
        share_calibrator(self.envs)

    def _env_makers(self, n_envs: int, env_kwargs: dict[str, Any]) -> list[Callable[[], Any]]:
        return [lambda: MarvlEnv(**env_kwargs) for _ in range(n_envs)]

    def _step_simulations(self) -> list[SimStep]:
        return [env.step_simulation(action) for env, action in zip(self.envs, self.actions, strict=True)]

    def step_wait(self) -> Any:
        partials = self._step_simulations()
        model = self.envs[0].reward_model
        embeddings = model.encode([p.rendered for p in partials]) if model is not None else [None] * self.num_envs
        for i, (env, partial) in enumerate(zip(self.envs, partials, strict=True)):
            obs, self.buf_rews[i], terminated, truncated, self.buf_infos[i] = env.finish_step(partial, embeddings[i])
            self.buf_dones[i] = terminated or truncated
            self.buf_infos[i]["TimeLimit.truncated"] = truncated and not terminated
            if self.buf_dones[i]:
                self.buf_infos[i]["terminal_observation"] = obs
                obs, self.reset_infos[i] = env.reset()
            self._save_obs(i, obs)
        return self._obs_from_buf(), np.copy(self.buf_rews), np.copy(self.buf_dones), deepcopy(self.buf_infos)


class MarvlWorkerVecEnv(MarvlBatchedVecEnv):
    """:class:`MarvlBatchedVecEnv` whose sub-envs simulate and render in ``num_workers`` worker processes."""

    def __init__(self, n_envs: int, num_workers: int, **env_kwargs: Any) -> None:
        from marvl_envs.vector_workers import WorkerPool

        self.pool = WorkerPool(n_envs, num_workers)
        try:
            super().__init__(n_envs, **env_kwargs)
        except BaseException:
            self.pool.close()
            raise

    def _env_makers(self, n_envs: int, env_kwargs: dict[str, Any]) -> list[Callable[[], Any]]:
        from functools import partial

        from marvl_envs.vector_workers import WorkerSubEnv

        return [partial(WorkerSubEnv, self.pool, slot, **env_kwargs) for slot in range(n_envs)]

    def _step_simulations(self) -> list[SimStep]:
        from marvl_envs.vector_workers import step_simulations

        partials = step_simulations(self.envs, self.pool, dict(enumerate(self.actions)))  # type: ignore[arg-type]
        return [partials[i] for i in range(self.num_envs)]

    def close(self) -> None:
        super().close()
        self.pool.close()


def make_sb3_vec_env(
    env_id: str,
    n_envs: int = 1,
    seed: int | None = None,
    monitor: bool = True,
    num_workers: int = 0,
    **env_kwargs: Any,
) -> VecEnv:
    """An SB3 VecEnv for a MARVL id; ``env_kwargs`` are the options of ``gym.make``.

    ``num_workers=0``: all sub-envs in this process; ``W >= 1``: their simulators in W worker processes.

    With ``monitor=True`` it is wrapped in ``VecMonitor`` so SB3 logs episode return, length and
    success rate (from ``info["is_success"]``).
    """
    import marvl_envs  # noqa: F401 - registers the ids

    task, camera = catalog.id_target(env_id) if env_id in catalog.env_ids() else (None, None)
    if task is None:
        from marvl_envs.errors import unknown_choice

        raise unknown_choice("env id", env_id, catalog.env_ids())
    kwargs = {"task": task, "camera": camera, **env_kwargs}
    from marvl_envs.vector_workers import check_num_workers

    num_workers = check_num_workers(num_workers)  # "2" and True are refused by name, not a TypeError
    venv: VecEnv = (
        MarvlWorkerVecEnv(n_envs, num_workers, **kwargs) if num_workers else MarvlBatchedVecEnv(n_envs, **kwargs)
    )
    if seed is not None:
        venv.seed(seed)
    if monitor:
        venv = VecMonitor(venv, info_keywords=("is_success",))
    return venv


__all__ = [
    "MarvlBatchedVecEnv",
    "MarvlWorkerVecEnv",
    "make_sb3_vec_env",
]

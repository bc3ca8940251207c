"""A batched vector env: N sub-envs in this process, one encoder forward for all their frames.

``gym.make_vec("MARVL-drawer-open-v0", num_envs=8)`` uses this (the ids register it as their
``vector_entry_point``; ``vectorization_mode="sync"/"async"`` still give Gymnasium's own). Per step:
every sub-env simulates and renders, the N frames go through the encoder in one batch, then every
sub-env computes its reward from its embedding. The encoder is a per-process singleton, so 8
sub-envs hold one model, and all sub-envs share their CTS calibrators (one threshold per layout).

Autoreset follows Gymnasium 1.x's default, ``AutoresetMode.NEXT_STEP``: the step after a sub-env's
episode ends resets that sub-env and returns its first observation, with reward 0 and
terminated = truncated = False.

``num_workers=W`` (W >= 1) moves the simulators into W render worker processes
(``marvl_envs.vector_workers``); the encoder, rewards and infos stay here and are the same.
"""

from __future__ import annotations

import copy
import time
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import EnvSpec
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space, concatenate, create_empty_array

from marvl_envs.compose import EnvParts
from marvl_envs.env import MarvlEnv, SimStep
from marvl_envs.errors import MarvlInputError
from marvl_envs.sim.base import SimAdapter


def share_calibrator(envs: list[MarvlEnv]) -> None:
    """Give every sub-env the first one's CTS thresholds, so a vector env has one threshold per layout."""
    first = envs[0].reward_model
    if first is None:
        return
    for env in envs[1:]:
        assert env.reward_model is not None
        env.reward_model.share_calibrator(first)


class MarvlVectorEnv(VectorEnv):
    """N :class:`MarvlEnv` sub-envs with batched encoding.

    Example:
        >>> import gymnasium as gym, marvl_envs
        >>> envs = gym.make_vec("MARVL-drawer-open-v0", num_envs=2, reward="sparse")
        >>> obs, info = envs.reset(seed=0)
        >>> obs.shape
        (2, 39)
    """

    metadata = {"render_modes": ["rgb_array"], "autoreset_mode": AutoresetMode.NEXT_STEP}  # noqa: RUF012

    def __init__(self, num_envs: int, max_episode_steps: int | None = None, **env_kwargs: Any) -> None:
        if num_envs < 1:
            raise MarvlInputError(f"num_envs must be >= 1, got {num_envs}")
        self.envs = self._make_envs(num_envs, env_kwargs)
        first = self.envs[0]
        if max_episode_steps is not None:
            for env in self.envs:
                env.max_episode_steps = min(env.max_episode_steps, int(max_episode_steps))
        share_calibrator(self.envs)
        self.num_envs = num_envs
        self.single_observation_space = first.observation_space
        self.single_action_space = first.action_space
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.render_mode = first.render_mode
        self._spec: EnvSpec | None = None
        self._autoreset = np.zeros(num_envs, dtype=bool)
        self._obs: Any = create_empty_array(self.single_observation_space, n=num_envs, fn=np.zeros)
        # seconds spent per stage of step() so far (bench/bench_vector_workers.py prints the split)
        self.stage_seconds: dict[str, float] = {}

    def _make_envs(self, num_envs: int, env_kwargs: dict[str, Any]) -> list[MarvlEnv]:
        check_shared_parts(env_kwargs.get("parts"), num_envs)
        return [MarvlEnv(**env_kwargs) for _ in range(num_envs)]

    def _step_simulations(self, actions: dict[int, Any]) -> dict[int, SimStep]:
        """``step_simulation`` of the given sub-envs (index -> action); the workers' env does it in parallel."""
        start = time.perf_counter()
        partials = {i: self.envs[i].step_simulation(action) for i, action in actions.items()}
        self._add_seconds("simulate", time.perf_counter() - start)
        return partials

    def _add_seconds(self, stage: str, seconds: float) -> None:
        self.stage_seconds[stage] = self.stage_seconds.get(stage, 0.0) + seconds

    @property
    def stage_split(self) -> dict[str, float]:
        """Seconds per stage of step() so far (reset, simulate, encode, reward)."""
        return dict(self.stage_seconds)

    @property
    def spec(self) -> EnvSpec | None:
        return self._spec

    @spec.setter
    def spec(self, spec: EnvSpec | None) -> None:
        # gym.make_vec sets the vector env's spec after construction; give each sub-env the spec gym.make
        # would have given it (the id, without the vector-only kwargs), so that get_attr("spec") names
        # the id, as it does for Gymnasium's Sync/AsyncVectorEnv
        self._spec = spec
        for env in self.envs:
            env.spec = None if spec is None else single_env_spec(spec)

    @property
    def encoder(self) -> Any:
        model = self.envs[0].reward_model
        return None if model is None else model.encoder

    def reset(
        self, *, seed: int | list[int | None] | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        if seed is None or isinstance(seed, int):
            seeds: list[int | None] = [None if seed is None else seed + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise MarvlInputError(f"reset got {len(seeds)} seeds for {self.num_envs} sub-envs")
        if seed is not None:
            self._np_random_seed = seed  # type: ignore[assignment]
        infos: dict[str, Any] = {}
        observations = []
        for i, (env, s) in enumerate(zip(self.envs, seeds, strict=True)):
            obs, info = env.reset(seed=s, options=options)
            observations.append(obs)
            infos = self._add_info(infos, info, i)
        self._autoreset[:] = False
        self._obs = concatenate(self.single_observation_space, observations, self._obs)
        return self._obs.copy() if isinstance(self._obs, np.ndarray) else self._obs, infos

    def step(self, actions: Any) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        actions = list(gym.vector.utils.iterate(self.action_space, actions))
        rewards = np.zeros(self.num_envs, dtype=np.float64)
        terminated = np.zeros(self.num_envs, dtype=bool)
        truncated = np.zeros(self.num_envs, dtype=bool)
        observations: list[Any] = [None] * self.num_envs
        infos: dict[str, Any] = {}
        start = time.perf_counter()
        # resets first, then the other sub-envs' simulation: neither touches another sub-env's state,
        # so this is the order a one-by-one loop would give, and the simulations can run in parallel
        for i in map(int, np.flatnonzero(self._autoreset)):
            observations[i], info = self.envs[i].reset()
            infos = self._add_info(infos, info, i)
        self._add_seconds("reset", time.perf_counter() - start)
        partials = self._step_simulations({i: a for i, a in enumerate(actions) if not self._autoreset[i]})
        start = time.perf_counter()
        embeddings = self._encode([p.rendered for p in partials.values()]) if self.encoder is not None else None
        encoded = time.perf_counter()
        self._add_seconds("encode", encoded - start)
        for j, (i, partial) in enumerate(partials.items()):
            emb = None if embeddings is None else embeddings[j]
            observations[i], rewards[i], terminated[i], truncated[i], info = self.envs[i].finish_step(partial, emb)
            infos = self._add_info(infos, info, i)
        self._add_seconds("reward", time.perf_counter() - encoded)
        self._autoreset = terminated | truncated
        self._obs = concatenate(self.single_observation_space, observations, self._obs)
        obs = self._obs.copy() if isinstance(self._obs, np.ndarray) else self._obs
        return obs, rewards, terminated, truncated, infos

    def _encode(self, frames: list[np.ndarray]) -> np.ndarray | None:
        if not frames:
            return None
        return self.encoder.encode_images(np.stack(frames))

    def render(self) -> Any:
        return tuple(env.render() for env in self.envs) if self.render_mode == "rgb_array" else None

    # --- sub-env access, as Gymnasium's SyncVectorEnv has it (skrl's wrapper renders via call("render")) ------
    def call(self, name: str, *args: Any, **kwargs: Any) -> tuple[Any, ...]:
        """Call the sub-envs' method ``name`` with args and kwargs (or read the attribute, if not callable).

        Returns:
            The results, one per sub-env.
        """
        results = []
        for env in self.envs:
            function = env.get_wrapper_attr(name)
            results.append(function(*args, **kwargs) if callable(function) else function)
        return tuple(results)

    def get_attr(self, name: str) -> tuple[Any, ...]:
        """The sub-envs' attribute ``name``, one per sub-env (a method is called, as SyncVectorEnv does)."""
        return self.call(name)

    def set_attr(self, name: str, values: list[Any] | tuple[Any, ...] | Any) -> None:
        """Set the sub-envs' attribute ``name``: to each value of a list/tuple of ``num_envs`` values, or all
        to one value.

        Raises:
            ValueError: a list or tuple whose length is not ``num_envs``.
        """
        if not isinstance(values, (list, tuple)):
            values = [values for _ in range(self.num_envs)]
        if len(values) != self.num_envs:
            raise MarvlInputError(
                "Values must be a list or tuple with length equal to the number of environments. "
                f"Got `{len(values)}` values for {self.num_envs} environments."
            )
        for env, value in zip(self.envs, values, strict=True):
            env.set_wrapper_attr(name, value)

    def close_extras(self, **kwargs: Any) -> None:
        for env in self.envs:
            env.close()


def check_shared_parts(parts: EnvParts | None, num_envs: int) -> None:
    """Refuse parts that ``num_envs`` sub-envs cannot share (one simulator adapter, one reward model); the
    registry, a backend entry, a simulator factory and an encoder are shared, as the encoder cache's is."""
    if parts is None or num_envs == 1:
        return
    for name, one in (("sim", isinstance(parts.sim, SimAdapter)), ("reward_model", parts.reward_model is not None)):
        if one:
            raise MarvlInputError(
                f"parts.{name} is one object, and {num_envs} sub-envs cannot share it: pass a factory as parts.sim "
                "(e.g. the adapter class's build), leave the reward model to the env, or use num_envs=1"
            )


_VECTOR_KWARGS = ("num_envs", "num_workers", "vectorization_mode", "vector_kwargs", "wrappers")


def single_env_spec(spec: EnvSpec) -> EnvSpec:
    """The spec of one sub-env of a vector env made by ``gym.make_vec`` with ``spec``."""
    single = copy.deepcopy(spec)
    kwargs = {k: v for k, v in spec.kwargs.items() if k not in _VECTOR_KWARGS}
    # make_vec passes the id's episode length as a kwarg; gym.make keeps it in the spec instead
    if kwargs.get("max_episode_steps") is not None:
        single.max_episode_steps = int(kwargs.pop("max_episode_steps"))
    kwargs.pop("max_episode_steps", None)
    single.kwargs = kwargs
    return single


class MarvlWorkerVectorEnv(MarvlVectorEnv):
    """:class:`MarvlVectorEnv` whose sub-envs simulate and render in ``num_workers`` worker processes.

    Same observations, rewards and infos as ``num_workers=0`` for the same seeds; one encoder, here.
    Close it (or use it as a context manager) to stop the workers; they also exit with this process.
    """

    def __init__(
        self, num_envs: int, num_workers: int, max_episode_steps: int | None = None, **env_kwargs: Any
    ) -> None:
        from marvl_envs.vector_workers import WorkerPool

        if num_envs < 1:
            raise MarvlInputError(f"num_envs must be >= 1, got {num_envs}")
        self.pool = WorkerPool(num_envs, num_workers)
        try:
            super().__init__(num_envs, max_episode_steps=max_episode_steps, **env_kwargs)
        except BaseException:
            self.pool.close()
            raise

    def _make_envs(self, num_envs: int, env_kwargs: dict[str, Any]) -> list[MarvlEnv]:
        from marvl_envs.vector_workers import make_worker_envs

        parts = env_kwargs.get("parts")
        kept = [] if parts is None else [p for p in parts.given() if p != "encoder"]
        if kept:  # the workers build their simulators from the built-in registry and backend table
            raise MarvlInputError(
                f"parts ({', '.join(kept)}) do not reach render workers, which build their simulators from the "
                "built-in registry and backend table: use num_workers=0, or pass only an encoder"
            )
        return list(make_worker_envs(self.pool, env_kwargs))

    def _step_simulations(self, actions: dict[int, Any]) -> dict[int, SimStep]:
        from marvl_envs.vector_workers import step_simulations

        return step_simulations(self.envs, self.pool, actions)  # type: ignore[arg-type]

    @property
    def stage_split(self) -> dict[str, float]:
        """Seconds per stage so far: the workers' sim, render and transfer, and this process's stages."""
        return {**self.pool.seconds, **self.stage_seconds}

    def close_extras(self, **kwargs: Any) -> None:
        super().close_extras(**kwargs)
        self.pool.close()


def make_vector_env(num_envs: int = 1, num_workers: int = 0, **kwargs: Any) -> MarvlVectorEnv:
    """``vector_entry_point`` of every MARVL id (gymnasium passes the id's kwargs + the user's).

    ``num_workers=0``: all sub-envs in this process; ``W >= 1``: W render worker processes.
    """
    from marvl_envs.vector_workers import check_num_workers

    num_workers = check_num_workers(num_workers)
    if num_workers == 0:
        return MarvlVectorEnv(num_envs=num_envs, **kwargs)
    return MarvlWorkerVectorEnv(num_envs=num_envs, num_workers=num_workers, **kwargs)


__all__ = [
    "MarvlVectorEnv",
    "MarvlWorkerVectorEnv",
    "check_shared_parts",
    "make_vector_env",
    "share_calibrator",
    "single_env_spec",
]

"""Render workers: the sub-envs' simulators run in worker processes, the encoder stays here.

``gym.make_vec(id, num_envs=N, num_workers=W)`` (and ``make_sb3_vec_env(..., num_workers=W)``) split a
step in two places. W worker processes each own about N/W simulator adapters: they step them, render
the frames into one shared-memory block and send back the small things (observation, success, dense
reward) through a pipe. The main process keeps everything else: one :class:`MarvlEnv` per sub-env with
its reward model, episode seeding, step counting, termination and infos, so rewards and infos come from
the same code as with ``num_workers=0``; its ``sim`` is a :class:`RemoteSim` stand-in that hands over
what the worker computed. The N frames are encoded in one batched forward here.

Workers import the simulators but never torch. They start with ``forkserver`` (``spawn`` where that
is missing): a forked child would inherit the parent's EGL/GL state and torch's threads, which do not
survive a fork. They do not re-run the main module (:func:`main_module_hidden`), so unlike Gymnasium's
``AsyncVectorEnv`` they also start from a program read on standard input (``python - <<EOF``) or a
script without an ``if __name__ == "__main__":`` guard, and a script that imports torch does not make
them import it.

A worker exits when the main process closes it, when its pipe reaches EOF (the main process died) or
when the main process is gone; a worker that dies or raises makes the next call in the main process
raise :class:`RenderWorkerError` naming the worker and what happened, instead of waiting forever.
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import signal
import sys
import time
import traceback
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from multiprocessing import shared_memory
from multiprocessing.connection import Connection, wait
from typing import Any, NoReturn

import numpy as np

from marvl_envs.env import MarvlEnv, SimStep
from marvl_envs.errors import MarvlInputError, RenderWorkerError
from marvl_envs.sim.base import SimAdapter
from marvl_envs.specs import CameraSpec

START_METHODS = ("forkserver", "spawn")  # never fork: see the module docstring
REPLY_TIMEOUT_S = 600.0  # a worker that answers nothing this long is stuck (one step is ~10-100 ms)
PARENT_CHECK_S = 2.0  # how often an idle worker checks that the main process still exists


@dataclass(frozen=True)
class SimBuild:
    """What a worker needs to build one sub-env's adapter (names, since TaskSpec does not pickle)."""

    task: str
    camera: CameraSpec
    image_size: tuple[int, int]
    render_quality: str
    observation: str
    goal_observation: str | None
    pybullet_renderer: str | None
    render_every_step: bool  # VLM reward modes need a frame after every reset and step


@dataclass(frozen=True)
class SimInfo:
    """What the main process needs of an adapter it does not hold."""

    observation_space: Any
    action_space: Any
    max_episode_steps: int
    max_rollout_steps: int
    signal_names: frozenset[str]


# --- the worker process (no torch here) ------------------------------------------------------------------------
def _worker_main(conn: Connection, parent_pid: int, environment: dict[str, str]) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the main process's to handle; it closes us
    os.environ.update(environment)  # before the simulator and its GL library are loaded
    state = _WorkerState()
    try:
        while True:
            if not conn.poll(PARENT_CHECK_S):
                if not _process_exists(parent_pid):
                    return
                continue
            try:
                command, args = conn.recv()
            except (EOFError, OSError):  # the main process is gone
                return
            try:
                reply: tuple[str, Any] = ("ok", getattr(state, command)(*args))
            except BaseException as exc:  # sent to the main process, which raises it with this worker's name
                reply = ("error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}")
            try:
                conn.send(reply)
            except (BrokenPipeError, OSError):
                return
            if command == "close":
                return
    finally:
        state.close()


def _process_exists(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else (the pid was reused): treat as gone
        return False
    return True


class _WorkerState:
    """The adapters of one worker and the shared frame block; each public method is a command."""

    def __init__(self) -> None:
        self.adapters: dict[int, SimAdapter] = {}
        self.build_spec: SimBuild | None = None
        self.memory: shared_memory.SharedMemory | None = None
        self.frames: np.ndarray | None = None

    def build(self, spec: SimBuild, slots: Sequence[int], memory_name: str, n_envs: int) -> SimInfo:
        from marvl_envs import catalog
        from marvl_envs.env import make_adapter

        task = catalog.registry().tasks.get(spec.task)
        if task is None:
            raise MarvlInputError(
                f"task {spec.task!r} is not in the built-in registry a render worker reads; tasks added with "
                "register_file() need num_workers=0"
            )
        self.memory = _attach_shared_memory(memory_name)
        height, width = spec.image_size
        self.frames = np.ndarray((n_envs, height, width, 3), dtype=np.uint8, buffer=self.memory.buf)
        self.build_spec = spec
        for slot in slots:
            self.adapters[slot] = make_adapter(
                task,
                spec.camera,
                spec.image_size,
                spec.render_quality,
                spec.observation,
                spec.goal_observation,
                spec.pybullet_renderer,
            )
        first = self.adapters[slots[0]]
        return SimInfo(
            first.observation_space,
            first.action_space,
            first.max_episode_steps,
            first.max_rollout_steps,
            frozenset(first.signal_names),
        )

    def reset(self, slot: int, seed: int | None, fresh: bool) -> Any:
        assert self.build_spec is not None
        obs, _ = self.adapters[slot].reset(seed, fresh=fresh)
        if self.build_spec.render_every_step:
            self.render(slot)
        return obs

    def step(
        self, actions: Sequence[tuple[int, np.ndarray]]
    ) -> tuple[list[tuple[int, Any, bool, float]], float, float]:
        assert self.build_spec is not None
        results, sim_s, render_s = [], 0.0, 0.0
        for slot, action in actions:
            adapter = self.adapters[slot]
            start = time.perf_counter()
            obs, info = adapter.step(action)
            results.append((slot, obs, adapter.is_success(info), adapter.dense_reward(info)))
            simulated = time.perf_counter()
            if self.build_spec.render_every_step:
                self.render(slot)
            sim_s, render_s = sim_s + simulated - start, render_s + time.perf_counter() - simulated
        return results, sim_s, render_s

    def render(self, slot: int) -> None:
        assert self.frames is not None
        self.frames[slot] = self.adapters[slot].render()

    def close(self) -> None:
        for adapter in self.adapters.values():
            adapter.close()
        self.adapters.clear()
        self.frames = None
        if self.memory is not None:
            self.memory.close()
            self.memory = None


def _attach_shared_memory(name: str) -> shared_memory.SharedMemory:
    # attaching registers the block with the resource tracker again, but forkserver and spawn children
    # share the main process's tracker, whose registry is a set: the main process's unlink unregisters it
    return shared_memory.SharedMemory(name=name)


# --- the main process side --------------------------------------------------------------------------------------
def check_num_workers(num_workers: object) -> int:
    """``num_workers`` as an int >= 0, or a :class:`MarvlInputError` naming the option and its valid values."""
    valid = "0 (every sub-env in this process) or 1..num_envs (that many render worker processes)"
    # bool is an int subclass: without this, num_workers=True would quietly mean one worker
    if isinstance(num_workers, bool) or not isinstance(num_workers, int | np.integer):
        raise MarvlInputError(
            f"num_workers must be an integer, {valid}; got {num_workers!r} ({type(num_workers).__name__})"
        )
    if num_workers < 0:
        raise MarvlInputError(f"num_workers must be {valid}; got {num_workers}")
    return int(num_workers)


@contextlib.contextmanager
def main_module_hidden() -> Iterator[None]:
    """Hide ``__main__``'s ``__file__`` and ``__spec__`` from multiprocessing while workers start.

    A spawn or forkserver child re-runs the parent's main module before it unpickles its target
    (``multiprocessing.spawn.prepare``), from ``__spec__.name`` or else ``__file__``; it skips that when
    neither is set, as for ``python -c``. A render worker needs nothing from the main module (its target
    and every command it receives are marvl_envs objects), and re-running it breaks: ``python - <<EOF``
    sets ``__file__ = "<stdin>"``, which the child cannot open ("exited with code 1"), and an unguarded
    script would start workers again. ``Process.start()`` reads the attributes synchronously, so they are
    missing only while the workers start, and are put back as they were; code in another thread that reads
    ``__main__.__file__`` at that moment would not find it.
    """
    main = sys.modules.get("__main__")
    if main is None:
        yield
        return
    saved: dict[str, Any] = {name: vars(main)[name] for name in ("__file__", "__spec__") if name in vars(main)}
    vars(main).pop("__file__", None)
    if "__spec__" in saved:
        main.__spec__ = None  # not deleted: multiprocessing reads main.__spec__ unguarded
    try:
        yield
    finally:
        vars(main).update(saved)


def start_context() -> Any:
    """forkserver where it exists, else spawn (never fork)."""
    available = mp.get_all_start_methods()
    method = next(m for m in START_METHODS if m in available)
    return mp.get_context(method)


def worker_environment() -> dict[str, str]:
    """The thread settings of this process that the workers must see, passed explicitly.

    forkserver children see the environment of the moment the forkserver started, not of now. Mesa's
    llvmpipe keeps its default (one rasterizer thread per core in every worker): capping each of 2
    workers at 1 thread made the render stage slower (201 vs 145 ms per step, bench_vector_workers.py
    --render-threads-variant, busy 2-core machine), so only a cap the user set is passed on.
    """
    return {var: os.environ[var] for var in THREAD_VARS if var in os.environ}


THREAD_VARS = ("LP_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")


class WorkerPool:
    """W render worker processes owning N sub-env slots (contiguous blocks, sizes differing by at most one).

    Workers start at construction (they import the simulators while the main process loads the encoder)
    and build their adapters at the first :meth:`build`.
    """

    def __init__(self, num_envs: int, num_workers: int, reply_timeout_s: float = REPLY_TIMEOUT_S) -> None:
        num_workers = check_num_workers(num_workers)
        if num_workers < 1:
            raise MarvlInputError(f"num_workers must be >= 1 for render workers, got {num_workers}")
        if num_workers > num_envs:
            raise MarvlInputError(
                f"num_workers={num_workers} is more than num_envs={num_envs}; each worker needs a sub-env"
            )
        self.num_envs, self.num_workers, self.reply_timeout_s = num_envs, num_workers, reply_timeout_s
        self.slots = [list(map(int, block)) for block in np.array_split(np.arange(num_envs), num_workers)]
        self.owner = {slot: k for k, block in enumerate(self.slots) for slot in block}
        self.failure: str | None = None
        self.memory: shared_memory.SharedMemory | None = None
        self.frames: np.ndarray | None = None
        self.spec: SimBuild | None = None
        self.info: SimInfo | None = None
        self.closed = False
        # time per stage of the last steps, read by bench/bench_vector_workers.py
        self.seconds = {"sim": 0.0, "render": 0.0, "transfer": 0.0}
        context = start_context()
        if context.get_start_method() == "forkserver":
            # the forkserver imports these once; every worker forked from it then starts without re-importing
            # gymnasium/numpy/the registry ("__main__" is the default preload, kept for other users of the
            # forkserver; started by us, under main_module_hidden, it has no main module to import)
            context.set_forkserver_preload(["__main__", "marvl_envs.env"])
        self.connections: list[Connection] = []
        self.processes: list[Any] = []
        environment = worker_environment()
        try:
            with main_module_hidden():
                for k in range(num_workers):
                    self._start_worker(context, k, environment)
        except BaseException:
            self.close()
            raise

    def _start_worker(self, context: Any, k: int, environment: dict[str, str]) -> None:
        parent_end, child_end = context.Pipe(duplex=True)
        process = context.Process(
            target=_worker_main,
            args=(child_end, os.getpid(), environment),
            name=f"marvl-render-worker-{k}",
            daemon=True,
        )
        process.start()
        child_end.close()  # else the worker would not see EOF when this process dies
        self.connections.append(parent_end)
        self.processes.append(process)

    @property
    def pids(self) -> list[int | None]:
        return [p.pid for p in self.processes]

    # --- commands ----------------------------------------------------------------------------------------------
    def build(self, spec: SimBuild) -> SimInfo:
        """Build every worker's adapters (once, for the first sub-env's spec; all sub-envs share it)."""
        if self.spec is not None:
            if spec != self.spec:
                raise MarvlInputError(f"render workers serve one sub-env spec; got {spec} after {self.spec}")
            assert self.info is not None
            return self.info
        height, width = spec.image_size
        self.memory = shared_memory.SharedMemory(create=True, size=max(1, self.num_envs * height * width * 3))
        self.frames = np.ndarray((self.num_envs, height, width, 3), dtype=np.uint8, buffer=self.memory.buf)
        for k, block in enumerate(self.slots):
            self._send(k, "build", spec, block, self.memory.name, self.num_envs)
        infos = [self._receive(k) for k in range(self.num_workers)]
        self.spec, self.info = spec, infos[0]
        return self.info

    def reset(self, slot: int, seed: int | None, fresh: bool) -> Any:
        k = self.owner[slot]
        self._send(k, "reset", slot, seed, fresh)
        return self._receive(k)

    def render(self, slot: int) -> np.ndarray:
        """A copy of the slot's last frame, rendering it first unless every step renders anyway."""
        assert self.spec is not None and self.frames is not None
        if not self.spec.render_every_step:
            k = self.owner[slot]
            self._send(k, "render", slot)
            self._receive(k)
        return self.frames[slot].copy()

    def step(self, actions: dict[int, np.ndarray]) -> dict[int, tuple[Any, bool, float]]:
        """Step the given slots, each worker its own in parallel; returns slot -> (obs, success, dense)."""
        start = time.perf_counter()
        by_worker: dict[int, list[tuple[int, np.ndarray]]] = {}
        for slot, action in actions.items():
            by_worker.setdefault(self.owner[slot], []).append((slot, action))
        for k, batch in by_worker.items():
            self._send(k, "step", batch)
        results: dict[int, tuple[Any, bool, float]] = {}
        critical = (0.0, 0.0)
        for k in by_worker:
            replies, sim_s, render_s = self._receive(k)
            results.update({slot: (obs, success, dense) for slot, obs, success, dense in replies})
            critical = max(critical, (sim_s, render_s), key=sum)
        # the slowest worker bounds the step; the rest of the wait is pipes, pickling and scheduling
        self.seconds["sim"] += critical[0]
        self.seconds["render"] += critical[1]
        self.seconds["transfer"] += max(0.0, time.perf_counter() - start - sum(critical))
        return results

    # --- pipes -------------------------------------------------------------------------------------------------
    def _send(self, k: int, command: str, *args: Any) -> None:
        self._check_usable()
        try:
            self.connections[k].send((command, args))
        except (BrokenPipeError, OSError) as exc:
            self._fail(k, f"its pipe is closed ({exc}); {self._exit_text(k)}")

    def _receive(self, k: int) -> Any:
        connection, process = self.connections[k], self.processes[k]
        deadline = time.monotonic() + self.reply_timeout_s
        while True:
            ready = wait([connection, process.sentinel], timeout=max(0.0, deadline - time.monotonic()))
            if connection in ready:  # a reply sent just before dying is still read
                try:
                    status, payload = connection.recv()
                except (EOFError, OSError):
                    self._fail(k, self._exit_text(k))
                if status == "error":
                    self._fail(k, f"raised {payload}")
                return payload
            if process.sentinel in ready:
                self._fail(k, self._exit_text(k))
            if not ready:
                self._fail(k, f"sent no reply in {self.reply_timeout_s:.0f} s (stuck?)")

    def _exit_text(self, k: int) -> str:
        process = self.processes[k]
        process.join(timeout=1.0)
        code = process.exitcode
        if code is None:
            return "its pipe closed while it still runs"
        if code < 0:
            try:
                return f"it was killed by {signal.Signals(-code).name}"
            except ValueError:
                return f"it was killed by signal {-code}"
        return f"it exited with code {code}"

    def _fail(self, k: int, what: str) -> NoReturn:
        self.failure = f"render worker {k} (pid {self.processes[k].pid}) failed: {what}"
        self.close()  # the others hold sub-envs of a vector env that cannot go on
        raise RenderWorkerError(self.failure)

    def _check_usable(self) -> None:
        if self.failure is not None:
            raise RenderWorkerError(f"{self.failure}; make a new vector env")
        if self.closed:
            raise RenderWorkerError("the render workers are closed")

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop every worker (asked first, then terminated, then killed) and free the frame block."""
        if self.closed:
            return
        self.closed = True
        for connection, process in zip(self.connections, self.processes, strict=True):
            if process.is_alive():
                with contextlib.suppress(BrokenPipeError, OSError):  # it died meanwhile: joined below
                    connection.send(("close", ()))
        deadline = time.monotonic() + timeout_s
        for process in self.processes:
            process.join(timeout=max(0.0, deadline - time.monotonic()))
            if process.is_alive():
                process.terminate()
                process.join(timeout=1.0)
            if process.is_alive():
                process.kill()
                process.join(timeout=1.0)
        for connection in self.connections:
            connection.close()
        self.frames = None
        if self.memory is not None:
            self.memory.close()
            self.memory.unlink()
            self.memory = None

    def __del__(self) -> None:
        if not getattr(self, "closed", True):
            # an env the user never closed; at interpreter exit multiprocessing may be half torn down
            with contextlib.suppress(Exception):
                self.close(timeout_s=1.0)


class RemoteSim(SimAdapter):
    """The main process's stand-in for a sub-env's adapter that lives in a render worker.

    ``step`` returns what the vector env already got from the worker for this step (:meth:`deliver`),
    so the :class:`MarvlEnv` around it runs its usual bookkeeping; called on its own (no delivery) it
    asks the worker itself.
    """

    def __init__(self, pool: WorkerPool, slot: int, spec: SimBuild, info: SimInfo) -> None:
        self.pool, self.slot, self.spec = pool, slot, spec
        self.image_size = spec.image_size
        self.observation_space, self.action_space = info.observation_space, info.action_space
        self.max_episode_steps, self.max_rollout_steps = info.max_episode_steps, info.max_rollout_steps
        self.signal_names = info.signal_names
        self._delivered: tuple[Any, bool, float] | None = None

    def deliver(self, result: tuple[Any, bool, float]) -> None:
        self._delivered = result

    def reset(self, seed: int | None, fresh: bool = False) -> tuple[Any, dict[str, Any]]:
        self._delivered = None
        return self.pool.reset(self.slot, seed, fresh), {}

    def step(self, action: np.ndarray) -> tuple[Any, dict[str, Any]]:
        result = self._delivered
        if result is None:
            result = self.pool.step({self.slot: np.asarray(action, dtype=np.float32)})[self.slot]
        self._delivered = None
        obs, success, dense = result
        return obs, {"is_success": success, "dense_reward": dense}

    def is_success(self, info: dict[str, Any]) -> bool:
        return bool(info["is_success"])

    def dense_reward(self, info: dict[str, Any]) -> float:
        return float(info["dense_reward"])

    def render(self, camera: CameraSpec | None = None) -> np.ndarray:
        if camera is not None and camera != self.spec.camera:
            raise MarvlInputError("a render worker renders its env's own camera only; use num_workers=0 for others")
        return self.pool.render(self.slot)

    def _in_worker(self, what: str) -> MarvlInputError:
        return MarvlInputError(f"{what}: the simulator runs in a render worker; use num_workers=0 for it")

    def signals(self) -> dict[str, float]:
        raise self._in_worker("signals()")

    def make_oracle(self) -> Callable[[], np.ndarray]:
        raise self._in_worker("make_oracle()")

    def get_state(self) -> Any:
        raise self._in_worker("get_state()")

    def set_state(self, state: Any) -> None:
        raise self._in_worker("set_state()")

    def backend_version(self) -> str:
        return "in a render worker"


class WorkerSubEnv(MarvlEnv):
    """A :class:`MarvlEnv` whose simulator runs in a render worker; reward model and bookkeeping stay here."""

    def __init__(self, pool: WorkerPool, slot: int, **env_kwargs: Any) -> None:
        self._pool, self._slot = pool, slot
        super().__init__(**env_kwargs)

    def _make_sim(self, quality: str, observation: str) -> SimAdapter:
        spec = SimBuild(
            task=self.task_spec.name,
            camera=self.camera_spec,
            image_size=self.image_size,
            render_quality=quality,
            observation=observation,
            goal_observation=self.goal_observation,
            pybullet_renderer=self.pybullet_renderer,
            render_every_step=self.mode.uses_vlm,
        )
        return RemoteSim(self._pool, self._slot, spec, self._pool.build(spec))

    @property
    def remote(self) -> RemoteSim:
        assert isinstance(self.sim, RemoteSim)
        return self.sim

    def check_step(self, action: Any) -> np.ndarray:
        """What :meth:`step_simulation` checks before simulating, done before the worker simulates."""
        if self._needs_reset:
            import gymnasium as gym

            raise gym.error.ResetNeeded("call reset() before step() (and again after an episode ends)")
        return self._check_action(action)

    def close(self) -> None:
        # the adapter is the worker's, closed with the pool; only the reward model is ours
        model = getattr(self, "reward_model", None)
        if model is not None:
            model.close()

    def __getstate__(self) -> dict[str, Any]:
        raise MarvlInputError("a sub-env of a vector env with render workers does not pickle; use num_workers=0")


def make_worker_envs(pool: WorkerPool, env_kwargs: dict[str, Any]) -> list[WorkerSubEnv]:
    return [WorkerSubEnv(pool, slot, **env_kwargs) for slot in range(pool.num_envs)]


def step_simulations(envs: Sequence[WorkerSubEnv], pool: WorkerPool, actions: dict[int, Any]) -> dict[int, SimStep]:
    """``step_simulation`` of the given sub-envs, their simulators stepped in parallel by the workers.

    Returns sub-env index -> the partial step :meth:`MarvlEnv.finish_step` takes, as in-process.
    """
    checked = {i: envs[i].check_step(action) for i, action in actions.items()}
    results = pool.step(checked)
    start = time.perf_counter()
    partials = {}
    for i, action in checked.items():
        envs[i].remote.deliver(results[i])
        partials[i] = envs[i].step_simulation(action)  # its render() copies the frame out of shared memory
    pool.seconds["transfer"] += time.perf_counter() - start
    return partials


__all__ = [
    "RemoteSim",
    "RenderWorkerError",
    "WorkerPool",
    "WorkerSubEnv",
    "check_num_workers",
    "main_module_hidden",
    "make_worker_envs",
    "step_simulations",
]

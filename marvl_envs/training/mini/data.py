"""Training frames for the ``mini`` backbone: scripted-oracle, paused-oracle and random-action rollouts, many views.

Labels (``CollectConfig.labels``):

- ``"state"`` (mini v3): every frame is labelled with the stage and the per-stage progress *of the simulator's
  state* at that step (:mod:`marvl_envs.progress`: how far the stage's registry signals have moved from where the
  stage began toward the threshold its ``until`` condition needs). Privileged information used: the backend's
  signals the registry conditions read (gripper-object and object-target distances, success flags, joint
  angles), nothing else. So a frame off the expert's path gets the progress its state has, not the expert's
  clock: hovering above the button is "stage 1, progress 0" however long it lasts, a random arm near the drawer
  handle counts as stage-0 progress, a failed episode's frames keep their labels.
- ``"time"`` (mini v1/v2): the fraction of the stage's oracle steps done, found on the rollout the way
  ``marvl_envs.goals.oracle_goal_frames`` finds goal frames; random-action frames count as no progress; frames
  in a stage the oracle never ended are dropped.

Rollouts per task and seed: the oracle, with Gaussian action noise from ``seeds[noisy_from:]`` on (cycling
through ``noise_levels``); every ``pause_every``-th episode *pauses* once (``pause_steps`` zero-action steps,
then the oracle goes on): either when a stage that is not the last first ends (the arm hovers next to the
object: the evaluation's "hover") or part-way through the last stage (its "stop-short"), chosen at random;
and a few random-action episodes. A reversed ("rewound", ReWiND) video needs no frames of its own here: its
frames are the expert's, and a state label does not depend on the order frames are shown in.

Frames are stored already resized to the tower's input size (uint8), one compressed ``<task>.npz`` per task
plus ``manifest.json``, in a cache folder (never shipped). Collection is seeded per task (from the task's name,
not its position), so it is reproducible and resumable, and runs in parallel worker processes.

Views: the suite's named cameras except the held-out ones, plus a fresh random free-camera pose
around the workspace for part of the frames (:mod:`marvl_envs.sim.camera_poses`); poses whose viewing
direction lies within ``exclude_deg`` of a held-out camera's are rejected, so held-out views stay unseen.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import tempfile
import time
import warnings
import zlib
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from marvl_envs import catalog
from marvl_envs.digest import sha256_bytes
from marvl_envs.paths import cache_dir
from marvl_envs.sim import BACKENDS
from marvl_envs.sim.camera_poses import random_pose
from marvl_envs.specs import CameraSpec, TaskSpec

DATA_VERSION = 2
SOURCE_ORACLE, SOURCE_NOISY, SOURCE_RANDOM, SOURCE_PAUSE = 0, 1, 2, 3  # pause: frames of a paused episode's pause
LABELS = ("state", "time")
# layout seeds 0-9 are the RL grid's, 1000 and above the evaluations': training draws from 10-999 only
TRAIN_SEED_RANGE = (10, 1000)
RANDOM_POSE = -1  # camera index of a random free-camera pose


@dataclass(frozen=True)
class CollectConfig:
    """What to collect. The defaults are the shipped backbone's recipe."""

    tasks: tuple[str, ...]
    seeds: tuple[int, ...] = tuple(range(10, 34))
    labels: str = "state"
    noisy_from: int = 12  # seeds[noisy_from:] add Gaussian action noise to the oracle (off-expert states)
    noise_levels: tuple[float, ...] = (0.3, 0.5, 1.0)  # cycled through by the noisy seeds
    pause_every: int = 3  # every n-th episode pauses once (hover / stop-short); 0: never ("state" labels only)
    pause_steps: int = 30
    frame_stride: int = 2  # render every n-th step (random phase per episode)
    random_view_fraction: float = 0.5  # share of frames seen from a random free-camera pose
    random_episodes: int = 2  # random-action episodes per task (labelled as no progress)
    random_steps: int = 40
    extra_steps: int = 6  # oracle steps kept after the last stage ended (labelled progress 1)
    image_size: int = 96  # stored frame size (the tower's input size; training can shrink it, never enlarge)
    held_out_cameras: tuple[str, ...] = ("corner3", "right")  # Meta-World corner3, Franka Kitchen right
    exclude_deg: float = 20.0
    seed: int = 0
    panda_frames_per_episode: int = 12  # PyBullet renders cost ~4x MuJoCo's: fewer frames per episode

    def __post_init__(self) -> None:
        if self.labels not in LABELS:
            raise ValueError(f"labels must be one of {LABELS}, got {self.labels!r}")
        if self.labels == "time" and self.pause_every:
            raise ValueError("paused episodes need state labels (the expert's clock says nothing about a pause)")
        if not self.noise_levels or min(self.noise_levels) <= 0:
            raise ValueError(f"noise_levels must be positive standard deviations, got {self.noise_levels!r}")

    def noise_of(self, index: int) -> float:
        """The action noise of the ``index``-th seed (0 before ``noisy_from``)."""
        if index < self.noisy_from:
            return 0.0
        return float(self.noise_levels[(index - self.noisy_from) % len(self.noise_levels)])

    def key(self) -> str:
        """Cache folder name: every field but ``tasks`` (a task's frames do not depend on the others)."""
        fields = {k: v for k, v in asdict(self).items() if k != "tasks"}
        blob = json.dumps({"v": DATA_VERSION, **fields}, sort_keys=True)
        return sha256_bytes(blob.encode())[:12]


@dataclass
class TaskFrames:
    frames: list[np.ndarray] = field(default_factory=list)
    stage: list[int] = field(default_factory=list)
    progress: list[float] = field(default_factory=list)
    source: list[int] = field(default_factory=list)
    camera: list[int] = field(default_factory=list)
    seed: list[int] = field(default_factory=list)
    step: list[int] = field(default_factory=list)
    pose: list[np.ndarray] = field(default_factory=list)


def task_rng(config: CollectConfig, task: str) -> np.random.Generator:
    return np.random.default_rng([config.seed, zlib.crc32(task.encode())])


def default_cache_dir() -> Path:
    return cache_dir() / "mini-data"


def training_tasks(backends: Sequence[str] | None = None) -> list[str]:
    """Every registered task of the given backends (default: all), grouped by backend in the table's order
    (Meta-World, then Panda-Gym)."""
    reg = catalog.registry()
    chosen = [b for b in BACKENDS if backends is None or b in backends]
    return [t for b in chosen for t, spec in reg.tasks.items() if reg.suites[spec.suite].backend == b]


# --- cameras ---------------------------------------------------------------------------------------------------
def _pose_vector(cam: CameraSpec) -> np.ndarray:
    if cam.kind == "pose":
        return np.array([*cam.position, *cam.lookat, cam.fovy or 0.0], np.float32)  # type: ignore[misc]
    if cam.kind == "orbit":
        return np.array([*cam.target, cam.distance, cam.yaw, cam.pitch, 0.0], np.float32)  # type: ignore[misc]
    return np.full(7, np.nan, np.float32)


# --- labelling --------------------------------------------------------------------------------------------------
def stage_progress(t: int, boundaries: Sequence[int], n_stages: int) -> tuple[int, float] | None:
    """(stage, progress) of the frame after ``t`` steps, given each reached stage's end step; None if unknown.

    Stage k spans steps (b_{k-1}, b_k] (b_{-1} = 0); its goal frame (step b_k) has progress 1.
    Frames past the last stage stay at progress 1; frames in a stage the oracle never ended are unknown.
    """
    prev = 0
    for k, b in enumerate(boundaries):
        if t <= b:
            return k, (1.0 if b == prev else (t - prev) / (b - prev))
        prev = b
    if len(boundaries) == n_stages:
        return n_stages - 1, 1.0
    return None


# --- one task ----------------------------------------------------------------------------------------------------
def _pick_camera(
    rng: np.random.Generator, config: CollectConfig, suite: str, backend: str, named: list[CameraSpec],
    declared: Sequence[CameraSpec],
) -> tuple[CameraSpec, int]:  # fmt: skip
    if not named or rng.random() < config.random_view_fraction:
        kinds = BACKENDS[backend].camera_kinds
        held_out, exclude = config.held_out_cameras, config.exclude_deg
        return random_pose(rng, suite, kinds, held_out, exclude, declared), RANDOM_POSE
    i = int(rng.integers(len(named)))
    return named[i], i


def _record(
    out: TaskFrames, adapter: Any, rng: np.random.Generator, config: CollectConfig, named: list[CameraSpec],
    declared: list[CameraSpec], backend: str, seed: int, step: int, source: int,
) -> int:  # fmt: skip
    cam, index = _pick_camera(rng, config, adapter.task.suite, backend, named, declared)
    out.frames.append(adapter.render(cam))
    out.camera.append(index)
    out.pose.append(_pose_vector(cam))
    out.seed.append(seed)
    out.step.append(step)
    out.source.append(source)
    return len(out.frames) - 1


@dataclass
class _Context:
    """What every episode of one task's collection shares."""

    adapter: Any
    rng: np.random.Generator
    config: CollectConfig
    task: TaskSpec
    backend: str
    named: list[CameraSpec]
    declared: list[CameraSpec]
    out: TaskFrames
    stats: dict[str, float]

    def record(self, seed: int, step: int, source: int) -> int:
        return _record(self.out, self.adapter, self.rng, self.config, self.named, self.declared, self.backend,
                       seed, step, source)  # fmt: skip


def _state_label(progress: Any, signals: dict[str, float]) -> tuple[int, float]:
    """(stage, progress of that stage) of the simulator's state now, from a :class:`TaskProgress` tracker."""
    return progress.stage, float(progress.per_stage(signals)[progress.stage])


def _pause_trigger(ctx: _Context) -> tuple[int, float]:
    """Where a paused episode pauses: (stage whose start triggers it, fraction of the last stage done).

    A stage k in 1..K-1 pauses when stage k-1 ends (hover next to the object); stage K-1 with fraction f pauses
    once the last stage's progress first reaches f (stop-short); single-stage tasks can only stop short.
    """
    n = len(ctx.task.stages)
    stage = int(ctx.rng.integers(1, n + 1))  # n: stop short in the last stage
    if stage < n:
        return stage, 0.0
    return n - 1, float(ctx.rng.uniform(0.3, 0.9))


def _state_episode(ctx: _Context, seed: int, noise: float, pause: bool) -> None:
    """One oracle episode labelled from the simulator's state (optionally paused once)."""
    from marvl_envs.reward.state import task_progress

    adapter, config, rng, out = ctx.adapter, ctx.config, ctx.rng, ctx.out
    adapter.reset(int(seed))
    tracker = task_progress(ctx.task, frozenset(adapter.signals()))
    tracker.reset(adapter.signals())
    oracle = adapter.make_oracle()
    stride = _stride(adapter, config)
    phase = int(rng.integers(stride))
    trigger = _pause_trigger(ctx) if pause else None
    source = SOURCE_NOISY if noise > 0 else SOURCE_ORACLE
    zero = np.zeros(adapter.action_space.shape, np.float32)
    pause_steps = min(config.pause_steps, adapter.max_episode_steps // 5)  # Panda-Gym's episodes are 50 steps
    n_stages, extra, paused, step = len(ctx.task.stages), 0, 0, 0

    def keep(signals: dict[str, float], src: int) -> None:
        ctx.record(seed, step, src)
        stage, progress = _state_label(tracker, signals)
        out.stage.append(stage)
        out.progress.append(progress)

    signals = adapter.signals()
    if phase == 0:
        keep(signals, source)
    while step < adapter.max_episode_steps:
        step += 1
        pausing = 0 < paused <= pause_steps
        if pausing:
            action = zero
        else:
            action = oracle()
            if noise > 0:
                action = np.clip(action + rng.normal(0.0, noise, size=action.shape), -1.0, 1.0).astype(np.float32)
        stage_before = tracker.stage
        adapter.step(action)
        signals = adapter.signals()
        tracker.update(signals)
        done = tracker.stage == n_stages - 1 and ctx.task.stages[-1].until.holds(signals)
        ended = tracker.stage != stage_before or (done and extra == 0)  # a stage's goal frame: always kept
        if pausing:
            paused += 1
            if step % stride == phase:
                keep(signals, SOURCE_PAUSE)
            continue
        if step % stride == phase or ended:
            keep(signals, source)
        if trigger is not None and paused == 0 and _triggered(tracker, signals, trigger):
            paused = 1
        if done:
            extra += 1
            if extra > config.extra_steps:
                break
    ctx.stats["episodes"] += 1
    ctx.stats["paused_episodes"] += int(paused > 0)
    ctx.stats["failed_episodes"] += int(not done)


def _triggered(tracker: Any, signals: dict[str, float], trigger: tuple[int, float]) -> bool:
    stage, fraction = trigger
    if tracker.stage != stage:
        return False
    return fraction == 0.0 or tracker.per_stage(signals)[stage] >= fraction


def _stride(adapter: Any, config: CollectConfig) -> int:
    # Panda-Gym's 50-step episodes (and its slow renders): a fixed number of frames per episode
    if adapter.max_episode_steps <= 100:
        return max(1, adapter.max_episode_steps // max(1, config.panda_frames_per_episode))
    return config.frame_stride


def _time_episode(ctx: _Context, seed: int, noise: float) -> None:
    """One oracle episode labelled by the fraction of each stage's oracle steps (mini v1/v2)."""
    adapter, config, rng, out, task = ctx.adapter, ctx.config, ctx.rng, ctx.out, ctx.task
    n_stages = len(task.stages)
    adapter.reset(int(seed))
    oracle = adapter.make_oracle()
    stride = _stride(adapter, config)
    phase = int(rng.integers(stride))
    source = SOURCE_NOISY if noise > 0 else SOURCE_ORACLE
    pending: list[tuple[int, int]] = []  # (frame index, step)
    if phase == 0:
        pending.append((ctx.record(seed, 0, source), 0))
    boundaries: list[int] = []
    extra = 0
    for step in range(1, adapter.max_episode_steps + 1):
        action = oracle()
        if noise > 0:
            action = np.clip(action + rng.normal(0.0, noise, size=action.shape), -1.0, 1.0).astype(np.float32)
        adapter.step(action)
        signals = adapter.signals()
        while len(boundaries) < n_stages and task.stages[len(boundaries)].until.holds(signals):
            boundaries.append(step)
        # the goal frame of each stage is always kept: it anchors progress 1
        if step % stride == phase or (boundaries and boundaries[-1] == step):
            pending.append((ctx.record(seed, step, source), step))
        if len(boundaries) == n_stages:
            extra += 1
            if extra > config.extra_steps:
                break
    ctx.stats["episodes"] += 1
    if len(boundaries) < n_stages:
        ctx.stats["failed_episodes"] += 1
    kept: list[int] = []
    for idx, step in pending:
        label = stage_progress(step, boundaries, n_stages)
        if label is None:
            ctx.stats["dropped_frames"] += 1
            continue
        kept.append(idx)
        out.stage.append(label[0])
        out.progress.append(label[1])
    _keep_only(out, kept, first=len(out.frames) - len(pending))


def _random_episode(ctx: _Context, seed: int) -> None:
    """Uniform random actions from a reset; labelled from the state ("state") or as no progress ("time")."""
    from marvl_envs.reward.state import task_progress

    adapter, config, rng = ctx.adapter, ctx.config, ctx.rng
    adapter.reset(seed)
    tracker = task_progress(ctx.task, frozenset(adapter.signals()))
    tracker.reset(adapter.signals())
    short = adapter.max_episode_steps <= 100
    n_frames = max(1, config.random_steps // (config.frame_stride * (3 if short else 1)))
    record_at = set(np.linspace(0, config.random_steps, n_frames, dtype=int).tolist())
    for step in range(config.random_steps + 1):
        if step > 0:
            adapter.step(rng.uniform(-1.0, 1.0, size=adapter.action_space.shape).astype(np.float32))
            tracker.update(adapter.signals())
        if step in record_at:
            ctx.record(seed, step, SOURCE_RANDOM)
            stage, progress = _state_label(tracker, adapter.signals()) if config.labels == "state" else (0, 0.0)
            ctx.out.stage.append(stage)
            ctx.out.progress.append(progress)


def collect_task(task_name: str, config: CollectConfig) -> dict[str, Any]:
    """Roll out one task (oracle, noisy and paused oracle, random actions) and return its labelled frames."""
    from marvl_envs.encoders.resize import resize_to_uint8
    from marvl_envs.env import make_adapter

    reg = catalog.registry()
    task: TaskSpec = reg.tasks[task_name]
    suite = reg.suites[task.suite]
    named_names = [c for c in reg.task_cameras(task_name) if c not in config.held_out_cameras]
    adapter = make_adapter(task, reg.camera(task_name, None), suite.image_size, suite.render_quality, "flat")
    ctx = _Context(
        adapter=adapter, rng=task_rng(config, task_name), config=config, task=task, backend=suite.backend,
        named=[reg.camera(task_name, c) for c in named_names],
        declared=[reg.camera(task_name, c) for c in reg.task_cameras(task_name)],  # random poses ban the held-out
        out=TaskFrames(), stats={"episodes": 0, "failed_episodes": 0, "paused_episodes": 0, "dropped_frames": 0},
    )  # fmt: skip
    t0 = time.perf_counter()
    try:
        for si, seed in enumerate(config.seeds):
            noise = config.noise_of(si)
            if config.labels == "state":
                pause = bool(config.pause_every) and si % config.pause_every == config.pause_every - 1
                _state_episode(ctx, int(seed), noise, pause)
            else:
                _time_episode(ctx, int(seed), noise)
        for e in range(config.random_episodes):
            _random_episode(ctx, int(config.seeds[e % len(config.seeds)]))
    finally:
        adapter.close()
    out = ctx.out
    frames = np.stack(out.frames) if out.frames else np.zeros((0, *suite.image_size, 3), np.uint8)
    chunks = [resize_to_uint8(frames[i : i + 256], config.image_size) for i in range(0, len(frames), 256)]
    small = np.concatenate(chunks) if chunks else np.zeros((0, config.image_size, config.image_size, 3), np.uint8)
    stats = {**ctx.stats, "seconds": round(time.perf_counter() - t0, 1)}
    return {
        "task": task_name,
        "cameras": named_names,
        "arrays": {
            "frames": small,
            "stage": np.asarray(out.stage, np.int8),
            "progress": np.asarray(out.progress, np.float32),
            "source": np.asarray(out.source, np.int8),
            "camera": np.asarray(out.camera, np.int8),
            "seed": np.asarray(out.seed, np.int32),
            "step": np.asarray(out.step, np.int16),
            "pose": np.stack(out.pose).astype(np.float32) if out.pose else np.zeros((0, 7), np.float32),
        },
        "stats": stats,
    }


def _keep_only(out: TaskFrames, keep: list[int], first: int) -> None:
    """Drop this episode's frames (indices >= first) that are not in ``keep`` (labels are already aligned)."""
    drop = set(range(first, len(out.frames))) - set(keep)
    if not drop:
        return
    for name in ("frames", "camera", "pose", "seed", "step", "source"):
        values = getattr(out, name)
        setattr(out, name, [v for i, v in enumerate(values) if i not in drop])


# --- the dataset ------------------------------------------------------------------------------------------------
def _atomic_savez(path: Path, arrays: dict[str, np.ndarray]) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".npz")
    os.close(fd)
    try:
        np.savez_compressed(tmp, **arrays)  # type: ignore[arg-type]
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _worker(args: tuple[str, CollectConfig, str]) -> dict[str, Any]:
    task, config, folder = args
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    warnings.filterwarnings("ignore", message="Constant", module="metaworld")  # its experts' gains warn every step
    import torch

    torch.set_num_threads(1)  # one core per worker; the pool provides the parallelism
    result = collect_task(task, config)
    _atomic_savez(Path(folder) / f"{task}.npz", result["arrays"])
    return {"task": task, "cameras": result["cameras"], "n": len(result["arrays"]["frames"]), **result["stats"]}


def collect(config: CollectConfig, cache_dir: Path | None = None, workers: int | None = None) -> Path:
    """Collect (or reuse) the dataset for ``config``; returns its folder. Tasks already on disk are skipped."""
    from tqdm.auto import tqdm

    folder = Path(cache_dir or default_cache_dir()) / config.key()
    folder.mkdir(parents=True, exist_ok=True)
    manifest_path = folder / "manifest.json"
    manifest = json.loads(manifest_path.read_text()) if manifest_path.exists() else {"tasks": {}}
    todo = [t for t in config.tasks if t not in manifest["tasks"] or not (folder / f"{t}.npz").exists()]
    workers = max(1, min(workers or os.cpu_count() or 1, len(todo) or 1))
    if todo:
        jobs = [(t, config, str(folder)) for t in todo]
        bar = tqdm(total=len(todo), desc="mini data", unit="task")
        ctx = mp.get_context("spawn")  # fresh processes: no inherited GL context or torch thread pool
        with ctx.Pool(workers, maxtasksperchild=8) as pool:
            for info in pool.imap_unordered(_worker, jobs):
                manifest["tasks"][info["task"]] = info
                bar.set_postfix_str(f"{info['task']} ({info['n']} frames, {info['seconds']} s)")
                bar.update()
                _write_manifest(manifest_path, config, manifest)
        bar.close()
    _write_manifest(manifest_path, config, manifest)
    return folder


def _write_manifest(path: Path, config: CollectConfig, manifest: dict[str, Any]) -> None:
    manifest = {**manifest, "version": DATA_VERSION, "config": asdict(config)}
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=".manifest.", suffix=".json")
    with os.fdopen(fd, "w") as f:
        json.dump(manifest, f, indent=1, sort_keys=True)
    os.replace(tmp, path)


def load_dataset(folder: Path, tasks: Sequence[str]) -> dict[str, np.ndarray]:
    """Concatenate the per-task arrays of ``tasks`` (in that order), adding a ``task`` index column."""
    parts: dict[str, list[np.ndarray]] = {}
    for i, task in enumerate(tasks):
        with np.load(Path(folder) / f"{task}.npz") as z:
            for name in z.files:
                parts.setdefault(name, []).append(z[name])
            parts.setdefault("task", []).append(np.full(len(z["stage"]), i, np.int16))
    return {name: np.concatenate(values) for name, values in parts.items()}


__all__ = [
    "DATA_VERSION",
    "LABELS",
    "RANDOM_POSE",
    "SOURCE_NOISY",
    "SOURCE_ORACLE",
    "SOURCE_PAUSE",
    "SOURCE_RANDOM",
    "TRAIN_SEED_RANGE",
    "CollectConfig",
    "TaskFrames",
    "collect",
    "collect_task",
    "default_cache_dir",
    "load_dataset",
    "stage_progress",
    "task_rng",
    "training_tasks",
]

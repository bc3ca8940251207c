"""Rollouts for the reward evaluation: every frame is rendered and encoded once, then scored by every mode.

An episode runs the env with ``reward="sparse"`` (no model inside), renders the cameras asked for at each
step straight from ``env.sim`` and batches the frames through the encoder. Each reward mode then replays
the embeddings through its own :class:`RewardPipeline`, built with the same :class:`StageEmbeddings` as the
env's ``VlmReward`` would build (stage texts or the instruction, shipped goal images, baseline text), so one
rollout gives every mode's reward and the rendering + encoding cost is paid once. An episode also keeps the
backend's signals at every step, which the state modes (``marvl-state``, ``progress``) replay through their
:class:`~marvl_envs.reward.state.StateReward` instead of embeddings.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from marvl_envs import catalog
from marvl_envs.backends import backend
from marvl_envs.goals import load_fixed_goals
from marvl_envs.reward.gating import OnlineCalibrator
from marvl_envs.reward.modes import MODES, RewardParams
from marvl_envs.reward.pipeline import RewardPipeline, StageEmbeddings
from marvl_envs.reward.state import StateReward, task_progress
from marvl_envs.reward.vlm import encode_goal_images
from marvl_envs.specs import CameraSpec, TaskSpec

ENCODE_BATCH = 64  # frames per encoder call: big enough to amortise the call, small enough to bound memory


class Embedder:
    """Collects (camera, step, frame) triples and encodes them in batches."""

    def __init__(self, encoder: Any) -> None:
        self.encoder = encoder
        self._keys: list[tuple[str, int]] = []
        self._frames: list[np.ndarray] = []
        self.rows: dict[str, dict[int, np.ndarray]] = {}

    def add(self, camera: str, step: int, frame: np.ndarray) -> None:
        self._keys.append((camera, step))
        self._frames.append(frame)
        if len(self._frames) >= ENCODE_BATCH:
            self.flush()

    def flush(self) -> None:
        if not self._frames:
            return
        emb = self.encoder.encode_images(np.stack(self._frames))
        for (camera, step), row in zip(self._keys, emb, strict=True):
            self.rows.setdefault(camera, {})[step] = row
        self._keys, self._frames = [], []


@dataclass
class Episode:
    """One rollout: per-step backend signals and the embeddings of every rendered frame.

    Step t = 0 is the reset frame; t = 1..N the frames after each action (``dense[t-1]`` belongs to step t).
    ``holds[t-1, k]``: the registry condition ``task.stages[k].until`` holds in the simulator's state at step t;
    ``actions[t-1]``: the action that led to step t (replayed by the failure rollouts);
    ``signals[t]``: the backend's signals at step t, one named field each (what the state modes score).
    """

    seed: int
    policy: str
    dense: np.ndarray  # (N,)
    success: np.ndarray  # (N,) bool
    emb: dict[str, dict[int, np.ndarray]]  # camera name -> step -> (D,)
    holds: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), dtype=bool))  # (N, K) bool
    actions: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), dtype=np.float32))  # (N, A)
    meta: dict[str, Any] = field(default_factory=dict)  # e.g. a failure rollout's sigma or freeze step
    signals: np.ndarray = field(default_factory=lambda: signal_array([], ()))  # (N+1,) structured

    @property
    def n_steps(self) -> int:
        return len(self.dense)

    @property
    def first_success(self) -> int | None:
        hits = np.flatnonzero(self.success)
        return int(hits[0]) + 1 if len(hits) else None

    def first_hold(self, stage: int) -> int | None:
        """The first step (1-based) at which stage ``stage``'s condition holds; None if it never does."""
        hits = np.flatnonzero(self.holds[:, stage]) if self.holds.size else np.zeros(0, dtype=np.int64)
        return int(hits[0]) + 1 if len(hits) else None

    def sequence(self, camera: str) -> np.ndarray:
        """(N+1, D) embeddings of ``camera`` at steps 0..N."""
        rows = self.emb[camera]
        return np.stack([rows[t] for t in range(self.n_steps + 1)])

    def switched_sequence(self, cycle: Sequence[str], every: int) -> np.ndarray:
        """(N+1, D): step 0 from ``cycle[0]``, step t >= 1 from ``cycle[((t-1) // every) % len(cycle)]``."""
        cams = [cycle[0]] + [switch_camera(cycle, every, t) for t in range(1, self.n_steps + 1)]
        return np.stack([self.emb[c][t] for t, c in enumerate(cams)])

    def signal_rows(self) -> list[dict[str, float]]:
        """The backend's signals at steps 0..N, one mapping per step."""
        return signal_dicts(self.signals)


def signal_array(rows: Sequence[Sequence[float]], names: Sequence[str]) -> np.ndarray:
    """Signal values (one row per step, in ``names`` order) as a (T,) array with one float field per signal:
    reversing or repeating its rows keeps each value with its name."""
    dtype = np.dtype([(n, np.float64) for n in names])
    return np.array([tuple(r) for r in rows], dtype=dtype)


def signal_dicts(signals: np.ndarray) -> list[dict[str, float]]:
    """A (T,) signal array (:func:`signal_array`) as T mappings name -> value."""
    names = signals.dtype.names or ()
    return [{n: float(row[n]) for n in names} for row in signals]


def switch_camera(cycle: Sequence[str], every: int, step: int) -> str:
    """The camera of a switching schedule at step >= 1: each camera in turn for ``every`` steps."""
    return cycle[((step - 1) // every) % len(cycle)]


def run_episode(
    env: Any,
    encoder: Any,
    seed: int,
    policy: str,
    cameras_at: Callable[[int], Sequence[CameraSpec]],
    max_steps: int,
    extra_after_success: int | None = None,
    on_step: Callable[[], None] | None = None,
) -> Episode:
    """Roll ``policy`` ("oracle" | "random", seeded) from ``env.reset(seed=seed)``; render ``cameras_at(t)``.

    Stops at the episode's end, after ``max_steps`` steps, or ``extra_after_success`` steps after the first
    success (when given).
    """
    if policy not in ("oracle", "random"):
        raise ValueError(f"policy must be 'oracle' or 'random', got {policy!r}")

    def make_actor(env: Any) -> Callable[[int], np.ndarray]:
        if policy == "oracle":
            expert = env.sim.make_oracle()
            return lambda t: expert()
        env.action_space.seed(seed)
        return lambda t: env.action_space.sample()

    return run_actions(env, encoder, seed, policy, make_actor, cameras_at, max_steps, extra_after_success, on_step)


def run_actions(
    env: Any,
    encoder: Any,
    seed: int,
    policy: str,
    make_actor: Callable[[Any], Callable[[int], np.ndarray]],
    cameras_at: Callable[[int], Sequence[CameraSpec]],
    max_steps: int,
    extra_after_success: int | None = None,
    on_step: Callable[[], None] | None = None,
    min_steps: int = 0,
) -> Episode:
    """Reset with ``seed``, build the actor (``make_actor(env)`` after the reset), act with ``actor(t)`` at t = 1..

    Stops at the episode's end, after ``max_steps`` steps, or ``extra_after_success`` steps after the first
    success (when given, and not before ``min_steps`` steps). ``cameras_at`` returning no camera: physics only.
    """
    env.reset(seed=seed)
    sim, stages = env.sim, env.task_spec.stages
    actor = make_actor(env)
    embedder = Embedder(encoder)
    for cam in cameras_at(0):
        embedder.add(cam.name, 0, sim.render(cam))
    first_signals = sim.signals()
    names = tuple(sorted(first_signals))
    signal_log = [[float(first_signals[n]) for n in names]]
    dense: list[float] = []
    success: list[bool] = []
    holds: list[list[bool]] = []
    actions: list[np.ndarray] = []
    first: int | None = None
    for t in range(1, max_steps + 1):
        action = np.asarray(actor(t))
        _, _, terminated, truncated, info = env.step(action)
        actions.append(action)
        dense.append(float(info["dense_reward"]))
        success.append(bool(info["is_success"]))
        signals = sim.signals()
        holds.append([stage.until.holds(signals) for stage in stages])
        signal_log.append([float(signals[n]) for n in names])
        if first is None and success[-1]:
            first = t
        for cam in cameras_at(t):
            embedder.add(cam.name, t, sim.render(cam))
        if on_step is not None:
            on_step()
        if terminated or truncated:
            break
        if extra_after_success is not None and first is not None and t >= max(first + extra_after_success, min_steps):
            break
    embedder.flush()
    return Episode(
        seed,
        policy,
        np.asarray(dense),
        np.asarray(success, dtype=bool),
        embedder.rows,
        holds=np.asarray(holds, dtype=bool).reshape(len(dense), len(stages)),
        actions=np.asarray(actions, dtype=np.float32).reshape(len(dense), -1),
        signals=signal_array(signal_log, names),
    )


def stage_embeddings(encoder: Any, task: TaskSpec, camera: CameraSpec, multi_stage: bool) -> StageEmbeddings:
    """What the env's VlmReward compares frames with, for a single- or multi-stage mode (shipped goals)."""
    goals = load_fixed_goals(task, camera)
    texts = [s.text for s in task.stages] if multi_stage else [task.instruction]
    embedded = encoder.encode_texts([*texts, task.baseline])
    images = list(goals.stages) if multi_stage else [goals.stages[-1]]
    return StageEmbeddings(texts=embedded[:-1], goals=encode_goal_images(encoder, images), baseline=embedded[-1])


@dataclass
class Curve:
    """One mode's reward along one episode (steps 1..N)."""

    r_vlm: np.ndarray
    r_stage: np.ndarray
    score: np.ndarray
    stage: np.ndarray
    advanced: np.ndarray  # bool: the stage tracker moved on at this step
    goal_similarity: np.ndarray | None = None  # cos(frame, goal image of the tracker's stage)
    stage_scores: np.ndarray | None = None  # (N, K) ungated score against every stage (``all_scores=True``)
    # (K,) the thresholds the gate applied in this episode (theta raised to any gate floor); None: ungated or
    # calibrating
    thresholds: np.ndarray | None = None


class CameraReward:
    """Every mode's reward for one (task, camera): a pipeline per frame mode (sharing the stage embeddings),
    a :class:`~marvl_envs.reward.state.StateReward` per state mode (which reads no camera: the same curves on
    every camera, reported beside the frame modes as their perfect-perception upper bound)."""

    def __init__(self, encoder: Any, task: TaskSpec, camera: CameraSpec, modes: Sequence[str], params: RewardParams):
        self.camera, self.params, self.task = camera, params, task
        self._signals = backend_signals(task)  # what the state modes' progress may read
        frame_modes = [m for m in modes if not MODES[m].from_state]
        kinds = {MODES[m].multi_stage for m in frame_modes}
        self.embeddings = {multi: stage_embeddings(encoder, task, camera, multi) for multi in kinds}
        self.pipelines = {
            m: RewardPipeline(MODES[m], params, self.embeddings[MODES[m].multi_stage]) for m in frame_modes
        }
        self.states = {m: self._state_reward(m) for m in modes if MODES[m].from_state}

    def _state_reward(self, mode: str, calibrator: OnlineCalibrator | None = None) -> StateReward:
        progress = task_progress(self.task, self._signals)
        if calibrator is None:
            calibrator = OnlineCalibrator(self.params.calibration_steps, self.params.quantile, progress.n_stages)
        return StateReward(MODES[mode], self.params, progress, self.task.name, calibrator=calibrator)

    def inputs(self, mode: str, ep: Episode) -> np.ndarray:
        """What ``mode`` scores along ``ep``: this camera's (N+1, D) embeddings, or the (N+1,) signal array."""
        return ep.signals if mode in self.states else ep.sequence(self.camera.name)

    def switched_inputs(self, mode: str, ep: Episode, cycle: Sequence[str], every: int) -> np.ndarray:
        """:meth:`inputs` under a camera-switching schedule (a state mode's are the same: it reads no frame)."""
        return ep.signals if mode in self.states else ep.switched_sequence(cycle, every)

    def calibrate(self, episodes: Sequence[Episode]) -> None:
        """Fill every mode's calibrator from random-action episodes, as the env does online.

        Ungated modes get a threshold too (never applied to their reward): it is the noise floor
        that the false-positive metric compares their scores with.
        """
        for pipeline in self.pipelines.values():
            for ep in episodes:
                seq = ep.sequence(self.camera.name)
                pipeline.reset(seq[0])
                for row in seq[1:]:
                    pipeline.calibrator.add(pipeline.scores(row))
        for reward in self.states.values():  # as StateReward.step calibrates: the scores, then the stage update
            for ep in episodes:
                rows = ep.signal_rows()
                reward.progress.reset(rows[0])
                for signals in rows[1:]:
                    reward.calibrator.add(reward.progress.per_stage(signals))
                    reward.progress.update(signals)

    def theta(self, mode: str) -> np.ndarray | None:
        if mode in self.states:
            return self.states[mode].calibrator.theta  # None until calibrated
        return self.pipelines[mode].theta

    def curve(self, mode: str, seq: np.ndarray, fresh: bool = False, all_scores: bool = False) -> Curve:
        """Replay ``seq`` (:meth:`inputs`) through ``mode``'s reward; ``fresh``: a new one, same calibration.

        ``all_scores``: also record each step's ungated score against every stage (``Curve.stage_scores``).
        """
        if mode in self.states:
            return self._state_curve(mode, seq, all_scores)
        pipeline = self.pipelines[mode]
        if fresh:
            pipeline = RewardPipeline(pipeline.mode, self.params, pipeline.emb, pipeline.calibrator)
        pipeline.reset(seq[0])
        out = _CurveRows(all_scores)
        for row in seq[1:]:
            out.add(pipeline.scores(row) if all_scores else None, *pipeline.step(row))
        return out.curve(pipeline.emb.n_stages, pipeline.thresholds() if pipeline.mode.gated else None)

    def _state_curve(self, mode: str, seq: np.ndarray, all_scores: bool) -> Curve:
        # always a fresh StateReward on the shared calibrator: its stage tracker is per episode anyway
        reward = self._state_reward(mode, self.states[mode].calibrator)
        rows = signal_dicts(seq)
        reward.reset(rows[0])
        out = _CurveRows(all_scores)
        for signals in rows[1:]:
            out.add(reward.progress.per_stage(signals) if all_scores else None, *reward.step(signals))
        return out.curve(reward.progress.n_stages, reward.thresholds())


class _CurveRows:
    """A :class:`Curve` built one step at a time from a reward's ``step`` output."""

    KEYS = ("r_vlm", "r_stage", "score", "stage", "advanced", "goal_similarity")

    def __init__(self, all_scores: bool) -> None:
        self.all_scores = all_scores
        self.rows: dict[str, list[Any]] = {k: [] for k in self.KEYS}
        self.stage_scores: list[Sequence[float] | np.ndarray] = []

    def add(self, stage_scores: Sequence[float] | np.ndarray | None, r_vlm: float, diag: dict[str, Any]) -> None:
        """``stage_scores``: before ``step``, the scores of this step in the stage it is scored in."""
        if stage_scores is not None:
            self.stage_scores.append(stage_scores)
        for key, value in (("r_vlm", r_vlm), ("advanced", diag["stage_advanced"])):
            self.rows[key].append(value)
        for key in ("r_stage", "score", "stage"):
            self.rows[key].append(diag[key])
        self.rows["goal_similarity"].append(diag.get("goal_similarity", math.nan))  # a state mode has no goal image

    def curve(self, n_stages: int, thresholds: np.ndarray | None = None) -> Curve:
        scores = np.asarray(self.stage_scores, dtype=np.float64).reshape(-1, n_stages)
        r = self.rows
        return Curve(
            r_vlm=np.asarray(r["r_vlm"], dtype=np.float64),
            r_stage=np.asarray(r["r_stage"], dtype=np.float64),
            score=np.asarray(r["score"], dtype=np.float64),
            stage=np.asarray(r["stage"], dtype=np.int64),
            advanced=np.asarray(r["advanced"], dtype=bool),
            goal_similarity=np.asarray(r["goal_similarity"], dtype=np.float64),
            stage_scores=scores if self.all_scores else None,
            thresholds=None if thresholds is None else np.asarray(thresholds, dtype=np.float64),
        )


def backend_signals(task: TaskSpec) -> frozenset[str]:
    """The signals ``task``'s backend reports (what its stages' progress may read)."""
    reg = catalog.registry()
    return frozenset(backend(reg.suites[task.suite].backend).signals[task.backend_task])


__all__ = [
    "ENCODE_BATCH",
    "CameraReward",
    "Curve",
    "Embedder",
    "Episode",
    "backend_signals",
    "run_actions",
    "run_episode",
    "signal_array",
    "signal_dicts",
    "stage_embeddings",
    "switch_camera",
]

"""Rollouts for the reward evaluation: every frame is rendered and encoded once, then scored by every mode.

An episode runs the env with ``reward="sparse"`` (no model inside), renders the cameras asked for at each
step straight from ``env.sim`` and batches the frames through the encoder. Each reward mode then replays
the embeddings through its own :class:`RewardPipeline`, built with the same :class:`StageEmbeddings` as the
env's ``VlmReward`` would build (stage texts or the instruction, shipped goal images, baseline text), so one
rollout gives every mode's reward and the rendering + encoding cost is paid once.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from marvl_envs.goals import load_fixed_goals
from marvl_envs.reward.modes import MODES, RewardParams
from marvl_envs.reward.pipeline import RewardPipeline, StageEmbeddings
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
    ``actions[t-1]``: the action that led to step t (replayed by the failure rollouts).
    """

    seed: int
    policy: str
    dense: np.ndarray  # (N,)
    success: np.ndarray  # (N,) bool
    emb: dict[str, dict[int, np.ndarray]]  # camera name -> step -> (D,)
    holds: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), dtype=bool))  # (N, K) bool
    actions: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), dtype=np.float32))  # (N, A)
    meta: dict[str, Any] = field(default_factory=dict)  # e.g. a failure rollout's sigma or freeze step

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


class CameraReward:
    """Every mode's reward pipeline for one (task, camera), sharing the stage embeddings."""

    def __init__(self, encoder: Any, task: TaskSpec, camera: CameraSpec, modes: Sequence[str], params: RewardParams):
        self.camera, self.params = camera, params
        kinds = {MODES[m].multi_stage for m in modes}
        self.embeddings = {multi: stage_embeddings(encoder, task, camera, multi) for multi in kinds}
        self.pipelines = {m: RewardPipeline(MODES[m], params, self.embeddings[MODES[m].multi_stage]) for m in modes}

    def calibrate(self, episodes: Sequence[np.ndarray]) -> None:
        """Fill every mode's calibrator from random-action episodes ((N+1, D) each), as the env does online.

        Ungated modes get a threshold too (never applied to their reward): it is the noise floor
        that the false-positive metric compares their scores with.
        """
        for pipeline in self.pipelines.values():
            for seq in episodes:
                pipeline.reset(seq[0])
                for row in seq[1:]:
                    pipeline.calibrator.add(pipeline.scores(row))

    def theta(self, mode: str) -> np.ndarray | None:
        return self.pipelines[mode].theta

    def curve(self, mode: str, seq: np.ndarray, fresh: bool = False, all_scores: bool = False) -> Curve:
        """Replay (N+1, D) embeddings through ``mode``'s pipeline; ``fresh``: a new pipeline, same calibration.

        ``all_scores``: also record each frame's ungated score against every stage (``Curve.stage_scores``).
        """
        pipeline = self.pipelines[mode]
        if fresh:
            pipeline = RewardPipeline(pipeline.mode, self.params, pipeline.emb, pipeline.calibrator)
        pipeline.reset(seq[0])
        keys = ("r_vlm", "r_stage", "score", "stage", "advanced", "goal_similarity", "stage_scores")
        out: dict[str, list[Any]] = {k: [] for k in keys}
        for row in seq[1:]:
            if all_scores:  # before step(): the scores of this frame in the stage it is scored in
                out["stage_scores"].append(pipeline.scores(row))
            r_vlm, diag = pipeline.step(row)
            out["r_vlm"].append(r_vlm)
            out["r_stage"].append(diag["r_stage"])
            out["score"].append(diag["score"])
            out["stage"].append(diag["stage"])
            out["advanced"].append(diag["stage_advanced"])
            out["goal_similarity"].append(diag["goal_similarity"])
        scores = np.asarray(out["stage_scores"], dtype=np.float64).reshape(-1, pipeline.emb.n_stages)
        return Curve(
            r_vlm=np.asarray(out["r_vlm"], dtype=np.float64),
            r_stage=np.asarray(out["r_stage"], dtype=np.float64),
            score=np.asarray(out["score"], dtype=np.float64),
            stage=np.asarray(out["stage"], dtype=np.int64),
            advanced=np.asarray(out["advanced"], dtype=bool),
            goal_similarity=np.asarray(out["goal_similarity"], dtype=np.float64),
            stage_scores=scores if all_scores else None,
        )

"""Failure-aware reward evaluation: does the reward pay less for stopping short than for succeeding?

A reward can follow the scripted expert closely (high VOC) and still pay a policy for hovering next to the goal.
So besides the expert, every held-out seed gets rollouts that fail on purpose, and the reward of each mode is
read along all of them (each rollout's frames rendered and encoded once, replayed through every mode's
pipeline, as for the expert). Rollout kinds, from the seed's ``env.reset(seed=...)`` (same layout as the expert):

- **expert**: the scripted expert until first success + 10 steps (the harness's oracle episode, N_e steps).
- **noisy** (sigma in ``sigmas``, default 0.3, 0.5, 1.0): ``clip(expert(obs) + N(0, sigma^2 I), low, high)``
  each step (closed loop, seeded per (seed, sigma)); until first success + 10 steps, at least N_e steps, at most
  N_e + H steps.
- **hover_k** (every stage k that is not the last): the expert's own actions (replayed) until the first step
  s_k at which stage k's registry condition ``task.stages[k].until`` holds, then zero actions; max(s_k + H, N_e)
  steps. The robot stalls at the start of stage k + 1 (above the button, at the handle).
- **stop-short**: the expert's actions until the step before the final condition first holds (s = T - 1), then
  zero actions; max(s + H, N_e) steps (a near-success). If the zero-action tail still reaches the final
  condition (momentum), s backs off by 1, 2, 4, ... steps (checked on physics-only probes) until it does not.
- **reversed**: the expert episode's frames played backwards (no new rollout: its embeddings replayed in
  reverse order through fresh pipelines; the pipeline's first frame is then the expert's last).
- **static**: the expert's first frame repeated for its N_e + 1 frames (fresh pipelines).
- **random**: uniform random actions (the harness's random-policy episodes, ``random_steps`` steps).

H = ``hover_steps`` (default 100; None: to the episode limit); every length is capped by the episode limit.

Metrics, per task x camera x mode (``r`` = the mode's r_vlm; means over seeds unless pooled):

- **voc**: the harness's Spearman of r with time progress on the expert (``oracle.spearman_time``).
- **spearman_dense_pooled**: Spearman of r with the backend's dense reward over every step of every
  expert, noisy, hover, stop-short and random episode of every seed, pooled.
- **hover_gate** (per hovered stage j = k + 1 with both means, and its max over stages): mean stage-j
  reward on hover_k's frames after the freeze while stage j's condition has not yet held / mean stage-j reward
  on the expert's frames where stage j's condition holds (pooled over seeds). The stage-j reward of a frame is
  what the mode would pay in stage j: CTS(score against stage j, theta_j) for gated modes, the score min-max
  scaled by its range over the expert's frames for ungated ones; single-stage modes have one stage, whose
  condition is the final one.
- **saturation_ratio**: the first step where r has covered 95% of the way from its episode minimum to its
  maximum / the step of first success, on expert episodes (< 1: the reward saturates before success).
- **kendall_tau**: Kendall tau-b of each episode's mean r over its first min(N, N_e) steps against the ranks
  random 0 < hover 1 < stop-short 2 < noisy 3 < expert 4 (all episodes of all seeds pooled, ties within a kind).
- **reversed_voc**, **static_voc**: Spearman of r with the step index on the reversed / static video.
- **static_mean_reward**: mean r on the static video; **static_mean_scaled**: the same in the expert episode's
  range of r (0 = its minimum, 1 = its maximum).
- **random_fp**: the harness's random-policy false-positive rate (``random.false_positive_rate``).
- **kind_means**: mean r per kind (each episode's mean over its first min(N, N_e) steps, then over episodes).

Per task x camera (the stage tracker and the goal images do not depend on the mode):

- **stage advance precision / recall** of the tracker (goal similarity above ``stage_threshold`` for
  ``patience`` steps; with ``stage_lookahead``, later stages' goals watched too, as the reward does) against
  the registry conditions, on every real rollout, and the median **lag** of its advances from the step the
  condition first held: see
  :func:`marvl_envs.training.evaluation.metrics.stage_advance_counts`.
- **auprc** of cos(frame, goal image of stage k) as a detector of "stage k's condition holds at this step",
  per stage, pooled over every step of every real rollout (the last stage's: success detection), with the
  positive rate (the AUPRC of a random score).

``dense`` is scored as a reference mode where it applies (its hover gate uses the dense reward itself).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

import marvl_envs.training.evaluation.metrics as M
from marvl_envs.errors import MarvlInputError, unknown_choice
from marvl_envs.reward.gating import cts_gate
from marvl_envs.reward.modes import MODES, reference_mode
from marvl_envs.reward.pipeline import watched_similarities
from marvl_envs.reward.projection import cosine
from marvl_envs.reward.stages import StageTracker
from marvl_envs.specs import CameraSpec, TaskSpec
from marvl_envs.training.evaluation.rollouts import CameraReward, Curve, Episode, run_actions, stage_embeddings

KINDS = ("noisy", "hover", "stop-short", "reversed", "static")  # expert and random: the harness's episodes
RANKS = {"random": 0, "hover": 1, "stop-short": 2, "noisy": 3, "expert": 4}  # intended quality order
ROLLOUT_KINDS = ("expert", "noisy", "hover", "stop-short", "random")  # real rollouts (not replays)
DEFAULT_SIGMAS = (0.3, 0.5, 1.0)
HOVER_STEPS = 100
EXTRA_AFTER_SUCCESS = 10  # as the expert's episodes
MODE_METRICS = (
    "voc", "spearman_dense_pooled", "hover_gate", "saturation_ratio", "kendall_tau", "reversed_voc",
    "static_voc", "static_mean_reward", "static_mean_scaled", "random_fp",
)  # fmt: skip
STAGE_METRICS = ("advance_precision", "advance_recall", "advance_median_lag", "auprc", "success_auprc")


@dataclass(frozen=True)
class FailureConfig:
    """Which failure kinds to roll and their parameters (see the module doc)."""

    kinds: tuple[str, ...] = KINDS
    sigmas: tuple[float, ...] = DEFAULT_SIGMAS
    hover_steps: int | None = HOVER_STEPS

    def __post_init__(self) -> None:
        for kind in self.kinds:
            if kind not in KINDS:
                raise unknown_choice("failure kind", kind, KINDS)
        if "noisy" in self.kinds and not self.sigmas:
            raise MarvlInputError("failure kind 'noisy' needs at least one noise level (sigmas)")
        if any(not (math.isfinite(s) and s > 0) for s in self.sigmas):
            raise MarvlInputError(f"noise levels must be finite and > 0, got {list(self.sigmas)}")
        if self.hover_steps is not None and (isinstance(self.hover_steps, bool) or self.hover_steps < 1):
            raise MarvlInputError(f"hover_steps must be a whole number >= 1 or None, got {self.hover_steps!r}")

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def parse_kinds(names: Sequence[str]) -> tuple[str, ...]:
    """``["all"]`` -> every kind, ``["none"]`` -> none, else the names (checked), in :data:`KINDS` order."""
    if list(names) == ["all"]:
        return KINDS
    if list(names) == ["none"] or not names:
        return ()
    for name in names:
        if name not in KINDS:
            raise unknown_choice("failure kind", name, [*KINDS, "all", "none"])
    return tuple(k for k in KINDS if k in names)


# --- rollouts ------------------------------------------------------------------------------------------------------
def _length(start: int, expert: Episode, hover_steps: int | None, limit: int) -> int:
    """max(start + H, N_e), capped by the episode limit (H None: the limit)."""
    if hover_steps is None:
        return limit
    return min(limit, max(start + hover_steps, expert.n_steps))


def _replay_then_zero(actions: np.ndarray, stop: int) -> Callable[[Any], Callable[[int], np.ndarray]]:
    """An actor factory: the recorded actions for steps 1..stop, zero actions after."""

    def make(env: Any) -> Callable[[int], np.ndarray]:
        zero = np.zeros(env.action_space.shape, dtype=np.float32)
        return lambda t: actions[t - 1] if t <= stop else zero

    return make


def _noisy_expert(seed: int, sigma: float) -> Callable[[Any], Callable[[int], np.ndarray]]:
    def make(env: Any) -> Callable[[int], np.ndarray]:
        expert, space = env.sim.make_oracle(), env.action_space
        rng = np.random.default_rng([seed, round(sigma * 1000)])
        return lambda t: np.clip(expert() + rng.normal(0.0, sigma, space.shape), space.low, space.high)

    return make


def noisy_episodes(env: Any, encoder: Any, expert: Episode, cams: Sequence[CameraSpec], config: FailureConfig,
                   on_step: Callable[[], None]) -> list[Episode]:  # fmt: skip
    limit = env.max_episode_steps
    longest = limit if config.hover_steps is None else min(limit, expert.n_steps + config.hover_steps)
    out = []
    for sigma in config.sigmas:
        ep = run_actions(
            env, encoder, expert.seed, "noisy", _noisy_expert(expert.seed, sigma), lambda t: cams, longest,
            EXTRA_AFTER_SUCCESS, on_step, min_steps=expert.n_steps,
        )  # fmt: skip
        ep.meta.update(sigma=sigma)
        out.append(ep)
    return out


def hover_episodes(env: Any, encoder: Any, expert: Episode, cams: Sequence[CameraSpec], config: FailureConfig,
                   on_step: Callable[[], None]) -> list[Episode]:  # fmt: skip
    """hover_k for every non-final stage k whose condition the expert reached."""
    out = []
    for k in range(expert.holds.shape[1] - 1):
        freeze = expert.first_hold(k)
        if freeze is None:
            continue
        steps = _length(freeze, expert, config.hover_steps, env.max_episode_steps)
        make = _replay_then_zero(expert.actions, freeze)
        ep = run_actions(env, encoder, expert.seed, "hover", make, lambda t: cams, steps, None, on_step)
        after = ep.holds[freeze:, k + 1]
        ep.meta.update(stage=k, freeze_step=freeze, next_condition_held=bool(after.any()))
        out.append(ep)
    return out


def stop_short_step(env: Any, expert: Episode, hover_steps: int | None) -> int | None:
    """The last expert step before zero actions: T - 1, backed off 1, 2, 4, ... while the tail still succeeds."""
    final = expert.first_hold(expert.holds.shape[1] - 1)
    if final is None:
        return None
    stop, back = final - 1, 1
    while stop >= 0:
        steps = _length(stop, expert, hover_steps, env.max_episode_steps)
        probe = run_actions(
            env, None, expert.seed, "probe", _replay_then_zero(expert.actions, stop), lambda t: [], steps
        )
        if not probe.holds[:, -1].any():
            return stop
        stop, back = stop - back, back * 2
    return None


def stop_short_episodes(env: Any, encoder: Any, expert: Episode, cams: Sequence[CameraSpec], config: FailureConfig,
                        on_step: Callable[[], None]) -> list[Episode]:  # fmt: skip
    stop = stop_short_step(env, expert, config.hover_steps)
    if stop is None:
        return []
    steps = _length(stop, expert, config.hover_steps, env.max_episode_steps)
    ep = run_actions(env, encoder, expert.seed, "stop-short", _replay_then_zero(expert.actions, stop),
                     lambda t: cams, steps, None, on_step)  # fmt: skip
    final = expert.first_hold(expert.holds.shape[1] - 1)
    ep.meta.update(stop_step=stop, backed_off=(final or 0) - 1 - stop)
    return [ep]


ROLLERS = {"noisy": noisy_episodes, "hover": hover_episodes, "stop-short": stop_short_episodes}


def failure_rollouts(env: Any, encoder: Any, experts: Sequence[Episode], cams: Sequence[CameraSpec],
                     config: FailureConfig, on_step: Callable[[], None]) -> dict[str, list[Episode]]:  # fmt: skip
    """The rolled failure kinds of ``config`` for every expert episode (reversed and static need no rollout)."""
    out: dict[str, list[Episode]] = {k: [] for k in ROLLERS if k in config.kinds}
    for expert in experts:
        for kind in out:
            out[kind].extend(ROLLERS[kind](env, encoder, expert, cams, config, on_step))
    return out


def episode_records(episodes: dict[str, list[Episode]]) -> dict[str, list[dict[str, Any]]]:
    """What eval.json records of each failure rollout: seed, steps, first success and the kind's own fields."""
    return {
        kind: [{"seed": e.seed, "steps": e.n_steps, "first_success": e.first_success, **e.meta} for e in eps]
        for kind, eps in episodes.items()
    }


# --- replays -------------------------------------------------------------------------------------------------------
def reversed_sequence(seq: np.ndarray) -> np.ndarray:
    """The expert's (N+1, D) embeddings, last frame first."""
    return np.ascontiguousarray(seq[::-1])


def static_sequence(seq: np.ndarray) -> np.ndarray:
    """The expert's first frame, N+1 times."""
    return np.repeat(seq[:1], len(seq), axis=0)


@dataclass
class KindCurves:
    """One mode's rewards on every episode of every kind (one camera)."""

    rollouts: dict[str, list[Curve]]  # kind -> one curve per episode
    reversed: list[Curve]
    static: list[Curve]


def replay_mode(
    reward: CameraReward, mode: str, episodes: dict[str, list[Episode]], kinds: Sequence[str]
) -> KindCurves:
    rollouts = {
        kind: [reward.curve(mode, reward.inputs(mode, ep), all_scores=kind in ("expert", "hover")) for ep in eps]
        for kind, eps in episodes.items()
    }
    experts = [reward.inputs(mode, ep) for ep in episodes["expert"]]
    rev = [reward.curve(mode, reversed_sequence(s), fresh=True) for s in experts] if "reversed" in kinds else []
    static = [reward.curve(mode, static_sequence(s), fresh=True) for s in experts] if "static" in kinds else []
    return KindCurves(rollouts, rev, static)


# --- per-mode metrics ----------------------------------------------------------------------------------------------
def _horizon_mean(values: np.ndarray, horizon: int) -> float:
    return float(np.mean(values[:horizon])) if len(values) else math.nan


def kind_means(rewards: dict[str, list[np.ndarray]], episodes: dict[str, list[Episode]]) -> dict[str, list[float]]:
    """Each episode's mean reward over its first min(N, N_e) steps (N_e: the same seed's expert episode)."""
    horizon = {ep.seed: ep.n_steps for ep in episodes["expert"]}
    return {
        kind: [_horizon_mean(r, horizon[ep.seed]) for r, ep in zip(rewards[kind], episodes[kind], strict=True)]
        for kind in rewards
    }


def kendall_of(means: dict[str, list[float]]) -> float:
    values = [v for kind in means for v in means[kind]]
    ranks = [RANKS[kind] for kind in means for _ in means[kind]]
    return M.kendall_order(values, ranks)


def pooled_dense_spearman(rewards: dict[str, list[np.ndarray]], episodes: dict[str, list[Episode]]) -> float:
    r = np.concatenate([x for kind in rewards for x in rewards[kind]])
    d = np.concatenate([ep.dense for kind in rewards for ep in episodes[kind]])
    return M.spearman(r, d)


def _stage_indices(task: TaskSpec, mode: str, stage: int) -> tuple[int, int]:
    """(the mode's stage for task stage ``stage``, the task stage whose condition ends it): single-stage modes
    have one stage, ended by the final condition."""
    if MODES[mode].multi_stage:
        return stage, stage
    return 0, len(task.stages) - 1


def stage_values(reward: CameraReward, mode: str, curve: Curve, stage: int, scale: tuple[float, float]) -> np.ndarray:
    """What ``mode`` would pay in ``stage`` for each frame of ``curve`` (gated: CTS; ungated: scaled score)."""
    assert curve.stage_scores is not None, "replay with all_scores=True"
    score = curve.stage_scores[:, stage]
    if not MODES[mode].gated:
        return M.range_normalise(score, *scale)
    # the thresholds this episode's gate applied (a gate floor depends on the episode's first frame)
    theta = curve.thresholds if curve.thresholds is not None else reward.theta(mode)
    if theta is None:
        return np.full(len(score), math.nan)
    return np.asarray(cts_gate(score, float(theta[stage]), reward.params.kappa), dtype=np.float64)


def _held(holds: np.ndarray, condition_stage: int) -> np.ndarray:
    """Per step: the stage's condition has held at this step or before."""
    return np.maximum.accumulate(holds[:, condition_stage]) if len(holds) else np.zeros(0, dtype=bool)


def _gate(hovering: list[np.ndarray], done: list[np.ndarray]) -> dict[str, float]:
    """The hover gate of pooled frames, with its two means (a gate near 0 from a reward dead everywhere shows)."""
    h = np.concatenate(hovering) if hovering else np.zeros(0)
    d = np.concatenate(done) if done else np.zeros(0)
    return {"gate": M.hover_gate(h, d), "hovering": M.nanmean(h), "done": M.nanmean(d)}


def _hovering_steps(ep: Episode, cond_stage: int) -> np.ndarray:
    """The steps after the freeze (index >= freeze step) at which the stage's condition has not yet held."""
    return (np.arange(ep.n_steps) >= ep.meta["freeze_step"]) & ~_held(ep.holds, cond_stage)


def hover_gates(reward: CameraReward, mode: str, task: TaskSpec, curves: KindCurves,
                episodes: dict[str, list[Episode]]) -> dict[int, dict[str, float]]:  # fmt: skip
    """Hover gate per hovered task stage j = k + 1 (see the module doc), with the hovering and done means."""
    out: dict[int, dict[str, float]] = {}
    hovers = list(zip(curves.rollouts.get("hover", []), episodes.get("hover", []), strict=True))
    experts = list(zip(curves.rollouts["expert"], episodes["expert"], strict=True))
    for j in sorted({ep.meta["stage"] + 1 for _, ep in hovers}):
        mode_stage, cond_stage = _stage_indices(task, mode, j)
        all_expert = np.concatenate([cv.stage_scores[:, mode_stage] for cv, _ in experts])  # type: ignore[index]
        scale = (float(all_expert.min()), float(all_expert.max()))
        done = [stage_values(reward, mode, cv, mode_stage, scale)[ep.holds[:, cond_stage]] for cv, ep in experts]
        hovering = [
            stage_values(reward, mode, cv, mode_stage, scale)[_hovering_steps(ep, cond_stage)]
            for cv, ep in hovers
            if ep.meta["stage"] + 1 == j
        ]
        out[j] = _gate(hovering, done)
    return out


def dense_hover_gates(episodes: dict[str, list[Episode]]) -> dict[int, dict[str, float]]:
    """The dense reward's own hover gate (reference): dense while hovering / dense once the stage is done."""
    out: dict[int, dict[str, float]] = {}
    for j in sorted({ep.meta["stage"] + 1 for ep in episodes.get("hover", [])}):
        done = [ep.dense[ep.holds[:, j]] for ep in episodes["expert"]]
        hovering = [ep.dense[_hovering_steps(ep, j)] for ep in episodes["hover"] if ep.meta["stage"] + 1 == j]
        out[j] = _gate(hovering, done)
    return out


def _max_or_nan(gates: dict[int, dict[str, float]]) -> float:
    """The worst (largest) gate; NaN when any stage's gate is undefined or there is none."""
    v = [g["gate"] for g in gates.values()]
    return max(v) if v and all(math.isfinite(x) for x in v) else math.nan


def static_numbers(static: list[np.ndarray], experts: list[np.ndarray]) -> dict[str, float]:
    scaled = [M.range_normalise([s.mean()], e.min(), e.max())[0] for s, e in zip(static, experts, strict=True)]
    return {
        "static_voc": M.nanmean([M.video_voc(s) for s in static]),
        "static_mean_reward": M.nanmean([float(s.mean()) for s in static]),
        "static_mean_scaled": M.nanmean(scaled),
    }


def curve_metrics(rewards: dict[str, list[np.ndarray]], episodes: dict[str, list[Episode]],
                  rev: list[np.ndarray], static: list[np.ndarray]) -> dict[str, Any]:  # fmt: skip
    """The metrics of one reward (a mode's r_vlm or the dense reward) that need only its values per episode."""
    means = kind_means(rewards, episodes)
    experts = rewards["expert"]
    out: dict[str, Any] = {
        "spearman_dense_pooled": pooled_dense_spearman(rewards, episodes),
        "saturation_ratio": M.nanmean(
            [M.saturation_ratio(r, ep.first_success) for r, ep in zip(experts, episodes["expert"], strict=True)]
        ),
        "kendall_tau": kendall_of(means),
        "kind_means": {kind: M.nanmean(v) for kind, v in means.items()},
        "reversed_voc": M.nanmean([M.video_voc(r) for r in rev]) if rev else math.nan,
    }
    nan = {"static_voc": math.nan, "static_mean_reward": math.nan, "static_mean_scaled": math.nan}
    out.update(static_numbers(static, experts) if static else nan)
    return out


def mode_metrics(reward: CameraReward, mode: str, task: TaskSpec, curves: KindCurves,
                 episodes: dict[str, list[Episode]], camera_result: dict[str, Any]) -> dict[str, Any]:  # fmt: skip
    rewards = {kind: [cv.r_vlm for cv in cvs] for kind, cvs in curves.rollouts.items()}
    out = curve_metrics(rewards, episodes, [cv.r_vlm for cv in curves.reversed], [cv.r_vlm for cv in curves.static])
    gates = hover_gates(reward, mode, task, curves, episodes)
    out["hover_gate_per_stage"] = {str(j): g for j, g in gates.items()}  # gate, hovering and done means
    out["hover_gate"] = _max_or_nan(gates)
    out["voc"] = camera_result["oracle"][mode]["spearman_time"]
    out["random_fp"] = camera_result["random"][mode]["false_positive_rate"]
    return out


def dense_metrics(
    episodes: dict[str, list[Episode]], kinds: Sequence[str], camera_result: dict[str, Any]
) -> dict[str, Any]:
    rewards = {kind: [ep.dense for ep in eps] for kind, eps in episodes.items()}
    rev = [ep.dense[::-1] for ep in episodes["expert"]] if "reversed" in kinds else []
    out = curve_metrics(rewards, episodes, rev, [])  # static: the reset frame has no dense reward
    gates = dense_hover_gates(episodes)
    out["hover_gate_per_stage"] = {str(j): g for j, g in gates.items()}
    out["hover_gate"] = _max_or_nan(gates)
    reference = reference_mode().name
    out["voc"] = camera_result["oracle"][reference]["spearman_time"]
    out["random_fp"] = camera_result["random"][reference]["false_positive_rate"]
    return out


# --- per-camera stage detection (mode-independent) -----------------------------------------------------------------
def tracker_replay(
    goals: np.ndarray, seq: np.ndarray, threshold: float, patience: int, lookahead: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """The multi-stage pipelines' stage tracker along (N+1, D) embeddings: (stage while scoring step t, stage
    after it). With ``lookahead`` (the reward's ``stage_lookahead``) it also watches later goals, as the pipeline
    does, so one step can finish several stages."""
    tracker = StageTracker(len(goals), threshold, patience, lookahead)
    stages, after = [], []
    for row in seq[1:]:
        stages.append(tracker.stage)
        after.append(tracker.update(*watched_similarities(tracker, goals, row)))  # as the pipeline feeds it
    return np.asarray(stages, dtype=np.int64), np.asarray(after, dtype=np.int64)


def stage_detection(goals: np.ndarray, episodes: dict[str, list[Episode]], camera: str, threshold: float,
                    patience: int, lookahead: int = 0) -> dict[str, Any]:  # fmt: skip
    """Tracker precision/recall and goal-similarity AUPRC per stage, over every real rollout of one camera."""
    eps = [ep for kind in episodes for ep in episodes[kind]]
    seqs = [ep.sequence(camera) for ep in eps]
    counts = [
        M.stage_advance_counts(*tracker_replay(goals, s, threshold, patience, lookahead), ep.holds)
        for s, ep in zip(seqs, eps, strict=True)
    ]
    pooled = M.precision_recall(counts)
    frames = np.concatenate([s[1:] for s in seqs])
    holds = np.concatenate([ep.holds for ep in eps])
    per_stage = []
    for k in range(len(goals)):
        pr = M.precision_recall([[c[k]] for c in counts]) if k < len(goals) - 1 else {}
        labels = holds[:, k]
        per_stage.append({
            "auprc": M.average_precision(np.asarray(cosine(frames, goals[k])), labels),
            "positive_rate": float(labels.mean()) if len(labels) else math.nan,
            **{f"advance_{key}": v for key, v in pr.items()},
        })  # fmt: skip
    finite = [s["auprc"] for s in per_stage if math.isfinite(s["auprc"])]
    return {
        "advance_precision": pooled["precision"],
        "advance_recall": pooled["recall"],
        "advance_median_lag": pooled["median_lag"],
        "advances": pooled["advances"],
        "reached": pooled["reached"],
        "auprc": float(np.mean(finite)) if finite else math.nan,
        "success_auprc": per_stage[-1]["auprc"],
        "per_stage": per_stage,
    }


# --- one camera ----------------------------------------------------------------------------------------------------
def score_camera(reward: CameraReward, encoder: Any, task: TaskSpec, modes: Sequence[str],
                 episodes: dict[str, list[Episode]], kinds: Sequence[str],
                 camera_result: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:  # fmt: skip
    """Every failure metric of one (task, camera): per mode (and dense), the stage detection, the first seed's curves.

    ``episodes``: kind -> episodes for "expert", "random" and the rolled failure kinds.
    """
    curves = {m: replay_mode(reward, m, episodes, kinds) for m in modes}
    out: dict[str, Any] = {"held_out": camera_result["held_out"], "modes": {}}
    for m in modes:
        out["modes"][m] = mode_metrics(reward, m, task, curves[m], episodes, camera_result)
    out["modes"][reference_mode().name] = dense_metrics(episodes, kinds, camera_result)
    if reward.pipelines:  # the frames were rendered: how the goal images detect the stages' conditions
        multi = reward.embeddings.get(True) or stage_embeddings(encoder, task, reward.camera, True)
        params = reward.params
        out["stages"] = stage_detection(
            multi.goals, episodes, reward.camera.name, params.stage_threshold, params.patience, params.stage_lookahead
        )
    else:  # only state modes: nothing rendered, and the state's own stage tracker is exact by construction
        out["stages"] = {key: math.nan for key in STAGE_METRICS} | {"advances": 0, "reached": 0, "per_stage": []}
    return out, first_seed_trace(curves, episodes)


def kind_label(kind: str, ep: Episode) -> str:
    if kind == "noisy":
        return f"noisy σ={ep.meta['sigma']:g}"
    if kind == "hover":
        return f"hover after stage {ep.meta['stage']}"
    return kind


def first_seed_trace(curves: dict[str, KindCurves], episodes: dict[str, list[Episode]]) -> dict[str, Any]:
    """Every kind's curves on the first seed, for the figures and for re-plotting from eval.json."""
    seed = episodes["expert"][0].seed
    lines: dict[str, Any] = {}
    for kind, eps in episodes.items():
        for i, ep in enumerate(eps):
            if ep.seed == seed:
                lines[kind_label(kind, ep)] = {
                    "kind": kind,
                    "dense": ep.dense.tolist(),
                    "modes": {m: c.rollouts[kind][i].r_vlm.tolist() for m, c in curves.items()},
                }
    for name in ("reversed", "static"):
        if any(getattr(c, name) for c in curves.values()):
            lines[name] = {
                "kind": name,
                "dense": None,
                "modes": {m: getattr(c, name)[0].r_vlm.tolist() for m, c in curves.items()},
            }
    return {"seed": seed, "first_success": episodes["expert"][0].first_success, "lines": lines}


def definitions() -> dict[str, str]:
    """The rollout kinds and metrics, as eval.json's ``definitions`` states them (the module doc, shortened)."""
    return {
        "failure_kinds": "from the seed's reset (the expert's layout): noisy = clip(expert + N(0, sigma^2), low, high) "
        "each step, until first success + 10 steps, at least N_e (expert episode length) and at most N_e + H steps; "
        "hover_k = the expert's actions until stage k's registry condition first holds (step s_k), then zero actions, "
        "max(s_k + H, N_e) steps, for each stage k but the last; stop-short = the expert's actions until the step "
        "before the final condition first holds (T - 1, backed off 1, 2, 4.. steps while the zero-action tail still "
        "reaches it), then zero actions, max(s + H, N_e) steps; reversed = the expert's frames backwards, static = the "
        "expert's first frame N_e + 1 times (both replayed through fresh pipelines, no rollout); random = the "
        "random-policy episodes; H = hover_steps (None: to the episode limit); lengths capped by the episode limit",
        "voc": "Spearman of r_vlm with time progress on expert episodes (= oracle.spearman_time)",
        "spearman_dense_pooled": "Spearman of r_vlm with the dense reward over every step of every expert, noisy, "
        "hover, stop-short and random episode of every seed, pooled",
        "hover_gate": "per hovered stage j = k + 1: mean stage-j reward on hover_k frames after the freeze while "
        "stage j's condition has not held / mean stage-j reward on expert frames where stage j's condition holds "
        "(pooled over seeds; hover_gate_per_stage gives both means); stage-j reward = CTS(score vs stage j, "
        "theta_j) (gated) or the score min-max scaled "
        "over expert frames (ungated); single-stage modes: stage 0, ended by the final condition; the task value "
        "is the max over hovered stages (null if any is undefined); dense: the dense reward itself",
        "saturation_ratio": "first step where r_vlm covers 95% of its episode min->max range / first success "
        "step, on expert episodes, mean over seeds (null: flat reward)",
        "kendall_tau": "Kendall tau-b of each episode's mean r_vlm over its first min(N, N_e) steps against ranks "
        "random 0 < hover 1 < stop-short 2 < noisy 3 < expert 4, all episodes of all seeds pooled",
        "reversed_voc": "Spearman of r_vlm with the step index on the reversed expert video, mean over seeds",
        "static_voc": "Spearman of r_vlm with the step index on the static video (0 for a flat reward)",
        "static_mean_reward": "mean r_vlm on the static video; static_mean_scaled: in the same seed's expert "
        "range of r_vlm (0 = its min, 1 = its max)",
        "random_fp": "= random.false_positive_rate (random policy, no-progress steps, value > 0.5)",
        "kind_means": "per kind: mean over episodes of the episode's mean r_vlm over its first min(N, N_e) steps",
        "advance_precision": "stage tracker (goal similarity > stage_threshold for patience steps) replayed on "
        "every real rollout: advances out of stage k made at a step where stage k's condition had held (then or "
        "before) / all advances out of stage k, pooled over non-final stages and episodes",
        "advance_recall": "episodes with a correct advance out of stage k / episodes where stage k's condition "
        "held at some step, pooled over non-final stages",
        "advance_median_lag": "median over advances out of stage k (in episodes where k's condition held) of the "
        "advance's step minus the step k's condition first held; negative: the tracker moved on early",
        "auprc": "average precision of cos(frame, goal image of stage k) for 'stage k's condition holds at this "
        "step' over every step of every real rollout; mean over stages; success_auprc: the last stage's; "
        "per_stage.positive_rate: the AUPRC of an uninformative score",
    }


__all__ = ["KINDS", "FailureConfig", "failure_rollouts", "parse_kinds", "score_camera"]

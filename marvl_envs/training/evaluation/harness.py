"""Per-task evaluation: calibrate, roll the oracle (fixed + switching camera) and a random policy, score every mode."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

import marvl_envs.training.evaluation.metrics as M
from marvl_envs import catalog
from marvl_envs.reward.modes import MODES, RewardParams, reference_mode
from marvl_envs.specs import CameraSpec, TaskSpec
from marvl_envs.training.evaluation.failures import FailureConfig, episode_records, failure_rollouts, score_camera
from marvl_envs.training.evaluation.rollouts import CameraReward, Curve, Episode, run_episode, switch_camera

if TYPE_CHECKING:
    from marvl_envs.env import MarvlEnv

EXTRA_AFTER_SUCCESS = 10  # oracle episodes end this many steps after the first success
ORACLE_METRICS = ("spearman_time", "spearman_dense", "drop_fraction_time", "drop_fraction_dense")
SWITCH_METRICS = ("mean_abs_diff", "max_abs_diff", "relative", "correlation", "spearman_time_switched")


def calibration_episodes(
    env: Any,
    encoder: Any,
    cams: Sequence[CameraSpec],
    steps: int,
    first_seed: int,
    on_step: Callable[[], None],
    episode_steps: int | None = None,
) -> list[Episode]:
    """Random-action episodes totalling ``steps`` steps; a new seeded episode (layout) every ``episode_steps``.

    ``episode_steps=None``: the env's episode length, as online calibration does (on Meta-World, 500 steps
    are then one layout; shorter episodes spread theta over several layouts).
    """
    episodes: list[Episode] = []
    remaining, seed = steps, first_seed
    length = min(episode_steps or env.max_episode_steps, env.max_episode_steps)
    while remaining > 0:
        ep = run_episode(env, encoder, seed, "random", lambda t: cams, min(remaining, length), None, on_step)
        episodes.append(ep)
        remaining -= ep.n_steps
        seed += 1
    return episodes


def _oracle_metrics(reward: np.ndarray, ep: Episode) -> dict[str, float]:
    progress = M.time_progress(ep.n_steps, ep.first_success)
    nan = math.nan
    return {
        "spearman_time": M.spearman(reward, progress) if progress is not None else nan,
        "spearman_dense": M.spearman(reward, ep.dense),
        "drop_fraction_time": M.drop_fraction(reward, progress) if progress is not None else nan,
        "drop_fraction_dense": M.drop_fraction(reward, ep.dense),
    }


def _aggregate(per_seed: list[dict[str, float]], keys: Sequence[str]) -> dict[str, Any]:
    out: dict[str, Any] = {k: M.nanmean([d[k] for d in per_seed]) for k in keys}
    out["per_seed"] = {k: [d[k] for d in per_seed] for k in keys}
    return out


def evaluate_task(
    task: str,
    cameras: Sequence[str],
    held_out: Sequence[str],
    seeds: Sequence[int],
    encoder: Any,
    modes: Sequence[str],
    params: RewardParams,
    calibration_seed: int,
    random_steps: int,
    switch_every: int,
    switch_cameras: Sequence[str],
    on_step: Callable[[], None],
    calibration_episode_steps: int | None = None,
    image_size: int | str | None = None,
    render_quality: str | None = None,
    pybullet_renderer: str | None = None,
    failures: FailureConfig | None = None,
) -> dict[str, Any]:
    """Every metric of one task over ``cameras`` x ``seeds``; also the first seed's curves (``traces``).

    ``failures``: also roll its failure kinds from every oracle episode and score them (``result["failures"]``).
    """
    reg = catalog.registry()
    env = _evaluation_env(task, encoder, image_size, render_quality, pybullet_renderer)
    renders = any(not MODES[m].from_state for m in modes)  # state modes read the signals: no frame needed
    try:
        specs = {c: reg.camera(task, c) for c in cameras}
        every_cam = {c: reg.camera(task, c) for c in dict.fromkeys([*cameras, *switch_cameras])} if renders else {}
        rewards = {c: CameraReward(encoder, env.task_spec, specs[c], modes, params) for c in cameras}

        # 1. calibration (random actions, shared by every mode: same frames, one pipeline per mode)
        cams = list(specs.values()) if renders else []  # what calibration, random and failure rollouts render
        steps = params.calibration_steps
        cal = calibration_episodes(env, encoder, cams, steps, calibration_seed, on_step, calibration_episode_steps)
        for c in cameras:
            rewards[c].calibrate(cal)

        # 2. oracle episodes; each evaluated camera also gets a switching schedule starting from itself
        cycles = {c: [c, *[s for s in switch_cameras if s != c]] for c in cameras}
        oracle = _oracle_episodes(env, encoder, seeds, every_cam, cameras, cycles, switch_every, on_step)
        # 3. random-policy episodes (seeded like the oracle's layouts, random actions)
        random_eps = [
            run_episode(env, encoder, s, "random", lambda t: cams, random_steps, None, on_step) for s in seeds
        ]
        # 4. failure rollouts (noisy, hover, stop-short) from each oracle episode, on the evaluated cameras
        rolled = failure_rollouts(env, encoder, oracle, cams, failures, on_step) if failures is not None else {}
        backend = env.sim.backend_version()
    finally:
        env.close()

    result = _task_record(env, params, backend, cal, oracle, random_eps)
    for c in cameras:
        result["cameras"][c], result["traces"][c] = _camera_metrics(
            rewards[c], modes, oracle, random_eps, cycles[c], switch_every, c in held_out
        )
    if failures is not None:
        result["failures"] = _failure_metrics(
            rewards, encoder, env.task_spec, modes, {"expert": oracle, "random": random_eps, **rolled}, failures, result
        )
    return result


def _evaluation_env(
    task: str, encoder: Any, image_size: int | str | None, render_quality: str | None, pybullet_renderer: str | None
) -> MarvlEnv:
    """A sparse-reward env of ``task`` that renders the frames to score; the encoder is the caller's, not its own."""
    from marvl_envs.env import MarvlEnv, check_image_size, resolve_image_size

    reg = catalog.registry()
    size = check_image_size(image_size)  # None: the suite's
    if image_size == "auto":  # the frame an RL env with this encoder renders (MarvlEnv's image_size="auto")
        size = resolve_image_size(None, reg.suites[reg.tasks[task].suite].image_size, encoder)
    return MarvlEnv(
        task, reward="sparse", image_size=size, render_quality=render_quality, pybullet_renderer=pybullet_renderer
    )


def _oracle_episodes(
    env: MarvlEnv,
    encoder: Any,
    seeds: Sequence[int],
    every_cam: dict[str, CameraSpec],
    cameras: Sequence[str],
    cycles: dict[str, list[str]],
    switch_every: int,
    on_step: Callable[[], None],
) -> list[Episode]:
    """The expert on each seed, rendering at each step the evaluated cameras and where their switch cycles are."""

    def oracle_cams(t: int) -> list[CameraSpec]:
        names = set(cameras) if t == 0 else {*cameras, *(switch_camera(cycles[c], switch_every, t) for c in cameras)}
        return [every_cam[n] for n in every_cam if n in names]

    limit = env.max_episode_steps
    return [run_episode(env, encoder, s, "oracle", oracle_cams, limit, EXTRA_AFTER_SUCCESS, on_step) for s in seeds]


def _task_record(
    env: MarvlEnv,
    params: RewardParams,
    backend: str,
    cal: list[Episode],
    oracle: list[Episode],
    random_eps: list[Episode],
) -> dict[str, Any]:
    """A task's result before scoring: what it is, the settings, and which episodes were rolled."""
    return {
        "n_stages": len(env.task_spec.stages),
        "instruction": env.task_spec.instruction,
        "stages": [s.text for s in env.task_spec.stages],
        "params": params.as_dict(),
        "frame_size": list(env.image_size),
        "backend": backend,
        "episodes": {
            "calibration": [{"seed": e.seed, "steps": e.n_steps} for e in cal],
            "oracle": [{"seed": e.seed, "steps": e.n_steps, "first_success": e.first_success} for e in oracle],
            "random": [
                {
                    "seed": e.seed,
                    "steps": e.n_steps,
                    "no_progress_steps": int(M.no_progress_mask(e.dense, e.success).sum()),
                }
                for e in random_eps
            ],
        },
        "cameras": {},
        "traces": {},
    }


def _failure_metrics(
    rewards: dict[str, CameraReward],
    encoder: Any,
    task: TaskSpec,
    modes: Sequence[str],
    episodes: dict[str, list[Episode]],
    config: FailureConfig,
    result: dict[str, Any],
) -> dict[str, Any]:
    out: dict[str, Any] = {"episodes": episode_records({k: v for k, v in episodes.items() if k != "expert"})}
    out["cameras"], out["traces"] = {}, {}
    for c, reward in rewards.items():
        out["cameras"][c], out["traces"][c] = score_camera(
            reward, encoder, task, modes, episodes, config.kinds, result["cameras"][c]
        )
    return out


def _camera_metrics(
    reward: CameraReward,
    modes: Sequence[str],
    oracle: list[Episode],
    random_eps: list[Episode],
    cycle: list[str],
    switch_every: int,
    held_out: bool,
) -> tuple[dict[str, Any], dict[str, Any]]:
    fixed: dict[str, list[Curve]] = {m: [reward.curve(m, reward.inputs(m, ep)) for ep in oracle] for m in modes}
    switched = {
        m: [reward.curve(m, reward.switched_inputs(m, ep, cycle, switch_every), fresh=True) for ep in oracle]
        for m in modes
    }
    out: dict[str, Any] = {
        "held_out": held_out,
        "theta": {m: _as_list(reward.theta(m)) for m in modes},
        "oracle": {},
        "random": {},
        "switch": {"cycle": cycle, "every": switch_every, "modes": {}},
    }
    curves_of: dict[str, list[np.ndarray]] = {m: [cv.r_vlm for cv in fixed[m]] for m in modes}
    reference = reference_mode().name  # the backend's own dense reward, scored as a mode beside the others
    curves_of[reference] = [ep.dense for ep in oracle]
    for m, curves in curves_of.items():
        out["oracle"][m] = _aggregate(
            [_oracle_metrics(r, ep) for r, ep in zip(curves, oracle, strict=True)], ORACLE_METRICS
        )
        if m in fixed and MODES[m].multi_stage:
            out["oracle"][m]["stage_advances"] = [int(cv.advanced.sum()) for cv in fixed[m]]

    out["random"] = _random_metrics(reward, modes, curves_of, random_eps)

    for m in modes:
        per_seed = []
        for f, s, ep in zip(fixed[m], switched[m], oracle, strict=True):
            d = M.switch_variation(s.r_vlm, f.r_vlm)
            progress = M.time_progress(ep.n_steps, ep.first_success)
            d["spearman_time_switched"] = M.spearman(s.r_vlm, progress) if progress is not None else math.nan
            per_seed.append(d)
        out["switch"]["modes"][m] = _aggregate(per_seed, SWITCH_METRICS)

    # first seed's curves, for the figures and for anyone re-plotting from eval.json
    first = oracle[0]
    trace: dict[str, Any] = {
        "seed": first.seed,
        "first_success": first.first_success,
        "dense": first.dense.tolist(),
        "switch_cameras": [switch_camera(cycle, switch_every, t) for t in range(1, first.n_steps + 1)],
        "modes": {
            m: {
                "r_vlm": fixed[m][0].r_vlm.tolist(),
                "r_switch": switched[m][0].r_vlm.tolist(),
                "stage_transitions": (np.flatnonzero(fixed[m][0].advanced) + 1).tolist(),
                "gated": MODES[m].gated,
            }
            for m in modes
        },
    }
    return out, trace


def _random_metrics(
    reward: CameraReward, modes: Sequence[str], curves_of: dict[str, list[np.ndarray]], random_eps: list[Episode]
) -> dict[str, Any]:
    """The random policy's false positives per mode (the reference last): gated modes by their gated stage reward,
    the others by r_vlm scaled to the oracle's range (``curves_of``: each mode's oracle rewards)."""
    reference = reference_mode().name
    out: dict[str, Any] = {}
    masks = [M.no_progress_mask(ep.dense, ep.success) for ep in random_eps]
    for m in [*modes, reference]:
        oracle_vals = np.concatenate(curves_of[m]) if curves_of[m] else np.zeros(1)
        low, high = float(oracle_vals.min()), float(oracle_vals.max())
        values, above, advances = [], [], 0
        for ep in random_eps:
            if m == reference:
                values.append(M.range_normalise(ep.dense, low, high))
                continue
            cv = reward.curve(m, reward.inputs(m, ep))
            values.append(cv.r_stage if MODES[m].gated else M.range_normalise(cv.r_vlm, low, high))
            # the thresholds this episode's gate applied (theta, raised to any gate floor), else the calibrated ones
            theta = cv.thresholds if cv.thresholds is not None else reward.theta(m)
            above.append(cv.score > theta[cv.stage] if theta is not None else np.zeros(len(cv.score), bool))
            advances += int(cv.advanced.any())
        mask = np.concatenate(masks) if masks else np.zeros(0, bool)
        entry: dict[str, Any] = {
            "false_positive_rate": M.false_positive_rate(np.concatenate(values), mask) if values else math.nan,
            "normalisation": "r_stage (gated)" if m != reference and MODES[m].gated else "oracle-range",
            "oracle_range": [low, high],
            "no_progress_steps": int(mask.sum()),
            "steps": int(mask.size),
        }
        if m != reference:
            entry["above_theta_rate"] = M.false_positive_rate(np.concatenate(above).astype(float), mask)
            entry["episodes_with_stage_advance"] = advances
        out[m] = entry
    return out


def _as_list(theta: np.ndarray | None) -> list[float] | None:
    return None if theta is None else [float(x) for x in theta]


def separability(encoder: Any, tasks: Sequence[str], camera: str) -> dict[str, Any]:
    """cos(final goal image of task i, instruction of task j) over the tasks that declare ``camera``."""
    from marvl_envs.goals import load_fixed_goals
    from marvl_envs.reward.vlm import encode_goal_images

    reg = catalog.registry()
    names = [t for t in tasks if camera in reg.task_cameras(t)]
    if not names:
        return {"tasks": [], "matrix": [], "top1": {"image_to_text": math.nan, "text_to_image": math.nan}}
    images = [load_fixed_goals(reg.tasks[t], reg.camera(t, camera)).stages[-1] for t in names]
    texts = [reg.tasks[t].instruction for t in names]
    matrix = M.similarity_matrix(encode_goal_images(encoder, images), encoder.encode_texts(texts))
    return {"tasks": names, "instructions": texts, "matrix": matrix.tolist(), "top1": M.top1_accuracy(matrix)}


__all__ = [
    "EXTRA_AFTER_SUCCESS",
    "ORACLE_METRICS",
    "SWITCH_METRICS",
    "calibration_episodes",
    "evaluate_task",
    "separability",
]

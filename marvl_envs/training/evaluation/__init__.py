"""``evaluate_reward``: how well each reward mode tracks task progress, for one backbone (``marvl eval-reward``).

For every task x camera, with every frame rendered and encoded once and replayed through one reward
pipeline per mode (the env's own ``RewardPipeline`` and stage embeddings):

1. **calibration**: ``calibration_steps`` seeded random-action steps fill each mode's CTS calibrator
   (ungated modes get a threshold too, used only by the false-positive metric);
2. **oracle**: the scripted expert on each held-out seed, until first success + 10 steps (or the episode
   limit): Spearman of r_vlm with time progress and with the dense reward, and the drop fraction
   (definitions in :mod:`marvl_envs.training.evaluation.metrics`); ``dense`` is scored as a reference mode;
3. **random policy** on the same seeds (``random_steps`` steps): false-positive rate of gated r_stage
   (ungated: r_vlm scaled to its oracle range) above 0.5 on steps without task progress;
4. **camera switch** along the same oracle rollouts: the camera cycles through the task's cameras every
   ``switch_every`` steps (paper Appendix E.2) and the curve is compared with the fixed-camera one;
5. **separability**: cos(final goal image, instruction) over tasks, per camera, with top-1 accuracy;
6. **failures** (``failure_kinds``, off by default: about 3x the rendering): rollouts that fail on purpose
   (noisy expert, hover after each stage, stop-short, reversed and static videos) scored with VOC, pooled
   Spearman with the dense reward, hover gate, saturation ratio, Kendall order of the kinds, reversed/static
   VOC, stage-advance precision/recall and goal-similarity AUPRC
   (definitions in :mod:`marvl_envs.training.evaluation.failures`); summary in ``failure_summary``.

The state modes (``marvl-state``, ``progress``: perfect perception) replay the simulator's signals recorded on
the same rollouts; with only state modes nothing is rendered or encoded, and the frame-based stage detection is
left out (NaN). ``reward_params`` (``--param``) sets reward parameters over the registry's for every task.

Writes ``out_dir/eval.json`` and PNGs (``curves-<task>.png``, ``spearman.png``, ``switch-<task>.png``,
``similarity-<camera>.png``; with failures, ``failures-<task>.png``).

Example:
    >>> from pathlib import Path
    >>> result = evaluate_reward("tiny-random", ["reach"], ["corner2"], [100], Path("/tmp/ev"),
    ...                          calibration_steps=30)  # doctest: +SKIP
    >>> print(summary_table(result))  # doctest: +SKIP
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from marvl_envs import catalog
from marvl_envs.training.evaluation.failures import DEFAULT_SIGMAS, HOVER_STEPS, FailureConfig
from marvl_envs.training.evaluation.report import summary_table

DEFAULT_MODES = ("clip", "vlmrm", "tdp", "tdp+cts", "marvl")
PAPER_TASKS = catalog.registry().tagged("paper")  # the registry's tags = ["paper"]: the paper's 8 Meta-World tasks
CALIBRATION_SEED = 1_000_000  # calibration episodes use seeds from here: never one of the evaluated seeds


def _cameras_for(task: str, cameras: Sequence[str] | None, held_out: Sequence[str]) -> list[str]:
    from marvl_envs import catalog
    from marvl_envs.errors import unknown_choice

    reg = catalog.registry()
    declared = reg.task_cameras(task)
    if cameras is None:  # the suite's default camera, plus the backbone's held-out cameras this task has
        return list(dict.fromkeys([reg.camera(task, None).name, *(c for c in held_out if c in declared)]))
    chosen = [c for c in cameras if c in declared]
    if not chosen:
        raise unknown_choice(f"camera for task {task!r}", cameras[0], declared)
    return chosen


def _backbone_held_out(encoder: Any) -> list[str]:
    # the mini backbone records the cameras its training never rendered (config.json "held_out")
    config = getattr(encoder, "config", None)
    if isinstance(config, dict):
        return list(config.get("held_out", {}).get("cameras", []))
    return []


def evaluate_reward(
    backbone: str,
    tasks: Sequence[str],
    cameras: Sequence[str] | None,
    seeds: Sequence[int],
    out_dir: Path,
    modes: Sequence[str] = DEFAULT_MODES,
    calibration_steps: int = 500,
    random_steps: int = 100,
    switch_every: int = 5,
    switch_cameras: Sequence[str] | None = None,
    held_out_cameras: Sequence[str] | None = None,
    calibration_seed: int = CALIBRATION_SEED,
    calibration_episode_steps: int | None = None,
    device: str | None = None,
    image_size: int | str | None = None,
    render_quality: str | None = None,
    pybullet_renderer: str | None = None,
    figures: bool = True,
    progress: bool = True,
    failure_kinds: Sequence[str] = (),
    noise_sigmas: Sequence[float] = DEFAULT_SIGMAS,
    hover_steps: int | None = HOVER_STEPS,
    reward_params: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Evaluate every reward mode of ``backbone`` on ``tasks`` x ``cameras`` x ``seeds``; see the module doc.

    Args:
        cameras: camera names (each task uses those it declares); None: each task's default camera plus
            the backbone's held-out cameras.
        switch_cameras: the cycle for the camera-switch test (default: all the task's declared cameras).
        held_out_cameras: cameras reported apart as "held-out" (default: those the backbone's config lists).
        calibration_episode_steps: length of each random calibration episode (default: the env's episode
            length, as online calibration; shorter gives theta from more layouts).
        image_size: render square frames of this side (default: the suite's, 224); the encoder resizes them
            to its input, so this measures rendering at the input size vs rendering large and downsampling.
            ``"auto"``: the frame an RL env with this backbone renders (``image_size="auto"``: twice the
            encoder's input, up to the suite's; 128 px for ``mini``). Each task's ``frame_size`` says which.
        render_quality: the envs' ``render_quality`` (default: the env default, ``fast``); MuJoCo suites only.
        pybullet_renderer: the envs' ``pybullet_renderer`` (default: the suite's, ``tiny``); PyBullet suites only.
        figures: write the PNGs (eval.json is always written).
        failure_kinds: the failure rollouts to add (:data:`~marvl_envs.training.evaluation.failures.KINDS`;
            empty: none, the evaluation as before); the expert and random episodes are the harness's own.
        noise_sigmas: the noisy expert's noise levels (std of the Gaussian added to each action).
        hover_steps: zero-action steps of the hover and stop-short rollouts (None: to the episode limit).
        reward_params: reward parameters over the registry's for every task (e.g. ``{"kappa": 10}``), as
            ``gym.make(**reward_params)`` would take them; each task's resolved parameters are in its report.

    Returns the dict written to ``out_dir/eval.json``.
    """
    from marvl_envs.encoders import get_encoder, resolve_backbone
    from marvl_envs.training.evaluation.report import summarise_failures, write_json

    t0 = time.perf_counter()
    modes = _modes_to_score(modes)
    _check_request(tasks, seeds, image_size, render_quality, pybullet_renderer)
    kinds = tuple(dict.fromkeys(failure_kinds))
    failures = FailureConfig(kinds, tuple(noise_sigmas), hover_steps) if kinds else None
    overrides = _checked_reward_params(reward_params)
    _check_calibration_seeds(calibration_seed, calibration_steps, seeds)
    spec = resolve_backbone(backbone)
    encoder = get_encoder(spec, device=device)  # loaded only once every argument has been checked
    held = list(held_out_cameras) if held_out_cameras is not None else _backbone_held_out(encoder)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    run = _Run(
        tasks, {t: _cameras_for(t, cameras, held) for t in tasks}, held, seeds, modes, calibration_steps,
        calibration_seed, calibration_episode_steps, random_steps, switch_every, switch_cameras, image_size,
        render_quality, pybullet_renderer, failures, overrides,
    )  # fmt: skip
    result = _report(run, spec, encoder, _score_tasks(run, spec, encoder, progress))
    if failures:
        suites = {t: catalog.registry().tasks[t].suite for t in tasks}
        result["failure_summary"] = summarise_failures(result["per_task"], run.scored_modes, suites)
    if figures:
        result["figures"] = _figures(result, out_dir)
    result["runtime_s"] = round(time.perf_counter() - t0, 1)
    write_json(result, out_dir / "eval.json")
    return result


def _modes_to_score(modes: Sequence[str]) -> list[str]:
    """``modes`` without repeats or backend-only modes (the reference is scored anyway); refuses modes with no
    score (``sparse``): a frame mode is scored on the rendered frames, a state mode on the recorded signals."""
    from marvl_envs.errors import unknown_choice
    from marvl_envs.reward.modes import MODES

    modes = [m for m in dict.fromkeys(modes) if not (m in MODES and MODES[m].backend_only)]
    scored = [k for k, v in MODES.items() if v.uses_vlm or v.from_state]
    for m in modes:
        if m not in scored:
            raise unknown_choice("reward mode to evaluate", m, scored)
    return modes


def _check_request(
    tasks: Sequence[str],
    seeds: Sequence[int],
    image_size: int | str | None,
    render_quality: str | None,
    pybullet_renderer: str | None,
) -> None:
    """Refuse unknown tasks and options a task's backend lacks before the encoder loads."""
    from marvl_envs.backends import SimOptions, backend
    from marvl_envs.env import check_image_size
    from marvl_envs.errors import MarvlInputError, unknown_choice

    reg = catalog.registry()
    for t in tasks:
        if t not in reg.tasks:
            raise unknown_choice("task", t, reg.tasks)
    if not tasks or not seeds:
        raise MarvlInputError("evaluate_reward needs at least one task and one seed")
    check_image_size(image_size)
    for t in tasks:  # every task's options too: a refusal after the first tasks ran would lose their work
        sim_backend = backend(reg.suites[reg.tasks[t].suite].backend)
        sim_backend.check_options(SimOptions(pybullet_renderer=pybullet_renderer))
        sim_backend.check_render_quality(render_quality)


def _checked_reward_params(reward_params: Mapping[str, Any] | None) -> dict[str, Any]:
    """``reward_params`` checked as the env checks them (names and numbers) before anything runs."""
    from marvl_envs.errors import MarvlInputError
    from marvl_envs.reward.modes import resolve_params

    overrides = dict(reward_params or {})
    if "calibration_steps" in overrides:
        raise MarvlInputError("reward_params: pass calibration_steps as its own argument (--calibration-steps)")
    resolve_params(overrides)  # unknown names and non-numbers are refused here, by name
    return overrides


def _check_calibration_seeds(calibration_seed: int, calibration_steps: int, seeds: Sequence[int]) -> None:
    from marvl_envs.errors import MarvlInputError

    # calibration starts at most one seeded episode per step: these are every seed it can draw
    if any(calibration_seed <= s < calibration_seed + calibration_steps for s in seeds):
        raise MarvlInputError(f"calibration seeds from {calibration_seed} overlap the evaluated seeds {list(seeds)}")


@dataclass(frozen=True)
class _Run:
    """One evaluation's checked settings, shared by the scoring and the report."""

    tasks: Sequence[str]
    task_cameras: dict[str, list[str]]
    held_out: list[str]
    seeds: Sequence[int]
    modes: list[str]
    calibration_steps: int
    calibration_seed: int
    calibration_episode_steps: int | None
    random_steps: int
    switch_every: int
    switch_cameras: Sequence[str] | None
    image_size: int | str | None
    render_quality: str | None
    pybullet_renderer: str | None
    failures: FailureConfig | None
    reward_params: dict[str, Any]

    @property
    def scored_modes(self) -> list[str]:
        """The modes asked for, then the reference every one is compared with."""
        from marvl_envs.reward.modes import reference_mode

        return [*self.modes, reference_mode().name]


def _score_tasks(run: _Run, spec: str, encoder: Any, progress: bool) -> dict[str, Any]:
    """Each task's rollouts and metrics, from :func:`~marvl_envs.training.evaluation.harness.evaluate_task`."""
    from tqdm.auto import tqdm

    from marvl_envs.reward.modes import resolve_params
    from marvl_envs.training.evaluation.harness import evaluate_task

    reg = catalog.registry()
    per_task: dict[str, Any] = {}
    with tqdm(total=len(run.tasks), desc=f"eval-reward {spec}", unit="task", disable=not progress) as outer:
        for task in run.tasks:
            # the reward parameters the env would use with this encoder (its calibration key included)
            params = resolve_params(
                *reg.reward_layers(task, getattr(encoder, "reward_key", spec)),
                {**run.reward_params, "calibration_steps": run.calibration_steps},
            )
            switch_cycle = list(run.switch_cameras) if run.switch_cameras else list(reg.task_cameras(task))
            with tqdm(desc=task, unit="step", leave=False, disable=not progress) as bar:
                per_task[task] = evaluate_task(
                    task,
                    run.task_cameras[task],
                    run.held_out,
                    run.seeds,
                    encoder,
                    run.modes,
                    params,
                    run.calibration_seed,
                    run.random_steps,
                    run.switch_every,
                    switch_cycle,
                    bar.update,
                    run.calibration_episode_steps,
                    run.image_size,
                    run.render_quality,
                    run.pybullet_renderer,
                    run.failures,
                )
            outer.update()
    return per_task


def _report(run: _Run, spec: str, encoder: Any, per_task: dict[str, Any]) -> dict[str, Any]:
    """The eval.json dict (its keys in the order written): settings, per-task results, separability, summary."""
    from marvl_envs.training.evaluation.harness import separability
    from marvl_envs.training.evaluation.report import summarise, versions

    all_cameras = list(dict.fromkeys(c for cams in run.task_cameras.values() for c in cams))
    sep = {c: separability(encoder, run.tasks, c) for c in all_cameras}
    return {
        "backbone": spec,
        "encoder": repr(encoder),
        "weights_sha256": (getattr(encoder, "config", None) or {}).get("weights_sha256"),
        "tasks": list(run.tasks),
        "cameras": all_cameras,
        "task_cameras": run.task_cameras,
        "held_out_cameras": run.held_out,
        "seeds": list(run.seeds),
        "modes": run.modes,
        "calibration_steps": run.calibration_steps,
        "calibration_seed": run.calibration_seed,
        "calibration_episode_steps": run.calibration_episode_steps,
        "random_steps": run.random_steps,
        "image_size": run.image_size,
        "render_quality": run.render_quality,
        "pybullet_renderer": run.pybullet_renderer,
        "switch_every": run.switch_every,
        "definitions": _definitions(),
        "versions": versions(),
        "per_task": per_task,
        "separability": sep,
        "summary": summarise(per_task, run.scored_modes),
        "failures": run.failures.as_dict() if run.failures else None,
        "reward_params": run.reward_params,
    }


def _figures(result: dict[str, Any], out_dir: Path) -> list[str]:
    from marvl_envs.reward.modes import reference_mode
    from marvl_envs.training.evaluation import figures as F

    written = []
    for task, res in result["per_task"].items():
        cam = next(iter(res["traces"]))
        trace = res["traces"][cam]
        written.append(F.reward_curves(task, cam, trace, result["backbone"], out_dir / f"curves-{task}.png"))
        written.append(F.switch_curves(task, cam, trace, result["switch_every"], out_dir / f"switch-{task}.png"))
        if "failures" in res:
            lines = res["failures"]["traces"][cam]
            written.append(F.failure_curves(task, cam, lines, result["backbone"], out_dir / f"failures-{task}.png"))
    modes = [*result["modes"], reference_mode().name]
    table: dict[str, dict[str, float]] = {}
    summary = result["summary"]
    rows = {t: g["seen"] for t, g in summary["tasks"].items() if "seen" in g}
    if "seen" in summary["mean"]:
        rows["mean"] = summary["mean"]["seen"]
    if "held_out" in summary["mean"]:
        rows["mean (held-out cam)"] = summary["mean"]["held_out"]
    for row, by_mode in rows.items():
        table[row] = {f"{m}:{k}": by_mode[m][k] for m in modes for k in ("spearman_time", "spearman_dense")}
    written.append(F.spearman_bars(table, modes, result["backbone"], out_dir / "spearman.png"))
    for cam, sep in result["separability"].items():
        if sep["tasks"]:
            written.append(F.similarity_heatmap(sep, cam, result["backbone"], out_dir / f"similarity-{cam}.png"))
    return [p.name for p in written]


def _definitions() -> dict[str, str]:
    from marvl_envs.training.evaluation.failures import definitions as failure_definitions

    return {
        "time_progress": "min(t / first_success_step, 1) for steps t = 1..N of an oracle episode (1 after success)",
        "dense_progress": "the backend's dense reward info['dense_reward'] at each step",
        "spearman": "scipy.stats.spearmanr(r_vlm, progress) per episode, mean over seeds; 0 for a constant "
        "reward, null when progress is constant or the oracle never succeeded (time progress)",
        "drop_fraction": "#(progress rises strictly and r_vlm drops strictly) / #(progress rises strictly)",
        "false_positive_rate": "random policy: among steps with dense reward <= its first-step value and no "
        "success, the fraction with value > 0.5; value = r_stage for gated modes, r_vlm scaled by the "
        "(min, max) of the same mode's r_vlm over this task/camera's oracle episodes otherwise",
        "above_theta_rate": "same steps: fraction with the ungated stage score above the threshold the mode's "
        "gate applied (its calibrated theta, raised to any gate_floor; equals the false-positive rate for gated modes)",
        "switch": "oracle rollout re-scored with the camera cycling [fixed, other task cameras...] every "
        "switch_every steps (goal images and calibration of the fixed camera): mean/max |r_switch - r_fixed|, "
        "relative = mean / range(r_fixed), Pearson correlation, Spearman of r_switch with time progress",
        "separability": "cos(final goal image of task i, instruction of task j); top-1 = argmax on the diagonal",
        "episodes": "oracle: until first success + 10 steps or the episode limit; calibration: random actions",
        **failure_definitions(),
    }


__all__ = ["DEFAULT_MODES", "PAPER_TASKS", "FailureConfig", "evaluate_reward", "summary_table"]

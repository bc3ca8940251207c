"""Aggregation, JSON output and the Markdown summary table of a reward evaluation."""

from __future__ import annotations

import json
import math
import platform
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from marvl_envs.reward.modes import reference_mode
from marvl_envs.training.evaluation.metrics import nanmean

# (section of a camera's result, metric) pairs that the summary averages
SUMMARY_METRICS = (
    ("oracle", "spearman_time"),
    ("oracle", "spearman_dense"),
    ("oracle", "drop_fraction_time"),
    ("oracle", "drop_fraction_dense"),
    ("random", "false_positive_rate"),
    ("random", "above_theta_rate"),
    ("switch", "mean_abs_diff"),
    ("switch", "relative"),
    ("switch", "correlation"),
    ("switch", "spearman_time_switched"),
)
PACKAGES = ("marvl-envs", "numpy", "scipy", "torch", "open_clip_torch", "gymnasium", "metaworld", "mujoco")


def versions() -> dict[str, str]:
    """Python, platform and the versions of the packages the numbers depend on."""
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version(), "platform": platform.platform()}
    for name in PACKAGES:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "not installed"
    return out


def _metric(cam: dict[str, Any], section: str, mode: str, key: str) -> float:
    block = cam[section]["modes"] if section == "switch" else cam[section]
    value = block.get(mode, {}).get(key)
    return math.nan if value is None else float(value)


def summarise(per_task: dict[str, Any], modes: Sequence[str]) -> dict[str, Any]:
    """Per task and overall: every summary metric per mode, over seen cameras and over held-out ones."""
    tasks: dict[str, Any] = {}
    for task, res in per_task.items():
        cams = res["cameras"]
        groups = {
            "seen": [c for c in cams if not cams[c]["held_out"]] or list(cams),
            "held_out": [c for c in cams if cams[c]["held_out"]],
        }
        tasks[task] = {
            group: {
                m: {key: nanmean([_metric(cams[c], sec, m, key) for c in names]) for sec, key in SUMMARY_METRICS}
                for m in modes
            }
            for group, names in groups.items()
            if names
        }
    mean: dict[str, Any] = {}
    for group in ("seen", "held_out"):
        rows = [t[group] for t in tasks.values() if group in t]
        if rows:
            mean[group] = {m: {key: nanmean([r[m][key] for r in rows]) for _, key in SUMMARY_METRICS} for m in modes}
    return {"tasks": tasks, "mean": mean}


def _fmt(value: float | None) -> str:
    return "–" if value is None or not math.isfinite(value) else f"{value:+.2f}"


def summary_table(result: dict[str, Any], metric: str = "spearman_time") -> str:
    """Markdown: rows = tasks + mean (+ the held-out camera's mean), columns = modes, cells = ``metric``.

    Default cells: Spearman of r_vlm with time progress on the held-out seeds (mean over seeds and the
    cameras the backbone saw in training). Works on the dict ``evaluate_reward`` returns or a loaded eval.json.
    """
    keys = [key for _, key in SUMMARY_METRICS]
    if metric not in keys:
        raise ValueError(f"unknown metric {metric!r}; expected one of {', '.join(keys)}")
    summary = result["summary"]
    modes = [*result["modes"], reference_mode().name]
    held = result.get("held_out_cameras") or []
    seen = [c for c in result["cameras"] if c not in held] or result["cameras"]
    header = f"| task ({', '.join(seen)}) | " + " | ".join(modes) + " |"
    lines = [header, "|" + "---|" * (len(modes) + 1)]
    for task, groups in summary["tasks"].items():
        cells = [_fmt(groups["seen"][m][metric]) if "seen" in groups else "–" for m in modes]
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    if "seen" in summary["mean"]:
        lines.append(
            "| **mean** | " + " | ".join(f"**{_fmt(summary['mean']['seen'][m][metric])}**" for m in modes) + " |"
        )
    if "held_out" in summary["mean"]:
        label = f"mean, held-out camera ({', '.join(c for c in result['cameras'] if c in held)})"
        lines.append(f"| {label} | " + " | ".join(_fmt(summary["mean"]["held_out"][m][metric]) for m in modes) + " |")
    seeds = ", ".join(map(str, result["seeds"]))
    section = next((sec for sec, key in SUMMARY_METRICS if key == metric), "oracle")
    where = {"oracle": "oracle", "random": "random-policy", "switch": "camera-switched oracle"}[section]
    lines.append("")
    lines.append(f"`{metric}` of r_vlm on {where} trajectories, backbone `{result['backbone']}`, seeds {seeds}.")
    return "\n".join(lines)


def to_jsonable(obj: Any) -> Any:
    """numpy -> Python; NaN/inf -> None (strict JSON); floats rounded to 6 digits to keep the file readable."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, bool | np.bool_):
        return bool(obj)
    if isinstance(obj, int | np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        value = float(obj)
        return round(value, 6) if math.isfinite(value) else None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def write_json(result: dict[str, Any], path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(to_jsonable(result), indent=1, allow_nan=False) + "\n")
    return path


# --- failure-aware evaluation --------------------------------------------------------------------------------------
# metric -> (comparison, threshold, how many tasks the issue asks to meet it): the targets MARVL's offline reward
# is graded on (``docs/eval/failure-mini.md``); never used to choose anything
FAILURE_TARGETS: dict[str, tuple[str, float, str]] = {
    "hover_gate": ("<=", 0.3, ">= 6 of the paper's 8"),
    "saturation_ratio": (">=", 0.9, ">= 6 of the paper's 8"),
    "spearman_dense_pooled": (">=", 0.85, ">= 6 of the paper's 8"),
    "reversed_voc": ("<", 0.0, "all"),
    "random_fp": ("<=", 0.05, "all"),
}
_COMPARE = {"<=": lambda v, t: v <= t, ">=": lambda v, t: v >= t, "<": lambda v, t: v < t}


def meets(metric: str, value: float | None) -> bool:
    """Whether ``value`` meets ``metric``'s target (an undefined value never does)."""
    op, threshold, _ = FAILURE_TARGETS[metric]
    return value is not None and math.isfinite(value) and bool(_COMPARE[op](value, threshold))


def _camera_groups(cams: dict[str, Any]) -> dict[str, list[str]]:
    groups = {
        "seen": [c for c in cams if not cams[c]["held_out"]] or list(cams),
        "held_out": [c for c in cams if cams[c]["held_out"]],
    }
    return {g: names for g, names in groups.items() if names}


def _failure_task(cams: dict[str, Any], modes: Sequence[str], mode_keys: Sequence[str]) -> dict[str, Any]:
    """One task: every failure metric per mode and the stage detection, averaged over a group's cameras."""
    from marvl_envs.training.evaluation.failures import STAGE_METRICS

    out: dict[str, Any] = {}
    for group, names in _camera_groups(cams).items():
        entry: dict[str, Any] = {
            m: {key: nanmean([_num(cams[c]["modes"][m].get(key)) for c in names]) for key in mode_keys} for m in modes
        }
        entry["stages"] = {key: nanmean([_num(cams[c]["stages"][key]) for c in names]) for key in STAGE_METRICS}
        out[group] = entry
    return out


def _num(value: Any) -> float:
    return math.nan if value is None else float(value)


def _mean_over(rows: list[dict[str, Any]], modes: Sequence[str], mode_keys: Sequence[str]) -> dict[str, Any]:
    out: dict[str, Any] = {m: {key: nanmean([r[m][key] for r in rows]) for key in mode_keys} for m in modes}
    out["stages"] = {key: nanmean([r["stages"][key] for r in rows]) for key in rows[0]["stages"]}
    return out


def summarise_failures(per_task: dict[str, Any], modes: Sequence[str], suites: dict[str, str]) -> dict[str, Any]:
    """Per task, per suite and overall (seen / held-out cameras): failure metrics per mode; target counts.

    ``suites``: task -> suite name. ``targets[metric][mode]``: how many tasks (seen cameras) meet the target.
    """
    from marvl_envs.training.evaluation.failures import MODE_METRICS

    keys = MODE_METRICS
    tasks = {
        t: _failure_task(res["failures"]["cameras"], modes, keys) for t, res in per_task.items() if "failures" in res
    }
    by_suite: dict[str, Any] = {}
    for suite in dict.fromkeys(suites[t] for t in tasks):
        names = [t for t in tasks if suites[t] == suite]
        by_suite[suite] = {
            g: _mean_over([tasks[t][g] for t in names if g in tasks[t]], modes, keys)
            for g in ("seen", "held_out")
            if any(g in tasks[t] for t in names)
        }
    mean = {
        g: _mean_over([t[g] for t in tasks.values() if g in t], modes, keys)
        for g in ("seen", "held_out")
        if any(g in t for t in tasks.values())
    }
    targets = {
        metric: {
            "target": f"{op} {threshold:g}",
            "issue_asks": asks,
            "modes": {m: _count(tasks, m, metric) for m in modes},
        }
        for metric, (op, threshold, asks) in FAILURE_TARGETS.items()
    }
    return {"tasks": tasks, "suites": by_suite, "mean": mean, "targets": targets}


def _count(tasks: dict[str, Any], mode: str, metric: str) -> dict[str, Any]:
    values = {t: g["seen"][mode][metric] for t, g in tasks.items() if "seen" in g}
    met = [t for t, v in values.items() if meets(metric, v)]
    return {"met": len(met), "of": len(values), "tasks_met": met}


def failure_table(result: dict[str, Any], metric: str, group: str = "seen") -> str:
    """Markdown: rows = tasks (+ suite means + the target count), columns = modes (+ dense), cells = ``metric``."""
    from marvl_envs.training.evaluation.failures import MODE_METRICS

    if metric not in MODE_METRICS:
        raise ValueError(f"unknown failure metric {metric!r}; expected one of {', '.join(MODE_METRICS)}")
    summary = result["failure_summary"]
    modes = [*result["modes"], reference_mode().name]
    lines = ["| task | " + " | ".join(modes) + " |", "|" + "---|" * (len(modes) + 1)]
    for task, groups in summary["tasks"].items():
        cells = [_mark(metric, groups[group][m][metric]) if group in groups else "–" for m in modes]
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    for suite, groups in summary["suites"].items():
        if group in groups:
            lines.append(f"| *mean, {suite}* | " + " | ".join(_fmt3(groups[group][m][metric]) for m in modes) + " |")
    if metric in FAILURE_TARGETS and group == "seen":
        counts = summary["targets"][metric]["modes"]
        target = summary["targets"][metric]
        cells = [f"{counts[m]['met']}/{counts[m]['of']}" if m in counts else "–" for m in modes]
        lines.append(f"| **meets {target['target']}** (asked: {target['issue_asks']}) | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _fmt3(value: float | None) -> str:
    """Three decimals: a value just under a target (0.896 for >= 0.9) must not print as the target."""
    return "–" if value is None or not math.isfinite(value) else f"{value:+.3f}"


def _mark(metric: str, value: float) -> str:
    """A cell, in bold where it meets the metric's target."""
    text = _fmt3(value)
    return f"**{text}**" if metric in FAILURE_TARGETS and meets(metric, value) else text


def stage_table(result: dict[str, Any], group: str = "seen") -> str:
    """Markdown: per task, the stage tracker's advance precision/recall/lag and the goal-similarity AUPRC."""
    from marvl_envs.training.evaluation.failures import STAGE_METRICS as keys

    lines = ["| task | " + " | ".join(keys) + " |", "|" + "---|" * (len(keys) + 1)]
    for task, groups in result["failure_summary"]["tasks"].items():
        if group in groups:
            lines.append(f"| {task} | " + " | ".join(_fmt3(groups[group]["stages"][k]) for k in keys) + " |")
    return "\n".join(lines)


__all__ = [
    "FAILURE_TARGETS",
    "PACKAGES",
    "SUMMARY_METRICS",
    "failure_table",
    "meets",
    "stage_table",
    "summarise",
    "summarise_failures",
    "summary_table",
    "to_jsonable",
    "versions",
    "write_json",
]

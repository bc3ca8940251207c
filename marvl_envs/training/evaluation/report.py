"""Aggregation, JSON output and the Markdown summary table of a reward evaluation."""

from __future__ import annotations

import json
import math
import platform
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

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
    modes = [*result["modes"], "dense"]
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

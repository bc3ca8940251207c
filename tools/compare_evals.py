"""Before/after tables (and a figure) from two or more ``marvl eval-reward`` JSON reports on the same tasks.

Each report is ``LABEL=PATH`` (the ``report.json`` an ``eval-reward --out`` folder holds). Printed as Markdown:

- the failure targets (``--failures`` reports): how many tasks meet each, per reward mode and report, on the seen
  cameras and, in brackets, the held-out ones;
- per task, one mode's failure metrics, report by report (``--mode``, default ``marvl``);
- mean Spearman(r_vlm, time) (VOC) per suite and camera group, per mode, report by report.

Reports must share tasks, seeds and cameras (else a comparison says nothing): a mismatch is refused, naming it.
Reports run with other ``--modes`` are compared on the modes they all scored.

    python tools/compare_evals.py v2=eval-v2/report.json v3=eval-v3/report.json --png before-after.png
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path
from typing import Any

from marvl_envs.training.evaluation.report import FAILURE_TARGETS, meets

SAME = ("tasks", "seeds", "task_cameras", "held_out_cameras")


def load(specs: list[str]) -> dict[str, dict[str, Any]]:
    """``LABEL=PATH`` -> report; refuses reports that were not run on the same tasks, seeds and cameras."""
    reports: dict[str, dict[str, Any]] = {}
    for spec in specs:
        label, sep, path = spec.partition("=")
        if not sep or not label or not path:
            raise SystemExit(f"{spec!r}: expected LABEL=PATH, e.g. v3=marvl-eval/report.json")
        reports[label] = json.loads(Path(path).read_text())
    first_label, first = next(iter(reports.items()))
    for label, rep in reports.items():
        for key in SAME:
            if rep.get(key) != first.get(key):
                raise SystemExit(f"{label} and {first_label} differ in {key!r}: {rep.get(key)} vs {first.get(key)}")
    return reports


def graded(reports: dict[str, dict[str, Any]]) -> dict[str, dict[str, Any]]:
    """The reports run with ``--failures`` (the others have no failure metrics)."""
    return {label: rep for label, rep in reports.items() if rep.get("failure_summary")}


def shared_modes(reports: dict[str, dict[str, Any]]) -> list[str]:
    """The reward modes every report scored (in the first report's order), then the dense reference: reports run
    with other ``--modes`` are compared on what they have in common."""
    first, *others = reports.values()
    return [m for m in first["modes"] if all(m in rep["modes"] for rep in others)] + ["dense"]


def fmt(value: Any) -> str:
    return "–" if value is None or not math.isfinite(float(value)) else f"{float(value):+.3f}"


def target_counts(reports: dict[str, dict[str, Any]]) -> str:
    """Rows: metric x mode; columns: reports; cells ``met/of (held-out met/of)``."""
    with_failures = graded(reports)
    if not with_failures:
        return ""
    labels = list(with_failures)
    modes = shared_modes(with_failures)
    lines = ["| metric | target | mode | " + " | ".join(labels) + " |", "|---|---|---|" + "---|" * len(labels)]
    for metric, (op, threshold, asks) in FAILURE_TARGETS.items():
        for mode in modes:
            cells = []
            for rep in with_failures.values():
                tasks = rep["failure_summary"]["tasks"]
                seen = [meets(metric, g["seen"][mode][metric]) for g in tasks.values() if "seen" in g]
                held = [meets(metric, g["held_out"][mode][metric]) for g in tasks.values() if "held_out" in g]
                cell = f"{sum(seen)}/{len(seen)}" + (f" ({sum(held)}/{len(held)})" if held else "")
                cells.append(cell)
            lines.append(f"| {metric} | {op} {threshold:g} ({asks}) | {mode} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def per_task(reports: dict[str, dict[str, Any]], mode: str, group: str = "seen") -> str:
    """Rows: tasks; columns: each failure metric as ``before -> after`` over the reports, for ``mode``."""
    with_failures = graded(reports)
    if not with_failures:
        return ""
    metrics = [*FAILURE_TARGETS, "voc", "kendall_tau"]
    lines = ["| task | " + " | ".join(metrics) + " |", "|---|" + "---|" * len(metrics)]
    tasks = next(iter(with_failures.values()))["failure_summary"]["tasks"]
    for task in tasks:
        cells = []
        for metric in metrics:
            values = []
            for rep in with_failures.values():
                g = rep["failure_summary"]["tasks"][task].get(group)
                value = g[mode][metric] if g else None
                text = fmt(value)
                values.append(f"**{text}**" if metric in FAILURE_TARGETS and meets(metric, value) else text)
            cells.append(" → ".join(values))
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def voc_table(reports: dict[str, dict[str, Any]]) -> str:
    """Mean Spearman(r_vlm, time) per suite and camera group (mean over its tasks): ``before -> after``."""
    from marvl_envs import catalog

    reg = catalog.registry()
    first = next(iter(reports.values()))
    modes = shared_modes(reports)
    suites: dict[str, list[str]] = {}
    for task in first["summary"]["tasks"]:
        suites.setdefault(reg.tasks[task].suite, []).append(task)
    lines = ["| suite (tasks) | cameras | " + " | ".join(modes) + " |", "|---|---|" + "---|" * len(modes)]
    for suite, tasks in suites.items():
        for group in ("seen", "held_out"):
            if not any(group in first["summary"]["tasks"][t] for t in tasks):
                continue
            cells = [
                " → ".join(fmt(_suite_mean(rep, tasks, group, mode)) for rep in reports.values()) for mode in modes
            ]
            lines.append(f"| {suite} ({len(tasks)}) | {group} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _suite_mean(rep: dict[str, Any], tasks: list[str], group: str, mode: str) -> float | None:
    values = [
        rep["summary"]["tasks"][t][group][mode]["spearman_time"]
        for t in tasks
        if group in rep["summary"]["tasks"][t] and rep["summary"]["tasks"][t][group][mode]["spearman_time"] is not None
    ]
    return sum(values) / len(values) if values else None


def figure(reports: dict[str, dict[str, Any]], mode: str, out: Path) -> None:
    """One panel per target metric: per task, one bar per report; the target drawn as a line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    with_failures = graded(reports)
    tasks = list(next(iter(with_failures.values()))["failure_summary"]["tasks"])
    fig, axes = plt.subplots(1, len(FAILURE_TARGETS), figsize=(4.2 * len(FAILURE_TARGETS), 4.2), sharey=False)
    width = 0.8 / len(with_failures)
    x = np.arange(len(tasks))
    for ax, (metric, (op, threshold, _)) in zip(axes, FAILURE_TARGETS.items(), strict=True):
        for i, (label, rep) in enumerate(with_failures.items()):
            vals = [
                rep["failure_summary"]["tasks"][t]["seen"][mode][metric]
                if "seen" in rep["failure_summary"]["tasks"][t]
                else None
                for t in tasks
            ]
            ax.bar(x + i * width, [np.nan if v is None else v for v in vals], width, label=label)
        ax.axhline(threshold, color="k", linestyle="--", linewidth=1)
        ax.set_title(f"{metric} (target {op} {threshold:g})", fontsize=9)
        ax.set_xticks(x + width * (len(with_failures) - 1) / 2, tasks, rotation=60, ha="right", fontsize=7)
    axes[0].legend(fontsize=8)
    first = next(iter(with_failures.values()))
    fig.suptitle(f"reward mode {mode!r}, seeds {first['seeds']}, seen cameras; dashed: the target", fontsize=10)
    fig.tight_layout()
    fig.savefig(out, dpi=90)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("reports", nargs="+", help="LABEL=PATH of an eval-reward report.json (two or more)")
    p.add_argument("--mode", default="marvl", help="the reward mode of the per-task table and the figure")
    p.add_argument("--png", type=Path, default=None, help="also draw the per-task failure metrics here")
    a = p.parse_args(argv)
    if len(a.reports) < 2:
        p.error("give two or more reports to compare")
    reports = load(a.reports)
    parts = [
        ("Failure targets met (seen cameras; held-out in brackets)", target_counts(reports)),
        (f"Per task, {a.mode!r} (seen cameras), " + " → ".join(reports), per_task(reports, a.mode)),
        ("Mean Spearman(r_vlm, time) on the scripted expert, " + " → ".join(reports), voc_table(reports)),
    ]
    for title, text in parts:
        if text:
            print(f"### {title}\n\n{text}\n")
    if a.png is not None and graded(reports):
        figure(reports, a.mode, a.png)
        print(f"wrote {a.png}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

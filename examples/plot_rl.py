"""Figure + table of the RL comparison from docs/rl/results.csv (written by examples/rl_comparison.py).

    python examples/plot_rl.py [--results docs/rl/results.csv] [--out docs/rl/success.png] [--steps 100000]
                               [--readme README.md]

One panel per task (and camera variant), one colour per reward mode (each mode drawn later is thinner or
dashed, so equal curves all show): mean success rate over the seeds that reached the budget (over every seed
while none has) with a 95% bootstrap band over seeds. Prints a markdown
table (also written next to the figure as table.md): how many seeds ran (and reached the budget), final
success (mean over those seeds at the last step they all reached), the mean over the last 5 evaluations (one
evaluation episode on a fixed layout makes a single point 0 or 1), the first evaluation step where the
mean reaches 0.5, and how many seeds ever succeeded and in how many of their evaluations (with one episode per
point, a seed that succeeds once and loses it again shows only here). A second table (per-seed.md) gives each
run in words: when it first succeeded, in how many evaluations, and its last point. With --readme, both
tables also replace the README's copies between the marker lines ``<!-- rl-table -->`` / ``<!-- /rl-table -->``
and ``<!-- rl-per-seed -->`` / ``<!-- /rl-per-seed -->``, so the README never shows a table older than the CSV.
"""

from __future__ import annotations

import argparse
import csv
import os
import re
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from marvl_envs.plotting import subplots

NO_TASK_REWARD = "-"  # rl_comparison.py's task_reward column of a mode that never reads the task reward

ROOT = Path(__file__).resolve().parent.parent
MODE_ORDER = ("sparse", "dense", "progress", "marvl-state", "marvl", "marvl-coordinate", "clip", "marvl-no-cts")
COLOURS = {"sparse": "tab:gray", "dense": "tab:green", "marvl": "tab:blue", "clip": "tab:orange",
           "marvl-no-cts": "tab:purple", "progress": "tab:olive", "marvl-state": "tab:cyan",
           "marvl-coordinate": "tab:red"}  # fmt: skip


def read(path: Path, algo: str | None = None) -> dict[tuple[str, str], dict[str, dict[int, dict[int, float]]]]:
    """{(task, camera): {mode: {seed: {step: success_rate}}}} of one learner's rows (``algo``, e.g. sbx-sac;
    None: the file must hold one learner only, since two learners' seeds would be averaged into one curve)."""
    runs: dict[tuple[str, str], dict[str, dict[int, dict[int, float]]]] = defaultdict(
        lambda: defaultdict(lambda: defaultdict(dict))
    )
    with path.open() as f:
        rows = list(csv.DictReader(f))
    algos = sorted({r["algo"] for r in rows})
    if algo is None and len(algos) > 1:
        raise SystemExit(f"{path} holds rows of several learners {algos}; pick one with --algo")
    if algo is not None and algo not in algos:
        raise SystemExit(f"{path} has no rows of --algo {algo!r}; it has {algos}")
    layouts: dict[tuple[str, str], set[str]] = defaultdict(set)
    conventions: dict[tuple[str, str], set[str]] = defaultdict(set)
    rows = [r for r in rows if algo is None or r["algo"] == algo]
    backbones: dict[str, set[str]] = defaultdict(set)  # per mode, over the file
    for r in rows:
        backbones[r["mode"]].add(r.get("backbone") or "")
    for r in rows:
        cell = (r["task"], r["camera"])
        runs[cell][line_name(r, backbones)][int(r["seed"])][int(r["step"])] = float(r["success_rate"])
        layouts[cell].add(r.get("layout") or "episode")  # files before the column: episode
        if r.get("task_reward") != NO_TASK_REWARD:  # dense reads no task reward: its rows fit either convention
            conventions[cell].add(r.get("task_reward") or "success")  # files before the column: 1/0
    mixed = {label(*cell): sorted(v) for cell, v in layouts.items() if len(v) > 1}
    if mixed:  # a fixed layout and per-episode layouts are different tasks: never one curve
        raise SystemExit(f"{path} mixes task layouts in one panel {mixed}; keep each layout's rows in its own file")
    mixed = {label(*cell): sorted(v) for cell, v in conventions.items() if len(v) > 1}
    if mixed:  # -1/0 and 1/0 task rewards are different experiments (SAC explores differently): never one panel
        raise SystemExit(f"{path} mixes task reward conventions in one panel {mixed}; keep each in its own file")
    return runs


def line_name(row: dict[str, str], backbones: dict[str, set[str]]) -> str:
    """A curve's name: the mode, and its backbone where the file has the mode with several (``marvl [mini-v2]``)."""
    mode = row["mode"]
    return f"{mode} [{row['backbone']}]" if len(backbones[mode]) > 1 else mode


def common_curve(seeds: dict[int, dict[int, float]]) -> tuple[np.ndarray, np.ndarray]:
    """Steps every seed has evaluated, and the (seeds, steps) success matrix on them."""
    steps = sorted(set.intersection(*(set(s) for s in seeds.values())))
    return np.array(steps), np.array([[curve[t] for t in steps] for curve in seeds.values()])


LATE_POINTS = 5  # "late success": the last 5 evaluations (25k steps at the grid's 5k), less 0/1 noise than one point


def finished_first(seeds: dict[int, dict[int, float]], budget: int) -> dict[int, dict[int, float]]:
    """The seeds that reached the budget; all of them while none has (a run in progress would otherwise cut
    every finished seed's curve at its own last evaluation)."""
    finished = {s: curve for s, curve in seeds.items() if curve and max(curve) >= budget}
    return finished or seeds


def table_row(cell: str, mode: str, seeds: dict[int, dict[int, float]], budget: int) -> str | None:
    """One markdown row: seeds (at the budget), final success, late success, steps to 50% (of the seed mean,
    over the finished seeds: :func:`finished_first`), and of those seeds how many ever succeeded and in how many
    of their evaluations (on the steps they share)."""
    steps, values = common_curve(finished_first(seeds, budget))
    if steps.size == 0:
        return None
    mean = values.mean(axis=0)
    reached = sum(bool(curve) and max(curve) >= budget for curve in seeds.values())
    hit = steps[np.flatnonzero(mean >= 0.5)]
    to_half = f"{int(hit[0]):,}" if hit.size else "not reached"
    late = mean[-LATE_POINTS:]
    late_text = f"{late.mean():.2f} ({int(steps[-len(late)]):,}-{int(steps[-1]):,})"
    final = f"{mean[-1]:.2f} at {int(steps[-1]):,}"
    ever = f"{int((values > 0).any(axis=1).sum())} of {len(values)}; {int((values > 0).sum())} of {values.size}"
    return f"| {cell} | {mode} | {len(seeds)} ({reached}) | {final} | {late_text} | {to_half} | {ever} |"


def kilo(step: int) -> str:
    return f"{step // 1000}k" if step and step % 1000 == 0 else f"{step:,}"


def seed_summary(curve: dict[int, float], budget: int) -> str:
    """One run in words, up to the budget: "first at 40k; 13 of 21 evaluations; 1 at 100k" (an evaluation
    counts when any of its episodes succeeded); a run short of the budget says it is in progress."""
    steps = sorted(t for t in curve if t <= budget)
    if not steps:
        return "-"
    hits = [t for t in steps if curve[t] > 0]
    first = f"first at {kilo(hits[0])}" if hits else "never"
    last = steps[-1]
    running = "" if last >= budget else " (in progress)"
    return f"{first}; {len(hits)} of {len(steps)} evaluations; {curve[last]:g} at {kilo(last)}{running}"


def mode_rank(mode: str) -> tuple[int, str]:
    base = mode.split(" [", 1)[0]  # "marvl [mini-v2]" sorts with marvl
    return (MODE_ORDER.index(base) if base in MODE_ORDER else 99, mode)


def panel_order(runs: dict[tuple[str, str], Any]) -> list[tuple[str, str]]:
    """(task, camera) keys, default cameras first: the figure's panels and the per-seed table's rows alike."""
    return sorted(runs, key=lambda k: (k[1] != "default", k))


def per_seed_table(runs: dict[tuple[str, str], dict[str, dict[int, dict[int, float]]]], budget: int) -> list[str]:
    """Markdown: one row per (task, seed), one column per reward mode, each cell :func:`seed_summary`."""
    modes = sorted({m for by_mode in runs.values() for m in by_mode}, key=mode_rank)
    lines = ["| task | seed | " + " | ".join(modes) + " |", "|---|---|" + "---|" * len(modes)]
    for key in panel_order(runs):
        by_mode = runs[key]
        for seed in sorted({s for seeds in by_mode.values() for s in seeds}):
            cells = [seed_summary(by_mode[m][seed], budget) if seed in by_mode.get(m, {}) else "-" for m in modes]
            lines.append(f"| {label(*key)} | {seed} | " + " | ".join(cells) + " |")
    return lines


def summary_table(runs: dict[tuple[str, str], dict[str, dict[int, dict[int, float]]]], budget: int) -> list[str]:
    """Markdown: one :func:`table_row` per (task, camera) panel and mode, in the figure's order."""
    lines = [
        f"| task | mode | seeds (at budget) | final success | last {LATE_POINTS} evaluations | steps to 50% "
        "| seeds that succeeded; successful evaluations |",
        "|---|---|---|---|---|---|---|",
    ]
    for key in panel_order(runs):
        for mode in sorted(runs[key], key=mode_rank):
            row = table_row(label(*key), mode, runs[key][mode], budget)
            if row is not None:
                lines.append(row)
    return lines


def fill_readme(path: Path, blocks: dict[str, str]) -> None:
    """Replace what stands between ``<!-- name -->`` and ``<!-- /name -->`` with ``blocks[name]``, for every
    name; nothing is written unless every block is found (a missing marker names itself and what to add)."""
    text = path.read_text()
    for name, body in blocks.items():
        pattern = re.compile(rf"(^<!-- {re.escape(name)} -->\n).*?(^<!-- /{re.escape(name)} -->$)", re.M | re.S)
        matches = list(pattern.finditer(text))
        if len(matches) != 1:
            raise SystemExit(
                f"{path} needs exactly one block between the lines '<!-- {name} -->' and '<!-- /{name} -->' "
                "(each on its own line) where the table goes; nothing was written"
            )
        # blank lines around the table: Markdown starts a table only after the comment's HTML block has ended
        start, end = matches[0].end(1), matches[0].start(2)
        text = f"{text[:start]}\n{body.strip()}\n\n{text[end:]}"
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    os.replace(tmp, path)  # the README is whole or untouched, never half-written


def bootstrap_band(values: np.ndarray, n: int = 2000, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """95% bootstrap interval of the mean over seeds (rows), per column."""
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(values), size=(n, len(values)))
    means = values[idx].mean(axis=1)
    return np.percentile(means, 2.5, axis=0), np.percentile(means, 97.5, axis=0)


def label(task: str, camera: str) -> str:
    return task if camera == "default" else f"{task} ({camera})"


DEFAULT_TITLE = "sbx SAC (paper settings), backbone mini, Meta-World goal hidden (one layout per seed)"
# Modes that draw the same curve (0 throughout, say) must all stay visible: each one drawn later (MODE_ORDER)
# is thinner or dashed, so the lines beneath it show at its edges or through its gaps.
LINES = {"sparse": ("-", 3.6), "dense": ("-", 2.8), "progress": ("-", 2.4), "marvl-state": ("--", 2.2),
         "marvl": ("-", 2.0), "clip": ("--", 1.5), "marvl-no-cts": (":", 1.5)}  # fmt: skip


def draw(
    results: Path,
    out: Path,
    *,
    steps: int = 100_000,
    title: str = DEFAULT_TITLE,
    algo: str | None = None,
    readme: Path | None = None,
    quiet: bool = False,
) -> list[Path]:
    """Draw the figure ``out`` and both tables (beside it, and in ``readme`` if given) from ``results``; the
    files written, in that order."""
    if not results.exists():
        raise SystemExit(f"no results at {results}; run examples/rl_comparison.py first")
    runs = read(results, algo)
    panels = panel_order(runs)
    cols = min(4, len(panels))
    rows_n = -(-len(panels) // cols)
    fig, axes = subplots(rows_n, cols, figsize=(4.2 * cols, 3.2 * rows_n), squeeze=False)
    for ax, key in zip(axes.flat, panels, strict=False):
        by_mode = runs[key]
        for mode in sorted(by_mode, key=mode_rank):
            curve_steps, values = common_curve(finished_first(by_mode[mode], steps))
            if curve_steps.size == 0:
                continue
            mean = values.mean(axis=0)
            lo, hi = bootstrap_band(values)
            colour = COLOURS.get(mode)  # a backbone-qualified line ("marvl [mini-v2]") gets the next free colour
            style, width = LINES.get(mode.split(" [", 1)[0], ("-", 1.5))
            ax.plot(curve_steps, mean, color=colour, linestyle=style, linewidth=width, label=f"{mode} ({len(values)})")
            ax.fill_between(curve_steps, lo, hi, color=colour, alpha=0.2)
        ax.set_title(label(*key), fontsize=9)
        ax.set_xlabel("env steps")
        # 1 evaluation episode on a fixed layout (every episode is the same), 10 on per-episode layouts
        ax.set_ylabel("success rate (deterministic policy)")
        ax.set_ylim(-0.03, 1.03)
        ax.legend(fontsize=7, title="mode (seeds)", title_fontsize=7)
    for ax in list(axes.flat)[len(panels) :]:
        ax.axis("off")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    text = "\n".join(summary_table(runs, steps))
    table = out.parent / "table.md"
    table.write_text(text + "\n")
    per_seed = "\n".join(per_seed_table(runs, steps))
    per_seed_path = out.parent / "per-seed.md"
    per_seed_path.write_text(per_seed + "\n")
    written = [out, table, per_seed_path]
    if not quiet:
        print(text, per_seed, sep="\n\n")
        print(f"wrote {out}, {table} and {per_seed_path}")
    if readme is not None:
        fill_readme(readme, {"rl-table": text, "rl-per-seed": per_seed})
        written.append(readme)
        if not quiet:
            print(f"replaced both tables in {readme}")
    return written


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--results", type=Path, default=ROOT / "docs" / "rl" / "results.csv")
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "rl" / "success.png")
    parser.add_argument("--steps", type=int, default=100_000, help="the budget a finished run reaches")
    parser.add_argument("--title", default=DEFAULT_TITLE)
    parser.add_argument("--algo", help="plot this learner's rows (the algo column, e.g. sbx-sac) if several")
    parser.add_argument("--readme", type=Path, help="also replace the two tables' marked copies in this file")
    args = parser.parse_args()
    draw(args.results, args.out, steps=args.steps, title=args.title, algo=args.algo, readme=args.readme)


if __name__ == "__main__":
    main()

"""Success-rate curves from SB3 runs logged by examples/train_sb3.py (progress.csv), one panel per task.

    python examples/plot_success.py runs/ --out success.png

Runs are grouped by (env id, reward mode) from their folder name
``<env>-<algo>-<reward>-<backbone>-s<seed>``; the curve is the mean over seeds, the band min..max.
"""

from __future__ import annotations

import argparse
import csv
import re
from collections import defaultdict
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

NAME = re.compile(r"^(?P<env>MARVL-.+-v0)-(?P<algo>sac|td3)-(?P<reward>[a-z+-]+?)-(?P<backbone>.+)-s(?P<seed>\d+)$")


def read_curve(path: Path) -> tuple[np.ndarray, np.ndarray]:
    steps, success = [], []
    with path.open() as f:
        for row in csv.DictReader(f):
            if row.get("rollout/success_rate") and row.get("time/total_timesteps"):
                steps.append(float(row["time/total_timesteps"]))
                success.append(float(row["rollout/success_rate"]))
    return np.array(steps), np.array(success)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("runs", type=Path)
    parser.add_argument("--out", type=Path, default=Path("success.png"))
    parser.add_argument("--title", help="figure title (e.g. the budget)")
    args = parser.parse_args()
    groups: dict[str, dict[str, list[tuple[np.ndarray, np.ndarray]]]] = defaultdict(lambda: defaultdict(list))
    for csv_path in sorted(args.runs.glob("*/progress.csv")):
        match = NAME.match(csv_path.parent.name)
        if match is None:
            continue
        steps, success = read_curve(csv_path)
        if steps.size:
            groups[match["env"]][f"{match['reward']} ({match['algo']})"].append((steps, success))
    if not groups:
        raise SystemExit(f"no runs with a success rate under {args.runs}")
    fig, axes = plt.subplots(1, len(groups), figsize=(4.5 * len(groups), 3.4), squeeze=False)
    for ax, (env, by_reward) in zip(axes[0], sorted(groups.items()), strict=True):
        for label, curves in sorted(by_reward.items()):
            grid = np.linspace(0, min(c[0][-1] for c in curves), 50)
            ys = np.stack([np.interp(grid, s, y) for s, y in curves])
            ax.plot(grid, ys.mean(0), label=f"{label}, {len(curves)} seed{'s' * (len(curves) > 1)}")
            ax.fill_between(grid, ys.min(0), ys.max(0), alpha=0.2)
        ax.set_title(env, fontsize=9)
        ax.set_xlabel("env steps")
        ax.set_ylabel("success rate")
        ax.set_ylim(-0.02, 1.02)
        ax.legend(fontsize=7)
    if args.title:
        fig.suptitle(args.title, fontsize=10)
    fig.tight_layout()
    fig.savefig(args.out, dpi=90)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()

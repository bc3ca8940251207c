"""PNG figures of a reward evaluation (matplotlib, Agg): reward curves, Spearman bars, camera switch, heatmap."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from marvl_envs.plotting import subplots
from marvl_envs.reward.modes import reference_mode


def _scaled(values: list[float]) -> np.ndarray:
    v = np.asarray(values, dtype=np.float64)
    span = float(np.ptp(v)) if len(v) else 0.0
    return (v - v.min()) / span if span > 0 else np.zeros_like(v)


def reward_curves(task: str, camera: str, trace: dict[str, Any], backbone: str, path: Path) -> Path:
    """Like the paper's Figure 5: ungated modes (min-max scaled) left, gated modes right; stage changes dashed."""
    fig, axes = subplots(1, 2, figsize=(12, 4), sharex=True)
    steps = np.arange(1, len(trace["dense"]) + 1)
    for ax, gated in zip(axes, (False, True), strict=True):
        for mode, curve in trace["modes"].items():
            if curve["gated"] != gated:
                continue
            y = np.asarray(curve["r_vlm"]) if gated else _scaled(curve["r_vlm"])
            (line,) = ax.plot(steps, y, label=mode)
            for t in curve["stage_transitions"]:
                ax.axvline(t, color=line.get_color(), ls="--", alpha=0.8)
        ax.plot(steps, _scaled(trace["dense"]), "g--", alpha=0.5, label="dense reward (scaled)")
        if trace["first_success"] is not None:
            ax.axvline(trace["first_success"], color="k", ls=":", label="first success")
        ax.set_xlabel("oracle step")
        ax.set_ylabel("r_vlm" if gated else "r_vlm (min-max scaled)")
        ax.set_title("gated (CTS)" if gated else "ungated")
        ax.legend(fontsize=7, loc="best")
    fig.suptitle(f"{task} / {camera} / {backbone}, seed {trace['seed']}: dashed = stage transition", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    return path


def spearman_bars(table: dict[str, dict[str, float]], modes: list[str], backbone: str, path: Path) -> Path:
    """Grouped bars: rows of ``table`` (tasks + mean) x modes, one panel per progress definition."""
    rows = list(table)
    fig, axes = subplots(2, 1, figsize=(max(8, 1.1 * len(rows) * 0.9 + 3), 7), sharex=True)
    width = 0.8 / max(1, len(modes))
    x = np.arange(len(rows))
    for ax, key in zip(axes, ("spearman_time", "spearman_dense"), strict=True):
        for i, mode in enumerate(modes):
            vals = [table[r].get(f"{mode}:{key}", np.nan) for r in rows]
            ax.bar(x + (i - (len(modes) - 1) / 2) * width, np.nan_to_num(vals, nan=0.0), width, label=mode)
        ax.axhline(0, color="k", lw=0.5)
        ax.set_ylim(-1, 1)
        ax.set_ylabel(f"Spearman vs {'time' if key.endswith('time') else 'dense reward'}")
    axes[0].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    axes[-1].set_xticks(x, rows, rotation=30, ha="right", fontsize=8)
    fig.suptitle(f"reward vs progress along oracle trajectories ({backbone})", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    return path


def switch_curves(task: str, camera: str, trace: dict[str, Any], every: int, path: Path) -> Path:
    """Per mode: r_vlm from the fixed camera and with the camera switched every ``every`` steps (bands)."""
    modes = list(trace["modes"])
    fig, axes = subplots(1, len(modes), figsize=(3.2 * len(modes), 3.0), squeeze=False)
    steps = np.arange(1, len(trace["dense"]) + 1)
    cams = trace["switch_cameras"]
    for ax, mode in zip(axes[0], modes, strict=True):
        curve = trace["modes"][mode]
        for start in range(0, len(steps), every):
            if cams[start] != camera:  # shade the stretches seen from another camera
                ax.axvspan(start + 0.5, min(start + every, len(steps)) + 0.5, color="0.9", lw=0)
        ax.plot(steps, curve["r_vlm"], label=f"fixed ({camera})")
        ax.plot(steps, curve["r_switch"], label=f"switch every {every}")
        ax.set_title(mode, fontsize=9)
        ax.set_xlabel("oracle step", fontsize=8)
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"{task}: camera switching (grey = other camera), seed {trace['seed']}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    return path


def similarity_heatmap(sep: dict[str, Any], camera: str, backbone: str, path: Path) -> Path:
    """Text-image similarity matrix (rows: goal images, columns: instructions), top-1 accuracy in the title."""
    m = np.asarray(sep["matrix"], dtype=np.float64)
    n = len(sep["tasks"])
    fig, ax = subplots(figsize=(1.0 + 0.75 * n + 2, 1.0 + 0.6 * n + 1))
    im = ax.imshow(m, cmap="viridis")
    ax.set_xticks(range(n), sep["tasks"], rotation=45, ha="right", fontsize=8)
    ax.set_yticks(range(n), sep["tasks"], fontsize=8)
    ax.set_xlabel("instruction")
    ax.set_ylabel("final goal image")
    for i in range(n):
        for j in range(n):
            bright = m[i, j] > (m.min() + m.max()) / 2  # viridis is light at the top: dark text there
            ax.text(j, i, f"{m[i, j]:.2f}", ha="center", va="center", fontsize=6, color="k" if bright else "w")
    fig.colorbar(im, ax=ax, fraction=0.046)
    top1 = sep["top1"]["image_to_text"]
    ax.set_title(f"{backbone} / {camera}: image->text top-1 {top1:.2f}", fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    return path


KIND_STYLES = {  # colour and line style per rollout kind
    "expert": ("k", "-"),
    "noisy": ("tab:blue", "-"),
    "hover": ("tab:orange", "-"),
    "stop-short": ("tab:red", "-"),
    "reversed": ("tab:purple", "--"),
    "static": ("tab:gray", "--"),
    "random": ("tab:green", ":"),
}


def failure_curves(task: str, camera: str, trace: dict[str, Any], backbone: str, path: Path) -> Path:
    """One page per task: a panel per mode (and the dense reward), one line per rollout kind (first seed)."""
    lines = trace["lines"]
    reference = reference_mode().name  # the backend's dense reward, scored beside the modes
    modes = [*next(iter(lines.values()))["modes"], reference]
    cols = min(3, len(modes))
    rows = -(-len(modes) // cols)
    fig, axes = subplots(rows, cols, figsize=(4.2 * cols, 2.9 * rows), squeeze=False)
    for ax, mode in zip(axes.flat, modes, strict=False):
        for label, line in lines.items():
            y = line["dense"] if mode == reference else line["modes"][mode]
            if y is None:
                continue
            colour, style = KIND_STYLES[line["kind"]]
            shade = _shade(label, line["kind"], lines)
            ax.plot(np.arange(1, len(y) + 1), y, color=colour, ls=style, alpha=shade, lw=1.2, label=label)
        if trace["first_success"] is not None:
            ax.axvline(trace["first_success"], color="k", ls=":", lw=0.8)
        ax.set_title(mode if mode != reference else f"{reference} reward (reference)", fontsize=9)
        ax.set_xlabel("step", fontsize=8)
        ax.tick_params(labelsize=7)
    for ax in list(axes.flat)[len(modes) :]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=6, loc="best")
    fig.suptitle(
        f"{task} / {camera} / {backbone}, seed {trace['seed']}: r_vlm per rollout kind (dotted: expert's success)",
        fontsize=9,
    )
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    return path


def _shade(label: str, kind: str, lines: dict[str, Any]) -> float:
    """Lighter lines for the later members of a kind (noise levels, hover stages)."""
    same = [name for name, line in lines.items() if line["kind"] == kind]
    return 1.0 - 0.5 * same.index(label) / max(1, len(same) - 1) if len(same) > 1 else 1.0


__all__ = [
    "KIND_STYLES",
    "failure_curves",
    "reward_curves",
    "similarity_heatmap",
    "spearman_bars",
    "switch_curves",
]

"""``marvl render``: one PNG with every camera's start frame and stage goals, labelled by stage text."""

from __future__ import annotations

import textwrap
from pathlib import Path

from marvl_envs import catalog
from marvl_envs.goals import load_fixed_goals


def contact_sheet(task_name: str, out: Path, root: Path | None = None) -> Path:
    from marvl_envs.plotting import subplots

    reg = catalog.registry()
    task = reg.tasks[task_name]
    cameras = reg.task_cameras(task_name)
    goals = {c: load_fixed_goals(task, reg.camera(task_name, c), root=root) for c in cameras}
    columns = ["start", *[f"stage {i}: {s.text}" for i, s in enumerate(task.stages)]]
    fig, axes = subplots(len(cameras), len(columns), figsize=(2.4 * len(columns), 2.5 * len(cameras)), squeeze=False)
    for r, cam in enumerate(cameras):
        frames = [goals[cam].start, *goals[cam].stages]
        for c, frame in enumerate(frames):
            ax = axes[r][c]
            ax.imshow(frame)
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title("\n".join(textwrap.wrap(columns[c], 24)), fontsize=8)
            if c == 0:
                ax.set_ylabel(cam, fontsize=9)
            if c > 0:
                ax.set_xlabel(f"step {goals[cam].steps[c - 1]}", fontsize=7)
    fig.suptitle(f"{task_name}: {task.instruction}", fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=80)
    return out


__all__ = [
    "contact_sheet",
]

"""``marvl goals``: regenerate the shipped goal images from scripted-oracle rollouts.

Seeded and reproducible: the same command on the same software writes byte-identical images.
A task whose oracle misses a stage on the requested seed is retried on the next seeds; if every
try fails, the error names the task and the stage.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from tqdm.auto import tqdm

from marvl_envs import catalog
from marvl_envs.errors import unknown_choice
from marvl_envs.goals import GoalError, default_goals_root, oracle_goal_frames, write_goal_set


def generate(
    tasks: Sequence[str],
    cameras: Sequence[str] | None = None,
    seed: int = 0,
    retries: int = 10,
    root: Path | None = None,
) -> list[Path]:
    """Write goal sets for ``tasks`` x their cameras (or only ``cameras``) under ``root`` (default: each
    task's :func:`~marvl_envs.goals.default_goals_root`); returns the folders."""
    from marvl_envs.env import make_adapter

    reg = catalog.registry()
    written: list[Path] = []
    for task_name in (bar := tqdm(list(tasks), desc="goal images", unit="task")):
        bar.set_postfix_str(task_name)
        task = reg.tasks[task_name]
        declared = reg.task_cameras(task_name)
        for cam in cameras or ():
            if cam not in declared:
                raise unknown_choice(f"camera for task {task_name!r}", cam, declared)
        specs = [reg.camera(task_name, c) for c in (cameras or declared)]
        suite = reg.suites[task.suite]
        adapter = make_adapter(task, specs[0], suite.image_size, suite.render_quality, "flat")
        try:
            errors = []
            for attempt in range(retries + 1):
                try:
                    frames = oracle_goal_frames(adapter, task, seed + attempt, specs)
                    break
                except GoalError as exc:
                    errors.append(str(exc))
            else:
                raise GoalError(f"task {task_name!r}: no seed in {seed}..{seed + retries} works: " + " | ".join(errors))
            for spec in specs:
                where = Path(root) if root is not None else default_goals_root(task)
                written.append(
                    write_goal_set(task, spec, frames[spec.name], seed + attempt, adapter.backend_version(), where)
                )
        finally:
            adapter.close()
    return written


__all__ = [
    "generate",
]

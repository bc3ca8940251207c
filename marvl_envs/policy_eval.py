"""``marvl evaluate``: a trained SB3 policy on every camera variant of its task.

The paper's camera study trains on one camera and evaluates on others. MARVL policies act on the
state (the camera only shapes the reward), so success per camera differs only through the episode
seeds; what does change per camera is what the reward model makes of the same behaviour. So the
table reports, per camera: success rate, mean episode length to success, and the mean r_vlm the
reward model gives along the policy's episodes (``--backbone``; ``--reward sparse`` skips it).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
from tqdm.auto import tqdm

from marvl_envs import catalog
from marvl_envs.errors import MarvlInputError
from marvl_envs.reward.modes import get_mode


def load_sb3_model(path: Path) -> Any:
    from stable_baselines3 import PPO, SAC, TD3

    errors = []
    for algo in (SAC, TD3, PPO):
        try:
            return algo.load(str(path), device="cpu")
        except Exception as exc:  # wrong algorithm class for this zip: try the next one
            errors.append(f"{algo.__name__}: {exc}")
    raise MarvlInputError(f"{path}: not an SB3 SAC/TD3/PPO model ({'; '.join(errors)})")


def evaluate_on_cameras(
    model_path: Path,
    env_id: str,
    episodes: int = 10,
    seed: int = 1000,
    reward: str = "marvl",
    backbone: str | None = None,
    out_dir: Path | None = None,
    layout_seed: int | None = None,
) -> dict[str, dict[str, float]]:
    """Success of a trained policy on every camera of its task. ``layout_seed``: on a fixed layout (a hidden
    Meta-World goal) the layout the policy trained on, so every camera shows that task; None: each
    episode's seed draws its own layout."""
    import gymnasium as gym

    task, _ = catalog.id_target(env_id)
    reg = catalog.registry()
    model = load_sb3_model(model_path)
    results: dict[str, dict[str, float]] = {}
    cameras = reg.task_cameras(task)
    for camera in tqdm(cameras, desc="cameras"):
        kwargs: dict[str, Any] = {"reward": reward}
        if layout_seed is not None:
            kwargs["layout_seed"] = layout_seed
        if get_mode(reward).shaped:  # a mode with a shaping term: its backbone and calibration
            kwargs.update(backbone=backbone, calibration="auto")
        env = gym.make(catalog.env_id(task, camera), **kwargs)
        successes: list[bool] = []
        lengths: list[int] = []
        r_vlm: list[float] = []
        for episode in range(episodes):
            obs, _ = env.reset(seed=seed + episode)
            done, success, t = False, False, 0
            while not done:
                action, _ = model.predict(obs, deterministic=True)
                obs, _, terminated, truncated, info = env.step(action)
                t += 1
                r_vlm.append(float(info.get("r_vlm", 0.0)))
                if info["is_success"] and not success:
                    success, lengths = True, [*lengths, t]
                done = terminated or truncated
            successes.append(success)
        env.close()
        results[camera] = {
            "success_rate": float(np.mean(successes)),
            "mean_steps_to_success": float(np.mean(lengths)) if lengths else float("nan"),
            "mean_r_vlm": float(np.mean(r_vlm)),
        }
    if out_dir is not None:
        write_report(results, env_id, model_path, out_dir)
    return results


def format_table(results: dict[str, dict[str, float]]) -> str:
    lines = ["| camera | success rate | steps to success | mean r_vlm |", "|---|---|---|---|"]
    for camera, r in results.items():
        lines.append(
            f"| {camera} | {r['success_rate']:.2f} | {r['mean_steps_to_success']:.0f} | {r['mean_r_vlm']:.3f} |"
        )
    return "\n".join(lines)


def write_report(results: dict[str, dict[str, float]], env_id: str, model_path: Path, out_dir: Path) -> None:
    from marvl_envs.plotting import subplots

    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "camera_eval.json").write_text(
        json.dumps({"env_id": env_id, "model": str(model_path), "results": results}, indent=2)
    )
    fig, axes = subplots(1, 2, figsize=(9, 3.2))
    names = list(results)
    axes[0].bar(names, [results[c]["success_rate"] for c in names])
    axes[0].set_ylim(0, 1)
    axes[0].set_ylabel("success rate")
    axes[1].bar(names, [results[c]["mean_r_vlm"] for c in names], color="tab:orange")
    axes[1].set_ylabel("mean r_vlm along the policy's episodes")
    for ax in axes:
        ax.tick_params(axis="x", rotation=45)
    fig.suptitle(f"{env_id}: policy {model_path.name} on every camera")
    fig.tight_layout()
    fig.savefig(out_dir / "camera_eval.png", dpi=90)


__all__ = [
    "evaluate_on_cameras",
    "format_table",
    "load_sb3_model",
    "write_report",
]

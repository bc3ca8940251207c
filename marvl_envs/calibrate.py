"""``marvl calibrate``: measure the CTS threshold of an env with random actions and save it.

The file is keyed by everything theta depends on (task, camera, backbone, mode, alpha, quantile,
stage texts, goal images, image size, render quality); an env given a file made under any other
setting refuses it with a message saying what changed.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from marvl_envs.errors import MarvlError


def cache_dir() -> Path:
    return Path(os.environ.get("MARVL_CACHE", Path.home() / ".cache" / "marvl_envs"))


def default_calibration_path(task: str, camera: str, backbone: str, mode: str) -> Path:
    """Where ``marvl calibrate`` writes and ``calibration="auto"`` looks (``$MARVL_CACHE/calibration``)."""
    safe = re.sub(r"[^A-Za-z0-9_.+-]+", "_", f"{task}--{camera}--{backbone}--{mode}")
    return cache_dir() / "calibration" / f"{safe}.json"


def calibrate(
    env_id: str,
    steps: int | None = None,
    backbone: str | None = None,
    out: Path | None = None,
    seed: int = 0,
    reward: str = "marvl",
    **options: Any,
) -> Path:
    """Run ``steps`` random-action steps of ``env_id`` (made with ``options``) and save the CTS thresholds."""
    import gymnasium as gym

    from marvl_envs.reward.calibration import save_calibration

    kwargs: dict[str, Any] = {"calibration_steps": steps} if steps else {}
    env = gym.make(env_id, backbone=backbone, reward=reward, **kwargs, **options)
    base: Any = env.unwrapped
    model = getattr(base, "reward_model", None)
    if model is None or not model.mode.gated:
        raise MarvlError(f"reward mode {reward!r} has no CTS gate to calibrate; use marvl, tdp+cts, ...")
    n = model.params.calibration_steps
    env.action_space.seed(seed)
    env.reset(seed=seed)
    for _ in tqdm(range(n), desc=f"calibrating {env_id}", unit="step"):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    theta = model.calibrator.theta
    assert theta is not None, "calibrator should be ready after calibration_steps steps"
    path = Path(out) if out else default_calibration_path(base.task_spec.name, base.camera_name, model.backbone, reward)
    save_calibration(path, model.calibration_key(), theta, n, extra={"env_id": env_id, "seed": seed})
    env.close()
    return path

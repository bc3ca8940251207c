"""``marvl calibrate``: measure the CTS threshold of an env with random actions and save it.

The file is keyed by everything theta depends on (task, camera, backbone, mode, alpha, quantile,
stage texts, goal images, image size, render quality); an env given a file made under any other
setting refuses it with a message saying what changed. The default file name carries a digest of that
key too, so calibrating another setup (``--option alpha=0.5``) writes a file of its own instead of
replacing the default setup's, and ``calibration="auto"`` finds only a file made for its own setup.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from marvl_envs.errors import MarvlInputError
from marvl_envs.reward.calibration import default_calibration_path
from marvl_envs.reward.calibration import find_calibration as find_calibration  # where it was before


def check_out_file(path: Path) -> None:
    """Refuse an output path the JSON file cannot be written to, naming what is in the way."""
    if path.is_dir():
        raise MarvlInputError(
            f"--out {path} is a folder; give the path of the JSON file to write, e.g. --out {path / 'calibration.json'}"
        )
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise MarvlInputError(
                    f"--out {path}: {parent} is a file, not a folder; choose a path whose parent folders are folders"
                )
            if not os.access(parent, os.W_OK | os.X_OK):
                raise MarvlInputError(
                    f"--out {path}: the folder {parent} is not writable; choose a folder you can write to"
                )
            return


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

    if steps is not None and (isinstance(steps, bool) or not isinstance(steps, int) or steps < 1):
        # 0 used to fall through to the registry's 10,000 steps: refuse it instead of guessing
        raise MarvlInputError(
            f"steps={steps!r}: calibration needs a whole number of steps >= 1 (default: the registry's)"
        )
    if steps is not None and "calibration_steps" in options:
        raise MarvlInputError("calibration_steps is the number of calibration steps: give it once, as steps= (--steps)")
    if out is not None:
        check_out_file(Path(out))  # before the encoder loads and thousands of steps run
    kwargs: dict[str, Any] = {"calibration_steps": steps} if steps is not None else {}
    env = gym.make(env_id, backbone=backbone, reward=reward, **kwargs, **options)
    try:
        base: Any = env.unwrapped
        model = getattr(base, "reward_model", None) or getattr(base, "state_reward", None)  # VLM or state modes
        if model is None or not model.mode.gated:
            raise MarvlInputError(f"reward mode {reward!r} has no CTS gate to calibrate; use marvl, tdp+cts, ...")
        n = model.params.calibration_steps
        env.action_space.seed(seed)
        env.reset(seed=seed)
        for _ in tqdm(range(n), desc=f"calibrating {env_id}", unit="step"):
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            if terminated or truncated:
                env.reset()
        theta = model.calibrator.theta
        assert theta is not None, "calibrator should be ready after calibration_steps steps"
        path = Path(out) if out else default_calibration_path(model.calibration_key())
        save_calibration(path, model.calibration_key(), theta, n, extra={"env_id": env_id, "seed": seed})
    finally:
        env.close()
    return path


__all__ = [
    "calibrate",
    "check_out_file",
    "default_calibration_path",
]

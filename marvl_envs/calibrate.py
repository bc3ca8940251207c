"""``marvl calibrate``: measure the CTS threshold of an env with random actions and save it.

The file is keyed by everything theta depends on (task, camera, backbone, mode, alpha, quantile,
stage texts, goal images, image size, render quality); an env given a file made under any other
setting refuses it with a message saying what changed. The default file name carries a digest of that
key too, so calibrating another setup (``--option alpha=0.5``) writes a file of its own instead of
replacing the default setup's, and ``calibration="auto"`` finds only a file made for its own setup.
"""

from __future__ import annotations

import glob
import re
import warnings
from pathlib import Path
from typing import Any

from tqdm.auto import tqdm

from marvl_envs import catalog
from marvl_envs.errors import MarvlError
from marvl_envs.reward.calibration import CalibrationKey


def cache_dir() -> Path:
    return catalog.cache_dir()


def default_calibration_path(key: CalibrationKey) -> Path:
    """Where ``marvl calibrate`` writes and ``calibration="auto"`` looks (``$MARVL_CACHE/calibration``):
    ``<task>--<camera>--<backbone>--<mode>--<12 hex digits of the key's digest>.json``."""
    safe = re.sub(r"[^A-Za-z0-9_.+-]+", "_", f"{key.task}--{key.camera}--{key.backbone}--{key.mode}")
    return cache_dir() / "calibration" / f"{safe}--{key.digest()[:12]}.json"


def find_calibration(key: CalibrationKey) -> Path | None:
    """The file ``calibration="auto"`` uses: :func:`default_calibration_path` of ``key`` if it exists (or a file
    under the name used before the digest was part of it, if made for ``key``). When there is none but files
    for other setups of the same task, camera, backbone and mode exist, warn what differs: the env then
    calibrates online, and the user may have meant to calibrate this setup."""
    from marvl_envs.reward.calibration import CalibrationError, read_calibration

    path = default_calibration_path(key)
    if path.exists():
        return path
    prefix = path.name.rsplit("--", 1)[0]
    legacy = path.with_name(f"{prefix}.json")
    others = [legacy] if legacy.exists() else []
    others += sorted(path.parent.glob(f"{glob.escape(prefix)}--*.json"))
    differences = []
    for other in others:
        try:
            made_for = read_calibration(other)["key"]
        except CalibrationError:
            continue
        if made_for.digest() == key.digest():
            return other
        differences.append(f"{other.name}: {'; '.join(made_for.diff(key))}")
    if differences:
        warnings.warn(
            f'calibration="auto": no calibration file for this setup in {path.parent} (files for other setups: '
            f"{' | '.join(differences[:3])}); calibrating online. Run `marvl calibrate` with this env's options "
            "(--option KEY=VALUE) to make one",
            stacklevel=4,
        )
    return None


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
        raise MarvlError(f"steps={steps!r}: calibration needs a whole number of steps >= 1 (default: the registry's)")
    kwargs: dict[str, Any] = {"calibration_steps": steps} if steps is not None else {}
    env = gym.make(env_id, backbone=backbone, reward=reward, **kwargs, **options)
    try:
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
        path = Path(out) if out else default_calibration_path(model.calibration_key())
        save_calibration(path, model.calibration_key(), theta, n, extra={"env_id": env_id, "seed": seed})
    finally:
        env.close()
    return path

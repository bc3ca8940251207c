"""Training code of the offline ``mini`` backbone (data collection, the CNN, the training loop).

The encoder that loads the result is ``marvl_envs.encoders.mini``. Importing this package is cheap:
torch, the simulators and sentence-transformers load only when :func:`train_backbone` runs.
"""

from __future__ import annotations

import os
from pathlib import Path

__all__ = ["train_backbone"]


def train_backbone(
    out_dir: str | os.PathLike[str],
    *,
    seconds_budget: float | None = None,
    quick: bool = False,
    seed: int = 0,
    tasks: list[str] | None = None,
    cache_dir: str | os.PathLike[str] | None = None,
    workers: int | None = None,
) -> Path:
    """Collect oracle/random rollouts (cached), train the image tower, write the weights folder.

    Writes ``model.safetensors`` + ``config.json`` into ``out_dir`` (atomically) and returns it;
    load it with ``backbone="mini:<out_dir>"``. ``quick=True``: 3 tasks, a minute or so (tests).
    See :func:`marvl_envs.training.mini.train.train_backbone`.
    """
    from marvl_envs.training.mini.train import train_backbone as _train

    return _train(
        out_dir, seconds_budget=seconds_budget, quick=quick, seed=seed, tasks=tasks, cache_dir=cache_dir,
        workers=workers,
    )  # fmt: skip

"""Where marvl_envs keeps what it makes at run time (one place, so every writer agrees)."""

from __future__ import annotations

import os
from pathlib import Path


def cache_dir() -> Path:
    """``$MARVL_CACHE``, else ``$XDG_CACHE_HOME/marvl_envs``, else ``~/.cache/marvl_envs``: calibration files,
    goal sets ``marvl goals`` wrote for an installed package (it never writes into site-packages), data sets."""
    if os.environ.get("MARVL_CACHE"):
        return Path(os.environ["MARVL_CACHE"]).expanduser()
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join("~", ".cache")
    return Path(base).expanduser() / "marvl_envs"


__all__ = ["cache_dir"]

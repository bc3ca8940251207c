"""Confidence-Thresholded Shaping (CTS, paper Sec. 3.3): r = sigmoid(kappa * (r~ - theta)).

theta is the m-th quantile of the ungated scores seen during the first n_steps environment steps
(paper: 10k steps, m = 0.97, kappa = 100), i.e. the environment's background "noise floor".

Example:
    >>> import numpy as np
    >>> theta = cts_threshold(np.linspace(0.0, 1.0, 101), 0.97)
    >>> round(theta, 6), cts_gate(theta, theta, kappa=100.0)
    (0.97, 0.5)
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from marvl_envs.errors import MarvlInputError


def cts_threshold(scores: ArrayLike, quantile: float) -> float | np.ndarray:
    """theta = np.quantile(scores, quantile) over axis 0: float for (n,), array (K,) for an (n, K) window.

    Example:
        >>> cts_threshold([[0.0, 10.0], [1.0, 20.0], [2.0, 30.0]], 0.5).tolist()
        [1.0, 20.0]
    """
    s = np.asarray(scores, dtype=np.float64)
    if not (np.isfinite(quantile) and 0.0 < quantile <= 1.0):
        raise MarvlInputError(f"CTS quantile must be in (0, 1], got {quantile!r}")
    if s.ndim not in (1, 2) or s.shape[0] == 0 or s.size == 0:
        raise MarvlInputError(f"CTS calibration window is empty or not (n,) / (n, K): shape {s.shape}")
    if not np.all(np.isfinite(s)):
        raise MarvlInputError(f"CTS calibration window has {int(np.sum(~np.isfinite(s)))} non-finite score(s)")
    theta = np.quantile(s, quantile, axis=0)
    return float(theta) if np.ndim(theta) == 0 else np.asarray(theta, dtype=np.float64)


def cts_gate(score: ArrayLike, theta: ArrayLike, kappa: float) -> float | np.ndarray:
    """sigmoid(kappa * (score - theta)) in [0, 1], overflow-free for any finite input; float for scalars.

    Example:
        >>> cts_gate([0.0, 0.5, 1.0], 0.5, kappa=1e6).tolist()
        [0.0, 0.5, 1.0]
    """
    if not (np.isfinite(kappa) and kappa > 0):
        raise MarvlInputError(f"CTS steepness kappa must be a finite positive number, got {kappa!r}")
    s, t = np.asarray(score, dtype=np.float64), np.asarray(theta, dtype=np.float64)
    # kappa * diff may overflow to +-inf (handled exactly below); exp(-|z|) only ever underflows to 0.
    with np.errstate(over="ignore", under="ignore"):
        z = kappa * (s - t)
        e = np.exp(-np.abs(z))
        out = np.where(z >= 0, 1.0 / (1.0 + e), e / (1.0 + e))
    return float(out) if out.ndim == 0 else out


class OnlineCalibrator:
    """Collects the first n_steps vectors of K per-stage ungated scores, then freezes theta (K,).

    Each step the caller scores the current frame against every stage (so every stage gets a threshold
    from the same frames) and calls ``add``. Memory is one preallocated float32 (n_steps, K) window,
    released once theta is frozen; later ``add`` calls are ignored.

    Example:
        >>> cal = OnlineCalibrator(n_steps=2, quantile=1.0, n_stages=2)
        >>> cal.add([0.1, 0.4]); cal.add([0.3, 0.2]); cal.add([9.0, 9.0])
        >>> cal.ready, cal.n_seen, cal.theta.round(3).tolist()
        (True, 2, [0.3, 0.4])
    """

    def __init__(self, n_steps: int, quantile: float, n_stages: int) -> None:
        if int(n_steps) != n_steps or n_steps < 1:
            raise MarvlInputError(f"n_steps must be a positive integer, got {n_steps!r}")
        if int(n_stages) != n_stages or n_stages < 1:
            raise MarvlInputError(f"n_stages must be a positive integer, got {n_stages!r}")
        if not (np.isfinite(quantile) and 0.0 < quantile <= 1.0):
            raise MarvlInputError(f"CTS quantile must be in (0, 1], got {quantile!r}")
        self.n_steps, self.quantile, self.n_stages = int(n_steps), float(quantile), int(n_stages)
        self.n_seen = 0
        self.theta: np.ndarray | None = None
        self._window: np.ndarray | None = np.empty((self.n_steps, self.n_stages), dtype=np.float32)

    @classmethod
    def from_theta(cls, theta: ArrayLike, n_steps: int = 1, quantile: float = 1.0) -> OnlineCalibrator:
        """An already-ready calibrator (e.g. theta from a calibration file); n_steps/quantile are metadata."""
        th = np.asarray(theta, dtype=np.float64).reshape(-1)
        if th.size == 0 or not np.all(np.isfinite(th)):
            raise MarvlInputError(f"theta must be a non-empty vector of finite floats, got {th.tolist()!r}")
        cal = cls(n_steps=n_steps, quantile=quantile, n_stages=th.size)
        cal.theta, cal.n_seen, cal._window = th, cal.n_steps, None
        return cal

    @property
    def ready(self) -> bool:
        return self.theta is not None

    def add(self, scores: ArrayLike) -> None:
        """Record one step's (K,) ungated scores; freezes theta on the n_steps-th call; no-op once ready."""
        if self.ready:
            return
        s = np.asarray(scores, dtype=np.float64).reshape(-1)
        if s.shape != (self.n_stages,):
            raise MarvlInputError(f"expected {self.n_stages} scores (one per stage), got shape {np.shape(scores)}")
        if not np.all(np.isfinite(s)):
            # Reject now: one NaN would otherwise surface only at freeze time, n_steps later.
            raise MarvlInputError(f"non-finite CTS calibration score(s): {s.tolist()!r}")
        assert self._window is not None
        self._window[self.n_seen] = s
        self.n_seen += 1
        if self.n_seen == self.n_steps:
            self.theta = np.atleast_1d(cts_threshold(self._window, self.quantile))
            self._window = None

    def state_dict(self) -> dict[str, Any]:
        """Plain JSON-able state (the partial window is included while still collecting)."""
        window = None if self._window is None else self._window[: self.n_seen].astype(float).tolist()
        return {
            "n_steps": self.n_steps,
            "quantile": self.quantile,
            "n_stages": self.n_stages,
            "n_seen": self.n_seen,
            "theta": None if self.theta is None else [float(t) for t in self.theta],
            "window": window,
        }

    def load_state_dict(self, d: dict[str, Any]) -> None:
        """Restore ``state_dict()`` output. n_stages must match (callers index theta by stage)."""
        if int(d["n_stages"]) != self.n_stages:
            raise MarvlInputError(f"calibrator state is for {d['n_stages']} stages, this one has {self.n_stages}")
        fresh = OnlineCalibrator(int(d["n_steps"]), float(d["quantile"]), self.n_stages)
        if d.get("theta") is not None:
            fresh = OnlineCalibrator.from_theta(d["theta"], fresh.n_steps, fresh.quantile)
            if fresh.n_stages != self.n_stages:
                raise MarvlInputError(f"calibrator state has {fresh.n_stages} thresholds, expected {self.n_stages}")
        else:
            rows = d.get("window") or []
            if len(rows) != int(d["n_seen"]) or len(rows) >= fresh.n_steps:
                raise MarvlInputError(f"calibrator state window has {len(rows)} rows, n_seen={d['n_seen']}")
            for row in rows:
                fresh.add(row)
        self.__dict__.update(fresh.__dict__)


__all__ = [
    "OnlineCalibrator",
    "cts_gate",
    "cts_threshold",
]

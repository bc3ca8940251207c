"""Task Direction Projection (TDP, paper Sec. 3.2 and Appendix D) and the VLM-RMs baseline score.

P_d(x) = (alpha * d d^T / |d|^2 + (1 - alpha) I) x keeps the part of x along d and shrinks the
orthogonal part by (1 - alpha). MARVL applies it to the text target (d_text = e_l - e_baseline) and to
the observation relative to the stage start (d_img = e_goal - e_start); the reward is their cosine.

Example:
    >>> import numpy as np
    >>> project_onto_direction(np.array([1.0, 1.0]), np.array([1.0, 0.0]), alpha=0.5).tolist()
    [1.0, 0.5]
    >>> obs, start, goal = np.array([0.5, 0.5]), np.array([0.0, 1.0]), np.array([1.0, 1.0])
    >>> text, baseline = np.array([1.0, 0.2]), np.array([0.0, 0.2])
    >>> [round(tdp_score(obs, start, goal, text, baseline, alpha=a), 4) for a in (0.0, 0.8)]
    [0.8321, 0.5202]
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from numpy.typing import ArrayLike

from marvl_envs.errors import MarvlInputError

# A direction shorter than this fraction of its endpoints' norms is treated as "start == goal": with
# float32 unit embeddings, re-encoding the same image differs by ~1e-7, so such a d is pure rounding noise.
DEGENERATE_RTOL = 1e-6

Score = float | np.ndarray


def _f64(x: ArrayLike) -> np.ndarray:
    return np.asarray(x, dtype=np.float64)


def _norm(x: np.ndarray) -> np.ndarray:
    # Row-wise L2 norm that neither overflows nor underflows: scale by the max |component| first.
    scale = np.max(np.abs(x), axis=-1, keepdims=True, initial=0.0)
    safe = np.where(scale > 0, scale, 1.0)
    return (np.sqrt(np.sum((x / safe) ** 2, axis=-1, keepdims=True)) * scale)[..., 0]


def _unit(x: np.ndarray) -> np.ndarray:
    n = _norm(x)[..., None]
    return np.divide(x, n, out=np.zeros_like(x), where=n > 0)


def _scalar_or_array(v: np.ndarray) -> Score:
    return float(v) if v.ndim == 0 else v


def _check(alpha: float, x: np.ndarray, d: np.ndarray) -> None:
    if not (np.isfinite(alpha) and 0.0 <= alpha <= 1.0):
        raise MarvlInputError(f"alpha must be in [0, 1], got {alpha!r}")
    if d.ndim != 1 or x.ndim not in (1, 2) or x.shape[-1] != d.shape[0]:
        raise MarvlInputError(f"expected x of shape (D,) or (N, D) and d of shape (D,), got {x.shape} and {d.shape}")


def _degenerate(d: np.ndarray, *refs: np.ndarray) -> bool:
    ref = max((float(_norm(r)) for r in refs), default=0.0)
    n = float(_norm(d))
    return n == 0.0 or n <= DEGENERATE_RTOL * ref


def project_onto_direction(x: ArrayLike, d: ArrayLike, alpha: float, *, eps: float = 0.0) -> np.ndarray:
    """P_d(x) for x of shape (D,) or (N, D) and d of shape (D,); float64 result.

    If |d| <= eps (or d is exactly zero) there is no direction to favour, so the projection is
    undefined; we return x unchanged (the alpha = 0 case) rather than divide by zero.

    Example:
        >>> project_onto_direction([[2.0, 4.0]], [0.0, 3.0], alpha=0.5).tolist()
        [[1.0, 4.0]]
    """
    x, d = _f64(x), _f64(d)
    _check(alpha, x, d)
    n = float(_norm(d))
    if alpha == 0.0 or n == 0.0 or n <= eps:
        return x.copy()
    u = d / n  # unit direction: d d^T / |d|^2 == u u^T, and u never overflows
    return alpha * (x @ u)[..., None] * u + (1.0 - alpha) * x


def project_text(e_text: ArrayLike, e_baseline: ArrayLike, alpha: float) -> np.ndarray:
    """e'_l = P_{d_text}(e_text) with d_text = e_text - e_baseline (returned unchanged if they coincide)."""
    t, b = _f64(e_text), _f64(e_baseline)
    d = t - b
    if _degenerate(d, t, b):
        _check(alpha, t, d)
        return t.copy()
    return project_onto_direction(t, d, alpha)


def project_image(e_obs: ArrayLike, e_start: ArrayLike, e_goal: ArrayLike, alpha: float) -> np.ndarray:
    """e'_o = P_{d_img}(e_obs - e_start) + e_start with d_img = e_goal - e_start; e_obs (D,) or (N, D)."""
    o, s, g = _f64(e_obs), _f64(e_start), _f64(e_goal)
    d = g - s
    rel = o - s
    if _degenerate(d, s, g):
        _check(alpha, rel, d)
        return o.copy()
    return project_onto_direction(rel, d, alpha) + s


def cosine(a: ArrayLike, b: ArrayLike) -> Score:
    """Row-wise cosine over the last axis, broadcasting (N, D) vs (D,); 0 where either vector is zero.

    Example:
        >>> cosine([[1.0, 0.0], [0.0, 0.0]], [1.0, 1.0]).round(4).tolist()
        [0.7071, 0.0]
    """
    ua, ub = _unit(_f64(a)), _unit(_f64(b))
    return _scalar_or_array(np.clip(np.sum(ua * ub, axis=-1), -1.0, 1.0))


def tdp_score(
    e_obs: ArrayLike, e_start: ArrayLike, e_goal: ArrayLike, e_text: ArrayLike, e_baseline: ArrayLike, alpha: float
) -> Score:
    """MARVL dense stage reward r~_t = cos(e'_o, e'_l); with alpha = 0 it is the raw CLIP cosine(e_obs, e_text)."""
    return cosine(project_image(e_obs, e_start, e_goal, alpha), project_text(e_text, e_baseline, alpha))


def vlmrm_score(e_obs: ArrayLike, e_text: ArrayLike, e_baseline: ArrayLike, alpha: float) -> Score:
    """VLM-RMs goal-baseline regularisation (Rocamonde et al. 2023): 1 - |P_d(x - g)|^2 / 2 on unit vectors.

    x, g, b are the L2-normalised observation, goal text and baseline text; d = g - b. With alpha = 0
    this is 1 - |x - g|^2 / 2 = cos(x, g). If g == b there is no direction and P is the identity.

    Example:
        >>> round(vlmrm_score([1.0, 0.0], [1.0, 1.0], [0.0, 1.0], alpha=0.0), 4)
        0.7071
    """
    x, g, b = _unit(_f64(e_obs)), _unit(_f64(e_text)), _unit(_f64(e_baseline))
    d = g - b
    diff = x - g
    if _degenerate(d, g, b):
        _check(alpha, diff, d)
        p = diff
    else:
        p = project_onto_direction(diff, d, alpha)
    return _scalar_or_array(1.0 - 0.5 * np.sum(p * p, axis=-1))


# --- the stage scores: one per frame score kind (marvl_envs.reward.modes.SCORE_KINDS), one signature ---------------
# (frame, stage start, stage goal image, stage text, baseline text, alpha) -> the frame's score in that stage; every
# argument an embedding (D,) but alpha; ``start`` is None for a kind that does not read it (ScoreKind.uses_start)
StageScore = Callable[[np.ndarray, np.ndarray | None, np.ndarray, np.ndarray, np.ndarray, float], Score]


def cosine_stage_score(
    frame: np.ndarray, start: np.ndarray | None, goal: np.ndarray, text: np.ndarray, baseline: np.ndarray, alpha: float
) -> Score:
    """Score kind ``cosine``: :func:`cosine` of the frame and the stage text (raw CLIP, VLM-RM style)."""
    return cosine(frame, text)


def tdp_stage_score(
    frame: np.ndarray, start: np.ndarray | None, goal: np.ndarray, text: np.ndarray, baseline: np.ndarray, alpha: float
) -> Score:
    """Score kind ``tdp``: :func:`tdp_score` of the frame against the stage's start and goal and its text."""
    assert start is not None, "the tdp score reads the stage's start (ScoreKind.uses_start)"
    return tdp_score(frame, start, goal, text, baseline, alpha)


def vlmrm_stage_score(
    frame: np.ndarray, start: np.ndarray | None, goal: np.ndarray, text: np.ndarray, baseline: np.ndarray, alpha: float
) -> Score:
    """Score kind ``vlmrm``: :func:`vlmrm_score` of the frame against the stage text and the baseline."""
    return vlmrm_score(frame, text, baseline, alpha)


def progress_coordinate(e_obs: ArrayLike, e_start: ArrayLike, e_goal: ArrayLike) -> Score:
    """c_t = <e_obs - e_start, d_img> / |d_img|^2 (Appendix D): 0 at the start, 1 at the goal; 0 if d_img ~ 0."""
    o, s, g = _f64(e_obs), _f64(e_start), _f64(e_goal)
    d = g - s
    rel = o - s
    _check(0.0, rel, d)
    if _degenerate(d, s, g):
        return _scalar_or_array(np.zeros(rel.shape[:-1]))
    n = float(_norm(d))
    u = d / n
    return _scalar_or_array((rel @ u) / n)


def coordinate_stage_score(
    frame: np.ndarray, start: np.ndarray | None, goal: np.ndarray, text: np.ndarray, baseline: np.ndarray, alpha: float
) -> Score:
    """Score kind ``coordinate``: the projected progress coordinate c_t (:func:`progress_coordinate`) clipped to
    [0, 1], i.e. how far the frame has moved from the stage's start toward its goal image. The paper (Appendix D)
    takes c_t as the monotone proxy of task progress that the TDP reward is a function of; read directly, the stage's
    start scores 0 by construction, whatever it looks like to the text, so standing at a stage's start (hovering)
    earns nothing. The text does not enter it.

    Example:
        >>> start, goal = np.array([1.0, 0.0]), np.array([0.0, 1.0])
        >>> [round(float(coordinate_stage_score(f, start, goal, goal, start, 0.8)), 3)
        ...  for f in (start, 0.5 * (start + goal), goal, 2 * goal - start)]
        [0.0, 0.5, 1.0, 1.0]
    """
    assert start is not None, "the coordinate score reads the stage's start (ScoreKind.uses_start)"
    c = progress_coordinate(frame, start, goal)
    return _scalar_or_array(np.clip(np.asarray(c), 0.0, 1.0))


__all__ = [
    "DEGENERATE_RTOL",
    "Score",
    "StageScore",
    "coordinate_stage_score",
    "cosine",
    "cosine_stage_score",
    "progress_coordinate",
    "project_image",
    "project_onto_direction",
    "project_text",
    "tdp_score",
    "tdp_stage_score",
    "vlmrm_score",
    "vlmrm_stage_score",
]

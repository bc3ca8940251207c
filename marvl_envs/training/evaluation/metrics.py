"""Reward-quality metrics on per-step sequences: pure numpy/scipy, no simulator, no model.

Definitions (also written into ``eval.json`` under ``definitions``):

- **time progress** of an oracle episode that first succeeds at step T: ``p_t = min(t / T, 1)`` for
  steps t = 1..N (every step after the first success counts as 1). Undefined when the oracle never succeeds.
- **dense progress**: the backend's hand-made dense reward ``info["dense_reward"]`` at each step.
- **Spearman**: ``scipy.stats.spearmanr`` of the reward with a progress; 0.0 when the reward is constant
  (a reward that never moves carries no progress signal), NaN when progress is constant or < 3 steps.
- **drop fraction**: among the steps where progress rises strictly (p_t > p_{t-1}), the fraction where the
  reward drops strictly (r_t < r_{t-1}): how often the reward contradicts progress.
- **false-positive rate**: among the no-progress steps of random-policy episodes (dense reward not above
  the episode's first-step value, and no success), the fraction whose reward value is above 0.5.
- **switch variation**: mean |r_switch - r_fixed| along the same trajectory, its value relative to the
  fixed curve's range, and the Pearson correlation of the two curves.

Failure-aware metrics (how they are applied to rollouts: :mod:`marvl_envs.training.evaluation.failures`):

- **VOC of a video** (value-order correlation, GVL): Spearman of the reward with the step index 1..N.
- **hover gate**: mean stage reward on hovering frames / mean stage reward on frames where the stage is done.
- **saturation ratio**: the first step at which the reward has covered 95% of the way from its episode minimum
  to its episode maximum, divided by the step of first success (< 1: the reward saturates before success).
- **Kendall order**: Kendall's tau-b of per-episode values against their intended quality ranks.
- **average precision** (AUPRC): sum over the distinct score thresholds, highest first, of
  (recall_i - recall_{i-1}) * precision_i (scikit-learn's ``average_precision_score``).
- **stage-advance precision / recall**: of the stage tracker's advances out of stage k, the fraction made at a
  step where stage k's condition had held (at that step or before); of the episodes where stage k's condition
  held at some step, the fraction with such a correct advance out of stage k; the **lag** of an advance: its
  step minus the step stage k's condition first held (negative: early).
"""

from __future__ import annotations

import math
import warnings
from typing import Any

import numpy as np
from numpy.typing import ArrayLike


def _f64(x: ArrayLike) -> np.ndarray:
    return np.asarray(x, dtype=np.float64).reshape(-1)


def time_progress(n_steps: int, first_success: int | None) -> np.ndarray | None:
    """``min(t / first_success, 1)`` for t = 1..n_steps; None when the episode never succeeded."""
    if first_success is None:
        return None
    if first_success < 1:
        raise ValueError(f"first_success is a 1-based step index, got {first_success}")
    t = np.arange(1, n_steps + 1, dtype=np.float64)
    return np.minimum(t / float(first_success), 1.0)


def spearman(reward: ArrayLike, progress: ArrayLike) -> float:
    """Spearman rank correlation of reward with progress (0.0 for a constant reward, NaN if undefined)."""
    r, p = _f64(reward), _f64(progress)
    if r.shape != p.shape:
        raise ValueError(f"reward and progress differ in length: {r.shape} vs {p.shape}")
    if len(r) < 3 or np.ptp(p) == 0 or not (np.all(np.isfinite(r)) and np.all(np.isfinite(p))):
        return math.nan
    if np.ptp(r) == 0:
        return 0.0
    from scipy.stats import spearmanr

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        value = float(spearmanr(r, p).statistic)
    return value


def drop_fraction(reward: ArrayLike, progress: ArrayLike) -> float:
    """Fraction of strictly-rising-progress steps on which the reward strictly drops (NaN if none rise)."""
    r, p = _f64(reward), _f64(progress)
    if r.shape != p.shape:
        raise ValueError(f"reward and progress differ in length: {r.shape} vs {p.shape}")
    rises = np.diff(p) > 0
    if not rises.any():
        return math.nan
    drops = np.diff(r) < 0
    return float(np.sum(drops & rises) / np.sum(rises))


def no_progress_mask(dense: ArrayLike, success: ArrayLike) -> np.ndarray:
    """Steps of an episode without task progress: dense reward not above its first-step value, no success."""
    d = _f64(dense)
    s = np.asarray(success, dtype=bool).reshape(-1)
    if d.shape != s.shape:
        raise ValueError(f"dense and success differ in length: {d.shape} vs {s.shape}")
    if len(d) == 0:
        return np.zeros(0, dtype=bool)
    return (d <= d[0]) & ~s


def false_positive_rate(values: ArrayLike, no_progress: ArrayLike, threshold: float = 0.5) -> float:
    """Fraction of no-progress steps whose value is above ``threshold`` (NaN when there are none)."""
    v = _f64(values)
    m = np.asarray(no_progress, dtype=bool).reshape(-1)
    if v.shape != m.shape:
        raise ValueError(f"values and mask differ in length: {v.shape} vs {m.shape}")
    if not m.any():
        return math.nan
    return float(np.mean(v[m] > threshold))


def range_normalise(values: ArrayLike, low: float, high: float) -> np.ndarray:
    """Map [low, high] (e.g. the reward's range along oracle episodes) to [0, 1]; values outside stay outside."""
    v = _f64(values)
    span = high - low
    if not math.isfinite(span) or span <= 0:
        return np.zeros_like(v)
    return (v - low) / span


def switch_variation(switched: ArrayLike, fixed: ArrayLike) -> dict[str, float]:
    """How much switching cameras moves the reward curve: mean/max |diff|, relative to range, correlation."""
    s, f = _f64(switched), _f64(fixed)
    if s.shape != f.shape:
        raise ValueError(f"curves differ in length: {s.shape} vs {f.shape}")
    if len(s) == 0:
        return {"mean_abs_diff": math.nan, "max_abs_diff": math.nan, "relative": math.nan, "correlation": math.nan}
    diff = np.abs(s - f)
    span = float(np.ptp(f))
    if np.array_equal(s, f):
        corr = 1.0  # identical curves, constant or not
    elif np.ptp(s) == 0 or span == 0:
        corr = 0.0  # one curve is flat: no shared shape
    else:
        corr = float(np.corrcoef(s, f)[0, 1])
    mean = float(diff.mean())
    return {
        "mean_abs_diff": mean,
        "max_abs_diff": float(diff.max()),
        "relative": mean / span if span > 0 else (0.0 if mean == 0 else math.nan),
        "correlation": corr,
    }


def similarity_matrix(image_emb: ArrayLike, text_emb: ArrayLike) -> np.ndarray:
    """cos(image_i, text_j) for unit-norm (or any) embeddings, shape (n_images, n_texts)."""
    a = np.asarray(image_emb, dtype=np.float64)
    b = np.asarray(text_emb, dtype=np.float64)
    a = a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)
    b = b / np.maximum(np.linalg.norm(b, axis=1, keepdims=True), 1e-12)
    return a @ b.T


def top1_accuracy(matrix: ArrayLike) -> dict[str, float]:
    """Diagonal top-1 accuracy of a square similarity matrix, rows (image->text) and columns (text->image)."""
    m = np.asarray(matrix, dtype=np.float64)
    if m.ndim != 2 or m.shape[0] != m.shape[1] or m.shape[0] == 0:
        raise ValueError(f"expected a non-empty square matrix, got shape {m.shape}")
    idx = np.arange(m.shape[0])
    return {
        "image_to_text": float(np.mean(np.argmax(m, axis=1) == idx)),
        "text_to_image": float(np.mean(np.argmax(m, axis=0) == idx)),
    }


def nanmean(values: list[float] | np.ndarray) -> float:
    """Mean over the finite entries; NaN when there are none (without numpy's empty-slice warning)."""
    v = _f64(values) if len(values) else np.zeros(0)
    v = v[np.isfinite(v)]
    return float(v.mean()) if len(v) else math.nan


def video_voc(reward: ArrayLike) -> float:
    """Spearman of a reward with its step index 1..N (GVL's value-order correlation); 0.0 for a flat reward."""
    r = _f64(reward)
    return spearman(r, np.arange(1, len(r) + 1, dtype=np.float64))


def hover_gate(hovering: ArrayLike, done: ArrayLike) -> float:
    """mean(hovering) / mean(done): what stalling in a stage earns relative to finishing it (NaN if undefined)."""
    h, d = _f64(hovering), _f64(done)
    if len(h) == 0 or len(d) == 0 or not d.mean() > 0:
        return math.nan
    return float(h.mean() / d.mean())


def saturation_step(reward: ArrayLike, level: float = 0.95) -> int | None:
    """First step (1-based) where ``reward`` has covered ``level`` of its episode range; None if it is flat."""
    r = _f64(reward)
    if len(r) == 0 or not np.all(np.isfinite(r)) or np.ptp(r) == 0:
        return None
    low, span = float(r.min()), float(np.ptp(r))
    return int(np.flatnonzero(r - low >= level * span - 1e-12 * span)[0]) + 1


def saturation_ratio(reward: ArrayLike, first_success: int | None, level: float = 0.95) -> float:
    """``saturation_step(reward) / first_success`` (NaN for a flat reward or an episode without success)."""
    step = saturation_step(reward, level)
    if step is None or first_success is None:
        return math.nan
    return step / float(first_success)


def kendall_order(values: ArrayLike, ranks: ArrayLike) -> float:
    """Kendall's tau-b of ``values`` with ``ranks`` (ties allowed); 0.0 for constant values, NaN if undefined."""
    v, k = _f64(values), _f64(ranks)
    if v.shape != k.shape:
        raise ValueError(f"values and ranks differ in length: {v.shape} vs {k.shape}")
    if len(v) < 2 or np.ptp(k) == 0 or not np.all(np.isfinite(v)):
        return math.nan
    if np.ptp(v) == 0:
        return 0.0
    from scipy.stats import kendalltau

    return float(kendalltau(v, k).statistic)


def average_precision(scores: ArrayLike, labels: ArrayLike) -> float:
    """Area under the precision-recall curve as average precision (NaN without a positive label)."""
    s = _f64(scores)
    y = np.asarray(labels, dtype=bool).reshape(-1)
    if s.shape != y.shape:
        raise ValueError(f"scores and labels differ in length: {s.shape} vs {y.shape}")
    if not y.any():
        return math.nan
    order = np.argsort(-s, kind="mergesort")
    s, y = s[order], y[order]
    last_of_group = np.r_[np.flatnonzero(np.diff(s) != 0), len(s) - 1]  # one threshold per distinct score
    tp = np.cumsum(y)[last_of_group].astype(np.float64)
    precision = tp / (last_of_group + 1)
    recall = tp / tp[-1]
    return float(np.sum(np.diff(np.r_[0.0, recall]) * precision))


def stage_advance_counts(stage: ArrayLike, after: ArrayLike, holds: ArrayLike) -> list[dict[str, Any]]:
    """Per non-final stage k of one episode: the tracker's advances out of k, how many were correct, whether
    k's condition was ever reached, whether a correct advance out of k happened (see the module doc), and
    ``lags``: each advance's step minus the step k's condition first held (negative: early; only if it held).

    ``stage[t-1]``: the tracker's stage while scoring step t; ``after[t-1]``: its stage after step t (a tracker
    with a lookahead can jump: a step from stage i to j > i + 1 advances out of every stage i..j-1 at once);
    ``holds[t-1, k]``: stage k's condition holds at step t.
    """
    st = np.asarray(stage, dtype=np.int64).reshape(-1)
    nxt = np.asarray(after, dtype=np.int64).reshape(-1)
    h = np.asarray(holds, dtype=bool)
    if h.ndim != 2 or h.shape[0] != len(st) or len(nxt) != len(st):
        raise ValueError(f"stage {st.shape}, after {nxt.shape} and holds {h.shape} disagree")
    held_by = np.maximum.accumulate(h, axis=0) if len(st) else h
    out: list[dict[str, Any]] = []
    for k in range(h.shape[1] - 1):
        events = (st <= k) & (nxt > k)
        correct = events & held_by[:, k]
        reached = bool(held_by[-1, k]) if len(st) else False
        first = int(np.argmax(held_by[:, k])) if reached else None
        out.append(
            {"advances": int(events.sum()), "correct": int(correct.sum()), "reached": int(reached),
             "recalled": int(reached and bool(correct.any())),
             "lags": [int(t) - first for t in np.flatnonzero(events)] if first is not None else []}
        )  # fmt: skip
    return out


def precision_recall(counts: list[list[dict[str, Any]]]) -> dict[str, float]:
    """Pool :func:`stage_advance_counts` over episodes (and stages): precision and recall of the advances,
    and the median lag of the advances from the step the condition first held (NaN: none to measure)."""
    flat = [c for episode in counts for c in episode]
    advances, correct = sum(c["advances"] for c in flat), sum(c["correct"] for c in flat)
    reached, recalled = sum(c["reached"] for c in flat), sum(c["recalled"] for c in flat)
    lags = [lag for c in flat for lag in c["lags"]]
    return {
        "precision": correct / advances if advances else math.nan,
        "recall": recalled / reached if reached else math.nan,
        "advances": advances,
        "reached": reached,
        "median_lag": float(np.median(lags)) if lags else math.nan,
    }


__all__ = [
    "average_precision",
    "drop_fraction",
    "false_positive_rate",
    "hover_gate",
    "kendall_order",
    "nanmean",
    "no_progress_mask",
    "precision_recall",
    "range_normalise",
    "saturation_ratio",
    "saturation_step",
    "similarity_matrix",
    "spearman",
    "stage_advance_counts",
    "switch_variation",
    "time_progress",
    "top1_accuracy",
    "video_voc",
]

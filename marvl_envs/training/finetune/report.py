"""Evidence of a scene-view decomposition fine-tune: do "scene" embeddings cluster by task rather than by view?

Everything here works on plain numpy arrays (no model code): ``embedding_metrics`` (silhouette + 1-NN accuracy
by task and by view), ``similarity_matrix`` / ``diagonal_accuracy`` (image-vs-instruction cosine, like the paper's
figure), ``write_report`` (t-SNE, similarity heatmaps, optional reconstruction grid, ``report.json``) and
``format_report`` (a text table for the CLI). scikit-learn and matplotlib are imported lazily inside functions.
"""

from __future__ import annotations

import json
import math
import textwrap
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from marvl_envs.fileio import atomic_write
from marvl_envs.plotting import subplots
from marvl_envs.training.evaluation.report import to_jsonable

METRIC_KEYS = ("silhouette_task", "silhouette_view", "knn_task_accuracy", "knn_view_accuracy")
_MARKERS = ("o", "s", "^", "v", "D", "P", "X", "*", "<", ">", "h", "p")
_KNN_CHUNK = 1024  # rows of the N x N cosine matrix held at once in the 1-NN search
_TSNE_EXACT_MAX = 500  # exact t-SNE is faster than Barnes-Hut (and thread-free) for small N


# ---------------------------------------------------------------- validation helpers


def _as_embeddings(x: Any, name: str) -> np.ndarray:
    arr = np.asarray(x)
    if arr.ndim != 2:
        raise ValueError(f"{name} must be a 2-D (N, D) array of embeddings, got shape {arr.shape}")
    if not np.issubdtype(arr.dtype, np.number) or np.issubdtype(arr.dtype, np.complexfloating):
        raise ValueError(f"{name} must be a real numeric array, got dtype {arr.dtype}")
    arr = arr.astype(np.float64, copy=False)
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} contains NaN or inf")
    return arr


def _as_labels(x: Any, name: str, n: int, n_name: str) -> np.ndarray:
    arr = np.asarray(x)
    if arr.ndim != 1:
        raise ValueError(f"{name} must be a 1-D array of labels, got shape {arr.shape}")
    if len(arr) != n:
        raise ValueError(f"{name} has {len(arr)} labels but {n_name} has {n} rows")
    return arr


def _as_task_ids(x: Any, name: str, n: int, n_name: str, n_tasks: int, t_name: str) -> np.ndarray:
    arr = _as_labels(x, name, n, n_name)
    if len(arr) and not np.issubdtype(arr.dtype, np.integer):
        raise ValueError(f"{name} must hold integer task ids (indices into {t_name}), got dtype {arr.dtype}")
    arr = arr.astype(np.int64, copy=False)
    if len(arr) and (arr.min() < 0 or arr.max() >= n_tasks):
        raise ValueError(f"{name} ids must lie in [0, {n_tasks}) (the {n_tasks} entries of {t_name})")
    return arr


def _normalise(emb: np.ndarray) -> np.ndarray:
    """Rows scaled to unit L2 norm; an all-zero row stays zero (cosine 0 with everything)."""
    norms = np.linalg.norm(emb, axis=1, keepdims=True)
    return emb / np.where(norms > 0, norms, 1.0)


# ---------------------------------------------------------------- metrics


def _silhouette(emb: np.ndarray, labels: np.ndarray) -> float:
    from sklearn.metrics import silhouette_score

    n_labels = len(np.unique(labels))
    if not 2 <= n_labels <= len(labels) - 1:  # sklearn's (and the definition's) valid range
        return math.nan
    return float(silhouette_score(emb, labels, metric="cosine"))


def _nearest_neighbour(unit: np.ndarray) -> np.ndarray:
    """Index of each row's nearest other row by cosine (ties -> lowest index), computed in row chunks."""
    n = len(unit)
    nn = np.empty(n, dtype=np.int64)
    for start in range(0, n, _KNN_CHUNK):
        stop = min(n, start + _KNN_CHUNK)
        sim = unit[start:stop] @ unit.T
        sim[np.arange(stop - start), np.arange(start, stop)] = -np.inf  # exclude the point itself
        nn[start:stop] = np.argmax(sim, axis=1)
    return nn


def _knn_accuracy(nn: np.ndarray, labels: np.ndarray) -> float:
    if len(np.unique(labels)) < 2:  # a single label: trivially 1.0, which would say nothing
        return math.nan
    return float(np.mean(labels[nn] == labels))


def embedding_metrics(emb: np.ndarray, task: np.ndarray, view: np.ndarray) -> dict[str, float]:
    """How the embeddings cluster by task vs by camera view.

    Returns ``silhouette_task`` / ``silhouette_view`` (scikit-learn ``silhouette_score``, ``metric="cosine"``,
    in [-1, 1], higher = tighter, better separated clusters under that labelling) and ``knn_task_accuracy`` /
    ``knn_view_accuracy`` (fraction of points whose nearest neighbour by cosine, excluding itself, has the same
    label; robust to non-convex clusters; ties go to the lowest index).

    ``emb`` is (N, D), ``task`` and ``view`` are length-N labels of any hashable dtype.

    Degenerate cases give ``nan`` instead of raising: a labelling with a single distinct label makes both of its
    metrics nan (silhouette is undefined, 1-NN accuracy would be a meaningless 1.0); a labelling where every
    point has its own label (or N < 3) has a nan silhouette; N < 2 makes every metric nan.
    Raises ``ValueError`` (naming the argument) on a non-2-D or non-finite ``emb`` or mismatched label lengths.
    """
    emb = _as_embeddings(emb, "emb")
    task = _as_labels(task, "task", len(emb), "emb")
    view = _as_labels(view, "view", len(emb), "emb")
    if len(emb) < 2:
        return dict.fromkeys(METRIC_KEYS, math.nan)
    unit = _normalise(emb)
    nn = _nearest_neighbour(unit)
    return {
        "silhouette_task": _silhouette(unit, task),
        "silhouette_view": _silhouette(unit, view),
        "knn_task_accuracy": _knn_accuracy(nn, task),
        "knn_view_accuracy": _knn_accuracy(nn, view),
    }


def similarity_matrix(image_emb: np.ndarray, task: np.ndarray, text_emb: np.ndarray) -> np.ndarray:
    """(T, T) mean cosine of task i's images (rows) with task j's instruction embedding (columns).

    ``image_emb`` is (N, D), ``task`` holds integer ids in [0, T) indexing the rows of ``text_emb`` (T, D).
    Both sides are L2-normalised here. A task without images gets a row of nan.
    """
    image_emb = _as_embeddings(image_emb, "image_emb")
    text_emb = _as_embeddings(text_emb, "text_emb")
    if text_emb.shape[1] != image_emb.shape[1]:
        raise ValueError(f"text_emb has dimension {text_emb.shape[1]} but image_emb has dimension {image_emb.shape[1]}")
    n_tasks = len(text_emb)
    task = _as_task_ids(task, "task", len(image_emb), "image_emb", n_tasks, "text_emb")
    cos = _normalise(image_emb) @ _normalise(text_emb).T  # (N, T)
    matrix = np.full((n_tasks, n_tasks), np.nan)
    for t in range(n_tasks):
        rows = cos[task == t]
        if len(rows):
            matrix[t] = rows.mean(axis=0)
    return matrix


def diagonal_accuracy(matrix: np.ndarray) -> float:
    """Fraction of rows whose maximum is on the diagonal (strictly: a tie with an off-diagonal cell is a miss).

    Rows that are all nan (tasks without images) are left out; nan if no row is left or the matrix is 1 x 1
    (nothing to confuse the diagonal with).
    """
    m = np.asarray(matrix, dtype=np.float64)
    if m.ndim != 2 or m.shape[0] != m.shape[1]:
        raise ValueError(f"matrix must be square (T, T), got shape {m.shape}")
    n = len(m)
    if n < 2:
        return math.nan
    hits: list[bool] = []
    for i in range(n):
        row = m[i]
        if np.isnan(row).all():
            continue
        off = np.delete(row, i)
        off = off[~np.isnan(off)]
        hits.append(bool(not np.isnan(row[i]) and (len(off) == 0 or row[i] > off.max())))
    return float(np.mean(hits)) if hits else math.nan


# ---------------------------------------------------------------- figures


def _fmt(value: float | None, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "n/a"
    return f"{value:.{digits}f}"


def _tsne(emb: np.ndarray, seed: int) -> np.ndarray:
    """2-D t-SNE of L2-normalised embeddings (euclidean on unit vectors is monotone in cosine), seeded."""
    n = len(emb)
    if n < 3:  # t-SNE needs a few points; place them on a line so the figure still renders
        return np.stack([np.arange(n, dtype=np.float64), np.zeros(n)], axis=1)
    from sklearn.manifold import TSNE

    perplexity = min(30.0, (n - 1) / 3.0)
    method = "exact" if n <= _TSNE_EXACT_MAX else "barnes_hut"
    tsne = TSNE(n_components=2, perplexity=perplexity, init="pca", random_state=seed, method=method)
    return np.asarray(tsne.fit_transform(_normalise(emb)), dtype=np.float64)


def _task_colours(n_tasks: int) -> list[Any]:
    import matplotlib

    cmap = matplotlib.colormaps["tab10" if n_tasks <= 10 else "tab20"]
    return [cmap(i % cmap.N) for i in range(n_tasks)]


def _plot_tsne(
    path: Path,
    panels: Sequence[tuple[str, np.ndarray, dict[str, float]]],
    task: np.ndarray,
    view: np.ndarray,
    task_names: Sequence[str],
    seed: int,
) -> None:
    from matplotlib.lines import Line2D

    colours = _task_colours(len(task_names))
    views = list(np.unique(view))
    marker_of = {v: _MARKERS[i % len(_MARKERS)] for i, v in enumerate(views)}
    fig, axes = subplots(1, len(panels), figsize=(6.5 * len(panels), 6), squeeze=False)
    for ax, (label, emb, metrics) in zip(axes[0], panels, strict=True):
        xy = _tsne(emb, seed)
        for t in range(len(task_names)):
            for v in views:
                sel = (task == t) & (view == v)
                if sel.any():
                    ax.scatter(
                        xy[sel, 0], xy[sel, 1], s=22, color=colours[t], marker=marker_of[v], alpha=0.85, linewidths=0
                    )
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(
            f"{label}: silhouette task {_fmt(metrics['silhouette_task'])}, view {_fmt(metrics['silhouette_view'])}\n"
            f"1-NN same task {_fmt(metrics['knn_task_accuracy'])}, same view {_fmt(metrics['knn_view_accuracy'])}",
            fontsize=9,
        )
    task_handles = [
        Line2D([], [], ls="", marker="o", color=colours[t], label=textwrap.shorten(name, 40))
        for t, name in enumerate(task_names)
    ]
    view_handles = [Line2D([], [], ls="", marker=marker_of[v], color="0.35", label=f"view {v}") for v in views]
    fig.legend(handles=task_handles, title="task (colour)", loc="center left", bbox_to_anchor=(1.0, 0.65), fontsize=8)
    fig.legend(handles=view_handles, title="view (marker)", loc="center left", bbox_to_anchor=(1.0, 0.2), fontsize=8)
    fig.suptitle("t-SNE of scene embeddings: colour = task, marker = camera view", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90, bbox_inches="tight")


def _plot_similarity(path: Path, panels: Sequence[tuple[str, np.ndarray, float]], task_names: Sequence[str]) -> None:
    n = len(task_names)
    side = max(4.5, 0.55 * n + 2.5)
    fig, axes = subplots(1, len(panels), figsize=(side * len(panels) + 1.0, side), squeeze=False)
    labels = [textwrap.shorten(name, 28) for name in task_names]
    annotate = n <= 25
    for k, (ax, (label, matrix, diag)) in enumerate(zip(axes[0], panels, strict=True)):
        finite = matrix[np.isfinite(matrix)]
        vmin, vmax = (float(finite.min()), float(finite.max())) if len(finite) else (0.0, 1.0)
        if vmax <= vmin:
            vmin, vmax = vmin - 1e-6, vmax + 1e-6
        im = ax.imshow(np.ma.masked_invalid(matrix), cmap="viridis", vmin=vmin, vmax=vmax)
        if annotate:
            mid = (vmin + vmax) / 2
            for i in range(n):
                for j in range(n):
                    value = matrix[i, j]
                    if np.isfinite(value):
                        ax.text(
                            j,
                            i,
                            f"{value:.2f}",
                            ha="center",
                            va="center",
                            fontsize=7 if n <= 12 else 5,
                            color="black" if value > mid else "white",
                        )
        ax.set_xticks(range(n))
        ax.set_xticklabels(labels, rotation=60, ha="right", fontsize=7)
        ax.set_yticks(range(n))
        ax.set_yticklabels(labels, fontsize=7)
        ax.set_xlabel("instruction text (task)")
        if k == 0:  # the next panel's ylabel would collide with this panel's colourbar label
            ax.set_ylabel("images of task")
        ax.set_title(f"{label}: diagonal accuracy {_fmt(diag, 2)}", fontsize=10)
        fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04, label="mean cosine")
    fig.suptitle("image-instruction cosine similarity (rows: images' task, columns: instructions)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90, bbox_inches="tight")


def _check_reconstructions(reconstructions: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
    if not reconstructions:
        raise ValueError("reconstructions must hold at least one row of images")
    rows: dict[str, np.ndarray] = {}
    for key, images in reconstructions.items():
        arr = np.asarray(images)
        if arr.dtype != np.uint8 or arr.ndim != 4 or arr.shape[-1] != 3 or arr.shape[0] == 0:
            raise ValueError(
                f"reconstructions[{key!r}] must be uint8 images of shape (K, H, W, 3) with K >= 1, "
                f"got {arr.dtype} {arr.shape}"
            )
        rows[str(key)] = arr
    return rows


def _plot_reconstructions(path: Path, rows: Mapping[str, np.ndarray]) -> None:
    n_cols = max(len(images) for images in rows.values())
    fig, axes = subplots(len(rows), n_cols, figsize=(1.8 * n_cols + 1.2, 1.9 * len(rows)), squeeze=False)
    for r, (key, images) in enumerate(rows.items()):
        for c in range(n_cols):
            ax = axes[r][c]
            ax.set_xticks([])
            ax.set_yticks([])
            if c < len(images):
                ax.imshow(images[c])
            else:
                ax.axis("off")
            if c == 0:
                ax.set_ylabel("\n".join(textwrap.wrap(key, 18)), fontsize=8)
    fig.suptitle("scene-view decoder: one row per kind of image", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=90, bbox_inches="tight")


# ---------------------------------------------------------------- report


def _task_beats_view(metrics: Mapping[str, float]) -> bool:
    """silhouette_task > silhouette_view; False when either is nan."""
    return bool(metrics["silhouette_task"] > metrics["silhouette_view"])


def write_report(
    out_dir: str | Path,
    *,
    before: np.ndarray,
    after: np.ndarray,
    task: np.ndarray,
    view: np.ndarray,
    task_names: list[str],
    text_before: np.ndarray,
    text_after: np.ndarray,
    reconstructions: dict[str, np.ndarray] | None = None,
    meta: dict[str, Any] | None = None,
    seed: int = 0,
) -> dict[str, Any]:
    """Write the fine-tuning evidence into ``out_dir`` and return the report dict.

    ``before`` / ``after``: (N, D) scene embeddings of the same N images before and after fine-tuning (D may
    differ); ``task``: integer ids in [0, len(task_names)); ``view``: camera-view labels; ``text_before`` /
    ``text_after``: (len(task_names), D) instruction embeddings in the matching space.

    Files: ``tsne.png`` (seeded t-SNE, before | after, colour = task, marker = view), ``similarity.png``
    (image-instruction cosine heatmaps with diagonal accuracy), ``reconstructions.png`` when ``reconstructions``
    (row name -> uint8 (K, H, W, 3)) is given, and ``report.json`` (written atomically; NaN stored as null).
    ``meta`` keys are merged into the top level of the report (a key that collides with one of the report's own
    raises ``ValueError``). The returned dict keeps NaN as ``float('nan')``.
    """
    before, after, task, view, names, texts = _checked_inputs(
        before, after, task, view, task_names, text_before, text_after
    )
    rows = _check_reconstructions(reconstructions) if reconstructions is not None else None
    stages: dict[str, dict[str, Any]] = {}
    for stage, emb in (("before", before), ("after", after)):
        matrix = similarity_matrix(emb, task, texts[stage])
        metrics: dict[str, Any] = dict(embedding_metrics(emb, task, view))
        metrics["diagonal_accuracy"] = diagonal_accuracy(matrix)
        metrics["similarity"] = matrix
        stages[stage] = metrics
    report = _report_dict(stages, len(before), names, view, bool(rows), meta)

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _plot_tsne(
        out / "tsne.png",
        [("before", before, stages["before"]), ("after", after, stages["after"])],
        task,
        view,
        names,
        seed,
    )
    _plot_similarity(
        out / "similarity.png",
        [(stage, stages[stage]["similarity"], stages[stage]["diagonal_accuracy"]) for stage in ("before", "after")],
        names,
    )
    if rows:
        _plot_reconstructions(out / "reconstructions.png", rows)
    text = json.dumps(to_jsonable(report), indent=1, allow_nan=False) + "\n"
    atomic_write(out / "report.json", text.encode())
    return report


def _checked_inputs(
    before: np.ndarray,
    after: np.ndarray,
    task: np.ndarray,
    view: np.ndarray,
    task_names: list[str],
    text_before: np.ndarray,
    text_after: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[str], dict[str, np.ndarray]]:
    """:func:`write_report`'s arrays checked against each other (rows, dimensions, ids), before anything is written;
    the instruction embeddings keyed by the stage ("before" / "after") whose space they are in."""
    before = _as_embeddings(before, "before")
    n = len(before)
    after = _as_embeddings(after, "after")
    if len(after) != n:
        raise ValueError(f"after has {len(after)} rows but before has {n} rows")
    names = [str(name) for name in task_names]
    if not names:
        raise ValueError("task_names must name at least one task")
    task = _as_task_ids(task, "task", n, "before", len(names), "task_names")
    view = _as_labels(view, "view", n, "before")
    texts = {}
    for t_name, t_emb, i_name, i_emb in (
        ("text_before", text_before, "before", before),
        ("text_after", text_after, "after", after),
    ):
        arr = _as_embeddings(t_emb, t_name)
        if len(arr) != len(names):
            raise ValueError(f"{t_name} has {len(arr)} rows but task_names has {len(names)} entries")
        if arr.shape[1] != i_emb.shape[1]:
            raise ValueError(f"{t_name} has dimension {arr.shape[1]} but {i_name} has dimension {i_emb.shape[1]}")
        texts[i_name] = arr
    return before, after, task, view, names, texts


def _report_dict(
    stages: dict[str, dict[str, Any]],
    n: int,
    names: list[str],
    view: np.ndarray,
    has_reconstructions: bool,
    meta: dict[str, Any] | None,
) -> dict[str, Any]:
    """report.json's content: both stages' metrics (the similarity matrices apart), counts, files, ``meta``."""
    report: dict[str, Any] = {
        "before": {k: v for k, v in stages["before"].items() if k != "similarity"},
        "after": {k: v for k, v in stages["after"].items() if k != "similarity"},
        "clusters_by_task_more_than_view_before": _task_beats_view(stages["before"]),
        "clusters_by_task_more_than_view_after": _task_beats_view(stages["after"]),
        "n_images": n,
        "n_tasks": len(names),
        "n_views": len(np.unique(view)),
        "task_names": names,
        "similarity_before": stages["before"]["similarity"].tolist(),
        "similarity_after": stages["after"]["similarity"].tolist(),
        "files": [
            "tsne.png",
            "similarity.png",
            *(["reconstructions.png"] if has_reconstructions else []),
            "report.json",
        ],
    }
    for key, value in (meta or {}).items():
        if key in report:
            raise ValueError(f"meta key {key!r} collides with a report field")
        report[key] = value
    return report


def format_report(report: Mapping[str, Any]) -> str:
    """A small text table: before/after x silhouette task/view, 1-NN task/view, diagonal accuracy, verdict.

    Accepts the dict ``write_report`` returns or the parsed ``report.json`` (null read as n/a).
    """
    columns = [
        ("sil task", "silhouette_task"),
        ("sil view", "silhouette_view"),
        ("kNN task", "knn_task_accuracy"),
        ("kNN view", "knn_view_accuracy"),
        ("diag acc", "diagonal_accuracy"),
    ]
    header = f"{'':<7}" + "".join(f"{title:>10}" for title, _ in columns) + f"{'task>view':>11}"
    lines = [header, "-" * len(header)]
    for stage in ("before", "after"):
        metrics = report.get(stage, {})
        cells = "".join(f"{_fmt(metrics.get(key)):>10}" for _, key in columns)
        verdict = "yes" if report.get(f"clusters_by_task_more_than_view_{stage}") else "no"
        lines.append(f"{stage:<7}{cells}{verdict:>11}")
    n_info = [f"{report[k]} {k[2:]}" for k in ("n_images", "n_tasks", "n_views") if k in report]
    if n_info:
        lines.append(", ".join(n_info) + "; task>view = silhouette by task above silhouette by view")
    return "\n".join(lines)


__all__ = [
    "METRIC_KEYS",
    "diagonal_accuracy",
    "embedding_metrics",
    "format_report",
    "similarity_matrix",
    "write_report",
]

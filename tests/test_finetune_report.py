"""marvl_envs.training.finetune.report on synthetic embeddings: metrics, similarity matrix, write_report's files."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from marvl_envs.training.finetune import report as rep

N_TASKS, N_VIEWS, PER_CELL, DIM = 4, 3, 5, 32  # 60 points


def _labels() -> tuple[np.ndarray, np.ndarray]:
    task = np.repeat(np.arange(N_TASKS), N_VIEWS * PER_CELL)
    view = np.tile(np.repeat(np.arange(N_VIEWS), PER_CELL), N_TASKS)
    return task, view


def _centroids(k: int, seed: int) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(k, DIM))


def _clustered(labels: np.ndarray, centroids: np.ndarray, seed: int, noise: float = 0.15) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return centroids[labels] + noise * rng.normal(size=(len(labels), DIM))


@pytest.fixture(scope="module")
def data() -> dict[str, np.ndarray]:
    task, view = _labels()
    task_c, view_c = _centroids(N_TASKS, 1), _centroids(N_VIEWS, 2)
    return {
        "task": task,
        "view": view,
        "task_c": task_c,
        "by_task": _clustered(task, task_c, 3),  # "after": scene embeddings cluster by task
        "by_view": _clustered(view, view_c, 4),  # "before": they cluster by camera view
    }


def test_task_clusters(data: dict[str, np.ndarray]) -> None:
    m = rep.embedding_metrics(data["by_task"], data["task"], data["view"])
    assert set(m) == {"silhouette_task", "silhouette_view", "knn_task_accuracy", "knn_view_accuracy"}
    assert m["silhouette_task"] > 0.5 > m["silhouette_view"]
    assert m["knn_task_accuracy"] == pytest.approx(1.0)
    assert m["knn_view_accuracy"] < 0.6


def test_view_clusters(data: dict[str, np.ndarray]) -> None:
    m = rep.embedding_metrics(data["by_view"], data["task"], data["view"])
    assert m["silhouette_view"] > 0.5 > m["silhouette_task"]
    assert m["knn_view_accuracy"] == pytest.approx(1.0)
    assert m["knn_task_accuracy"] < 0.6


def test_string_labels_and_degenerate(data: dict[str, np.ndarray]) -> None:
    emb, view = data["by_task"], data["view"]
    names = np.array([f"task{t}" for t in data["task"]])
    assert rep.embedding_metrics(emb, names, view) == rep.embedding_metrics(emb, data["task"], view)
    one = rep.embedding_metrics(emb, np.zeros(len(emb), dtype=int), view)
    assert math.isnan(one["silhouette_task"]) and math.isnan(one["knn_task_accuracy"])
    assert math.isfinite(one["silhouette_view"]) and math.isfinite(one["knn_view_accuracy"])
    assert all(math.isnan(v) for v in rep.embedding_metrics(emb[:1], [0], [0]).values())


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [({"task": np.zeros(5)}, "task"), ({"view": np.zeros(5)}, "view"), ({"emb": np.zeros(5)}, "emb")],
)
def test_mismatched_lengths_raise(data: dict[str, np.ndarray], kwargs: dict[str, np.ndarray], name: str) -> None:
    args = {"emb": data["by_task"], "task": data["task"], "view": data["view"], **kwargs}
    with pytest.raises(ValueError, match=name):
        rep.embedding_metrics(**args)


def test_similarity_matrix(data: dict[str, np.ndarray]) -> None:
    emb, task, texts = data["by_task"], data["task"], data["task_c"]
    m = rep.similarity_matrix(emb, task, texts)
    assert m.shape == (N_TASKS, N_TASKS)
    assert np.all(m <= 1 + 1e-9) and np.all(m >= -1 - 1e-9)
    assert rep.diagonal_accuracy(m) == 1.0
    # scaling does not matter (both sides normalised)
    np.testing.assert_allclose(rep.similarity_matrix(3 * emb, task, 7 * texts), m)
    permuted = rep.similarity_matrix(emb, task, texts[[1, 2, 3, 0]])
    assert rep.diagonal_accuracy(permuted) < 1.0
    with pytest.raises(ValueError, match="text_emb"):
        rep.similarity_matrix(emb, task, texts[:, :5])
    with pytest.raises(ValueError, match="task"):
        rep.similarity_matrix(emb, task[:-1], texts)
    with pytest.raises(ValueError, match="task"):
        rep.similarity_matrix(emb, task, texts[:2])  # ids beyond the texts given


def test_diagonal_accuracy_edge_cases() -> None:
    assert rep.diagonal_accuracy(np.eye(3)) == 1.0
    assert rep.diagonal_accuracy(np.ones((3, 3))) == 0.0  # ties are misses
    assert rep.diagonal_accuracy(np.array([[1.0, 0.0], [np.nan, np.nan]])) == 1.0  # task without images skipped
    assert math.isnan(rep.diagonal_accuracy(np.ones((1, 1))))
    with pytest.raises(ValueError, match="square"):
        rep.diagonal_accuracy(np.ones((2, 3)))


def _check_png(path: Path) -> None:
    assert path.stat().st_size > 5_000
    with Image.open(path) as im:
        im.verify()
    with Image.open(path) as im:
        assert min(im.size) > 100


def test_write_report(tmp_path: Path, data: dict[str, np.ndarray]) -> None:
    rng = np.random.default_rng(0)
    recon = {
        key: rng.integers(0, 256, size=(3, 16, 16, 3), dtype=np.uint8)
        for key in ("input", "reconstruction", "cross (scene i, view m from another scene)", "scene swap")
    }
    names = ["reach the red button", "open the drawer", "push the puck", "close the window"]
    out = tmp_path / "rep"
    result = rep.write_report(
        out,
        before=data["by_view"],
        after=data["by_task"],
        task=data["task"],
        view=data["view"],
        task_names=names,
        text_before=_centroids(N_TASKS, 9),
        text_after=data["task_c"],
        reconstructions=recon,
        meta={"backbone": "synthetic", "epochs": np.int64(3), "ckpt": tmp_path / "x.pt"},
    )
    for name in ("tsne.png", "similarity.png", "reconstructions.png"):
        _check_png(out / name)
    assert not list(out.glob(".*.tmp"))
    saved = json.loads((out / "report.json").read_text())
    for key in ("before", "after", "n_images", "n_tasks", "n_views", "task_names", "backbone", "epochs", "ckpt"):
        assert key in saved
    assert saved["n_images"] == N_TASKS * N_VIEWS * PER_CELL
    assert (saved["n_tasks"], saved["n_views"], saved["task_names"]) == (N_TASKS, N_VIEWS, names)
    assert saved["clusters_by_task_more_than_view_after"] is True
    assert saved["clusters_by_task_more_than_view_before"] is False
    assert saved["after"]["diagonal_accuracy"] == 1.0
    assert saved["after"]["knn_task_accuracy"] == pytest.approx(1.0)
    assert saved["after"]["silhouette_task"] == pytest.approx(result["after"]["silhouette_task"])
    table = rep.format_report(saved)
    assert "before" in table and "after" in table and "sil task" in table
    assert rep.format_report(result) == table


def test_write_report_degenerate_and_errors(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    n = 12
    emb = rng.normal(size=(n, 8))
    task, view = np.zeros(n, dtype=int), np.arange(n) % 2
    text = rng.normal(size=(1, 8))
    kwargs = {"before": emb, "after": emb, "task": task, "view": view, "task_names": ["only"]}
    result = rep.write_report(tmp_path / "one", **kwargs, text_before=text, text_after=text)
    assert math.isnan(result["after"]["silhouette_task"]) and math.isnan(result["after"]["diagonal_accuracy"])
    assert result["clusters_by_task_more_than_view_after"] is False
    saved = json.loads((tmp_path / "one" / "report.json").read_text())
    assert saved["after"]["silhouette_task"] is None
    assert not (tmp_path / "one" / "reconstructions.png").exists()
    assert "n/a" in rep.format_report(saved)
    with pytest.raises(ValueError, match="after"):
        rep.write_report(tmp_path / "bad", **{**kwargs, "after": emb[:-1]}, text_before=text, text_after=text)
    with pytest.raises(ValueError, match="text_after"):
        rep.write_report(tmp_path / "bad", **kwargs, text_before=text, text_after=np.ones((2, 8)))
    with pytest.raises(ValueError, match="view"):
        rep.write_report(tmp_path / "bad", **{**kwargs, "view": view[:3]}, text_before=text, text_after=text)
    with pytest.raises(ValueError, match="reconstructions"):
        rep.write_report(
            tmp_path / "bad", **kwargs, text_before=text, text_after=text, reconstructions={"x": np.zeros((2, 4, 4))}
        )
    assert not (tmp_path / "bad").exists()

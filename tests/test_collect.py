"""``marvl collect``: the multi-view data set (layout, views shared across scenes, determinism, loader checks)."""

from __future__ import annotations

import hashlib
import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("metaworld")

from marvl_envs.cli import main
from marvl_envs.errors import MarvlInputError
from marvl_envs.sim.camera_poses import HELD_OUT_FORWARD
from marvl_envs.training.finetune import collect as C
from marvl_envs.training.finetune.collect import CollectConfig, DatasetError, collect_multiview, load_multiview

SMALL = CollectConfig(tasks=("reach", "drawer-open"), images=12, views=3, image_size=64)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return collect_multiview(SMALL, tmp_path_factory.mktemp("mv") / "data", progress=False)


@pytest.fixture
def copy(dataset: Path, tmp_path: Path) -> Path:
    """A private copy of the data set that a test may damage."""
    return Path(shutil.copytree(dataset, tmp_path / "copy"))


def read_manifest(path: Path) -> dict:
    return json.loads((path / "manifest.json").read_text())


def test_manifest_structure(dataset: Path) -> None:
    m = read_manifest(dataset)
    assert m["format"] == "marvl-multiview" and m["version"] == 1
    assert m["config"]["images"] == 12 and m["config"]["tasks"] == ["reach", "drawer-open"]
    assert m["image_size"] == 64
    assert set(m["tasks"]) == {"reach", "drawer-open"} and all(t["suite"] == "metaworld" for t in m["tasks"].values())
    assert all(t["instruction"] for t in m["tasks"].values())
    assert {"metaworld", "mujoco"} <= set(m["software"])
    assert [s["id"] for s in m["scenes"]] == [0, 1, 2, 3]
    # round robin over tasks, at distinct steps, from episode seeds that are apart from the evaluation seeds
    assert [s["task"] for s in m["scenes"]] == ["reach", "drawer-open"] * 2
    assert all(s["seed"] >= 1000 and s["source"] in ("oracle", "random") for s in m["scenes"])
    assert {s["source"] for s in m["scenes"]} == {"oracle", "random"}  # oracle_fraction 0.5, one episode per task
    for task in ("reach", "drawer-open"):
        steps = [(s["seed"], s["step"]) for s in m["scenes"] if s["task"] == task]
        assert len(set(steps)) == len(steps)
    assert len(m["images"]) == 12 and sorted(p.name for p in (dataset / "images").iterdir()) == sorted(
        Path(i["file"]).name for i in m["images"]
    )
    for img in m["images"]:
        assert img["file"] == f"images/s{img['scene']:05d}_v{img['view']:02d}.png"
        assert hashlib.sha256((dataset / img["file"]).read_bytes()).hexdigest() == img["sha256"]
    assert not list(dataset.parent.glob("*.partial-*"))  # the temp folder was renamed into place


def test_every_scene_has_every_view_and_views_are_shared(dataset: Path) -> None:
    m = read_manifest(dataset)
    view_ids = [v["id"] for v in m["views"]]
    assert view_ids == [0, 1, 2]  # one suite: V views, ids unique across the data set
    poses = {json.dumps(v["camera"], sort_keys=True) for v in m["views"]}
    assert len(poses) == 3 and all(v["camera"]["kind"] == "pose" for v in m["views"])
    for scene in m["scenes"]:
        assert sorted(i["view"] for i in m["images"] if i["scene"] == scene["id"]) == view_ids
    # the views keep away from the held-out camera corner3, as the mini backbone's random poses do
    banned = np.asarray(HELD_OUT_FORWARD["metaworld"]["corner3"])
    for v in m["views"]:
        forward = np.asarray(v["camera"]["lookat"]) - np.asarray(v["camera"]["position"])
        cos = forward @ banned / (np.linalg.norm(forward) * np.linalg.norm(banned))
        assert math.degrees(math.acos(np.clip(cos, -1, 1))) > SMALL.exclude_deg
    # view k is the same pose in any data set of the same seed, whatever its tasks
    other = C.sample_views(CollectConfig(tasks=("push",), views=3, seed=SMALL.seed))["metaworld"]
    assert [c.pose_dict() for c in other] == [v["camera"] for v in m["views"]]


def test_loader_and_pixels(dataset: Path) -> None:
    mv = load_multiview(dataset)
    assert len(mv) == 12 and mv.images.shape == (12, 64, 64, 3) and mv.images.dtype == np.uint8
    assert mv.scene.tolist() == [0, 0, 0, 1, 1, 1, 2, 2, 2, 3, 3, 3]
    assert mv.view.tolist() == [0, 1, 2] * 4
    assert mv.task_names == ["reach", "drawer-open"] and mv.task.tolist() == [0] * 3 + [1] * 3 + [0] * 3 + [1] * 3
    assert len(mv.instructions) == 2 and mv.scene.dtype == mv.view.dtype == mv.task.dtype == np.int64
    frames = mv.images.astype(np.int16)

    def differ(a: int, b: int) -> float:
        return float(np.abs(frames[a] - frames[b]).mean())

    for s in range(4):  # the views of one scene differ
        idx = np.flatnonzero(mv.scene == s)
        assert all(differ(a, b) > 5 for a in idx for b in idx if a < b)
    for v in range(3):  # the scenes seen from one view differ (other task, or the same episode later on)
        idx = np.flatnonzero(mv.view == v)
        assert all(differ(a, b) > 0.5 for a in idx for b in idx if a < b)


def test_deterministic_and_overwrite_replaces(dataset: Path, copy: Path) -> None:
    marked = read_manifest(copy) | {"marker": True}
    (copy / "manifest.json").write_text(json.dumps(marked))
    with pytest.raises(DatasetError, match="overwrite"):
        collect_multiview(SMALL, copy, progress=False)  # refused before rendering anything
    assert read_manifest(copy)["marker"] is True
    collect_multiview(SMALL, copy, overwrite=True, progress=False)
    assert "marker" not in read_manifest(copy)
    for img in read_manifest(dataset)["images"]:  # byte-identical PNGs from the same config
        assert (copy / img["file"]).read_bytes() == (dataset / img["file"]).read_bytes()
    assert not list(copy.parent.glob("copy.*"))  # neither the partial nor the old folder is left behind


def test_refuses_foreign_folder_even_with_overwrite(tmp_path: Path) -> None:
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    with pytest.raises(DatasetError, match="not a marvl-multiview data set"):
        collect_multiview(SMALL, tmp_path / "mine", overwrite=True, progress=False)
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep me"


def test_failure_leaves_nothing(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    calls = []

    def broken_png(frame: np.ndarray) -> bytes:
        calls.append(1)
        if len(calls) > 2:
            raise OSError("disk full")
        return b"png"

    monkeypatch.setattr(C, "_png", broken_png)
    config = CollectConfig(tasks=("reach",), images=4, views=2, image_size=32)
    with pytest.raises(OSError, match="disk full"):
        collect_multiview(config, tmp_path / "out", progress=False)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("changes", "match"),
    [({"views": 1}, "at least 2 views"), ({"images": 2}, "not even one scene"), ({"tasks": ("no-such",)}, "no-such")],
)
def test_bad_config(tmp_path: Path, changes: dict, match: str) -> None:
    with pytest.raises(MarvlInputError, match=match):  # a DatasetError or an unknown task
        collect_multiview(CollectConfig(**{"views": 3, **changes}), tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()


def test_loader_errors(copy: Path, tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match=r"no such data set folder.*marvl collect --out"):
        load_multiview(tmp_path / "nothing")
    m = read_manifest(copy)
    first = copy / m["images"][0]["file"]

    first.write_bytes(first.read_bytes()[:-10])  # truncated: a corrupt image
    with pytest.raises(DatasetError, match=rf"{first.name}: sha256 mismatch"):
        load_multiview(copy)
    first.unlink()
    with pytest.raises(DatasetError, match=rf"{first.name}: image missing"):
        load_multiview(copy)

    manifest = copy / "manifest.json"
    manifest.write_text(json.dumps(m | {"version": 99}))
    with pytest.raises(DatasetError, match="version 99"):
        load_multiview(copy)
    manifest.write_text(json.dumps(m | {"format": "something-else"}))
    with pytest.raises(DatasetError, match="format 'something-else'"):
        load_multiview(copy)
    manifest.write_text("{not json")
    with pytest.raises(DatasetError, match="not valid JSON"):
        load_multiview(copy)
    manifest.unlink()
    with pytest.raises(DatasetError, match=r"manifest.json: missing.*marvl collect --out"):
        load_multiview(copy)


def test_loader_rejects_differing_shapes(copy: Path) -> None:
    from PIL import Image

    m = read_manifest(copy)
    path = copy / m["images"][1]["file"]
    Image.new("RGB", (32, 32)).save(path)
    m["images"][1]["sha256"] = hashlib.sha256(path.read_bytes()).hexdigest()
    (copy / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DatasetError, match="differs from the others"):
        load_multiview(copy)


def test_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "cli"
    argv = ["collect", "--out", str(out), "--tasks", "reach", "--images", "4", "--views", "2", "--image-size", "32"]
    assert main(argv) == 0
    assert "wrote 4 images (2 scenes x 2 views, 1 tasks)" in capsys.readouterr().out
    mv = load_multiview(out)
    assert mv.images.shape == (4, 32, 32, 3) and mv.task_names == ["reach"]
    assert main(argv) == 2  # exists: refused, with the hint
    assert "--overwrite" in capsys.readouterr().err
    assert main(["collect", "--out", str(tmp_path / "x"), "--tasks", "rech"]) == 2
    assert "reach" in capsys.readouterr().err

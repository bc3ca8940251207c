"""What the wheel carries: goal sets (one lossless frames.webp each) that decode to the pixels their manifests hash
(those hashes are the ones the PNG per frame they replaced decoded to: the change of storage changed no pixel, so
no embedding and no calibration key), one version source, py.typed, project files that agree with it.
scripts/check_wheel.sh builds and installs the real wheel."""

from __future__ import annotations

import importlib.metadata
import io
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import marvl_envs
from marvl_envs.goals import FRAMES, MANIFEST, goals_dir, image_sha256, png_bytes, read_frames

REPO = Path(__file__).resolve().parents[1]

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


def test_every_shipped_goal_image_decodes_to_its_manifest_hash():
    manifests = sorted(goals_dir().glob(f"*/*/{MANIFEST}"))
    assert len(manifests) > 300
    for manifest in manifests:
        m = json.loads(manifest.read_text())
        path = manifest.parent / m["frames"]
        entries = [m["start"], *m["stages"]]
        for entry, pixels in zip(entries, read_frames(path, len(entries), m["image_shape"], str(path)), strict=True):
            assert list(pixels.shape) == m["image_shape"], path
            assert image_sha256(pixels) == entry["sha256"], f"{path}: decoded pixels differ from the manifest's"
    files = {p for p in goals_dir().glob("*/*/*") if p.is_file()}
    named = {m.parent / n for m in manifests for n in (MANIFEST, FRAMES)}
    assert files == named, f"goal files no manifest names (they would ship for nothing): {sorted(files - named)[:3]}"


def test_png_bytes_is_lossless():
    rng = np.random.default_rng(0)
    image = np.repeat(rng.integers(0, 256, (32, 32, 3), dtype=np.uint8), 2, axis=0)  # noise and repeats
    with Image.open(io.BytesIO(png_bytes(image))) as img:
        assert np.array_equal(np.asarray(img.convert("RGB")), image)


def test_one_version_source():
    project = tomllib.loads((REPO / "pyproject.toml").read_text())
    assert "version" not in project["project"] and "version" in project["project"]["dynamic"]
    source = REPO / project["tool"]["hatch"]["version"]["path"]
    assert source == Path(marvl_envs.__file__)
    assert re.fullmatch(r"\d+\.\d+\.\d+(\.dev\d+|rc\d+)?", marvl_envs.__version__)
    assert marvl_envs.__version__ == importlib.metadata.version("marvl-envs"), "reinstall: pip install -e ."


def test_project_files_agree_with_the_version():
    citation = (REPO / "CITATION.cff").read_text()
    assert re.search(rf"^version: {re.escape(marvl_envs.__version__)}$", citation, re.M)
    assert "preferred-citation:" in citation and "MARVL: Multi-Stage Guidance" in citation
    changelog = (REPO / "CHANGELOG.md").read_text()
    assert f"## [{marvl_envs.__version__}]" in changelog or "## [Unreleased]" in changelog
    assert (REPO / "LICENSE").read_text().startswith("MIT License")
    assert importlib.metadata.metadata("marvl-envs")["License-Expression"] == "MIT"


def test_py_typed_ships():
    """The wheel takes every file under marvl_envs/ that git does not ignore (scripts/check_wheel.sh checks the
    real wheel)."""
    marker = Path(marvl_envs.__file__).with_name("py.typed")
    assert marker.is_file()
    try:
        ignored = subprocess.run(["git", "check-ignore", "-q", str(marker)], cwd=REPO, check=False).returncode == 0
    except FileNotFoundError:
        pytest.skip("no git")
    assert not ignored

"""Runtime weak spots: the num_workers option, render workers started from stdin, a corrupt OpenVINO cache,
Panda envs left open at interpreter exit. Real parts throughout (worker processes, OpenVINO, PyBullet).
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from conftest import REPO, run_fresh_python

import marvl_envs  # noqa: F401 - registers the ids
from marvl_envs.errors import MarvlError
from marvl_envs.vector_workers import WorkerPool

ENV_ID = "MARVL-drawer-open-v0"


# --- a. num_workers ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("bad", ["2", True, 2.0, None])
def test_num_workers_that_is_not_an_integer_is_refused(bad: object) -> None:
    valid = r"num_workers must be an integer, 0 \(every sub-env in this process\) or 1\.\.num_envs"
    with pytest.raises(MarvlError, match=rf"{valid}.*got {bad!r}"):
        gym.make_vec(ENV_ID, num_envs=2, num_workers=bad, reward="sparse")
    with pytest.raises(MarvlError, match=valid):  # make_sb3_vec_env's way in: before any worker starts
        WorkerPool(2, bad)  # type: ignore[arg-type]


def test_num_workers_takes_numpy_integers() -> None:
    envs = gym.make_vec(ENV_ID, num_envs=2, num_workers=np.int64(0), reward="sparse")
    try:
        assert envs.reset(seed=0)[0].shape == (2, 39)
    finally:
        envs.close()


# --- b. render workers from a program read on standard input -------------------------------------------------
STDIN_PROGRAM = """
import gymnasium as gym, marvl_envs
print("main module ran")  # no __main__ guard: the workers must not run this again
envs = gym.make_vec("MARVL-drawer-open-v0", num_envs=2, num_workers=2, reward="sparse")
obs, _ = envs.reset(seed=0)
envs.step(envs.action_space.sample())
print("shape", obs.shape)
envs.close()
"""


def test_render_workers_start_from_a_program_on_stdin(tmp_path: Path) -> None:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    done = subprocess.run(
        [sys.executable, "-"],
        input=STDIN_PROGRAM,
        cwd=tmp_path,  # where no file named "<stdin>" exists
        env=env,
        capture_output=True,
        text=True,
        timeout=180,
        check=False,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.split("\n")[:2] == ["main module ran", "shape (2, 39)"], done.stdout


# --- c. a corrupt OpenVINO cache ---------------------------------------------------------------------------------
def _tiny_openvino_encoder() -> object:
    from marvl_envs.encoders import openclip as oc
    from marvl_envs.encoders.tiny import TINY_ARCH, TINY_SEED

    model, preprocess, tokenizer, dim = oc.load_openclip(TINY_ARCH, "random", seed=TINY_SEED)
    return oc.OpenClipEncoder(model, preprocess, tokenizer, spec="tiny", embed_dim=dim, runtime="openvino")


@pytest.fixture(scope="module")
def converted_ir(tmp_path_factory) -> tuple[Path, np.ndarray, np.ndarray]:
    """An OpenVINO cache holding the tiny backbone's IR, some frames and their embeddings; converted once."""
    pytest.importorskip("open_clip")
    pytest.importorskip("openvino")
    cache = tmp_path_factory.mktemp("marvl-cache")
    frames = np.random.default_rng(0).integers(0, 256, (2, 64, 64, 3), dtype=np.uint8)
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("MARVL_CACHE", str(cache))
        embeddings = _tiny_openvino_encoder().encode_images(frames)  # type: ignore[attr-defined]
    return cache / "openvino", frames, embeddings


@pytest.mark.parametrize("damaged", ["visual.bin", "visual.xml"])
def test_a_truncated_openvino_cache_is_converted_again_with_a_warning(
    tmp_path, monkeypatch, converted_ir, damaged
) -> None:
    cached, frames, want = converted_ir
    shutil.copytree(cached, tmp_path / "openvino")
    monkeypatch.setenv("MARVL_CACHE", str(tmp_path))
    (folder,) = (tmp_path / "openvino").iterdir()
    file = folder / damaged
    size = file.stat().st_size
    with file.open("r+b") as f:
        f.truncate(size // 2)  # as a full disk or a killed copy leaves it
    gist = re.escape(str(folder))
    with pytest.warns(UserWarning, match=rf"cached OpenVINO model {gist} is unreadable .*converting .* again"):
        again = _tiny_openvino_encoder()
    assert file.stat().st_size > size // 2  # written whole again (the XML's size varies a little)
    np.testing.assert_allclose(again.encode_images(frames), want, atol=1e-6)  # type: ignore[attr-defined]


def test_an_openvino_cache_unreadable_after_conversion_names_the_folder(tmp_path, monkeypatch) -> None:
    pytest.importorskip("open_clip")
    pytest.importorskip("openvino")
    from marvl_envs.encoders import BackboneError
    from marvl_envs.encoders import openclip as oc

    def garbage_ir(*_args: object) -> str:  # every conversion writes an unreadable IR
        folder = tmp_path / "openvino" / "visual-x"
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "visual.xml").write_text("<net><layers>")
        (folder / "visual.bin").write_bytes(b"")
        return str(folder / "visual.xml")

    monkeypatch.setattr(oc.OpenVinoImageTower, "_ir_path", staticmethod(garbage_ir))
    folder = tmp_path / "openvino" / "visual-x"
    with (
        pytest.warns(UserWarning, match="unreadable"),
        pytest.raises(BackboneError, match=rf"{re.escape(str(folder))}.*delete"),
    ):
        _tiny_openvino_encoder()


# --- d. Panda envs left open at exit -----------------------------------------------------------------------------
PANDA_LEFT_OPEN = """
import json
import gymnasium as gym, marvl_envs
# not closed, and referenced from a module that outlives pybullet's at interpreter exit
json.env = gym.make("MARVL-panda-reach-v0", reward="sparse", render_mode="rgb_array")
json.env.reset(seed=0)
json.env.render()
# not closed, with the eglRenderer plugin (Tiny where pybullet ships none)
egl = gym.make("MARVL-panda-push-v0", reward="sparse", render_mode="rgb_array", pybullet_renderer="egl")
egl.reset(seed=0)
egl.render()
print("made")
"""


def test_panda_envs_left_open_exit_without_noise() -> None:
    done = run_fresh_python(textwrap.dedent(PANDA_LEFT_OPEN), timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    assert (done.stdout, done.stderr) == ("made\n", ""), (done.stdout, done.stderr)

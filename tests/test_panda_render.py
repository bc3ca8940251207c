"""PyBullet renderers for Panda-Gym: Tiny (default) and the eglRenderer plugin, real pybullet throughout.

Frames are upright uint8 of the asked size with either renderer, EGL shows the same scene as Tiny within a
stated tolerance (it is not the same picture: bench/bench_panda_render.py, docs/panda-renderers.png),
envs rendered interleaved keep their own frames, a second live EGL simulator is refused instead of blanking
both, and making a Panda env prints nothing (PyBullet's ``argv[0]=...`` lines are silenced at the fd level).
"""

from __future__ import annotations

import importlib.util

import gymnasium as gym
import numpy as np
import pytest

import marvl_envs  # noqa: F401  (registers the ids)
from marvl_envs import catalog
from marvl_envs.errors import MarvlError, RegistryError, UnknownChoiceError
from marvl_envs.registry import load_file
from marvl_envs.sim.panda import PandaAdapter

REG = catalog.registry()
SIZE = (96, 72)  # (height, width): not square, so a transposed frame would show
# mean |Tiny - EGL| over the same state is 23-30 (0..255) on every task and both sizes (sky colour, shading,
# shadows, the translucent target); an upside-down or wrong-camera frame is far above this
SAME_SCENE_TOLERANCE = 40.0

# torch before any EGL context: a later torch/triton import in this process would segfault against Mesa's LLVM
pytestmark = [
    pytest.mark.usefixtures("torch_first"),
    pytest.mark.skipif(importlib.util.find_spec("eglRenderer") is None, reason="pybullet ships no eglRenderer"),
]


def adapter(task: str = "panda-push", renderer: str | None = None, size: tuple[int, int] = SIZE) -> PandaAdapter:
    spec = REG.tasks[task]
    return PandaAdapter(spec, REG.suites[spec.suite], REG.camera(task, None), size, renderer=renderer)


def mad(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.abs(a.astype(int) - b.astype(int)).mean())


def green(frame: np.ndarray) -> np.ndarray:
    f = frame.astype(int)
    return (f[..., 1] - np.maximum(f[..., 0], f[..., 2])) > 30


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max(1, (a | b).sum()))


def test_default_is_tiny_and_both_renderers_give_upright_uint8_frames():
    frames = {}
    for renderer in (None, "tiny", "egl"):
        sim = adapter(renderer=renderer)
        try:
            assert sim.renderer == (renderer or "tiny")
            sim.reset(0, fresh=True)
            frame = sim.render()
            assert frame.dtype == np.uint8 and frame.shape == (*SIZE, 3) and frame.flags.c_contiguous
            assert frame.std() > 5, f"{renderer}: blank frame"
            frames[renderer] = frame
        finally:
            sim.close()
    assert np.array_equal(frames[None], frames["tiny"])
    tiny, egl = frames["tiny"], frames["egl"]
    assert mad(egl, tiny) < SAME_SCENE_TOLERANCE, "EGL does not show Tiny's scene"
    # the same geometry from the same camera, upright and not mirrored: where the sky shows (Tiny white, EGL
    # blue-grey: the horizon and the arm's silhouette) and where the green cube/target are agree pixel for pixel
    sky_tiny, sky_egl = (tiny >= 250).all(axis=2), (np.abs(egl.astype(int) - (178, 178, 204)) <= 3).all(axis=2)
    green_tiny, green_egl = green(tiny), green(egl)
    assert green_tiny.sum() > 15 and green_egl.sum() > 15
    assert (sky_tiny == sky_egl).mean() > 0.97 > (sky_tiny == sky_egl[::-1]).mean()  # not upside down
    assert iou(green_tiny, green_egl) > 0.4 and iou(green_tiny, green_egl[:, ::-1]) < 0.2  # not mirrored
    assert np.abs(np.argwhere(green_tiny).mean(0) - np.argwhere(green_egl).mean(0)).max() < 2.0


def test_interleaved_rendering_keeps_each_envs_frames():
    sims = [adapter("panda-push", "tiny"), adapter("panda-reach", "egl"), adapter("panda-push", "tiny")]
    try:
        for seed, sim in enumerate(sims):
            sim.reset(seed, fresh=True)
        solo = [sim.render() for sim in sims]
        assert not np.array_equal(solo[0], solo[2])  # two layouts of one task: a swap between them would show
        for _ in range(3):
            for sim, expected in zip(sims, solo, strict=True):
                assert np.array_equal(sim.render(), expected)
        sims[1].step(np.zeros(3, np.float32))  # moving one scene leaves the others' frames alone
        assert [np.array_equal(s.render(), f) for s, f in zip(sims, solo, strict=True)] == [True, False, True]
    finally:
        for sim in sims:
            sim.close()


def test_a_second_live_egl_simulator_is_refused_and_allowed_after_close():
    first = adapter("panda-push", "egl")
    try:
        first.reset(0, fresh=True)
        frame = first.render()
        with pytest.raises(MarvlError, match=r"already has a live EGL Panda simulator.*pybullet_renderer='tiny'"):
            adapter("panda-reach", "egl")
        assert np.array_equal(first.render(), frame)  # the refused one did not disturb the live one
        first.reset(0, fresh=True)  # a seeded reset rebuilds the simulator: the same EGL owner, same frame
        assert np.array_equal(first.render(), frame)
    finally:
        first.close()
    again = adapter("panda-push", "egl")
    try:
        again.reset(0, fresh=True)
        assert np.array_equal(again.render(), frame)
    finally:
        again.close()


def test_unknown_renderer_is_a_clear_error(tmp_path):
    with pytest.raises(UnknownChoiceError, match=r"unknown pybullet_renderer 'opengl'.*egl, tiny"):
        adapter(renderer="opengl")
    path = tmp_path / "suite.toml"
    path.write_text(
        'schema = 1\n[suites.my-panda]\nbackend = "panda"\ndefault_camera = "front"\npybullet_renderer = "EGL"\n'
    )
    with pytest.raises(RegistryError, match=r"suites\.my-panda\.pybullet_renderer: expected one of"):
        load_file(path)


def test_render_quality_on_panda_is_refused_not_ignored():
    # PyBullet draws no MuJoCo meshes: a decimated (or any) render_quality would silently change nothing
    with pytest.raises(MarvlError, match=r"render_quality='decimated' is MuJoCo's option.*pybullet_renderer"):
        gym.make("MARVL-panda-reach-v0", reward="sparse", render_quality="decimated")
    gym.make("MARVL-panda-reach-v0", reward="sparse").close()  # unset: fine


@pytest.mark.parametrize("renderer", ["tiny", "egl"])
def test_making_and_closing_a_panda_env_prints_nothing(capfd, renderer):
    capfd.readouterr()
    sim = adapter(renderer=renderer)
    sim.reset(0, fresh=True)
    sim.render()
    sim.reset(1, fresh=True)  # rebuilds the simulator: a second connect
    sim.close()
    out, err = capfd.readouterr()
    assert "argv[" not in out + err
    assert out == "" and err == "", (out, err)


def test_gym_make_of_a_panda_id_prints_no_argv_lines(capfd):
    capfd.readouterr()
    env = gym.make("MARVL-panda-reach-v0", reward="sparse")
    env.reset(seed=0)
    env.close()
    out, err = capfd.readouterr()
    assert "argv[" not in out + err, out + err


def test_an_egl_env_dropped_without_close_frees_the_slot():
    first = adapter("panda-push", "egl")
    first.reset(0, fresh=True)
    frame = first.render()
    del first  # never closed
    again = adapter("panda-push", "egl")
    try:
        again.reset(0, fresh=True)
        assert np.array_equal(again.render(), frame)
    finally:
        again.close()

"""``pybullet_renderer="tiny-noshadow"``: Tiny without its shadow pass, real pybullet throughout.

It must be Tiny's camera and scene (the same view and projection as panda-gym's own render call), differ only
where the shadow pass darkened the picture, and never share a calibration file with the default ``tiny``.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import marvl_envs  # noqa: F401  (registers the ids)
from marvl_envs import catalog
from marvl_envs.errors import MarvlError
from marvl_envs.sim.panda import PandaAdapter, tiny_frame

REG = catalog.registry()
SIZE = (96, 72)  # (height, width): not square, so a transposed frame would show
STEPS = 12  # scripted-expert steps: the arm has moved, so its pose and the objects' are compared too


def same_state(task: str) -> dict[str, PandaAdapter]:
    """Two simulators, one per renderer, driven by the same seed and expert actions (PyBullet is deterministic)."""
    spec = REG.tasks[task]
    sims = {r: PandaAdapter(spec, REG.suites[spec.suite], REG.camera(task, None), SIZE, renderer=r)
            for r in ("tiny", "tiny-noshadow")}  # fmt: skip
    obs = {r: a.reset(0, fresh=True)[0] for r, a in sims.items()}
    oracle = sims["tiny"].make_oracle()
    for _ in range(STEPS):
        action = oracle()
        obs = {r: a.step(action)[0] for r, a in sims.items()}
    assert np.array_equal(obs["tiny"], obs["tiny-noshadow"])
    return sims


@pytest.mark.parametrize("task", ["panda-push", "panda-slide"])
def test_noshadow_is_tinys_picture_without_the_darkening_of_its_shadow_pass(task):
    sims = same_state(task)
    try:
        tiny, flat = sims["tiny"], sims["tiny-noshadow"]
        assert flat.renderer == "tiny-noshadow"
        a, b = tiny.render(), flat.render()
        assert b.dtype == np.uint8 and b.shape == (*SIZE, 3) and b.flags.c_contiguous
        # the replicated call is panda-gym's, pixel for pixel, with the shadow pass on: the camera is the same
        height, width = SIZE
        client = tiny.env.sim.physics_client
        assert np.array_equal(tiny_frame(client, tiny.camera, width, height, shadow=True), a)
        diff = b.astype(int) - a.astype(int)
        assert np.abs(diff).max() > 0, "no shadow pass to drop: the option would change nothing"
        assert diff.min() >= 0, "dropping the shadow pass only brightens (what it darkened)"
        assert np.abs(diff).mean() < 15  # the same scene; an upside-down or other camera's frame is far above
        sky_a, sky_b = (a >= 250).all(axis=2), (b >= 250).all(axis=2)  # the white sky: the arm's silhouette
        assert (sky_a == sky_b).mean() > 0.99
    finally:
        for sim in sims.values():
            sim.close()


@pytest.mark.usefixtures("torch_first")
def test_noshadow_frames_get_their_own_calibration_file():
    keys = {}
    for renderer in ("tiny", "tiny-noshadow"):
        env = gym.make("MARVL-panda-reach-v0", backbone="tiny-random", pybullet_renderer=renderer)
        try:
            assert env.unwrapped.sim.renderer == renderer
            keys[renderer] = dict(env.unwrapped.reward_model.calibration_key().params)
        finally:
            env.close()
    assert keys["tiny"] != keys["tiny-noshadow"]
    assert keys["tiny-noshadow"]["pybullet_renderer"] == "tiny-noshadow"
    assert "pybullet_renderer" not in keys["tiny"]  # files made before the option stay valid


def test_reward_evaluation_refuses_a_pybullet_renderer_for_a_mujoco_task_before_any_work(tmp_path):
    from marvl_envs.training.evaluation import evaluate_reward

    with pytest.raises(MarvlError, match=r"pybullet_renderer='tiny-noshadow' is for PyBullet backends"):
        evaluate_reward(
            "tiny-random", ["panda-reach", "reach"], None, [100], tmp_path, pybullet_renderer="tiny-noshadow"
        )
    assert not list(tmp_path.iterdir())  # refused before the encoder loaded or anything was written

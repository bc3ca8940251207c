"""``info_embedding=True``: the frame's embedding in info (reset and step, single and vector envs), and the stage
embeddings a training-side reward learner compares it with. Backbone ``tiny-random`` (offline)."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from marvl_envs.errors import MarvlError

pytestmark = pytest.mark.usefixtures("torch_first")
TINY = "tiny-random"
DRAWER = "MARVL-drawer-open-v0"


def test_info_carries_the_embedding_the_reward_was_computed_from():
    env = gym.make(DRAWER, backbone=TINY, info_embedding=True, render_mode="rgb_array")
    try:
        base = env.unwrapped
        encoder = base.reward_model.encoder
        _, info = env.reset(seed=0)
        first = encoder.encode_images(env.render()[None])[0]
        assert info["embedding"].dtype == np.float32 and info["embedding"].shape == (encoder.embed_dim,)
        np.testing.assert_allclose(info["embedding"], first, atol=1e-6)
        info = env.step(env.action_space.sample())[4]
        np.testing.assert_allclose(info["embedding"], encoder.encode_images(env.render()[None])[0], atol=1e-6)
        # the stage embeddings it is compared with; copies (a learner cannot change the env's reward)
        emb = base.stage_embeddings
        assert emb.texts.shape == emb.goals.shape == (2, encoder.embed_dim) and emb.baseline.shape == (
            encoder.embed_dim,
        )
        emb.goals[:] = 0
        assert np.abs(base.stage_embeddings.goals).sum() > 0
    finally:
        env.close()


def test_vector_envs_stack_the_embeddings():
    envs = gym.make_vec(DRAWER, num_envs=2, backbone=TINY, info_embedding=True)
    try:
        _, info = envs.reset(seed=0)
        dim = envs.unwrapped.encoder.embed_dim
        assert info["embedding"].shape == (2, dim) and info["embedding"].dtype == np.float32
        info = envs.step(envs.action_space.sample())[4]
        assert info["embedding"].shape == (2, dim) and not np.array_equal(*info["embedding"])
    finally:
        envs.close()


def test_without_the_option_there_is_no_embedding_and_modes_without_frames_refuse_it():
    env = gym.make(DRAWER, backbone=TINY)
    try:
        env.reset(seed=0)
        assert "embedding" not in env.step(env.action_space.sample())[4]
    finally:
        env.close()
    with pytest.raises(MarvlError, match="needs a reward mode that encodes frames"):
        gym.make(DRAWER, reward="sparse", info_embedding=True)
    with pytest.raises(MarvlError, match="expected True or False"):
        gym.make(DRAWER, backbone=TINY, info_embedding="yes")
    with pytest.raises(MarvlError, match="encodes nothing"):
        _ = gym.make(DRAWER, reward="sparse").unwrapped.stage_embeddings

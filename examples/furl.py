"""FuRL (Fu et al., ICML 2024: fuzzy VLM rewards with reward alignment), as its code runs it (experiments/train_furl.py,
models/projection.py, utils/buffer_utils.py of fuyw/FuRL), on the Relay of ``examples/relay.py``.

    python examples/train.py --env MARVL-reach-v0 --algo furl --backbone mini

Two small MLPs (``embedding -> 256 -> 64``), one for the instruction's and one for the frames' embeddings, are
trained online with Adam; the VLM reward of a transition is the cosine of its projected frame and the projected
instruction, recomputed for every sampled batch with the projection as it is before that step's update (the
replay buffer keeps each transition's frame embedding: ``info["embedding"]``, ``gym.make(info_embedding=True)``).
The projection's loss, every step after the warm-up:

- before the first success (or while no valid positive exists): :func:`goal_ranking_loss`, a pairwise hinge on the
  sampled batch that ranks frames closer to the goal image's embedding (L2, by more than ``l2_margin``) above
  farther ones (:func:`l2_rank_masks`);
- after: :func:`lagged_ranking_loss` on an :class:`EmbeddingBuffer` batch: frames of successful episodes (up to
  the first success, and the success frames right after it) above frames of failed episodes, and above the frame
  ``gap`` steps earlier in their own episode.

Relay as in ``relay.py``, until the embedding buffer holds ``relay_threshold`` positives.

The projection is JAX/flax: FuRL's own is (models/projection.py), sbx's agents are, and its per-step update is one
jitted call on the CPU; torch would do as well (the env's encoder is torch), but keeping the trainable parts in one
framework keeps the checkpoint one format (flax's msgpack for the projection and its Adam state).

Differences from FuRL's code, besides relay.py's:

- FuRL samples the lagged frame as ``(pos_idx - gap) % valid_size``, an index into the positives taken modulo the
  count of valid ones, which lands on another frame once some positives are invalid; here it is what that line
  means to do, the frame ``gap`` steps earlier in the same episode (a positive whose lagged frame was overwritten
  by the ring buffer stops being valid).
- FuRL's lagged loss would fail with no negative yet (every episode so far successful); here the negative term
  is left out until a failed episode exists.
- The goal embedding is the env's final goal image (``stage_embeddings.goals``, re-read each episode, for
  ``goal_mode="episode"``) and the text the instruction (``stage_embeddings.texts``); FuRL's are LIV's of an
  oracle trajectory's first success frame (centre-cropped) and of its task string.
- The VLM reward FuRL computes at collection time only for its logs is not computed.
"""

from __future__ import annotations

import importlib.util
import sys
from functools import partial
from pathlib import Path
from typing import TYPE_CHECKING, Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import serialization
from flax.training.train_state import TrainState


def _sibling(name: str) -> Any:
    """examples/ is not a package: load ``examples/<name>.py`` once, under a private module name."""
    key = f"marvl_examples_{name}"
    if key not in sys.modules:
        spec = importlib.util.spec_from_file_location(key, Path(__file__).resolve().with_name(f"{name}.py"))
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules[key] = module
        spec.loader.exec_module(module)
    return sys.modules[key]


if TYPE_CHECKING:  # mypy reads examples/relay.py as the module "relay"
    import relay
else:
    relay = _sibling("relay")

# FuRL's reward-alignment settings. models/projection.py: Projection's MLPs (256, 64), RewardModel's Adam lr 1e-4
# and margin 0.1 (train_furl.py builds RewardModel without a margin, so both losses use its default 0.1; the
# config's cosine_margin 0.25 goes to FuRLAgent, which does not use it). configs/metaworld.py: l2_margin 0.25
# (utils/buffer_utils.py DistanceBuffer.sample_with_mask), gap 10, embed_buffer_size 20000, rho 0.05,
# relay_threshold 2500 (experiments/train_furl.py: counted in positives of the embedding buffer)
FURL: dict[str, Any] = {
    "proj_hidden_dims": (256, 64),
    "proj_lr": 1e-4,
    "cosine_margin": 0.1,
    "l2_margin": 0.25,
    "gap": 10,
    "embed_buffer_size": 20_000,
}


# --- the losses (pure functions; tests/test_relay_furl.py checks them by hand) ---------------------------------------
def l2_rank_masks(distances: jax.Array, l2_margin: float) -> jax.Array:
    """``masks[i, j] = 1`` where frame i is closer to the goal than frame j by more than ``l2_margin``
    (FuRL's DistanceBuffer.sample_with_mask)."""
    delta = distances[:, None] - distances[None, :]
    return (delta < -l2_margin).astype(jnp.float32)


def goal_ranking_loss(cosines: jax.Array, masks: jax.Array, margin: float) -> jax.Array:
    """FuRL's loss before the first success (RewardModel.train_neg_step): for every pair (i, j) with frame i the
    closer to the goal, the hinge ``relu(margin - (cos_i - cos_j))``; summed over j, averaged over i."""
    delta = cosines[:, None] - cosines[None, :]
    return (jax.nn.relu(margin - delta) * masks).sum(-1).mean()


def lagged_ranking_loss(
    pos: jax.Array, neg: jax.Array, lag: jax.Array, margin: float, use_neg: jax.Array | bool = True
) -> jax.Array:
    """FuRL's loss after successes (RewardModel.train_pos_step), from the cosines of positives, negatives and the
    positives' lagged frames: ``mean(m_n * (neg - pos)) + mean(m_l * (lag - pos))`` with ``m = (x - pos + margin >
    0)``: a hinge's gradient, its value FuRL's (``x - pos``, not ``x - pos + margin``). ``use_neg=False``: no
    negative exists yet, the first term is left out."""
    neg_mask = (neg - pos + margin) > 0
    lag_mask = (lag - pos + margin) > 0
    neg_loss = (neg_mask * (neg - pos)).mean()
    lag_loss = (lag_mask * (lag - pos)).mean()
    return jnp.where(use_neg, neg_loss, 0.0) + lag_loss


def episode_labels(successes: np.ndarray, gap: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Which frames of a finished episode go to the embedding buffer (train_furl.py, at an episode's end):
    ``(negatives, positives, valid)`` as frame indices, ``valid[k]`` for ``positives[k]`` (a lagged frame exists:
    index >= gap). A failed episode gives all its frames as negatives; a successful one its frames up to and with
    the first success, then the success frames right after it, as positives.

    Example:
        >>> neg, pos, valid = episode_labels(np.array([0, 0, 1, 1, 0, 1]), gap=2)
        >>> neg.tolist(), pos.tolist(), valid.tolist()
        ([], [0, 1, 2, 3], [False, False, True, True])
    """
    successes = np.asarray(successes, dtype=bool)
    hits = np.flatnonzero(successes)
    none = np.zeros(0, dtype=np.int64)
    if hits.size == 0:
        return np.arange(len(successes)), none, np.zeros(0, dtype=bool)
    end = int(hits[0]) + 1
    while end < len(successes) and successes[end]:
        end += 1
    positives = np.arange(end)
    return none, positives, positives >= gap


class EmbeddingBuffer:
    """FuRL's EmbeddingBuffer: ring buffers of positive and negative frame embeddings (``max_size`` each); a
    positive is valid (sampled) when the frame ``gap`` steps before it in its episode is still held."""

    def __init__(self, dim: int, gap: int = FURL["gap"], max_size: int = FURL["embed_buffer_size"]) -> None:
        self.dim, self.gap, self.max_size = int(dim), int(gap), int(max_size)
        self.pos = np.zeros((self.max_size, self.dim), dtype=np.float32)
        self.neg = np.zeros((self.max_size, self.dim), dtype=np.float32)
        self.valid = np.zeros(self.max_size, dtype=bool)
        self.pos_ptr = self.pos_size = self.neg_ptr = self.neg_size = 0

    @property
    def valid_size(self) -> int:
        return int(self.valid.sum())

    def add_episode(self, embeddings: np.ndarray, successes: np.ndarray) -> None:
        negatives, positives, valid = episode_labels(successes, self.gap)
        for j in negatives:
            self.neg[self.neg_ptr] = embeddings[j]
            self.neg_ptr = (self.neg_ptr + 1) % self.max_size
            self.neg_size = min(self.neg_size + 1, self.max_size)
        for j, ok in zip(positives, valid, strict=True):
            self.pos[self.pos_ptr] = embeddings[j]
            self.valid[self.pos_ptr] = ok
            self.valid[(self.pos_ptr + self.gap) % self.max_size] = False  # its lagged frame was just overwritten
            self.pos_ptr = (self.pos_ptr + 1) % self.max_size
            self.pos_size = min(self.pos_size + 1, self.max_size)

    def sample(self, rng: np.random.Generator, batch_size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
        """(positives, negatives, the positives' lagged frames, whether negatives exist); needs a valid positive."""
        valid = np.flatnonzero(self.valid)
        pos_idx = valid[rng.integers(0, len(valid), size=batch_size)]
        lag_idx = (pos_idx - self.gap) % self.max_size
        has_neg = self.neg_size > 0
        neg_idx = rng.integers(0, self.neg_size, size=batch_size) if has_neg else np.zeros(batch_size, dtype=np.int64)
        return self.pos[pos_idx], self.neg[neg_idx], self.pos[lag_idx], has_neg

    def state(self) -> dict[str, Any]:
        return {"dim": self.dim, "gap": self.gap, "max_size": self.max_size, "pos": self.pos[: self.pos_size].copy(),
                "neg": self.neg[: self.neg_size].copy(), "valid": self.valid.copy(), "pos_ptr": self.pos_ptr,
                "pos_size": self.pos_size, "neg_ptr": self.neg_ptr, "neg_size": self.neg_size}  # fmt: skip

    @classmethod
    def from_state(cls, state: dict[str, Any]) -> EmbeddingBuffer:
        buffer = cls(state["dim"], state["gap"], state["max_size"])
        buffer.pos[: state["pos_size"]] = state["pos"]
        buffer.neg[: state["neg_size"]] = state["neg"]
        buffer.valid[:] = state["valid"]
        buffer.pos_ptr, buffer.pos_size = state["pos_ptr"], state["pos_size"]
        buffer.neg_ptr, buffer.neg_size = state["neg_ptr"], state["neg_size"]
        return buffer


# --- the projection -----------------------------------------------------------------------------------------------
class MLP(nn.Module):
    hidden_dims: tuple[int, ...]

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for i, size in enumerate(self.hidden_dims):
            x = nn.Dense(size)(x)
            if i + 1 < len(self.hidden_dims):
                x = nn.relu(x)
        return x


class Projection(nn.Module):
    """FuRL's Projection: one MLP for the text embedding, one for the image embeddings."""

    hidden_dims: tuple[int, ...] = FURL["proj_hidden_dims"]

    def setup(self) -> None:
        self.text_encoder = MLP(self.hidden_dims)
        self.image_encoder = MLP(self.hidden_dims)

    def __call__(self, text: jax.Array, images: jax.Array) -> tuple[jax.Array, jax.Array]:
        return self.text_encoder(text), self.image_encoder(images)


def projected_cosines(proj: Projection, params: Any, text: jax.Array, images: jax.Array) -> jax.Array:
    """The VLM reward: cosine of each projected image embedding with the projected text embedding (1, D)."""
    text_p, images_p = proj.apply({"params": params}, text, images)
    return optax.cosine_similarity(images_p, text_p, epsilon=1e-8)


def goal_ranking_step(
    proj: Projection, state: TrainState, text: jax.Array, images: jax.Array, distances: jax.Array,
    l2_margin: float, margin: float,
) -> tuple[TrainState, jax.Array, jax.Array]:  # fmt: skip
    """One Adam step on :func:`goal_ranking_loss` over a replay batch; returns (state, loss, the batch's rewards
    under the projection before the step)."""
    masks = l2_rank_masks(distances, l2_margin)

    def loss_fn(params: Any) -> tuple[jax.Array, jax.Array]:
        cosines = projected_cosines(proj, params, text, images)
        return goal_ranking_loss(cosines, masks, margin), cosines

    (loss, cosines), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params)
    return state.apply_gradients(grads=grads), loss, cosines


def lagged_ranking_step(
    proj: Projection, state: TrainState, text: jax.Array, batch_images: jax.Array, pos: jax.Array, neg: jax.Array,
    lag: jax.Array, use_neg: jax.Array, margin: float,
) -> tuple[TrainState, jax.Array, jax.Array]:  # fmt: skip
    """One Adam step on :func:`lagged_ranking_loss` over an embedding-buffer batch; returns (state, loss, the replay
    batch's rewards under the projection before the step)."""
    rewards = projected_cosines(proj, state.params, text, batch_images)

    def loss_fn(params: Any) -> jax.Array:
        cos = partial(projected_cosines, proj, params, text)
        return lagged_ranking_loss(cos(pos), cos(neg), cos(lag), margin, use_neg)

    loss, grads = jax.value_and_grad(loss_fn)(state.params)
    return state.apply_gradients(grads=grads), loss, rewards


def new_projection_state(proj: Projection, dim: int, seed: int, lr: float) -> TrainState:
    dummy = jnp.ones((1, dim), dtype=jnp.float32)
    params = proj.init(jax.random.PRNGKey(seed), dummy, dummy)["params"]
    return TrainState.create(apply_fn=proj.apply, params=params, tx=optax.adam(lr))


class FuRL(relay.Relay):
    """FuRL: Relay whose VLM reward is the learned projection's cosine, relabelled for every sampled batch."""

    algo = "furl"

    def __init__(self, env: Any, *, furl: dict[str, Any] | None = None, **kwargs: Any) -> None:
        self.furl_cfg = {**FURL, **(furl or {})}
        emb = env.get_attr("stage_embeddings")[0]
        self.text = jnp.asarray(emb.texts[:1], dtype=jnp.float32)  # (1, D): the instruction (single-stage modes)
        self.goal = np.asarray(emb.goals[0], dtype=np.float32)  # the final goal image's embedding
        self.dim = int(self.text.shape[1])
        super().__init__(env, **kwargs)
        self.proj = Projection(tuple(self.furl_cfg["proj_hidden_dims"]))
        self.proj_state = new_projection_state(self.proj, self.dim, self.seed, float(self.furl_cfg["proj_lr"]))
        self._goal_step = jax.jit(partial(goal_ranking_step, self.proj))
        self._lagged_step = jax.jit(partial(lagged_ranking_step, self.proj))
        self.embedding_buffer = EmbeddingBuffer(self.dim, self.furl_cfg["gap"], self.furl_cfg["embed_buffer_size"])
        self._traj_embeddings: list[np.ndarray] = []
        self._traj_successes: list[bool] = []
        self._proj_log: dict[str, float] = {}

    def make_extras(self, size: int) -> dict[str, np.ndarray]:
        return {"embedding": np.zeros((size, self.dim), dtype=np.float32), "distance": np.zeros(size, np.float32)}

    def collect(self, row: int, info: dict[str, Any]) -> None:
        embedding = np.asarray(info["embedding"], dtype=np.float32)
        self.extras["embedding"][row] = embedding
        self.extras["distance"][row] = float(np.linalg.norm(embedding - self.goal))
        self._traj_embeddings.append(embedding)
        self._traj_successes.append(bool(info.get("is_success")))

    def on_episode_start(self) -> None:
        self._traj_embeddings, self._traj_successes = [], []
        self.goal = np.asarray(self.env.get_attr("stage_embeddings")[0].goals[0], dtype=np.float32)

    def on_episode_end(self) -> None:
        if self._traj_embeddings:
            self.embedding_buffer.add_episode(np.stack(self._traj_embeddings), np.array(self._traj_successes))

    def relay_done(self) -> bool:
        return self.embedding_buffer.pos_size >= self.cfg["relay_threshold"]

    def batch_vlm_rewards(self, rows: np.ndarray) -> np.ndarray:
        """The batch's rewards under the current projection, and the projection's update of this step."""
        cfg, images = self.furl_cfg, jnp.asarray(self.extras["embedding"][rows])
        if self.success_steps > 0 and self.embedding_buffer.valid_size > 0:
            pos, neg, lag, has_neg = self.embedding_buffer.sample(self.rng, self.batch_size)
            self.proj_state, loss, rewards = self._lagged_step(
                self.proj_state, self.text, images, pos, neg, lag, jnp.asarray(has_neg), cfg["cosine_margin"]
            )
            phase = 1
        else:
            distances = jnp.asarray(self.extras["distance"][rows])
            self.proj_state, loss, rewards = self._goal_step(
                self.proj_state, self.text, images, distances, cfg["l2_margin"], cfg["cosine_margin"]
            )
            phase = 0
        rewards = np.array(rewards)  # a writable copy (torch takes it next)
        self._proj_log = {"loss": float(loss), "phase": phase, "batch_vlm_reward": float(rewards.mean())}
        return rewards

    def log_extra(self, logger: Any) -> None:
        for key, value in self._proj_log.items():
            logger.record(f"furl/{key}", value)
        buffer = self.embedding_buffer
        logger.record("furl/positives", buffer.pos_size)
        logger.record("furl/valid_positives", buffer.valid_size)
        logger.record("furl/negatives", buffer.neg_size)

    def extra_state(self) -> dict[str, Any]:
        return {"furl": self.furl_cfg, "projection": serialization.to_bytes(self.proj_state),
                "embedding_buffer": self.embedding_buffer.state()}  # fmt: skip

    def load_extra_state(self, state: dict[str, Any]) -> None:
        self.proj_state = serialization.from_bytes(self.proj_state, state["projection"])
        self.embedding_buffer = EmbeddingBuffer.from_state(state["embedding_buffer"])

    @classmethod
    def init_options(cls, state: dict[str, Any]) -> dict[str, Any]:
        return {**super().init_options(state), "furl": state["extra"]["furl"]}

"""examples/relay.py and examples/furl.py (the FuRL codebase's Relay and FuRL): the relay switch schedule, FuRL's
losses and embedding buffer on small inputs checked by hand, the shared-batch updates and checkpoints on a fake
8-step env (no rendering), and one paused-and-resumed train.py run on MARVL-reach-v0 with backbone tiny-random."""

from __future__ import annotations

import csv
import importlib.util
import json
import pickle
import sys
import zipfile
from pathlib import Path
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
pytest.importorskip("sbx")
pytestmark = pytest.mark.usefixtures("torch_first")


def example(name: str):
    key = f"marvl_examples_{name}"  # the name train.py and furl.py load it under: one copy of each class
    if key not in sys.modules:
        spec = importlib.util.spec_from_file_location(key, REPO / "examples" / f"{name}.py")
        assert spec is not None and spec.loader is not None
        module = importlib.util.module_from_spec(spec)
        sys.modules[key] = module
        spec.loader.exec_module(module)
    return sys.modules[key]


relay = example("relay")


@pytest.fixture(scope="module")
def furl():
    return example("furl")


# --- the relay schedule -------------------------------------------------------------------------------------------
def test_control_alternates_every_relay_freq_steps_from_the_episodes_starter():
    steps = [0, 49, 50, 99, 100, 149, 150, 499]
    assert [relay.acting_agent(s, 50, True) for s in steps] == ["vlm", "vlm", "sac", "sac", "vlm", "vlm", "sac", "sac"]
    assert [relay.acting_agent(s, 50, False) for s in steps] == ["sac", "sac", "vlm", "vlm", "sac", "sac", "vlm", "vlm"]
    assert [relay.acting_agent(s, 200, True) for s in (0, 199, 200, 399, 400)] == ["vlm", "vlm", "sac", "sac", "vlm"]


def test_the_starter_flips_every_episode_and_relay_freq_is_redrawn_then_relaying_stops():
    rng = np.random.default_rng(0)
    schedule = relay.RelaySchedule(relay_freq=50)
    starters, freqs = [], []
    for _ in range(40):
        starters.append(schedule.agent(0))
        schedule.next_episode(rng, relay.RELAY["relay_freqs"])
        freqs.append(schedule.relay_freq)
    assert starters == ["vlm", "sac"] * 20
    assert set(freqs) == {50, 100, 150, 200}
    schedule.active = False
    assert {schedule.agent(s) for s in range(0, 500, 7)} == {"vlm"}


# --- FuRL's losses, by hand ---------------------------------------------------------------------------------------
def test_l2_masks_and_the_goal_ranking_hinge(furl):
    import jax.numpy as jnp

    # d = (0.1, 0.5, 0.2): frame 0 is closer than frame 1 by 0.4 > 0.25, frame 2 than frame 1 by 0.3; 0 vs 2: 0.1
    masks = np.asarray(furl.l2_rank_masks(jnp.array([0.1, 0.5, 0.2]), 0.25))
    np.testing.assert_array_equal(masks, [[0, 1, 0], [0, 0, 0], [0, 1, 0]])
    # cos = (0.5, 0.45, 0.2): pair (0, 1): relu(0.1 - 0.05) = 0.05; pair (2, 1): relu(0.1 + 0.25) = 0.35
    loss = furl.goal_ranking_loss(jnp.array([0.5, 0.45, 0.2]), jnp.asarray(masks), 0.1)
    assert float(loss) == pytest.approx((0.05 + 0.0 + 0.35) / 3, abs=1e-6)
    # pairs ranked right by more than the margin cost nothing
    assert float(furl.goal_ranking_loss(jnp.array([0.9, 0.1, 0.8]), jnp.asarray(masks), 0.1)) == 0.0


def test_the_lagged_ranking_loss_has_furls_value(furl):
    import jax.numpy as jnp

    pos, neg, lag = jnp.array([0.9, 0.5]), jnp.array([0.2, 0.45]), jnp.array([0.85, 0.7])
    # negatives: 0.2 - 0.9 + 0.1 < 0 (no loss); 0.45 - 0.5 + 0.1 > 0: loss 0.45 - 0.5 = -0.05 -> mean -0.025
    # lagged: 0.85 - 0.9 + 0.1 > 0: -0.05; 0.7 - 0.5 + 0.1 > 0: 0.2 -> mean 0.075
    assert float(furl.lagged_ranking_loss(pos, neg, lag, 0.1)) == pytest.approx(-0.025 + 0.075, abs=1e-6)
    assert float(furl.lagged_ranking_loss(pos, neg, lag, 0.1, use_neg=False)) == pytest.approx(0.075, abs=1e-6)


def test_episode_labels_follow_train_furl(furl):
    neg, pos, valid = furl.episode_labels(np.array([0, 0, 0, 0]), gap=2)
    assert neg.tolist() == [0, 1, 2, 3] and pos.tolist() == [] and valid.tolist() == []
    # up to and with the first success (index 2), then the run of successes after it (3), not the later one (5)
    neg, pos, valid = furl.episode_labels(np.array([0, 0, 1, 1, 0, 1]), gap=2)
    assert neg.tolist() == [] and pos.tolist() == [0, 1, 2, 3] and valid.tolist() == [False, False, True, True]
    _, pos, valid = furl.episode_labels(np.array([1, 0, 1]), gap=10)
    assert pos.tolist() == [0] and valid.tolist() == [False]


def test_the_embedding_buffer_pairs_a_positive_with_the_frame_gap_steps_earlier(furl):
    dim, gap = 2, 3
    buffer = furl.EmbeddingBuffer(dim, gap=gap, max_size=12)

    def episode(k: int, n: int) -> np.ndarray:  # embedding = (episode, frame)
        return np.stack([np.array([k, j], dtype=np.float32) for j in range(n)])

    buffer.add_episode(episode(0, 5), np.zeros(5))  # failed: 5 negatives
    buffer.add_episode(episode(1, 6), np.array([0, 0, 0, 0, 1, 0]))  # 5 positives, frames 3 and 4 valid
    assert (buffer.neg_size, buffer.pos_size, buffer.valid_size) == (5, 5, 2)
    rng = np.random.default_rng(0)
    pos, neg, lag, has_neg = buffer.sample(rng, 64)
    assert has_neg and set(neg[:, 0]) == {0.0}
    assert set(pos[:, 1]) == {3.0, 4.0} and (pos[:, 0] == 1).all()
    np.testing.assert_array_equal(lag, pos - np.array([0, gap]))  # same episode, gap frames earlier
    # the ring (12 rows) wraps: episode 2's 9 positives overwrite rows 5..11 and 0..1 (episode 1's frames 0, 1)
    buffer.add_episode(episode(2, 9), np.array([0] * 8 + [1]))
    assert buffer.pos_size == 12 and buffer.pos_ptr == 2
    # episode 1's frame 3 lags on frame 0, overwritten: no longer valid; its frame 4 (lag: frame 1, also gone) neither
    pos, _, lag, _ = buffer.sample(rng, 256)
    assert set(map(tuple, pos.tolist())) == {(2.0, float(j)) for j in range(3, 9)}
    np.testing.assert_array_equal(lag, pos - np.array([0, gap]))
    restored = furl.EmbeddingBuffer.from_state(buffer.state())
    np.testing.assert_array_equal(restored.pos, buffer.pos)
    assert (restored.valid_size, restored.pos_ptr, restored.neg_size) == (buffer.valid_size, 2, 5)


# --- the learners on a fake env -----------------------------------------------------------------------------------
class FakeEnv(gym.Env):
    """8-step episodes; odd-numbered episodes succeed from their 5th step on; r_vlm = t / 8; a fixed embedding per
    (episode, step), as info_embedding=True gives it; stage_embeddings like MarvlEnv's."""

    DIM, LENGTH = 8, 8

    def __init__(self) -> None:
        self.observation_space = gym.spaces.Box(-1, 1, (3,), np.float32)
        self.action_space = gym.spaces.Box(-1, 1, (2,), np.float32)
        emb = np.random.default_rng(123).normal(size=(2, self.DIM))
        emb /= np.linalg.norm(emb, axis=1, keepdims=True)
        self.stage_embeddings = SimpleNamespace(texts=emb[:1], goals=emb[1:], baseline=emb[0])
        self.episode, self.t = -1, 0

    def _obs(self) -> np.ndarray:
        return np.array([self.t / self.LENGTH, self.episode % 2, 0.0], dtype=np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.episode, self.t = self.episode + 1, 0
        return self._obs(), {}

    def step(self, action):
        self.t += 1
        success = self.episode % 2 == 1 and self.t >= 5
        embedding = np.random.default_rng(1000 * self.episode + self.t).normal(size=self.DIM).astype(np.float32)
        info = {"is_success": success, "r_task": float(success) - 1.0, "r_vlm": self.t / self.LENGTH,
                "embedding": embedding / np.linalg.norm(embedding)}  # fmt: skip
        return self._obs(), info["r_task"], False, self.t >= self.LENGTH, info


def fake_venv():
    from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

    return VecMonitor(DummyVecEnv([FakeEnv]), info_keywords=("is_success",))


SMALL = {"batch_size": 8, "net_arch": [16, 16]}


def small_learner(cls, lib="sb3", **kwargs):  # torch agents: the same logic; sbx is the train.py test's
    return cls(fake_venv(), lib=lib, seed=0, learning_starts=4, buffer_size=200, sac=SMALL, verbose=0, **kwargs)


def test_both_agents_update_on_the_same_batch_with_their_own_rewards():
    model = small_learner(relay.Relay)
    calls = []
    original = model.train_agent

    def spy(agent, samples):
        calls.append((agent, samples))
        original(agent, samples)

    model.train_agent = spy
    rows_seen = []
    sample_rows = model.sample_rows
    model.sample_rows = lambda: rows_seen.append(sample_rows()) or rows_seen[-1]
    model.learn(12)
    assert len(calls) == 2 * (12 - 4) and len(rows_seen) == 12 - 4
    for k, rows in enumerate(rows_seen):
        (vlm_agent, vlm), (sac_agent, sac) = calls[2 * k], calls[2 * k + 1]
        assert vlm_agent is model.vlm_agent and sac_agent is model.sac_agent
        for field in ("observations", "actions", "next_observations", "dones"):
            np.testing.assert_array_equal(getattr(vlm, field).numpy(), getattr(sac, field).numpy())
        r_vlm = model.extras["r_vlm"][rows]
        np.testing.assert_allclose(sac.rewards.numpy()[:, 0], model.replay_buffer.rewards[rows, 0])
        np.testing.assert_allclose(vlm.rewards.numpy()[:, 0] - sac.rewards.numpy()[:, 0], 0.05 * r_vlm, atol=1e-6)
    assert model.vlm_agent._n_updates == model.sac_agent._n_updates == 8
    # r_vlm stored at collection: step t of an episode earned t / 8; the task reward is success - 1
    np.testing.assert_allclose(model.extras["r_vlm"][:12], [(i % 8 + 1) / 8 for i in range(12)])
    assert model.replay_buffer.rewards[:12, 0].tolist() == [-1.0] * 12  # episode 1 succeeds from its 5th step: row 12


def test_relaying_stops_at_the_episode_end_where_success_steps_reach_the_threshold():
    # episode 1 (steps 9..16) has 4 success steps: at its end (step 16) success_steps = 4 = the threshold
    model = small_learner(relay.Relay, relay={"relay_threshold": 4})
    model.learn(40)
    assert not model.schedule.active and model.success_steps == 4 + 4  # episode 3 succeeds too
    assert model.vlm_agent._n_updates == 40 - 4
    assert model.sac_agent._n_updates == 15 - 4  # steps 5..15; at step 16 the episode's end came first
    assert model.last_episode == {"vlm_steps": 8, "sac_steps": 0}


def spy_phases(model):
    seen = []
    original = model.batch_vlm_rewards

    def spy(rows):
        params = model.proj_state.params
        rewards = original(rows)
        seen.append((model._proj_log["phase"], rows, params, rewards))
        return rewards

    model.batch_vlm_rewards = spy
    return seen


def test_furl_ranks_by_goal_distance_while_no_valid_positive_exists(furl):
    model = small_learner(furl.FuRL)
    seen = spy_phases(model)
    model.learn(24)
    # a success from step 13 on, but with the gap of 10 no frame of an 8-step episode has a lagged frame
    assert [phase for phase, *_ in seen] == [0] * (24 - 4)
    assert model.embedding_buffer.neg_size == 16 and model.embedding_buffer.pos_size == 8
    assert model.embedding_buffer.valid_size == 0
    for _, rows, params, rewards in seen:  # each batch relabelled by the projection before that step's update
        expected = furl.projected_cosines(model.proj, params, model.text, model.extras["embedding"][rows])
        np.testing.assert_allclose(rewards, np.asarray(expected), atol=1e-6)
    distances = np.linalg.norm(model.extras["embedding"][:24] - model.goal, axis=1)
    np.testing.assert_allclose(model.extras["distance"][:24], distances, atol=1e-6)


def test_furl_with_a_short_gap_uses_the_lagged_loss_after_the_first_successful_episode(furl):
    model = small_learner(furl.FuRL, furl={"gap": 2})
    seen = spy_phases(model)
    model.learn(24)
    # the successful episode 1 enters the embedding buffer at its end, step 16, before that step's update
    assert [phase for phase, *_ in seen] == [0] * (15 - 4) + [1] * (24 - 15)
    assert model.embedding_buffer.pos_size == 8 and model.embedding_buffer.valid_size == 6
    assert np.isfinite(model._proj_log["loss"])


@pytest.mark.parametrize(("algo", "lib"), [("relay", "sb3"), ("furl", "sb3")])
def test_a_checkpoint_restores_agents_buffer_projection_and_counters(tmp_path, furl, algo, lib):
    cls = relay.Relay if algo == "relay" else furl.FuRL
    extra = {"furl": {"gap": 2}} if algo == "furl" else {}
    model = small_learner(cls, lib=lib, relay={"relay_threshold": 4}, **extra)
    model.learn(21)
    model.save(tmp_path / "model.zip")
    model.save_replay_buffer(tmp_path / "replay_buffer.pkl")
    loaded = cls.load(tmp_path / "model.zip", env=fake_venv())
    loaded.load_replay_buffer(tmp_path / "replay_buffer.pkl")
    assert type(loaded) is cls and loaded.lib == lib
    assert (loaded.num_timesteps, loaded.success_steps, loaded.episode_num) == (21, 4, 2)
    assert loaded.schedule == model.schedule and not loaded.schedule.active
    assert loaded.rng.bit_generator.state == model.rng.bit_generator.state
    assert list(loaded.ep_success_buffer) == [0.0, 1.0]
    assert loaded.replay_buffer.pos == 21
    np.testing.assert_array_equal(loaded.replay_buffer.observations, model.replay_buffer.observations)
    for key, column in model.extras.items():
        np.testing.assert_array_equal(loaded.extras[key], column)
    obs = np.array([[0.5, 1.0, 0.0]], dtype=np.float32)
    for name in ("vlm_agent", "sac_agent"):
        a, b = getattr(model, name), getattr(loaded, name)
        np.testing.assert_allclose(a.predict(obs, deterministic=True)[0], b.predict(obs, deterministic=True)[0])
    if algo == "furl":
        import jax

        assert loaded.furl_cfg["gap"] == 2
        leaves = jax.tree_util.tree_leaves
        for x, y in zip(leaves(model.proj_state), leaves(loaded.proj_state), strict=True):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))  # params, Adam moments, step count
        assert loaded.embedding_buffer.valid_size == model.embedding_buffer.valid_size > 0
    loaded.learn(5)  # and it goes on
    assert loaded.num_timesteps == 26


# --- train.py ---------------------------------------------------------------------------------------------------------
def load_train():
    return example("train")


def test_train_resolves_relay_defaults_and_refuses_what_they_do_not_support(capsys):
    train = load_train()
    args = train.parse_args(["--algo", "furl"])
    assert (args.reward, args.task_reward) == ("clip", "success-1")
    args = train.parse_args(["--algo", "sac"])
    assert (args.reward, args.task_reward) == ("marvl", "success")
    assert train.parse_args(["--algo", "relay", "--reward", "marvl"]).reward == "marvl"
    for argv in (["--algo", "furl", "--reward", "marvl"], ["--algo", "relay", "--reward", "sparse"],
                 ["--algo", "relay", "--n-envs", "2"], ["--algo", "furl", "--shaping", "potential"]):  # fmt: skip
        with pytest.raises(SystemExit):
            train.parse_args(argv)
    assert "--reward must be clip" in capsys.readouterr().err


def test_train_furl_pauses_at_a_checkpoint_and_resumes(tmp_path, capsys):
    train = load_train()
    argv = ["--env", "MARVL-reach-v0", "--algo", "furl", "--backbone", "tiny-random", "--image-size", "32",
            "--steps", "200", "--learning-starts", "50", "--eval-every", "100", "--out", str(tmp_path),
            "--name", "run", "--log-interval", "1000", "--threads", "0"]  # fmt: skip
    run = tmp_path / "run"
    train.main([*argv, "--pause-at", "100"])
    checkpoint = run / "checkpoint"
    assert json.loads((checkpoint / "state.json").read_text())["steps"] == 100 and not (run / "done.json").exists()
    with zipfile.ZipFile(checkpoint / "model.zip") as archive:
        assert {"vlm_agent.zip", "sac_agent.zip", "state.pkl"} <= set(archive.namelist())
        state = pickle.loads(archive.read("state.pkl"))
    assert state["algo"] == "furl" and state["num_timesteps"] == 100 and state["schedule"]["active"]
    assert state["extra"]["projection"] and state["extra"]["embedding_buffer"]["dim"] == 64
    with (checkpoint / "replay_buffer.pkl").open("rb") as f:
        column = pickle.load(f)["extras"]["embedding"]
    assert column.shape == (100, 64) and (np.abs(np.linalg.norm(column, axis=1) - 1) < 1e-4).all()
    train.main(argv)
    out = capsys.readouterr().out
    assert "resuming" in out and "from step 100" in out
    assert json.loads((run / "done.json").read_text())["steps"] == 200
    with (run / "evals.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == [0, 100, 200]
    assert not checkpoint.exists()

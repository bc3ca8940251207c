"""Relay: the baseline the paper runs in the FuRL codebase (experiments/train_relay.py of fuyw/FuRL), on SB3's API.

    python examples/train.py --env MARVL-reach-v0 --algo relay --backbone mini

Two SAC agents share one replay buffer:

- the VLM agent learns from ``r_task + rho * r_vlm``, with ``r_vlm`` the env's VLM reward stored when the
  transition was collected (``--reward clip``, the default: the cosine of the frame's and the instruction's
  embeddings, FuRL's ``VLMAgent.get_reward``); it is the policy that is evaluated;
- a plain SAC agent learns from the sparse task reward alone and acts with its sampled action plus
  ``N(0, expl_noise * max_action)``.

Within an episode control alternates between them every ``relay_freq`` steps (``relay_freq`` redrawn each
episode from ``relay_freqs``; the agent that starts flips every episode: :func:`acting_agent`). Both agents
update on the same sampled batch every step; relaying stops at the end of the episode in which the run's
cumulative success steps reach ``relay_threshold``: from then on only the VLM agent acts and learns.

The agents are SB3 / sbx ``SAC`` instances (``--lib``). Each one's own ``train(1, batch_size)`` runs the update:
the batch is drawn once from the shared buffer and handed to both through a one-batch stand-in for their
``replay_buffer`` (:class:`StagedBatch`), so "the same batch" is exact, with each agent's own rewards. The
``Relay`` object has the slice of SB3's algorithm API that ``examples/train.py`` uses (``learn`` with SB3
callbacks, ``predict``, ``save``/``load``, ``save_replay_buffer``/``load_replay_buffer``, ``set_logger``), so
evaluation, checkpoints, ``--pause-at`` and resuming are train.py's own.

Differences from FuRL's code: its SAC is its own flax implementation; here it is SB3's / sbx's (the update
order within a step is SB3's, critic then actor, where FuRL's updates the actor and temperature first, both from
the pre-update networks; SB3 bounds the log-std where FuRL's actor adds 1e-3 to a softplus std; the critic loss is
SB3's 0.5 * mean squared error per critic, FuRL's the sum of both critics' squared errors: a constant factor,
which Adam's updates do not see). Episodes time out (SB3's ``handle_timeout_termination``) where FuRL stores
``1 - terminated``: the same, as Meta-World episodes only time out. Random actions are drawn from the run's own
seeded generator, as is everything this module draws (FuRL: NumPy's global generator).
"""

from __future__ import annotations

import io
import pickle
import sys
import time
import zipfile
from collections import deque
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

# FuRL's SAC settings: configs/metaworld.py (lr, tau, gamma, batch_size, hidden_dims, start_timesteps) and
# models/sac.py, models/vlm.py (target_entropy = -act_dim / 2, log_alpha initialised at 0: alpha = 1)
FURL_SAC: dict[str, Any] = {
    "learning_rate": 1e-4,
    "tau": 0.01,
    "gamma": 0.99,
    "batch_size": 256,
    "net_arch": [256, 256],
    "learning_starts": 10_000,  # start_timesteps: random actions, no updates, until then
    "ent_coef_init": 1.0,
}
# Relay's settings: configs/metaworld.py (rho, relay_threshold, expl_noise) and experiments/train_relay.py
# (relay_freqs; the starting agent flips every episode)
RELAY: dict[str, Any] = {
    "rho": 0.05,
    "relay_freqs": (50, 100, 150, 200),
    "relay_threshold": 2500,  # cumulative success steps after which only the VLM agent acts and learns
    "expl_noise": 0.2,  # the SAC agent's action noise, times max_action
}
VLM, SAC = "vlm", "sac"


def acting_agent(ep_step: int, relay_freq: int, vlm_first: bool) -> str:
    """Who acts at step ``ep_step`` (0-based) of an episode: FuRL's ``policies[(ep_step // relay_freq) % 2]``,
    ``policies`` being ``["vlm", "sac"]`` in an episode the VLM agent starts and ``["sac", "vlm"]`` otherwise.

    Example:
        >>> [acting_agent(s, 50, True) for s in (0, 49, 50, 99, 100)]
        ['vlm', 'vlm', 'sac', 'sac', 'vlm']
    """
    first = (ep_step // relay_freq) % 2 == 0
    return VLM if first == vlm_first else SAC


@dataclass
class RelaySchedule:
    """The relay's state across episodes: this episode's ``relay_freq``, who starts it, and whether relaying is on."""

    relay_freq: int
    vlm_first: bool = True
    active: bool = True

    def agent(self, ep_step: int) -> str:
        return acting_agent(ep_step, self.relay_freq, self.vlm_first) if self.active else VLM

    def next_episode(self, rng: np.random.Generator, relay_freqs: Sequence[int]) -> None:
        """At an episode's end (FuRL's ``policies = policies[::-1]``; ``relay_freq = np.random.choice(...)``)."""
        self.vlm_first = not self.vlm_first
        self.relay_freq = int(rng.choice(np.asarray(relay_freqs)))


class StagedBatch:
    """Stands in for an agent's ``replay_buffer`` during one ``train(1, batch_size)`` call: its ``sample`` returns
    the batch drawn from the shared buffer (SB3's and sbx's SAC draw their batch through ``replay_buffer.sample``)."""

    def __init__(self, samples: Any) -> None:
        self.samples = samples

    def sample(self, batch_size: int, env: Any = None) -> Any:
        n = int(self.samples.observations.shape[0])
        if batch_size != n:
            raise RuntimeError(f"StagedBatch holds {n} transitions; the agent asked for {batch_size}")
        return self.samples


class PrefixedLogger:
    """The second agent's logger: its ``train/...`` records go to the run's logger as ``<prefix>/...``."""

    def __init__(self, logger: Any, prefix: str) -> None:
        self.logger, self.prefix = logger, prefix

    def record(self, key: str, value: Any, exclude: Any = None) -> None:
        head, _, tail = key.partition("/")
        self.logger.record(f"{self.prefix}/{tail}" if head == "train" else key, value, exclude)

    def __getattr__(self, name: str) -> Any:
        return getattr(self.logger, name)


def sac_class(lib: str) -> Any:
    if lib == "sbx":
        import sbx

        return sbx.SAC
    import stable_baselines3 as sb3

    return sb3.SAC


def make_agent(lib: str, env: Any, seed: int, sac: dict[str, Any]) -> Any:
    """One SAC with FuRL's settings; it owns no transitions (a one-row buffer): the shared buffer is the Relay's."""
    act_dim = int(np.prod(env.action_space.shape))
    return sac_class(lib)(
        "MlpPolicy",
        env,
        learning_rate=sac["learning_rate"],
        batch_size=sac["batch_size"],
        tau=sac["tau"],
        gamma=sac["gamma"],
        buffer_size=1,
        learning_starts=0,
        ent_coef=f"auto_{sac['ent_coef_init']}",
        target_entropy=-act_dim / 2,
        policy_kwargs={"net_arch": list(sac["net_arch"])},
        seed=seed,
        verbose=0,
    )


class Relay:
    """Relay on an SB3 VecEnv of one env (see the module docstring); the SB3-like API that train.py drives."""

    algo = "relay"
    AGENTS = ("vlm_agent", "sac_agent")

    def __init__(
        self,
        env: Any,
        *,
        lib: str = "sbx",
        seed: int = 0,
        learning_starts: int = FURL_SAC["learning_starts"],
        buffer_size: int = 1_000_000,
        sac: dict[str, Any] | None = None,
        relay: dict[str, Any] | None = None,
        stats_window_size: int = 100,
        verbose: int = 1,
        _agents: dict[str, Any] | None = None,
    ) -> None:
        from stable_baselines3.common.buffers import ReplayBuffer

        if env.num_envs != 1:
            raise ValueError(f"{type(self).__name__} runs one env (FuRL's loop); got a VecEnv of {env.num_envs}")
        self.env, self.lib, self.seed, self.verbose = env, lib, int(seed), verbose
        self.learning_starts, self.buffer_size = int(learning_starts), int(buffer_size)
        self.sac_cfg = {**FURL_SAC, **(sac or {})}
        self.cfg = {**RELAY, **(relay or {})}
        self.batch_size = int(self.sac_cfg["batch_size"])
        if _agents is None:
            _agents = {"vlm_agent": make_agent(lib, env, self.seed, self.sac_cfg),
                       "sac_agent": make_agent(lib, env, self.seed + 1, self.sac_cfg)}  # fmt: skip
        self.vlm_agent, self.sac_agent = _agents["vlm_agent"], _agents["sac_agent"]
        self.replay_buffer = ReplayBuffer(
            self.buffer_size, env.observation_space, env.action_space, device="cpu", n_envs=1,
            handle_timeout_termination=True,
        )  # fmt: skip
        self.extras = self.make_extras(self.buffer_size)  # per-transition columns, indexed like the buffer's rows
        self.rng = np.random.default_rng(self.seed)
        self.schedule = RelaySchedule(relay_freq=int(self.rng.choice(np.asarray(self.cfg["relay_freqs"]))))
        self.num_timesteps = 0
        self.success_steps = 0  # cumulative steps with info["is_success"] (FuRL's success_cnt)
        self.episode_num = 0
        self.ep_info_buffer: deque[dict[str, float]] = deque(maxlen=stats_window_size)
        self.ep_success_buffer: deque[float] = deque(maxlen=stats_window_size)
        self.last_episode: dict[str, int] = {"vlm_steps": 0, "sac_steps": 0}
        from stable_baselines3.common.logger import Logger

        self.set_logger(Logger(folder=None, output_formats=[]))  # silent until train.py sets its own

    # --- per-algorithm hooks (FuRL overrides them) ---------------------------------------------------------------
    def make_extras(self, size: int) -> dict[str, np.ndarray]:
        return {"r_vlm": np.zeros(size, dtype=np.float32)}

    def collect(self, row: int, info: dict[str, Any]) -> None:
        """Store what this algorithm keeps of a transition, in buffer row ``row``."""
        self.extras["r_vlm"][row] = float(info["r_vlm"])

    def on_episode_start(self) -> None:
        pass

    def on_episode_end(self) -> None:
        pass

    def relay_done(self) -> bool:
        return self.success_steps >= self.cfg["relay_threshold"]

    def batch_vlm_rewards(self, rows: np.ndarray) -> np.ndarray:
        """The VLM reward of the sampled rows: Relay's, stored at collection time."""
        return self.extras["r_vlm"][rows]

    def log_extra(self, logger: Any) -> None:
        pass

    def extra_state(self) -> dict[str, Any]:
        return {}

    def load_extra_state(self, state: dict[str, Any]) -> None:
        pass

    # --- the SB3 API train.py uses --------------------------------------------------------------------------------
    @property
    def logger(self) -> Any:
        return self._logger

    def set_logger(self, logger: Any) -> None:
        self._logger = logger
        self.vlm_agent.set_logger(logger)
        self.sac_agent.set_logger(PrefixedLogger(logger, "sac_train"))

    def get_env(self) -> Any:
        return self.env

    def predict(
        self, observation: Any, state: Any = None, episode_start: Any = None, deterministic: bool = False
    ) -> tuple[np.ndarray, Any]:
        """The VLM agent's action: the policy Relay and FuRL evaluate."""
        return self.vlm_agent.predict(observation, state, episode_start, deterministic)

    def learn(
        self,
        total_timesteps: int,
        callback: Any = None,
        log_interval: int = 4,
        reset_num_timesteps: bool = False,
        tb_log_name: str = "",
        progress_bar: bool = False,
    ) -> Relay:
        """FuRL's loop for ``total_timesteps`` more steps; SB3 callbacks as SB3 calls them (``on_step`` after each
        env step, here once its update is done too: a checkpoint at step t holds t transitions and their updates)."""
        from stable_baselines3.common.callbacks import BaseCallback, CallbackList

        if reset_num_timesteps:
            raise ValueError("Relay.learn goes on from num_timesteps (reset_num_timesteps=False)")
        if callback is None:
            callback = []
        if not isinstance(callback, BaseCallback):
            callback = CallbackList(list(callback))
        callback.init_callback(self)  # type: ignore[arg-type]
        end = self.num_timesteps + int(total_timesteps)
        self._start_time, self._steps_at_start = time.time_ns(), self.num_timesteps
        obs = self.env.reset()  # an episode cut by an interruption is lost, as in train.py's SB3 runs
        ep_step = 0
        self.on_episode_start()
        callback.on_training_start(locals(), globals())
        counts = {VLM: 0, SAC: 0}
        while self.num_timesteps < end:
            callback.on_rollout_start()
            action, buffer_action, who = self._act(obs, ep_step)
            if who is not None:
                counts[who] += 1
            new_obs, rewards, dones, infos = self.env.step(action[None])
            self.num_timesteps += 1
            info, done = infos[0], bool(dones[0])
            self.success_steps += int(bool(info.get("is_success")))
            self._store(obs, new_obs, buffer_action, info, done)
            ep_step += 1
            if done:
                self._end_episode(info, counts)
                counts, ep_step = {VLM: 0, SAC: 0}, 0
                self.on_episode_start()
            if self.num_timesteps > self.learning_starts:
                self.train_step()
            callback.update_locals(locals())
            keep_going = callback.on_step()
            callback.on_rollout_end()
            if done and log_interval and self.episode_num % log_interval == 0:
                self.dump_logs()
            obs = new_obs
            if not keep_going:
                break
        callback.on_training_end()
        return self

    # --- the loop's parts ---------------------------------------------------------------------------------------
    def _act(self, obs: np.ndarray, ep_step: int) -> tuple[np.ndarray, np.ndarray, str | None]:
        """(env action, buffer action (the policy's [-1, 1] scale), who chose it or None for a random warm-up one)."""
        space = self.env.action_space
        low, high = space.low.astype(np.float64), space.high.astype(np.float64)
        who: str | None = None
        if self.num_timesteps < self.learning_starts:  # FuRL: t <= start_timesteps (t counts from 1)
            action = self.rng.uniform(low, high)
        else:
            who = self.schedule.agent(ep_step)
            agent = self.vlm_agent if who == VLM else self.sac_agent
            action = np.asarray(agent.predict(obs, deterministic=False)[0], dtype=np.float64).reshape(-1)
            if who == SAC:
                max_action = float(high[0])
                noise = self.rng.normal(0.0, max_action * self.cfg["expl_noise"], size=action.shape)
                action = np.clip(action + noise, low, high)
        action = action.astype(np.float32)
        return action, self.vlm_agent.policy.scale_action(action[None]), who

    def _store(self, obs: np.ndarray, new_obs: np.ndarray, buffer_action: np.ndarray, info: dict, done: bool) -> None:
        next_obs = new_obs.copy()
        if done and info.get("terminal_observation") is not None:  # the VecEnv reset in the same step
            next_obs[0] = info["terminal_observation"]
        row = self.replay_buffer.pos
        self.collect(row, info)
        reward = np.array([info["r_task"]], dtype=np.float32)  # the env runs rho=0: its reward is r_task too
        self.replay_buffer.add(obs, next_obs, buffer_action, reward, np.array([done]), [info])

    def _end_episode(self, info: dict[str, Any], counts: dict[str, int]) -> None:
        self.episode_num += 1
        if "episode" in info:  # VecMonitor's
            self.ep_info_buffer.append(info["episode"])
        if info.get("is_success") is not None:  # as SB3 logs it: the episode's last step
            self.ep_success_buffer.append(float(info["is_success"]))
        self.last_episode = {"vlm_steps": counts[VLM], "sac_steps": counts[SAC]}
        self.on_episode_end()
        self.schedule.next_episode(self.rng, self.cfg["relay_freqs"])
        if self.schedule.active and self.relay_done():
            self.schedule.active = False
            if self.verbose:
                print(f"relay: stopped at step {self.num_timesteps} (the VLM agent alone from now on)", flush=True)

    def sample_rows(self) -> np.ndarray:
        upper = self.buffer_size if self.replay_buffer.full else self.replay_buffer.pos
        return self.rng.integers(0, upper, size=self.batch_size)

    def train_step(self) -> None:
        """One update of each agent on one batch; the VLM agent's rewards are ``r_task + rho * r_vlm``."""
        import torch

        rows = self.sample_rows()
        samples = self.replay_buffer._get_samples(rows)  # SB3's own row -> batch conversion (torch, CPU)
        r_vlm = np.array(self.batch_vlm_rewards(rows), dtype=np.float32).reshape(-1, 1)  # a writable copy
        vlm_rewards = samples.rewards + float(self.cfg["rho"]) * torch.from_numpy(r_vlm)
        self.train_agent(self.vlm_agent, samples._replace(rewards=vlm_rewards))
        if self.schedule.active:
            self.train_agent(self.sac_agent, samples)

    def train_agent(self, agent: Any, samples: Any) -> None:
        agent.replay_buffer = StagedBatch(samples)
        try:
            agent.train(gradient_steps=1, batch_size=self.batch_size)
        finally:
            agent.replay_buffer = None

    def dump_logs(self) -> None:
        logger = self.logger
        elapsed = max((time.time_ns() - self._start_time) / 1e9, sys.float_info.epsilon)
        logger.record("time/episodes", self.episode_num, exclude="tensorboard")
        if self.ep_info_buffer:
            logger.record("rollout/ep_rew_mean", float(np.mean([e["r"] for e in self.ep_info_buffer])))
            logger.record("rollout/ep_len_mean", float(np.mean([e["l"] for e in self.ep_info_buffer])))
        logger.record("time/fps", int((self.num_timesteps - self._steps_at_start) / elapsed))
        logger.record("time/time_elapsed", int(elapsed), exclude="tensorboard")
        logger.record("time/total_timesteps", self.num_timesteps, exclude="tensorboard")
        if self.ep_success_buffer:
            logger.record("rollout/success_rate", float(np.mean(self.ep_success_buffer)))
        logger.record("relay/active", int(self.schedule.active))
        logger.record("relay/success_steps", self.success_steps)
        logger.record("relay/vlm_steps_last_episode", self.last_episode["vlm_steps"])
        logger.record("relay/sac_steps_last_episode", self.last_episode["sac_steps"])
        self.log_extra(logger)
        logger.dump(step=self.num_timesteps)

    # --- checkpoints --------------------------------------------------------------------------------------------
    def state(self) -> dict[str, Any]:
        return {
            "algo": self.algo,
            "lib": self.lib,
            "seed": self.seed,
            "learning_starts": self.learning_starts,
            "buffer_size": self.buffer_size,
            "sac": self.sac_cfg,
            "relay": self.cfg,
            "stats_window_size": self.ep_info_buffer.maxlen,
            "num_timesteps": self.num_timesteps,
            "success_steps": self.success_steps,
            "episode_num": self.episode_num,
            "schedule": asdict(self.schedule),
            "rng": self.rng.bit_generator.state,
            "ep_info_buffer": list(self.ep_info_buffer),
            "ep_success_buffer": list(self.ep_success_buffer),
            "last_episode": self.last_episode,
            "extra": self.extra_state(),
        }

    def save(self, path: str | Path) -> None:
        """Both agents (SB3 zips) and the run's state (counters, relay schedule, generator, the subclass's own)."""
        with zipfile.ZipFile(path, "w") as archive:
            for name in self.AGENTS:
                blob = io.BytesIO()
                getattr(self, name).save(blob)
                archive.writestr(f"{name}.zip", blob.getvalue())
            archive.writestr("state.pkl", pickle.dumps(self.state(), protocol=pickle.HIGHEST_PROTOCOL))

    @classmethod
    def init_options(cls, state: dict[str, Any]) -> dict[str, Any]:
        """The constructor's options a checkpoint's state was made with (a subclass adds its own)."""
        keys = ("lib", "seed", "learning_starts", "buffer_size", "sac", "relay", "stats_window_size")
        return {key: state[key] for key in keys}

    @classmethod
    def load(cls, path: str | Path, env: Any, **_: Any) -> Relay:
        with zipfile.ZipFile(path) as archive:
            state = pickle.loads(archive.read("state.pkl"))
            if state["algo"] != cls.algo:
                raise ValueError(f"{path} is a {state['algo']} checkpoint, not {cls.algo}")
            agent_cls = sac_class(state["lib"])
            agents = {name: agent_cls.load(io.BytesIO(archive.read(f"{name}.zip")), env=env) for name in cls.AGENTS}
        model = cls(env, **cls.init_options(state), _agents=agents)
        model.num_timesteps = state["num_timesteps"]
        model.success_steps, model.episode_num = state["success_steps"], state["episode_num"]
        model.schedule = RelaySchedule(**state["schedule"])
        model.rng.bit_generator.state = state["rng"]
        model.ep_info_buffer.extend(state["ep_info_buffer"])
        model.ep_success_buffer.extend(state["ep_success_buffer"])
        model.last_episode = state["last_episode"]
        model.load_extra_state(state["extra"])
        return model

    def save_replay_buffer(self, path: str | Path) -> None:
        """SB3's buffer and the per-transition columns (their filled rows)."""
        filled = self.buffer_size if self.replay_buffer.full else self.replay_buffer.pos
        data = {"buffer": self.replay_buffer, "extras": {k: v[:filled] for k, v in self.extras.items()}}
        with open(path, "wb") as f:
            pickle.dump(data, f, protocol=pickle.HIGHEST_PROTOCOL)

    def load_replay_buffer(self, path: str | Path) -> None:
        from stable_baselines3.common.utils import get_device

        with open(path, "rb") as f:
            data = pickle.load(f)
        self.replay_buffer = data["buffer"]
        self.replay_buffer.device = get_device("cpu")
        for key, column in data["extras"].items():
            self.extras[key][: len(column)] = column

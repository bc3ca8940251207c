"""Train PPO or SAC on a MARVL id with Ray RLlib (new API stack), N env runners x M envs each.

    pip install "marvl-envs[metaworld,mini]" "ray[rllib]"
    python examples/rllib_train.py --algo sac --env MARVL-reach-v0 --runners 2 --envs-per-runner 2 --iterations 100
    python examples/rllib_train.py --algo ppo --env MARVL-reach-v0 --runners 4 --envs-per-runner 4 --iterations 50

- Each env runner is a Ray actor holding MARVL's batched vector env (``gym_env_vectorize_mode=
  "vector_entry_point"``): the simulators, their renders and one encoder per runner. The learner runs in
  this process (``--learner-gpus 1`` puts it on a GPU; ``--gpus-per-runner 0.25`` places each runner's
  encoder on a GPU share, since Ray hides the GPUs from actors that reserve none).
- SAC uses the paper's settings where RLlib has them (Appendix B): lr 3e-4 for actor, critics and alpha,
  batch 256, tau 0.005, gamma 0.99, (256, 256) networks, target entropy -act_dim/2, a uniform replay buffer,
  ``--learning-starts`` steps before the first update (10k; RLlib samples them from the initial policy,
  not uniformly at random as the paper does), and one update per sampled env step (``--updates-per-step``).
- Every iteration's success rate (training episodes, stochastic policy) and reward diagnostics come from
  ``marvl_envs.rllib.MarvlMetricsCallback`` (``marvl/success_rate``, ``marvl/r_vlm``, ``marvl/stage``,
  ``marvl/theta``, ``marvl/calibrating``); ``--out DIR`` writes them per iteration to ``DIR/metrics.jsonl``
  and the final checkpoint to ``DIR/checkpoint``.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # runnable from a source checkout

# the paper's SAC settings (Appendix B, Table "Hyperparameters for MARVL and Baselines")
PAPER_SAC = {"lr": 3e-4, "batch_size": 256, "tau": 0.005, "gamma": 0.99, "learning_starts": 10_000}
NET = [256, 256]
# what the progress bar and metrics.jsonl show, from result["env_runners"]
SHOWN = {
    "return": "episode_return_mean",
    "success": "marvl/success_rate",
    "r_vlm": "marvl/r_vlm",
    "stage": "marvl/stage",
    "theta": "marvl/theta",
    "calib": "marvl/calibrating",
}


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="MARVL-reach-v0", help="a MARVL id (marvl_envs.ENV_IDS)")
    parser.add_argument("--algo", choices=("ppo", "sac"), default="sac")
    parser.add_argument("--runners", type=int, default=2, help="env runners (Ray actors), 0: sample in this process")
    parser.add_argument("--envs-per-runner", type=int, default=2)
    parser.add_argument("--iterations", type=int, default=10, help="algo.train() calls")
    parser.add_argument("--reward", default="marvl")
    parser.add_argument("--backbone", default="mini")
    parser.add_argument("--image-size", type=int, help="square frame side (default: the env's 'auto')")
    parser.add_argument("--calibration", help="a `marvl calibrate` file or 'auto' (default: online, per runner)")
    parser.add_argument("--max-episode-steps", type=int, help="cap the id's episode length")
    parser.add_argument("--learning-starts", type=int, default=PAPER_SAC["learning_starts"], help="SAC")
    parser.add_argument(
        "--updates-per-step", type=float, default=1.0, help="SAC: updates of 256 per sampled env step (paper: 1)"
    )
    parser.add_argument("--train-batch", type=int, help="PPO: env steps per iteration (default: RLlib's 4000)")
    parser.add_argument(
        "--rollout-fragment",
        type=int,
        help="env steps per sub-env per sample call (default RLlib's 'auto': SAC 1, PPO batch / (runners x envs))",
    )
    parser.add_argument("--sample-timeout", type=float, default=600.0, help="sample_timeout_s (s, RLlib's: 60)")
    parser.add_argument("--gpus-per-runner", type=float, default=0.0, help="num_gpus_per_env_runner")
    parser.add_argument("--learner-gpus", type=float, default=0.0, help="num_gpus_per_learner")
    parser.add_argument("--num-cpus", type=int, help="CPUs of the local Ray instance (default: all)")
    parser.add_argument("--address", help="an existing Ray cluster to join, e.g. 'auto' (default: start a local one)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, help="write metrics.jsonl and the final checkpoint here")
    args = parser.parse_args(argv)
    if args.runners < 0:
        parser.error("--runners must be >= 0")
    if args.updates_per_step <= 0:
        parser.error("--updates-per-step must be > 0")
    for flag in ("envs_per_runner", "iterations"):
        if getattr(args, flag) < 1:
            parser.error(f"--{flag.replace('_', '-')} must be >= 1")
    import marvl_envs

    if args.env not in marvl_envs.ENV_IDS:
        from marvl_envs.errors import closest_first

        closest = ", ".join(closest_first(args.env, marvl_envs.ENV_IDS)[:5])
        parser.error(f"--env {args.env!r} is not a MARVL id; the closest ones: {closest} (`marvl list --ids`)")
    return args


def env_config(args: argparse.Namespace) -> dict[str, Any]:
    """The ``gym.make`` options every env runner passes to ``gym.make_vec``."""
    options: dict[str, Any] = {"reward": args.reward, "backbone": args.backbone}
    if args.image_size is not None:
        options["image_size"] = args.image_size
    if args.calibration is not None:
        options["calibration"] = args.calibration
    if args.max_episode_steps is not None:
        options["max_episode_steps"] = args.max_episode_steps
    return options


def action_dim(env_id: str) -> int:
    import gymnasium as gym

    env = gym.make(env_id, reward="sparse")  # no encoder: only the action space is needed here
    try:
        return int(env.action_space.shape[0])
    finally:
        env.close()


def build_config(args: argparse.Namespace) -> Any:
    """The RLlib AlgorithmConfig for ``args`` (not built yet)."""
    from ray.rllib.algorithms.ppo import PPOConfig
    from ray.rllib.algorithms.sac import SACConfig
    from ray.rllib.core.rl_module.default_model_config import DefaultModelConfig

    from marvl_envs.rllib import MarvlMetricsCallback

    config = SACConfig() if args.algo == "sac" else PPOConfig()
    config = (
        # "marvl_envs:" makes each runner process import marvl_envs, which registers the ids
        config.environment(f"marvl_envs:{args.env}", env_config=env_config(args))
        .env_runners(
            num_env_runners=args.runners,
            num_envs_per_env_runner=args.envs_per_runner,
            gym_env_vectorize_mode="vector_entry_point",  # MARVL's vector env: one encoder forward per step
            num_gpus_per_env_runner=args.gpus_per_runner,
            # rendered envs on a CPU: a runner's share of a PPO batch can take minutes, and RLlib drops
            # samples that take longer than this (60 s by default)
            sample_timeout_s=args.sample_timeout,
            rollout_fragment_length=args.rollout_fragment or "auto",
        )
        .learners(num_gpus_per_learner=args.learner_gpus)
        .rl_module(model_config=DefaultModelConfig(fcnet_hiddens=NET))
        .callbacks(MarvlMetricsCallback)
        .debugging(seed=args.seed)
    )
    if args.algo == "ppo":
        if args.train_batch is not None:
            config = config.training(
                train_batch_size_per_learner=args.train_batch, minibatch_size=min(128, args.train_batch)
            )
        return config
    batch = PAPER_SAC["batch_size"]
    # RLlib sets the update ratio as replayed / sampled steps but counts the local runner among the
    # samplers (it samples nothing when there are remote ones), so the ratio is scaled by N / (N + 1)
    # to give --updates-per-step updates of `batch` per sampled env step (the paper: 1)
    samplers = max(args.runners, 1)
    intensity = batch * args.updates_per_step * samplers / (args.runners + 1)
    return config.training(
        actor_lr=PAPER_SAC["lr"],
        critic_lr=PAPER_SAC["lr"],
        alpha_lr=PAPER_SAC["lr"],
        train_batch_size_per_learner=batch,
        tau=PAPER_SAC["tau"],
        gamma=PAPER_SAC["gamma"],
        target_entropy=-action_dim(args.env) / 2,
        num_steps_sampled_before_learning_starts=args.learning_starts,
        replay_buffer_config={"type": "EpisodeReplayBuffer", "capacity": 1_000_000},  # uniform, as the paper's
        training_intensity=intensity,
    )


def scalars(result: dict[str, Any]) -> dict[str, float]:
    runners = result.get("env_runners", {})
    row = {"iteration": result["training_iteration"], "env_steps": runners.get("num_env_steps_sampled_lifetime", 0)}
    row.update({name: float(runners[key]) for name, key in SHOWN.items() if key in runners})
    return row


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    import ray
    from tqdm import tqdm

    config = build_config(args)
    ray.init(address=args.address, num_cpus=args.num_cpus, include_dashboard=False)
    try:
        algo = config.build_algo()
        log = None
        try:
            if args.out is not None:
                args.out.mkdir(parents=True, exist_ok=True)
                log = (args.out / "metrics.jsonl").open("a", encoding="utf-8")
            with tqdm(range(args.iterations), desc=f"{args.algo} {args.env}", unit="it") as bar:
                for _ in bar:
                    row = scalars(algo.train())
                    bar.set_postfix({k: f"{v:.3g}" for k, v in row.items() if k != "iteration"})
                    if log is not None:
                        log.write(json.dumps(row) + "\n")
                        log.flush()
            if args.out is not None:
                print(f"checkpoint: {algo.save_to_path(str((args.out / 'checkpoint').resolve()))}")
        finally:
            if log is not None:
                log.close()
            algo.stop()
    finally:
        ray.shutdown()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

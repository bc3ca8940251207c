"""Env steps/s of RLlib env runners on a MARVL id: 1 runner vs 2, side by side in one run.

    pip install "marvl-envs[metaworld,mini]" "ray[rllib]"
    python bench/bench_rllib_runners.py --env MARVL-reach-v0 --envs-per-runner 2 --steps 200 --rounds 3

Both configurations are built once (PPO's env runners, MARVL's batched vector env in each, backbone
``mini``, the default MARVL reward and frame size) and then sampled in alternating rounds, so both see the
same machine load; each round every runner samples ``--steps`` env steps with its policy (what a training
iteration's sampling does, without the update). Throughput = all runners' steps / wall time of the round.
Ray's local instance gets 3 logical CPUs so that the 1-runner and 2-runner groups exist at once; only the
group being sampled does any work.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # runnable from a source checkout


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="MARVL-reach-v0")
    parser.add_argument("--backbone", default="mini")
    parser.add_argument("--envs-per-runner", type=int, default=2)
    parser.add_argument("--steps", type=int, default=200, help="env steps per runner per round")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--warmup", type=int, default=20, help="env steps per runner before timing")
    args = parser.parse_args(argv)
    for flag in ("envs_per_runner", "steps", "rounds"):
        if getattr(args, flag) < 1:
            parser.error(f"--{flag.replace('_', '-')} must be >= 1")
    return args


def build(args: argparse.Namespace, runners: int) -> Any:
    from ray.rllib.algorithms.ppo import PPOConfig

    config = (
        PPOConfig()
        .environment(f"marvl_envs:{args.env}", env_config={"backbone": args.backbone})
        .env_runners(
            num_env_runners=runners,
            num_envs_per_env_runner=args.envs_per_runner,
            gym_env_vectorize_mode="vector_entry_point",
        )
    )
    return config.build_algo()


def sample_round(algo: Any, steps: int) -> tuple[int, float]:
    """All runners sample ``steps`` env steps each, in parallel; returns (steps sampled, seconds)."""

    def sample(runner: Any) -> int:
        episodes = runner.sample(num_timesteps=steps, explore=True)
        return sum(len(e) for e in episodes)

    start = time.perf_counter()
    counts = algo.env_runner_group.foreach_env_runner(sample, local_env_runner=False)
    return sum(counts), time.perf_counter() - start


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    import ray

    load_start = os.getloadavg()
    ray.init(address="local", num_cpus=3, include_dashboard=False, log_to_driver=False)
    try:
        algos = {n: build(args, n) for n in (1, 2)}
        try:
            for algo in algos.values():
                sample_round(algo, args.warmup)
            rates: dict[int, list[float]] = {n: [] for n in algos}
            for round_index in range(args.rounds):
                for n, algo in algos.items():
                    count, seconds = sample_round(algo, args.steps)
                    rates[n].append(count / seconds)
                    print(
                        f"round {round_index + 1}: {n} runner(s) x {args.envs_per_runner} envs: "
                        f"{count} steps in {seconds:.1f} s = {count / seconds:.1f} steps/s",
                        flush=True,
                    )
        finally:
            for algo in algos.values():
                algo.stop()
    finally:
        ray.shutdown()
    median = {n: statistics.median(r) for n, r in rates.items()}
    print(
        f"\n{args.env}, backbone {args.backbone}, {args.envs_per_runner} envs per runner, {os.cpu_count()} CPUs, "
        f"load average {load_start[0]:.1f} at the start, {os.getloadavg()[0]:.1f} at the end"
    )
    for n in median:
        print(f"{n} runner(s): median {median[n]:.1f} env steps/s  (rounds: {', '.join(f'{r:.1f}' for r in rates[n])})")
    print(f"2 runners / 1 runner: {median[2] / median[1]:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

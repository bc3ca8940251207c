"""Soak check (not a test): memory stays flat over a long run and over many make/close cycles.

    python bench/soak.py [--steps 20000] [--cycles 100] [--env MARVL-drawer-open-v0] [--backbone mini]

1. One env with the VLM reward steps ``--steps`` random actions (episodes reset as they end); the
   resident set size (RSS) is sampled every 1000 steps. Growth after the first sample (the encoder, the
   renderer and the text cache are built by then) is what a leak would show.
2. ``--cycles`` times: ``gym.make`` + reset + 5 steps + ``close()``; RSS after each cycle.
Prints both series and the growth, and exits 1 if either grows by more than ``--tolerance-mib``.
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time


def rss_mib() -> float:
    """Current resident set size (Linux /proc), MiB; peak RSS elsewhere."""
    try:
        with open(f"/proc/{os.getpid()}/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except OSError:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", default="MARVL-drawer-open-v0")
    parser.add_argument("--backbone", default="mini")
    parser.add_argument("--steps", type=int, default=20_000)
    parser.add_argument("--cycles", type=int, default=100)
    parser.add_argument("--tolerance-mib", type=float, default=50.0)
    args = parser.parse_args()

    import gymnasium as gym
    from tqdm.auto import tqdm

    import marvl_envs  # noqa: F401

    options = {"backbone": args.backbone, "calibration_steps": 100}
    env = gym.make(args.env, **options)
    env.action_space.seed(0)
    env.reset(seed=0)
    series = []
    t0 = time.perf_counter()
    for step in tqdm(range(1, args.steps + 1), desc="soak steps", unit="step"):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
        if step % 1000 == 0:
            series.append(round(rss_mib(), 1))
    env.close()
    step_growth = series[-1] - series[0] if series else 0.0
    print(f"{args.steps} steps in {time.perf_counter() - t0:.0f} s; RSS every 1000 steps (MiB): {series}")
    print(f"RSS growth after the first 1000 steps: {step_growth:+.1f} MiB")

    cycles = []
    for _ in tqdm(range(args.cycles), desc="make/close", unit="cycle"):
        env = gym.make(args.env, **options)
        env.reset(seed=1)
        for _ in range(5):
            env.step(env.action_space.sample())
        env.close()
        cycles.append(round(rss_mib(), 1))
    # the first cycles still fill allocator pools; compare the last one with the tenth
    base = cycles[min(9, len(cycles) - 1)] if cycles else 0.0
    cycle_growth = cycles[-1] - base if cycles else 0.0
    print(f"RSS after each of {args.cycles} make/close cycles (MiB): first {cycles[:3]}, last {cycles[-3:]}")
    print(f"RSS growth from cycle 10 to cycle {args.cycles}: {cycle_growth:+.1f} MiB")
    bad = [name for name, growth in (("steps", step_growth), ("cycles", cycle_growth)) if growth > args.tolerance_mib]
    if bad:
        print(f"FAIL: RSS grew by more than {args.tolerance_mib} MiB over {', '.join(bad)}")
        sys.exit(1)
    print(f"OK: growth within {args.tolerance_mib} MiB")


if __name__ == "__main__":
    main()

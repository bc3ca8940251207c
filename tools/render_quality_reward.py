"""What render quality does to the reward: the same oracle rollout rendered at each quality.

    python tools/render_quality_reward.py [--backbone mini] [--tasks drawer-open push] [--seed 100]

For each task and quality it prints ms/frame, the mean |r_clip - r_clip(full)| along the rollout, and
Spearman(r_clip, step) — the numbers behind the README's choice of the default render quality.
"""

from __future__ import annotations

import argparse
import time
from typing import cast

import gymnasium as gym
import numpy as np
from scipy.stats import spearmanr

import marvl_envs  # noqa: F401
from marvl_envs.env import MarvlEnv

QUALITIES = ("full", "no-msaa", "fast", "decimated")


def rollout(task: str, quality: str, backbone: str, seed: int) -> tuple[np.ndarray, float]:
    env = gym.make(f"MARVL-{task}-v0", reward="clip", backbone=backbone, render_quality=quality)
    base = cast(MarvlEnv, env.unwrapped)
    env.reset(seed=seed)
    oracle = base.sim.make_oracle()
    rewards, render_s = [], []
    for _ in range(base.max_episode_steps):
        _, _, _, _, info = env.step(oracle())
        rewards.append(info["r_vlm"])
        t = time.perf_counter()
        base.sim.render()
        render_s.append(time.perf_counter() - t)
        if info["is_success"]:
            break
    env.close()
    return np.array(rewards), float(np.median(render_s) * 1000)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--backbone", default="mini")
    parser.add_argument("--tasks", nargs="+", default=["drawer-open", "push", "button-press-topdown"])
    parser.add_argument("--seed", type=int, default=100)
    args = parser.parse_args()
    print("| task | quality | render ms/frame | mean abs(r - r_full) | Spearman(r, step) |")
    print("|---|---|---|---|---|")
    for task in args.tasks:
        curves = {q: rollout(task, q, args.backbone, args.seed) for q in QUALITIES}
        full = curves["full"][0]
        for q, (r, ms) in curves.items():
            n = min(len(r), len(full))
            rho = spearmanr(r, np.arange(len(r))).statistic
            print(f"| {task} | {q} | {ms:.1f} | {np.abs(r[:n] - full[:n]).mean():.4f} | {rho:+.2f} |")


if __name__ == "__main__":
    main()

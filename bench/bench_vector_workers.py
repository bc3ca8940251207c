"""Render workers vs the in-process vector env, side by side in one run (not a test).

    python bench/bench_vector_workers.py [--backbones mini openclip:ViT-B-32@random] [--num-envs 8]
        [--workers 2] [--size 224] [--steps 20] [--rounds 3]

For each backbone it builds ``gym.make_vec(id, num_envs=N)`` (``num_workers=0``) and the same with
``num_workers=W``, then alternates rounds of steps between the two (so machine load hits both alike)
and prints vector steps/s, the ratio, and where a step's time goes (ms per vector step):
sim (backend step), render, transfer (pipes, pickling, shared-memory copies, waiting on the slower
worker), encode (one batched forward, main process), reward (the reward pipeline and infos) and
other (the rest of step()). With workers, sim and render are those of the slowest worker in each step.
``--render-threads-variant`` adds a third env: workers with llvmpipe capped at cores/W threads each
(``LP_NUM_THREADS``) instead of its default of one per core in every worker, to see whether a cap pays.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from collections.abc import Callable
from typing import Any

import numpy as np

ENV_ID = "MARVL-drawer-open-v0"
STAGES = ("sim", "render", "transfer", "encode", "reward", "other")


def cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def timed_method(fn: Callable[..., Any], totals: dict[str, float], stage: str) -> Callable[..., Any]:
    def wrapper(*args: Any, **kwargs: Any) -> Any:
        start = time.perf_counter()
        try:
            return fn(*args, **kwargs)
        finally:
            totals[stage] += time.perf_counter() - start

    return wrapper


class Measured:
    """One vector env, its steps timed and its stage split read before/after each round."""

    def __init__(self, name: str, envs: Any) -> None:
        self.name, self.envs = name, envs.unwrapped
        self.local = {"sim": 0.0, "render": 0.0}  # in-process sub-envs: their adapters are timed here
        if not hasattr(self.envs, "pool"):
            for env in self.envs.envs:
                env.sim.step = timed_method(env.sim.step, self.local, "sim")
                env.sim.render = timed_method(env.sim.render, self.local, "render")
        self.wall, self.steps = 0.0, 0
        self.split = dict.fromkeys(STAGES, 0.0)

    def snapshot(self) -> dict[str, float]:
        split = self.envs.stage_split
        if hasattr(self.envs, "pool"):
            return {k: split.get(k, 0.0) for k in ("sim", "render", "transfer", "encode", "reward")}
        # in-process: "simulate" is sim + render + step_simulation's own bookkeeping (counted as other)
        return {**self.local, "transfer": 0.0, "encode": split.get("encode", 0.0), "reward": split.get("reward", 0.0)}

    def run(self, actions: list[np.ndarray]) -> None:
        before = self.snapshot()
        start = time.perf_counter()
        for action in actions:
            self.envs.step(action)
        wall = time.perf_counter() - start
        after = self.snapshot()
        self.wall, self.steps = self.wall + wall, self.steps + len(actions)
        stages = {k: after[k] - before[k] for k in before}
        for k, v in stages.items():
            self.split[k] += v
        self.split["other"] += wall - sum(stages.values())

    def row(self) -> str:
        ms = {k: 1000 * v / self.steps for k, v in self.split.items()}
        return f"{self.name:<14} {self.steps / self.wall:8.2f} " + " ".join(f"{ms[k]:9.1f}" for k in STAGES)


def compare(backbone: str, args: argparse.Namespace) -> float:
    import gymnasium as gym

    import marvl_envs  # noqa: F401 - registers the ids

    options = dict(num_envs=args.num_envs, backbone=backbone, image_size=(args.size, args.size), device="cpu")
    start = time.perf_counter()
    local = gym.make_vec(ENV_ID, **options)
    built_local = time.perf_counter() - start
    start = time.perf_counter()
    workers = gym.make_vec(ENV_ID, num_workers=args.workers, **options)
    built_workers = time.perf_counter() - start
    variants = []
    if args.render_threads_variant:
        saved = os.environ.get("LP_NUM_THREADS")
        share = max(1, (os.cpu_count() or 1) // args.workers)
        os.environ["LP_NUM_THREADS"] = str(share)  # read when the pool starts its workers
        try:
            variants.append(gym.make_vec(ENV_ID, num_workers=args.workers, **options))
        finally:
            if saved is None:
                del os.environ["LP_NUM_THREADS"]
            else:
                os.environ["LP_NUM_THREADS"] = saved
    rng = np.random.default_rng(0)
    try:
        runs = [Measured("num_workers=0", local), Measured(f"num_workers={args.workers}", workers)]
        share = max(1, (os.cpu_count() or 1) // args.workers)
        runs += [Measured(f"W={args.workers},LP={share}", v) for v in variants]
        for run in runs:
            run.envs.reset(seed=0)
            for _ in range(2):  # warm-up: first renders make the GL contexts
                run.envs.step(np.zeros((args.num_envs, 4), dtype=np.float32))
        for _ in range(args.rounds):
            actions = [rng.uniform(-1, 1, size=(args.num_envs, 4)).astype(np.float32) for _ in range(args.steps)]
            for run in runs:
                run.run(actions)
        print(f"\nbackbone {backbone}, {args.num_envs} envs, {args.size} px, {args.rounds} x {args.steps} steps each")
        print(f"build: num_workers=0 {built_local:.1f} s, num_workers={args.workers} {built_workers:.1f} s")
        print(f"{'':<14} {'steps/s':>8} " + " ".join(f"{k + ' ms':>9}" for k in STAGES))
        for run in runs:
            print(run.row())
        ratio = (runs[1].steps / runs[1].wall) / (runs[0].steps / runs[0].wall)
        print(f"ratio num_workers={args.workers} / num_workers=0: {ratio:.2f}x (env-steps/s x{args.num_envs})")
        # Amdahl: only sim + render run in the workers; encode and reward stay serial in this process
        parallel = (runs[0].split["sim"] + runs[0].split["render"]) / runs[0].wall
        ceiling = 1 / (1 - parallel + parallel / args.workers)
        print(
            f"sim + render are {100 * parallel:.0f}% of a num_workers=0 step: "
            f"ceiling {ceiling:.2f}x with {args.workers} free cores"
        )
        for run in runs[2:]:
            print(f"ratio {run.name} / num_workers=0: {(run.steps / run.wall) / (runs[0].steps / runs[0].wall):.2f}x")
        return ratio
    finally:
        for envs in (local, workers, *variants):
            envs.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--backbones", nargs="+", default=["mini"])
    parser.add_argument("--num-envs", type=int, default=8)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--size", type=int, default=224)
    parser.add_argument("--steps", type=int, default=20, help="steps per round")
    parser.add_argument("--rounds", type=int, default=3, help="rounds, alternating between the envs")
    parser.add_argument("--render-threads-variant", action="store_true", help="also workers with llvmpipe capped")
    args = parser.parse_args()
    print(f"machine: {cpu_name()}, {platform.machine()}, {os.cpu_count()} CPUs; load average {os.getloadavg()}")
    ratios = {backbone: compare(backbone, args) for backbone in args.backbones}
    print(f"\nload average after: {os.getloadavg()}")
    print("ratios: " + ", ".join(f"{b} {r:.2f}x" for b, r in ratios.items()))


if __name__ == "__main__":
    main()

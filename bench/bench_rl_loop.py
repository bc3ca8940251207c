"""Steps/s of the whole RL loop (env + reward + SAC update), configurations side by side in one run (not a test).

    python bench/bench_rl_loop.py [--steps 300] [--envs MARVL-reach-v0 MARVL-panda-push-v0]

For every env id, each configuration runs in a fresh process (thread pools are fixed at import):
- ``sb3-224``:       SB3 SAC (torch), frames rendered at 224 px, every pool at its default size (the old loop);
- ``sbx-auto``:      sbx SAC (JAX), the default frame size (``image_size="auto"``), default pools;
- ``sbx-auto-1t``:   the same with every pool capped at one thread (``marvl_envs.threads.limit_threads(1)``),
  i.e. what ``examples/rl_comparison.py`` runs, two such runs side by side on two cores;
- ``sbx-decimated-1t``: the same with ``render_quality="decimated"`` (render-only simplified meshes; MuJoCo
  suites only, so it is skipped for Panda ids).
``--pairs`` (default: the two ``-1t`` configurations) also runs each of those as two processes at once
(seeds 0 and 1), the way the RL grid uses the machine: the row's steps/s is the sum of the two, i.e. the
training throughput of the whole CPU, against one ``sb3-224`` run that has every core to its thread pools.
Each process times ``--steps`` learner steps after the warm-up (paper SAC settings, one update per
step), then the parts alone on the same env: sim step, render, encode (batch 1), reward pipeline,
one SAC update. Backbone ``mini``. Ratios matter; absolute numbers move with the machine's load.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = {
    "sb3-224": {"lib": "sb3", "image_size": 224, "threads": None},
    "sbx-auto": {"lib": "sbx", "image_size": None, "threads": None},
    "sbx-auto-1t": {"lib": "sbx", "image_size": None, "threads": 1},
    "sbx-decimated-1t": {"lib": "sbx", "image_size": None, "threads": 1, "render_quality": "decimated"},
}
MUJOCO_ONLY = {"render_quality"}  # options only backends with MuJoCo render qualities have (the table says which)
WARMUP = 300  # random steps before updates start (the replay buffer needs a batch of 256)


def one(env_id: str, config: str, steps: int, seed: int = 0) -> dict[str, Any]:
    cfg = CONFIGS[config]
    if cfg["threads"]:
        from marvl_envs.threads import limit_threads

        limit_threads(cfg["threads"])
    sys.path.insert(0, str(ROOT / "examples"))
    import numpy as np
    from bench_throughput import timed  # this script's folder is on sys.path
    from stable_baselines3.common.callbacks import BaseCallback
    from train import NET, PAPER, algorithm_class

    from marvl_envs.sb3 import make_sb3_vec_env

    options: dict[str, Any] = {"reward": "marvl", "backbone": "mini", "calibration_steps": 50}
    if cfg["image_size"]:
        options["image_size"] = (cfg["image_size"], cfg["image_size"])
    if cfg.get("render_quality"):
        options["render_quality"] = cfg["render_quality"]
    venv = make_sb3_vec_env(env_id, n_envs=1, seed=seed, **options)
    act_dim = venv.action_space.shape[0]
    model = algorithm_class(cfg["lib"], "sac")(
        "MlpPolicy", venv, learning_rate=PAPER["learning_rate"], batch_size=PAPER["batch_size"], tau=PAPER["tau"],
        gamma=PAPER["gamma"], learning_starts=WARMUP, buffer_size=10_000, policy_kwargs={"net_arch": NET},
        target_entropy=-act_dim / 2, seed=seed, verbose=0,
    )  # fmt: skip

    class Clock(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.t_start: float | None = None

        def _on_step(self) -> bool:
            if self.num_timesteps == WARMUP + 20:  # past the first updates (JIT compilation in sbx)
                self.t_start = time.perf_counter()
            return True

    clock = Clock()
    model.learn(WARMUP + 20 + steps, callback=clock)
    assert clock.t_start is not None
    loop_s = (time.perf_counter() - clock.t_start) / steps

    env = venv.envs[0] if hasattr(venv, "envs") else venv.venv.envs[0]
    env = env.unwrapped
    action = np.zeros(act_dim, np.float32)
    env.reset(seed=1)
    frame = env.sim.render()
    emb = env.reward_model.encode([frame])[0]
    parts = {
        "sim": timed(lambda: env.sim.step(action), 100),
        "render": timed(env.sim.render, 50),
        "encode": timed(lambda: env.reward_model.encode([frame]), 50),
        "reward": timed(lambda: env.reward_model.step(emb), 100),
        "learner": timed(lambda: model.train(gradient_steps=1, batch_size=PAPER["batch_size"]), 50),
    }
    venv.close()
    return {
        "env": env_id,
        "config": config,
        "image_size": list(env.image_size),
        "loop_ms": 1000 * loop_s,
        "steps_per_s": 1 / loop_s,
        "parts_ms": {k: 1000 * v for k, v in parts.items()},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=300, help="timed learner steps per configuration")
    parser.add_argument("--envs", nargs="+", default=["MARVL-reach-v0", "MARVL-panda-push-v0"])
    parser.add_argument("--configs", nargs="+", default=list(CONFIGS), choices=list(CONFIGS))
    parser.add_argument(
        "--pairs", nargs="*", default=["sbx-auto-1t", "sbx-decimated-1t"], choices=list(CONFIGS),
        help="configurations also run as two processes at once (the whole CPU's throughput)",
    )  # fmt: skip
    parser.add_argument("--one", nargs=3, metavar=("ENV", "CONFIG", "SEED"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.one:
        print("RESULT " + json.dumps(one(args.one[0], args.one[1], args.steps, int(args.one[2]))), flush=True)
        return
    import marvl_envs  # noqa: F401  (registers the ids; torch-free: the timed children import the rest)
    from marvl_envs import catalog
    from marvl_envs.backends import backend

    load = os.getloadavg()[0]
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs; load average at start {load:.1f}")
    results = []
    runs = [(config, 1) for config in args.configs] + [(config, 2) for config in args.pairs]
    for env_id in args.envs:
        for config, copies in runs:
            label = config if copies == 1 else f"{config} x2"
            if MUJOCO_ONLY & set(CONFIGS[config]) and not backend(catalog.id_backend(env_id)).render_qualities:
                print(f"{env_id:22s} {label:20s} skipped (a MuJoCo-only option)", flush=True)
                continue
            # stderr (progress bars, warnings) goes to files: a full pipe would stall the run not yet read
            done = []
            with contextlib.ExitStack() as stack:
                logs = [stack.enter_context(tempfile.TemporaryFile("w+")) for _ in range(copies)]
                procs = [
                    subprocess.Popen(
                        [sys.executable, __file__, "--one", env_id, config, str(seed), "--steps", str(args.steps)],
                        stdout=subprocess.PIPE,
                        stderr=logs[seed],
                        text=True,
                        cwd=ROOT,
                    )
                    for seed in range(copies)
                ]
                for proc, log in zip(procs, logs, strict=True):
                    stdout, _ = proc.communicate()
                    line = [x for x in stdout.splitlines() if x.startswith("RESULT ")]
                    if proc.returncode != 0 or not line:
                        log.seek(0)
                        raise SystemExit(f"{env_id} {label} failed:\n{log.read()[-3000:]}")
                    done.append(json.loads(line[0][len("RESULT ") :]))
            r = {**done[0], "config": label, "steps_per_s": sum(d["steps_per_s"] for d in done)}
            results.append(r)
            print(f"{env_id:22s} {label:20s} {r['steps_per_s']:6.1f} steps/s ({r['loop_ms']:.1f} ms/step"
                  + (", each of two)" if copies == 2 else ")"), flush=True)  # fmt: skip
    print("\n(x2 rows: steps/s summed over two runs at once; the parts are the first run's)")
    print("| env | configuration | frame | steps/s | vs sb3-224 | sim | render | encode | reward | learner (ms) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in results:
        base = next(b for b in results if b["env"] == r["env"] and b["config"] == "sb3-224")
        p = r["parts_ms"]
        print(f"| {r['env']} | {r['config']} | {r['image_size'][0]} px | {r['steps_per_s']:.1f} | "
              f"{r['steps_per_s'] / base['steps_per_s']:.2f}x | {p['sim']:.2f} | {p['render']:.1f} | "
              f"{p['encode']:.1f} | {p['reward']:.2f} | {p['learner']:.1f} |")  # fmt: skip
    print(f"\nload average at end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()

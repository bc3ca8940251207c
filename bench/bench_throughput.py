"""Throughput and memory of MARVL envs, measured side by side in one run (not a test).

    python bench/bench_throughput.py [--backbone openclip:ViT-B-32@random] [--steps 40] [--num-envs 8]

Prints four figures:
1. single env steps/s vs the floor = bare backend step + bare render + bare encoder forward of one frame;
2. N-env batched vector env steps/s vs what a user writes by hand: raw Meta-World with its default
   render (``env.render()``, full quality) and one fp32 encoder forward per env per step;
3. peak RSS of 1 vs N envs (fresh subprocesses);
4. render ms/frame per render quality, and encoder ms/image for fp32 / bf16 and batch sizes.
Where CUDA is present it reports the GPU too. Ratios matter; absolute numbers move with machine load.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import platform
import subprocess
import sys
import time
from collections.abc import Callable

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")

TASK, BACKEND_TASK = "drawer-open", "drawer-open-v3"


def timed(fn: Callable[[], object], n: int, warmup: int = 2) -> float:
    """Seconds per call (median of per-call times, robust to a noisy shared machine)."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def machine() -> str:
    import torch

    gpu = f", GPU {torch.cuda.get_device_name(0)}" if torch.cuda.is_available() else ", no GPU"
    return f"{platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}{gpu}"


def single_env(backbone: str, steps: int, precision: str) -> None:
    import gymnasium as gym

    import marvl_envs  # noqa: F401

    env = gym.make(f"MARVL-{TASK}-v0", backbone=backbone, precision=precision, device="cpu", calibration_steps=10)
    env = env.unwrapped
    env.reset(seed=0)
    zero = np.zeros(4, dtype=np.float32)
    per_step = timed(lambda: env.step(zero), steps)
    sim, encoder = env.sim, env.reward_model.encoder
    frame = sim.render()
    floor = (
        timed(lambda: sim.env.step(zero.astype(np.float64)), steps)
        + timed(sim.render, steps)
        + timed(lambda: encoder.encode_images(frame[None]), steps)
    )
    print(
        f"1. single env ({precision}): {1 / per_step:.2f} steps/s; floor {1 / floor:.2f} steps/s; "
        f"ratio {floor / per_step:.2f} (goal >= 0.9)"
    )
    env.close()


def vector_vs_hand(backbone: str, steps: int, num_envs: int, device: str) -> None:
    import gymnasium as gym
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    import marvl_envs  # noqa: F401
    from marvl_envs.encoders import get_encoder

    # what a user writes by hand: raw Meta-World, its own renderer at default quality, fp32 per frame
    fp32 = get_encoder(backbone, device=device, precision="fp32")
    raw = []
    for i in range(num_envs):
        e = ALL_V3_ENVIRONMENTS[BACKEND_TASK](render_mode="rgb_array", camera_name="corner2", width=224, height=224)
        e._freeze_rand_vec, e._set_task_called, e.seeded_rand_vec = False, True, True
        e.seed(i)
        e.reset()
        raw.append(e)
    zero = np.zeros(4)

    def hand_step() -> None:
        for e in raw:
            e.step(zero)
            fp32.encode_images(np.flipud(e.render())[None].copy())

    hand = timed(hand_step, max(3, steps // 4))
    for e in raw:
        e.close()
    # bf16 pays off only where the CPU has bf16 units (AMX / AVX512-BF16); measure both and report each, then the
    # opt-in levers in fp32: render_quality="decimated" (render-only simplified meshes) and runtime="openvino"
    # (where installed) for the image tower
    variants = [("fp32", "fast", "torch"), ("bf16", "fast", "torch"), ("fp32", "decimated", "torch")]
    if importlib.util.find_spec("openvino") is not None:
        variants += [("fp32", "fast", "openvino"), ("fp32", "decimated", "openvino")]
    results: dict[tuple[str, str, str], float] = {}
    for precision, quality, runtime in variants:
        envs = gym.make_vec(
            f"MARVL-{TASK}-v0",
            num_envs=num_envs,
            backbone=backbone,
            precision=precision,
            device=device,
            calibration_steps=10,
            render_quality=quality,
            runtime=runtime,
        )
        envs.reset(seed=0)
        actions = np.zeros((num_envs, 4), dtype=np.float32)
        envs.step(actions)  # first call: OpenVINO compiles the model here
        results[precision, quality, runtime] = timed(lambda e=envs, a=actions: e.step(a), max(3, steps // 4))
        envs.close()
    ours = ", ".join(f"{' '.join(k)} {num_envs / t:.2f} ({hand / t:.2f}x)" for k, t in results.items())
    print(
        f"2. {num_envs} envs on {device}: by hand (default render, fp32 per env) {num_envs / hand:.2f} env-steps/s; "
        f"batched vector env (precision, render quality, runtime: env-steps/s, ratio to by hand) {ours} "
        "(goal >= 4x)"
    )


def peak_rss(num_envs: int, backbone: str) -> float:
    code = (
        "import resource, gymnasium as gym, numpy as np, marvl_envs\n"
        f"e = gym.make_vec('MARVL-{TASK}-v0', num_envs={num_envs}, backbone={backbone!r}, calibration_steps=10)\n"
        "e.reset(seed=0)\n"
        f"[e.step(np.zeros(({num_envs}, 4), np.float32)) for _ in range(3)]\n"
        "print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return int(out.stdout.strip().splitlines()[-1]) / 1024  # KiB -> MiB


def render_costs(steps: int) -> None:
    import gymnasium as gym

    import marvl_envs  # noqa: F401

    costs, frames = {}, {}
    for quality in ("full", "no-msaa", "fast", "decimated"):
        env = gym.make(f"MARVL-{TASK}-v0", reward="sparse", render_quality=quality).unwrapped
        env.reset(seed=0)
        costs[quality] = timed(env.sim.render, steps) * 1000
        frames[quality] = env.sim.render().astype(np.float64)
        env.close()
    line = ", ".join(
        f"{q} {ms:.1f} ms (mean |pixel - full| {np.abs(frames[q] - frames['full']).mean():.1f}/255)"
        for q, ms in costs.items()
    )
    print(f"4a. render per frame, 224 px: {line}")


def encoder_costs(backbone: str, device: str, steps: int) -> None:
    from marvl_envs.encoders import get_encoder

    rng = np.random.default_rng(0)
    rows = []
    precisions = ["fp32", "bf16"] + (["fp16"] if device == "cuda" else [])
    for batch in (1, 8, 32):
        images = rng.integers(0, 255, (batch, 224, 224, 3), dtype=np.uint8)
        cells = []
        for precision in precisions:
            enc = get_encoder(backbone, device=device, precision=precision)
            seconds = timed(lambda e=enc, x=images: e.encode_images(x), max(3, steps // 8))
            cells.append(f"{precision} {seconds / batch * 1000:.1f}")
        rows.append(f"batch {batch}: " + ", ".join(cells) + " ms/image")
    print(f"4b. encoder {backbone} on {device}: " + "; ".join(rows))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--backbone", default="openclip:ViT-B-32@random")
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--num-envs", type=int, default=8)
    parser.add_argument("--figures", default="1234", help="which figures to run, e.g. 2 or 34")
    args = parser.parse_args()
    import torch

    print(f"machine: {machine()}; backbone {args.backbone}")
    if "1" in args.figures:
        single_env(args.backbone, args.steps, "fp32")
        single_env(args.backbone, args.steps, "bf16")
    if "2" in args.figures:
        vector_vs_hand(args.backbone, args.steps, args.num_envs, "cpu")
    if "3" in args.figures:
        one, many = peak_rss(1, args.backbone), peak_rss(args.num_envs, args.backbone)
        print(f"3. peak RSS: 1 env {one:.0f} MiB, {args.num_envs} envs {many:.0f} MiB (ratio {many / one:.2f})")
    if "4" in args.figures:
        render_costs(args.steps)
        encoder_costs(args.backbone, "cpu", args.steps)
    if torch.cuda.is_available() and "2" in args.figures:
        vector_vs_hand(args.backbone, args.steps, args.num_envs, "cuda")
        encoder_costs(args.backbone, "cuda", args.steps)


if __name__ == "__main__":
    main()

"""Micro-benchmark: ms/image of ``openclip:ViT-B-32@random`` fp32 vs bf16 on this CPU, and preprocessing cost.

Run: ``PYTHONPATH=. python bench/bench_encoder.py [--device cpu] [--batches 1 8 32]``.
Random weights time the same as pretrained ones (same arch, same FLOPs) and need no network.
Torch's thread count is left at its default.
"""

from __future__ import annotations

import argparse
import os
import time
from collections.abc import Callable

import numpy as np


def best_ms(fn: Callable[[], object], min_s: float = 1.0, min_reps: int = 3) -> float:
    """Fastest of repeated calls, in ms (after one warm-up call)."""
    fn()
    times: list[float] = []
    start = time.perf_counter()
    while len(times) < min_reps or time.perf_counter() - start < min_s:
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1e3 * min(times)


def torch_preprocess(x: np.ndarray, size: int, mean: tuple, std: tuple) -> object:
    """The batched alternative to the PIL transform: bicubic antialiased resize + center crop + normalize."""
    import torch
    import torch.nn.functional as F

    t = torch.from_numpy(x).permute(0, 3, 1, 2).float()
    h, w = t.shape[-2:]
    s = size / min(h, w)
    nh, nw = round(h * s), round(w * s)
    if (nh, nw) != (h, w):
        t = F.interpolate(t, size=(nh, nw), mode="bicubic", antialias=True).clamp_(0, 255).round_()
    top, left = (nh - size) // 2, (nw - size) // 2
    t = t[..., top : top + size, left : left + size] / 255.0
    return (t - torch.tensor(mean).view(1, 3, 1, 1)) / torch.tensor(std).view(1, 3, 1, 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spec", default="openclip:ViT-B-32@random")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 8, 32])
    args = ap.parse_args()

    import open_clip
    import torch

    from marvl_envs.encoders import get_encoder

    rng = np.random.default_rng(0)
    encs = {p: get_encoder(args.spec, device=args.device, precision=p) for p in ("fp32", "bf16")}
    fp32 = encs["fp32"]
    print(f"{args.spec} on {args.device}, torch {torch.__version__}, {torch.get_num_threads()} threads")
    # Other processes on the CPU skew every number here; the load average says how much.
    print(f"cpus {os.cpu_count()}, load average at start {os.getloadavg()[0]:.2f}")

    print("\npreprocessing (ms/image, batch of 32 -> 224 px)")
    print(f"{'frame':>10} {'PIL eval transform':>19} {'torch batched':>14}")
    mean, std = open_clip.OPENAI_DATASET_MEAN, open_clip.OPENAI_DATASET_STD
    for h, w in [(224, 224), (480, 480), (480, 640)]:
        x = rng.integers(0, 256, (32, h, w, 3), dtype=np.uint8)
        pil = best_ms(lambda x=x: fp32.preprocess_images(x)) / 32
        tch = best_ms(lambda x=x: torch_preprocess(x, 224, mean, std)) / 32
        print(f"{h:>5}x{w:<4} {pil:>19.2f} {tch:>14.2f}")

    print("\nencode_images end to end from 224x224 uint8 frames (ms/image)")
    print(f"{'batch':>5} {'fp32':>8} {'bf16':>8} {'fp32/bf16':>10}")
    for b in args.batches:
        x = rng.integers(0, 256, (b, 224, 224, 3), dtype=np.uint8)
        ms = {p: best_ms(lambda e=e, x=x: e.encode_images(x)) / b for p, e in encs.items()}
        print(f"{b:>5} {ms['fp32']:>8.2f} {ms['bf16']:>8.2f} {ms['fp32'] / ms['bf16']:>9.2f}x")

    texts = [f"a robot arm doing task {i}" for i in range(32)]
    print("\nencode_texts, 32 new texts (ms/text; cache cleared each call)")
    for p, e in encs.items():

        def run(e=e) -> None:
            e.clear_text_cache()
            e.encode_texts(texts)

        print(f"{p:>5} {best_ms(run) / 32:>8.2f}")
    print(f"\nload average at end {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()

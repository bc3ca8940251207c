"""The encoder's CPU thread budget, side by side, on a quiet machine and under a competing CPU load.

Run: ``PYTHONPATH=. python bench/bench_encoder_threads.py [--backbones mini openclip:ViT-B-32@random] [--batch 1]``.

For each backbone it times one encode (``--batch`` frames) with the default budget (``MARVL_ENCODER_THREADS``
unset: 1 thread), with torch's own thread count (``threads = None``: one per core, what torch does when nothing
sets it) and with every whole number up to the core count, first with nothing else running, then beside
``--load`` busy processes (default: one per core; what a learner, a renderer or a second run does to an
encode). It prints ms per encode (median of the timed calls) and the default's ratio to the best setting in
each condition: the package's target is a default within 1.5x of the best under load.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import statistics
import time
from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np


def _spin(stop: float) -> None:
    while time.time() < stop:  # bounded: a busy loop that ends by itself even if the parent dies
        pass


@contextmanager
def cpu_load(processes: int, seconds: float) -> Iterator[None]:
    """``processes`` busy-looping processes for at most ``seconds`` (terminated on exit)."""
    ctx = mp.get_context("spawn")
    workers = [ctx.Process(target=_spin, args=(time.time() + seconds,), daemon=True) for _ in range(processes)]
    for w in workers:
        w.start()
    time.sleep(0.5)  # let them start spinning
    try:
        yield
    finally:
        for w in workers:
            w.terminate()
            w.join()


def time_settings(encoder: object, frames: np.ndarray, calls: int, options: dict[str, int | None]) -> dict[str, float]:
    """Median ms per encode of each setting; the settings take turns call by call, so a change in the
    machine's load during the run falls on all of them alike."""
    times: dict[str, list[float]] = {name: [] for name in options}
    for round_ in range(calls + 1):
        for name, threads in options.items():
            encoder.threads = threads  # type: ignore[attr-defined]
            start = time.perf_counter()
            encoder.encode_images(frames)  # type: ignore[attr-defined]
            if round_:  # the first round warms every setting up
                times[name].append(time.perf_counter() - start)
    return {name: 1e3 * statistics.median(t) for name, t in times.items()}


def settings(cores: int) -> dict[str, int | None]:
    from marvl_envs.encoders.torch_base import encoder_threads_from_env

    out: dict[str, int | None] = {"default": encoder_threads_from_env(), "torch's own": None}
    out.update({f"{n} thread{'s' if n > 1 else ''}": n for n in range(1, cores + 1)})
    return out


def bench_backbone(spec: str, batch: int, calls: int, load: int) -> None:
    import torch

    from marvl_envs.encoders import get_encoder

    encoder = get_encoder(spec, device="cpu")
    side = encoder.input_size or 224
    frames = np.random.default_rng(0).integers(0, 256, (batch, 2 * side, 2 * side, 3), dtype=np.uint8)
    cores = os.cpu_count() or 1
    rows: dict[str, dict[str, float]] = {}
    for condition, processes in (("quiet", 0), (f"{load} busy processes", load)):
        with cpu_load(processes, seconds=600) if processes else _nothing():
            for name, ms in time_settings(encoder, frames, calls, settings(cores)).items():
                rows.setdefault(name, {})[condition] = ms
    conditions = list(next(iter(rows.values())))
    print(f"\n{spec}, batch {batch}, {2 * side} px frames, torch {torch.__version__}, {cores} cores "
          f"(torch's own count: {torch.get_num_threads()}); ms per encode")  # fmt: skip
    print("| setting | " + " | ".join(conditions) + " |")
    print("|---|" + "---|" * len(conditions))
    for name, by_condition in rows.items():
        print(f"| {name} | " + " | ".join(f"{by_condition[c]:.1f}" for c in conditions) + " |")
    for c in conditions:
        best = min(r[c] for r in rows.values())
        print(f"{c}: default / best = {rows['default'][c] / best:.2f}")


@contextmanager
def _nothing() -> Iterator[None]:
    yield


def main() -> None:
    from marvl_envs.threads import limit_threads  # noqa: F401  (documents the knob for whole runs)

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--backbones", nargs="+", default=["mini", "openclip:ViT-B-32@random"])
    parser.add_argument("--batch", type=int, default=1)
    parser.add_argument("--calls", type=int, default=15)
    parser.add_argument("--load", type=int, default=os.cpu_count() or 1, help="busy processes beside the encodes")
    args = parser.parse_args()
    print(f"load average at start: {os.getloadavg()[0]:.2f}; {time.strftime('%Y-%m-%d %H:%M')}")
    for spec in args.backbones:
        bench_backbone(spec, args.batch, args.calls, args.load)
    print(f"load average at end: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()

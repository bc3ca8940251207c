"""PyBullet's renderers for Panda-Gym, side by side in one run: Tiny (CPU) vs the eglRenderer plugin (not a test).

    python bench/bench_panda_render.py [--task panda-push] [--frames 30] [--sheet docs/panda-render-tiny-vs-egl.png]
                                       [--fidelity]

1. ms/frame of ``PandaAdapter.render()`` at 224 and 64 px, both renderers, in alternating blocks on the same
   machine so load hits both alike; prints the Tiny/EGL ratio.
2. ``--sheet``: for every Panda task the same state (seed 0, 12 scripted-expert steps) rendered by both, with
   the amplified |difference|, and the mean abs pixel difference per task at 224 and 64 px.
3. ``--fidelity``: with the ``mini`` backbone (torch), cosine of the EGL frame's embedding with the Tiny frame's,
   and each one's cosine with the shipped (Tiny) final goal image, per task.
Only one EGL simulator may be live per process (see marvl_envs/sim/panda.py), so the EGL adapter is the only one.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np

from marvl_envs import catalog
from marvl_envs.sim.panda import PandaAdapter

REG = catalog.registry()
PANDA_TASKS = [t for t, s in REG.tasks.items() if REG.suites[s.suite].backend == "panda"]
STATE_STEPS = 12  # the compared state: far enough into the expert's motion that the arm has moved


def adapter(task: str, renderer: str, size: int) -> PandaAdapter:
    spec = REG.tasks[task]
    return PandaAdapter(spec, REG.suites[spec.suite], REG.camera(task, None), (size, size), renderer=renderer)


def same_state(task: str, size: int) -> dict[str, np.ndarray]:
    """Frames of one state by both renderers: two simulators driven by the same seed and actions."""
    sims = {r: adapter(task, r, size) for r in ("tiny", "egl")}
    try:
        obs = {r: a.reset(0, fresh=True)[0] for r, a in sims.items()}
        start = sims["tiny"].render()
        oracle = sims["tiny"].make_oracle()
        for _ in range(STATE_STEPS):
            action = oracle()
            obs = {r: a.step(action)[0] for r, a in sims.items()}
        # PyBullet is deterministic: the same seed and actions give the same state in both simulators
        assert np.array_equal(obs["tiny"], obs["egl"]), f"{task}: the two simulators diverged"
        if sims["egl"].renderer != "egl":
            raise SystemExit("the eglRenderer plugin did not load here (see the warning above)")
        return {**{r: a.render() for r, a in sims.items()}, "tiny-start": start}
    finally:
        for a in sims.values():
            a.close()


def bench_ms(task: str, frames: int, rounds: int) -> dict[tuple[str, int], float]:
    out = {}
    for size in (224, 64):
        sims = {r: adapter(task, r, size) for r in ("tiny", "egl")}
        for a in sims.values():
            a.reset(0, fresh=True)
            a.render()
        times: dict[str, list[float]] = {r: [] for r in sims}
        for _ in range(rounds):  # alternating blocks: a load spike on the shared machine hits both
            for r, a in sims.items():
                t = time.perf_counter()
                for _ in range(frames):
                    a.render()
                times[r].append((time.perf_counter() - t) / frames)
        for r, a in sims.items():
            out[(r, size)] = 1000 * float(np.median(times[r]))
            a.close()
    return out


def sheet(frames: dict[str, dict[str, np.ndarray]], mad: dict[str, dict[int, float]], out: Path) -> None:
    from marvl_envs.plotting import subplots

    fig, axes = subplots(len(frames), 3, figsize=(7.5, 2.6 * len(frames)), squeeze=False)
    for row, (task, pair) in enumerate(frames.items()):
        diff = np.abs(pair["tiny"].astype(int) - pair["egl"]).max(axis=2)
        panels = [(pair["tiny"], "Tiny (default)"), (pair["egl"], "EGL"), (diff, "|Tiny - EGL| (max over RGB)")]
        for col, (img, title) in enumerate(panels):
            ax = axes[row][col]
            ax.imshow(img, cmap="magma", vmin=0, vmax=255) if img.ndim == 2 else ax.imshow(img)
            ax.set_xticks([])
            ax.set_yticks([])
            if row == 0:
                ax.set_title(title, fontsize=9)
        axes[row][0].set_ylabel(task, fontsize=9)
        axes[row][2].set_xlabel(f"mean abs diff {mad[task][224]:.1f} (224 px), {mad[task][64]:.1f} (64 px)", fontsize=7)
    fig.suptitle(f"Panda-Gym, camera front, seed 0 after {STATE_STEPS} expert steps: Tiny vs EGL", fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=80)


def fidelity(enc: Any, frames: dict[str, dict[str, np.ndarray]]) -> None:
    from marvl_envs.goals import load_fixed_goals

    print(
        "\nmini embeddings (cosine), 64 px frames; goal = the shipped (Tiny) final goal image of the front camera;"
        f"\ntiny(0)~tiny: the same renderer {STATE_STEPS} expert steps apart, for scale"
    )
    print(f"{'task':<20} {'egl~tiny':>9} {'tiny(0)~tiny':>13} {'tiny~goal':>10} {'egl~goal':>9}")
    for task, pair in frames.items():
        goal = load_fixed_goals(REG.tasks[task], REG.camera(task, None)).stages[-1]
        e_tiny, e_egl, e_start = enc.encode_images(np.stack([pair["tiny"], pair["egl"], pair["tiny-start"]]))
        e_goal = enc.encode_images(goal[None])[0]
        cosines = (e_egl @ e_tiny, e_start @ e_tiny, e_tiny @ e_goal, e_egl @ e_goal)
        print(f"{task:<20} {cosines[0]:9.3f} {cosines[1]:13.3f} {cosines[2]:10.3f} {cosines[3]:9.3f}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="panda-push")
    parser.add_argument("--frames", type=int, default=10, help="frames per timed block")
    parser.add_argument("--rounds", type=int, default=5, help="alternating blocks per renderer and size")
    parser.add_argument("--sheet", type=Path, help="write the Tiny-vs-EGL camera sheet of every Panda task here")
    parser.add_argument("--fidelity", action="store_true", help="cosines under the mini backbone (needs torch)")
    args = parser.parse_args()
    enc = None
    if args.fidelity:
        from marvl_envs.encoders import get_encoder

        # before any EGL context: Mesa's LLVM and torch's (triton) clash and segfault the other way round
        enc = get_encoder("mini", device="cpu")
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"{platform.machine()}, {os.cpu_count()} cores, load average {load:.2f} at start")

    ms = bench_ms(args.task, args.frames, args.rounds)
    print(f"\n{args.task}, camera front, PandaAdapter.render() ms/frame (median of {args.rounds} blocks)")
    print(f"{'size':>5} {'tiny':>8} {'egl':>8} {'tiny/egl':>9}")
    for size in (224, 64):
        tiny, egl = ms[("tiny", size)], ms[("egl", size)]
        print(f"{size:>5} {tiny:8.1f} {egl:8.1f} {tiny / egl:9.2f}")

    if args.sheet or args.fidelity:
        frames = {t: same_state(t, 224) for t in PANDA_TASKS}
        small = {t: same_state(t, 64) for t in PANDA_TASKS}
        mad = {
            t: {
                s: float(np.abs(f["tiny"].astype(int) - f["egl"]).mean()) for s, f in ((224, frames[t]), (64, small[t]))
            }
            for t in PANDA_TASKS
        }
        print("\nmean abs pixel difference Tiny vs EGL (0..255), same state")
        for t in PANDA_TASKS:
            print(f"{t:<20} 224 px {mad[t][224]:5.1f}   64 px {mad[t][64]:5.1f}")
        if args.sheet:
            sheet(frames, mad, args.sheet)
            print(f"wrote {args.sheet}")
        if args.fidelity:
            fidelity(enc, small)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"\nload average {load:.2f} at the end")


if __name__ == "__main__":
    main()

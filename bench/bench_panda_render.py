"""PyBullet's renderers for Panda-Gym, side by side in one run: Tiny (CPU), Tiny without its shadow pass, and the
eglRenderer plugin (not a test).

    python bench/bench_panda_render.py [--task panda-push] [--frames 30] [--sheet docs/panda-renderers.png]
                                       [--fidelity]

1. ms/frame of ``PandaAdapter.render()`` at 224 and 64 px, every renderer, in alternating blocks on the same
   machine so load hits all alike; prints the Tiny/EGL and Tiny/no-shadow ratios.
2. ``--sheet``: for every Panda task the same state (seed 0, 12 scripted-expert steps) rendered by each, with
   the |difference| to Tiny, and the mean abs pixel difference per task at 224 and 64 px.
3. ``--fidelity``: with the ``mini`` backbone (torch), cosine of the EGL and no-shadow frames' embeddings with the
   Tiny frame's, and each one's cosine with the shipped (Tiny) final goal image, per task.
Only one EGL simulator may be live per process (see marvl_envs/sim/panda.py), so the EGL adapter is the only one
(the other two are Tiny simulators).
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
RENDERERS = ("tiny", "tiny-noshadow", "egl")
NOSHADOW_GAIN = 8  # the no-shadow difference is a few levels: amplified on the sheet to be seen


def adapter(task: str, renderer: str, size: int) -> PandaAdapter:
    spec = REG.tasks[task]
    return PandaAdapter(spec, REG.suites[spec.suite], REG.camera(task, None), (size, size), renderer=renderer)


def same_state(task: str, size: int) -> dict[str, np.ndarray]:
    """Frames of one state by every renderer: simulators driven by the same seed and actions."""
    sims = {r: adapter(task, r, size) for r in RENDERERS}
    try:
        obs = {r: a.reset(0, fresh=True)[0] for r, a in sims.items()}
        start = sims["tiny"].render()
        oracle = sims["tiny"].make_oracle()
        for _ in range(STATE_STEPS):
            action = oracle()
            obs = {r: a.step(action)[0] for r, a in sims.items()}
        # PyBullet is deterministic: the same seed and actions give the same state in both simulators
        assert all(np.array_equal(obs["tiny"], o) for o in obs.values()), f"{task}: the simulators diverged"
        if sims["egl"].renderer != "egl":
            raise SystemExit("the eglRenderer plugin did not load here (see the warning above)")
        return {**{r: a.render() for r, a in sims.items()}, "tiny-start": start}
    finally:
        for a in sims.values():
            a.close()


def bench_ms(task: str, frames: int, rounds: int) -> dict[tuple[str, int], float]:
    out = {}
    for size in (224, 64):
        sims = {r: adapter(task, r, size) for r in RENDERERS}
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


def sheet(frames: dict[str, dict[str, np.ndarray]], mad: dict[str, dict[str, dict[int, float]]], out: Path) -> None:
    from marvl_envs.plotting import subplots

    fig, axes = subplots(len(frames), 5, figsize=(12.5, 2.6 * len(frames)), squeeze=False)
    for row, (task, shot) in enumerate(frames.items()):
        egl_diff = np.abs(shot["tiny"].astype(int) - shot["egl"]).max(axis=2)
        flat_diff = np.abs(shot["tiny"].astype(int) - shot["tiny-noshadow"]).max(axis=2) * NOSHADOW_GAIN
        panels = [(shot["tiny"], "Tiny (default)"), (shot["tiny-noshadow"], "Tiny, no shadow pass"),
                  (flat_diff, f"|Tiny - no shadow| x{NOSHADOW_GAIN}"), (shot["egl"], "EGL"),
                  (egl_diff, "|Tiny - EGL|")]  # fmt: skip
        for col, (img, title) in enumerate(panels):
            ax = axes[row][col]
            ax.imshow(img, cmap="magma", vmin=0, vmax=255) if img.ndim == 2 else ax.imshow(img)
            ax.set_xticks([])
            ax.set_yticks([])
            if row == 0:
                ax.set_title(title, fontsize=9)
        axes[row][0].set_ylabel(task, fontsize=9)
        for col, r in ((2, "tiny-noshadow"), (4, "egl")):
            m = mad[r][task]
            axes[row][col].set_xlabel(f"mean abs diff {m[224]:.1f} (224 px), {m[64]:.1f} (64 px)", fontsize=7)
    fig.suptitle(f"Panda-Gym, camera front, seed 0 after {STATE_STEPS} expert steps: PyBullet's renderers", fontsize=10)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=80)


def fidelity(enc: Any, frames: dict[str, dict[str, np.ndarray]]) -> None:
    from marvl_envs.goals import load_fixed_goals

    print(
        "\nmini embeddings (cosine), 64 px frames; goal = the shipped (Tiny) final goal image of the front camera;"
        f"\ntiny(0)~tiny: the same renderer {STATE_STEPS} expert steps apart, for scale"
    )
    head = ("egl~tiny", "noshadow~tiny", "tiny(0)~tiny", "tiny~goal", "egl~goal", "noshadow~goal")
    print(f"{'task':<20} " + " ".join(f"{h:>13}" for h in head))
    for task, shot in frames.items():
        goal = load_fixed_goals(REG.tasks[task], REG.camera(task, None)).stages[-1]
        e_tiny, e_egl, e_flat, e_start = enc.encode_images(
            np.stack([shot["tiny"], shot["egl"], shot["tiny-noshadow"], shot["tiny-start"]])
        )
        e_goal = enc.encode_images(goal[None])[0]
        cosines = (e_egl @ e_tiny, e_flat @ e_tiny, e_start @ e_tiny, e_tiny @ e_goal, e_egl @ e_goal, e_flat @ e_goal)
        print(f"{task:<20} " + " ".join(f"{c:13.3f}" for c in cosines))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="panda-push")
    parser.add_argument("--frames", type=int, default=10, help="frames per timed block")
    parser.add_argument("--rounds", type=int, default=5, help="alternating blocks per renderer and size")
    parser.add_argument("--sheet", type=Path, help="write the renderers' camera sheet of every Panda task here")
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
    print(f"{'size':>5} {'tiny':>8} {'noshadow':>9} {'egl':>8} {'tiny/noshadow':>14} {'tiny/egl':>9}")
    for size in (224, 64):
        tiny, flat, egl = (ms[(r, size)] for r in RENDERERS)
        print(f"{size:>5} {tiny:8.1f} {flat:9.1f} {egl:8.1f} {tiny / flat:14.2f} {tiny / egl:9.2f}")

    if args.sheet or args.fidelity:
        frames = {t: same_state(t, 224) for t in PANDA_TASKS}
        small = {t: same_state(t, 64) for t in PANDA_TASKS}
        mad = {
            r: {
                t: {
                    s: float(np.abs(f["tiny"].astype(int) - f[r]).mean()) for s, f in ((224, frames[t]), (64, small[t]))
                }
                for t in PANDA_TASKS
            }
            for r in ("tiny-noshadow", "egl")
        }
        print("\nmean abs pixel difference to Tiny (0..255), same state")
        for t in PANDA_TASKS:
            cells = "   ".join(f"{r} 224 px {mad[r][t][224]:5.1f}, 64 px {mad[r][t][64]:5.1f}" for r in mad)
            print(f"{t:<20} {cells}")
        if args.sheet:
            sheet(frames, mad, args.sheet)
            print(f"wrote {args.sheet}")
        if args.fidelity:
            fidelity(enc, small)
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"\nload average {load:.2f} at the end")


if __name__ == "__main__":
    main()

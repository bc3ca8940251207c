"""render_quality="decimated" vs "fast": render cost, picture and mini embedding, side by side in one run.

    python bench/bench_mesh_decimation.py [--tasks drawer-open push kitchen-complete] [--sizes 64 224]
        [--sheet docs/mesh-decimation-sheet.png]

For each task: faces before/after decimation; median ms per frame of ``sim.render()`` for both qualities at
each size, measured in alternating rounds on the same states (so machine load hits both alike) and their
ratio; the mean abs pixel difference; and, under ``mini``, the cosine between the two frames of one state
next to the cosine between ``fast`` frames 10 expert steps apart (how far "decimated" moves a frame,
against how far progress moves it). The sheet shows fast | decimated | 4x |difference| per task.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from marvl_envs import catalog
from marvl_envs.compose import make_adapter


def oracle_states(sim, steps: int, every: int) -> list:
    sim.reset(100, fresh=True)
    oracle = sim.make_oracle()
    states = [sim.get_state()]
    for t in range(1, steps + 1):
        sim.step(oracle())
        if t % every == 0:
            states.append(sim.get_state())
    return states


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument(
        "--tasks", nargs="+", default=["drawer-open", "push", "button-press-topdown", "kitchen-complete"]
    )
    parser.add_argument("--sizes", nargs="+", type=int, default=[64, 224])
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--sheet", help="write the camera sheet here")
    args = parser.parse_args()

    from marvl_envs.encoders import get_encoder
    from marvl_envs.sim.render_meshes import face_counts

    encoder = get_encoder("mini", device="cpu")
    reg = catalog.registry()
    rows, sheet = [], []
    for task_name in args.tasks:
        task = reg.tasks[task_name]
        cam = reg.camera(task_name, None)
        for size in args.sizes:
            sims = {q: make_adapter(task, cam, (size, size), q, "flat") for q in ("fast", "decimated")}
            states = oracle_states(sims["fast"], 60, 10)
            times: dict[str, list[float]] = {"fast": [], "decimated": []}
            frames: dict[str, list[np.ndarray]] = {"fast": [], "decimated": []}
            for sim in sims.values():  # warm-up: GL contexts, the decimated model's compile
                sim.reset(100, fresh=True)
                sim.render()
            for _ in range(args.rounds):
                for q, sim in sims.items():
                    for state in states:
                        sim.set_state(state)
                        t = time.perf_counter()
                        frame = sim.render()
                        times[q].append(time.perf_counter() - t)
                        if len(frames[q]) < len(states):
                            frames[q].append(frame)
            fast, dec = np.stack(frames["fast"]), np.stack(frames["decimated"])
            diff = float(np.abs(fast.astype(int) - dec).mean())
            e_fast, e_dec = encoder.encode_images(fast), encoder.encode_images(dec)
            same_state = float(np.mean(np.sum(e_fast * e_dec, axis=1)))
            ten_steps = float(np.mean(np.sum(e_fast[1:] * e_fast[:-1], axis=1)))
            ms = {q: 1e3 * float(np.median(v)) for q, v in times.items()}
            xml = sims["fast"].frames.xml_path
            faces = face_counts(xml)
            rows.append(
                f"| {task_name} | {size} | {faces['faces_before']} -> {faces['faces_after']} | {ms['fast']:.1f} | "
                f"{ms['decimated']:.1f} | **{ms['fast'] / ms['decimated']:.2f}x** | {diff:.2f} | {same_state:.4f} | "
                f"{ten_steps:.4f} |"
            )
            print(rows[-1], flush=True)
            if size == max(args.sizes):
                a, b = fast[-1], dec[-1]
                sheet.append(np.concatenate([a, b, np.clip(4 * np.abs(a.astype(int) - b), 0, 255).astype(np.uint8)], 1))
            for sim in sims.values():
                sim.close()
    print()
    print(
        "| task | px | faces (all meshes) | fast ms/frame | decimated ms/frame | fast / decimated | mean abs diff "
        "(0-255) | mini cos(fast, decimated), same state | mini cos, fast frames 10 steps apart |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    print("\n".join(rows))
    if args.sheet:
        from PIL import Image

        Image.fromarray(np.concatenate(sheet, 0)).save(args.sheet)
        print(f"wrote {args.sheet}")


if __name__ == "__main__":
    main()

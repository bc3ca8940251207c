"""Convert goal sets stored one PNG per frame (marvl-envs 0.1.0) to one lossless ``frames.webp`` per set, never
changing a decoded pixel.

    nice .venv/bin/python tools/pack_goal_sets.py                  # all of goals/*/*/, in place
    nice .venv/bin/python tools/pack_goal_sets.py ~/.cache/marvl/goals   # e.g. sets `marvl goals` cached
    .venv/bin/python tools/pack_goal_sets.py --check               # only verify: every frame matches its manifest

For each set whose manifest still names PNG files, the PNGs are decoded (RGB uint8, as ``marvl_envs.goals``
reads them) and checked against the sha256 of the pixels its manifest records; ``frames.webp`` is written
(:func:`marvl_envs.goals.frames_bytes`: start, then the stages, stacked top to bottom), decoded again and checked
against the same hashes; then the manifest is rewritten (``"frames": "frames.webp"``, no ``file`` per entry,
every other field and every sha256 as it was) and the PNGs are deleted. A set already converted is only checked,
so running it again is a no-op. The encoders see exactly the pixels they saw before: every embedding of a goal,
and every calibration key (it digests the stage frames' pixel hashes), is unchanged.

``marvl goals`` (``marvl_envs.goal_generation``) writes the new layout itself; this is for sets written before.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from marvl_envs.fileio import atomic_write
from marvl_envs.goals import FRAMES, MANIFEST, frames_bytes, image_sha256, read_frames, read_png

ROOT = Path(__file__).resolve().parent.parent / "goals"


def converted(manifest: dict[str, Any]) -> dict[str, Any]:
    """The manifest ``write_goal_set`` writes for the same set: ``frames`` after ``image_shape``, no ``file``."""
    out: dict[str, Any] = {}
    for key, value in manifest.items():
        if key == "start":
            value = {k: v for k, v in value.items() if k != "file"}
        elif key == "stages":
            value = [{k: v for k, v in stage.items() if k != "file"} for stage in value]
        out[key] = value
        if key == "image_shape":
            out["frames"] = FRAMES
    return out


def pack(folder: Path, check: bool) -> tuple[int, int, str | None]:
    """(bytes before, bytes after, error) for one set."""
    manifest = json.loads((folder / MANIFEST).read_text())
    entries = [manifest["start"], *manifest["stages"]]
    hashes = [e["sha256"] for e in entries]
    if "frames" in manifest:
        frames = read_frames(folder / manifest["frames"], len(entries), manifest["image_shape"], str(folder))
        size = (folder / manifest["frames"]).stat().st_size
        bad = [i for i, (f, h) in enumerate(zip(frames, hashes, strict=True)) if image_sha256(f) != h]
        return size, size, f"{folder}: frames {bad} do not match the manifest" if bad else None
    pngs = [folder / e["file"] for e in entries]
    before = sum(p.stat().st_size for p in pngs)
    images = [read_png(p, str(p)) for p in pngs]
    if bad_files := [str(p) for p, image, h in zip(pngs, images, hashes, strict=True) if image_sha256(image) != h]:
        return before, before, f"decoded pixels do not match the manifest's sha256: {bad_files}"
    if check:
        return before, before, None
    data = frames_bytes(images)
    atomic_write(folder / FRAMES, data)
    again = read_frames(folder / FRAMES, len(entries), manifest["image_shape"], str(folder))
    if [image_sha256(f) for f in again] != hashes:  # frames_bytes checked it too: this reads the file back
        (folder / FRAMES).unlink()
        return before, before, f"{folder / FRAMES}: does not decode to the manifest's frames (left the PNGs)"
    atomic_write(folder / MANIFEST, (json.dumps(converted(manifest), indent=2) + "\n").encode())
    for p in pngs:
        p.unlink()
    return before, len(data), None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("root", nargs="?", type=Path, default=ROOT, help="goal sets root (default: the repo's goals/)")
    p.add_argument("--check", action="store_true", help="only verify every set against its manifest")
    args = p.parse_args(argv)

    folders = sorted(m.parent for m in args.root.glob(f"*/*/{MANIFEST}"))
    print(f"{len(folders)} goal sets under {args.root}" + (" (check only)" if args.check else ""))
    before = after = 0
    bad: list[str] = []
    start = time.perf_counter()
    for i, folder in enumerate(folders, 1):
        b, a, error = pack(folder, args.check)
        before, after = before + b, after + a
        if error:
            bad.append(error)
        if i % 50 == 0:
            print(f"  {i}/{len(folders)}  {before / 1e6:.1f} MB -> {after / 1e6:.1f} MB", flush=True)
    stray = sorted(p for f in folders for p in f.iterdir() if p.name not in (MANIFEST, FRAMES))
    if stray and not args.check:
        bad.append(f"{len(stray)} files no manifest names, e.g. {stray[0]}")
    took = time.perf_counter() - start
    print(f"{before / 1e6:.2f} MB -> {after / 1e6:.2f} MB in {took:.0f}s")
    for line in bad:
        print(line, file=sys.stderr)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())

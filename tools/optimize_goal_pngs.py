"""Re-encode the shipped goal PNGs losslessly, smaller, never changing a decoded pixel.

    .venv/bin/pip install pyoxipng==9.1.1   # optional: without it Pillow (optimize=True, compress_level=9) is used
    nice .venv/bin/python tools/optimize_goal_pngs.py            # all of goals/**/*.png, in place
    .venv/bin/python tools/optimize_goal_pngs.py --check         # only verify: every image matches its manifest

Each file is re-encoded in memory, decoded again and compared with the original's decoded pixels (as
``marvl_envs.goals.read_png`` reads them, RGB uint8) and with the sha256 its manifest records; a file is
replaced (atomically) only when the new bytes are smaller and decode to the identical image. Manifests record
the sha256 of the pixels, not of the PNG bytes, so they stay valid and are not touched. Running it again on
optimised files is a no-op. The encoders see exactly the pixels they saw before, so every embedding of a shipped
goal is unchanged.
"""

from __future__ import annotations

import argparse
import io
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from PIL import Image

from marvl_envs.fileio import atomic_write
from marvl_envs.goals import MANIFEST, image_sha256

ROOT = Path(__file__).resolve().parent.parent / "goals"


def decode(data: bytes) -> np.ndarray:
    with Image.open(io.BytesIO(data)) as img:
        return np.asarray(img.convert("RGB"), dtype=np.uint8)


def pillow_encoder(data: bytes) -> bytes:
    buf = io.BytesIO()
    with Image.open(io.BytesIO(data)) as img:
        img.convert("RGB").save(buf, format="PNG", optimize=True, compress_level=9)
    return buf.getvalue()


def make_encoder(tool: str, level: int) -> tuple[str, Callable[[bytes], bytes]]:
    if tool in ("auto", "oxipng"):
        try:
            import oxipng  # type: ignore[import-not-found]
        except ImportError:
            if tool == "oxipng":
                raise SystemExit("pyoxipng is not installed: pip install pyoxipng (or --tool pillow)") from None
        else:
            strip = oxipng.StripChunks.safe()

            def oxi(data: bytes) -> bytes:
                return bytes(oxipng.optimize_from_memory(data, level=level, strip=strip))

            return f"oxipng level {level}", oxi
    return "Pillow optimize=True compress_level=9", pillow_encoder


def manifest_hashes(root: Path) -> dict[Path, str]:
    """Every goal image the manifests under ``root`` name, with the sha256 of its pixels."""
    hashes: dict[Path, str] = {}
    for manifest in sorted(root.glob(f"*/*/{MANIFEST}")):
        m = json.loads(manifest.read_text())
        for entry in [m["start"], *m["stages"]]:
            hashes[manifest.parent / entry["file"]] = entry["sha256"]
    return hashes


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("root", nargs="?", type=Path, default=ROOT, help="goal sets root (default: the repo's goals/)")
    p.add_argument("--tool", choices=("auto", "oxipng", "pillow"), default="auto")
    p.add_argument("--level", type=int, default=4, help="oxipng level (default 4; 6 saves ~0.2%% more at 2x time)")
    p.add_argument("--check", action="store_true", help="only verify every image against its manifest")
    args = p.parse_args(argv)

    hashes = manifest_hashes(args.root)
    pngs = sorted(args.root.glob("*/*/*.png"))
    if stray := sorted(set(pngs) - set(hashes)):
        print(f"{len(stray)} PNGs no manifest names, e.g. {stray[0]}", file=sys.stderr)
        return 1
    name, encode = make_encoder(args.tool, args.level)
    print(f"{len(pngs)} goal images under {args.root}" + ("" if args.check else f"; re-encoding with {name}"))
    before = after = replaced = 0
    bad: list[str] = []
    start = time.perf_counter()
    for i, path in enumerate(pngs, 1):
        data = path.read_bytes()
        pixels = decode(data)
        before += len(data)
        if image_sha256(pixels) != hashes[path]:
            bad.append(f"{path}: decoded pixels do not match the manifest's sha256")
            after += len(data)
            continue
        if not args.check:
            new = encode(data)
            if len(new) < len(data) and np.array_equal(decode(new), pixels):
                atomic_write(path, new)
                data = new
                replaced += 1
        after += len(data)
        if i % 100 == 0:
            print(f"  {i}/{len(pngs)}  {before / 1e6:.1f} MB -> {after / 1e6:.1f} MB", flush=True)
    took = time.perf_counter() - start
    print(f"{before / 1e6:.2f} MB -> {after / 1e6:.2f} MB ({replaced} of {len(pngs)} files replaced) in {took:.0f}s")
    for line in bad:
        print(line, file=sys.stderr)
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())

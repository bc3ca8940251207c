"""``tiny-random``: a small, seeded, random-weight CLIP of open_clip's own architecture.

It is registered with open_clip as the arch ``marvl-tiny`` (so ``openclip:marvl-tiny@<file>`` loads
saved weights too) and goes through exactly the OpenCLIP code path: open_clip's tokenizer (its
vocabulary ships in the package) and its eval transform at 64 px. Offline, a few ms per image on
CPU, identical embeddings in every process: a stand-in for CLIP in tests and CI, not a reward model.
"""

from __future__ import annotations

import json
import os
import tempfile
import threading

import open_clip

from .openclip import OpenClipEncoder, load_openclip
from .spec import BackboneSpec

TINY_ARCH = "marvl-tiny"
TINY_SPEC = "tiny-random"
TINY_SEED = 1234
TINY_CFG: dict = {
    "embed_dim": 64,
    "vision_cfg": {"image_size": 64, "layers": 2, "width": 64, "head_width": 32, "patch_size": 16},
    "text_cfg": {"context_length": 77, "vocab_size": 49408, "width": 64, "heads": 2, "layers": 2},
}
_LOCK = threading.Lock()


def ensure_tiny_arch() -> None:
    """Register ``marvl-tiny`` with open_clip once per process (idempotent, thread-safe)."""
    with _LOCK:
        if TINY_ARCH in open_clip.list_models():
            return
        # open_clip's public way to add an arch is a JSON file named after it; the registry keeps
        # the entry after the file is gone, so a throwaway directory is enough.
        with tempfile.TemporaryDirectory(prefix="marvl_envs_") as tmp:
            path = os.path.join(tmp, f"{TINY_ARCH}.json")
            with open(path, "w") as f:
                json.dump(TINY_CFG, f)
            open_clip.add_model_config(path)


class TinyRandomEncoder(OpenClipEncoder):
    """``openclip:marvl-tiny@random`` with a fixed seed, under the spec ``tiny-random``."""

    def __init__(
        self, *, device: str = "cpu", precision: str = "fp32", seed: int = TINY_SEED, runtime: str = "torch"
    ) -> None:
        ensure_tiny_arch()
        model, preprocess, tokenizer, dim = load_openclip(TINY_ARCH, "random", seed=seed)
        super().__init__(
            model, preprocess, tokenizer, spec=TINY_SPEC, embed_dim=dim, device=device, precision=precision,
            runtime=runtime,
        )  # fmt: skip


def build_tiny_encoder(
    parsed: BackboneSpec, *, device: str, precision: str, runtime: str = "torch"
) -> TinyRandomEncoder:
    """Factory for the ``tiny-random`` kind."""
    return TinyRandomEncoder(device=device, precision=precision, runtime=runtime)

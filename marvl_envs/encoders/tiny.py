"""``tiny-random``: a small, seeded, random-weight CLIP of open_clip's own architecture.

Its architecture is the open_clip config ``model_configs/marvl-tiny.json`` (package data), registered
with open_clip as the arch ``marvl-tiny`` (so ``openclip:marvl-tiny@<file>`` loads saved weights too),
and it goes through exactly the OpenCLIP code path: open_clip's tokenizer (its vocabulary ships in the
package) and its eval transform at 64 px. Offline, a few ms per image on
CPU, identical embeddings in every process: a stand-in for CLIP in tests and CI, not a reward model.
"""

from __future__ import annotations

from .openclip import OpenClipEncoder, load_openclip
from .spec import BackboneSpec

TINY_ARCH = "marvl-tiny"
TINY_SPEC = "tiny-random"
TINY_SEED = 1234


class TinyRandomEncoder(OpenClipEncoder):
    """``openclip:marvl-tiny@random`` with a fixed seed, under the spec ``tiny-random``."""

    def __init__(
        self, *, device: str = "cpu", precision: str = "fp32", seed: int = TINY_SEED, runtime: str = "torch"
    ) -> None:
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


__all__ = [
    "TINY_ARCH",
    "TINY_SEED",
    "TINY_SPEC",
    "TinyRandomEncoder",
    "build_tiny_encoder",
]

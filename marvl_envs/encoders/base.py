"""The encoder interface every backbone implements (torch-free, so it imports cheaply).

Subclasses implement two batch hooks; this class does input checks, chunking, L2 normalisation
and the per-instance text cache, so every backbone behaves the same for reward code.
"""

from __future__ import annotations

import contextlib
import threading
from abc import ABC, abstractmethod
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from marvl_envs.errors import BackboneError, BackboneUnavailable, MarvlInputError

PRECISIONS = ("fp32", "bf16", "fp16")
RUNTIMES = ("torch", "openvino")  # what runs an openclip image tower (docs/site/performance.md, "Encoders")
ENV_RUNTIME = "MARVL_RUNTIME"  # the runtime when none is passed


@dataclass(frozen=True)
class TextCacheInfo:
    hits: int  # texts served from the cache
    misses: int  # texts that went through the text tower
    size: int  # texts held now
    tower_calls: int  # forward passes of the text tower


def check_precision(device: str, precision: str) -> str:
    """Validate ``precision`` for ``device``; return it lower-cased."""
    p = str(precision).strip().lower()
    if p not in PRECISIONS:
        raise BackboneError(f"unknown precision {precision!r}; expected one of {', '.join(PRECISIONS)}")
    if p == "fp16" and not str(device).startswith("cuda"):
        # CPU fp16 autocast is unsupported or very slow in torch; bf16 is the CPU half-precision.
        raise BackboneError(f"precision 'fp16' needs a CUDA device (device is {device!r}); on CPU use 'bf16' or 'fp32'")
    return p


def check_runtime(runtime: str, device: str, precision: str) -> str:
    """Validate ``runtime`` (what runs the image tower) for ``device`` and ``precision``; return it lower-cased."""
    r = str(runtime).strip().lower()
    if r not in RUNTIMES:
        raise BackboneError(f"unknown runtime {runtime!r}; expected one of {', '.join(RUNTIMES)}")
    if r == "openvino" and (not str(device).startswith("cpu") or precision != "fp32"):
        raise BackboneError(
            f"runtime 'openvino' runs the image tower in fp32 on the CPU (got device={device!r}, "
            f"precision={precision!r}); use runtime='torch' there"
        )
    return r


def as_image_batch(images: np.ndarray) -> np.ndarray:
    """Return ``images`` as a uint8 (N, H, W, 3) array; a single (H, W, 3) frame becomes N=1."""
    arr = np.asarray(images)
    if arr.ndim == 3:
        arr = arr[None]
    if arr.ndim != 4 or arr.shape[-1] != 3:
        raise MarvlInputError(f"expected RGB frames of shape (N, H, W, 3) or (H, W, 3), got {arr.shape}")
    if arr.dtype != np.uint8:
        raise TypeError(f"expected uint8 frames (0..255), got dtype {arr.dtype}")
    return arr


def l2_normalize(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float32)
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


class Encoder(ABC):
    """Image/text encoder into a shared, L2-normalised embedding space."""

    spec: str
    embed_dim: int
    device: str
    precision: str
    # side of the square image the tower consumes (frames are resized to it); None: it takes any size.
    # gym.make's image_size="auto" renders at this size.
    input_size: int | None = None

    def __init__(
        self,
        *,
        spec: str,
        embed_dim: int,
        device: str = "cpu",
        precision: str = "fp32",
        max_batch: int = 64,
        text_cache_size: int = 4096,
    ) -> None:
        self.spec = spec
        self.embed_dim = int(embed_dim)
        self.device = str(device)
        self.precision = check_precision(self.device, precision)
        self.max_batch = int(max_batch)
        self._text_cache: OrderedDict[str, np.ndarray] = OrderedDict()
        self._text_cache_size = int(text_cache_size)
        self._text_lock = threading.Lock()
        self._hits = self._misses = self._tower_calls = 0

    # -- hooks --------------------------------------------------------------------------------
    @abstractmethod
    def _encode_image_batch(self, images: np.ndarray) -> np.ndarray:
        """uint8 (n, H, W, 3) with n <= max_batch -> (n, D) float features (any norm)."""

    @abstractmethod
    def _encode_text_batch(self, texts: list[str]) -> np.ndarray:
        """n <= max_batch strings -> (n, D) float features (any norm)."""

    def _compute_scope(self) -> contextlib.AbstractContextManager[None]:
        """The context every tower call runs in (torch encoders: their CPU thread budget)."""
        return contextlib.nullcontext()

    # -- public API ---------------------------------------------------------------------------
    def encode_images(self, images: np.ndarray) -> np.ndarray:
        """Embed RGB uint8 frames (N, H, W, 3) or one (H, W, 3) -> float32 (N, D), unit norm."""
        arr = as_image_batch(images)
        if len(arr) == 0:
            return np.zeros((0, self.embed_dim), np.float32)
        with self._compute_scope():
            chunks = [self._encode_image_batch(arr[i : i + self.max_batch]) for i in range(0, len(arr), self.max_batch)]
        return l2_normalize(np.concatenate(chunks, axis=0))

    def encode_image(self, image: np.ndarray) -> np.ndarray:
        """Embed one (H, W, 3) frame -> float32 (D,)."""
        if np.ndim(image) != 3:
            raise MarvlInputError(f"encode_image takes one (H, W, 3) frame, got shape {np.shape(image)}")
        return self.encode_images(image)[0]

    def encode_texts(self, texts: Sequence[str]) -> np.ndarray:
        """Embed texts -> float32 (N, D), unit norm; a text already seen skips the text tower."""
        if isinstance(texts, str):  # a bare string would otherwise be iterated per character
            texts = [texts]
        texts = list(texts)
        if not all(isinstance(t, str) for t in texts):
            raise TypeError("encode_texts takes a sequence of str")
        if not texts:
            return np.zeros((0, self.embed_dim), np.float32)
        with self._text_lock:  # one lock: concurrent callers never run the tower twice for a text
            cache = self._text_cache
            missing = list(dict.fromkeys(t for t in texts if t not in cache))
            self._misses += len(missing)
            self._hits += len(texts) - len(missing)
            fresh: dict[str, np.ndarray] = {}
            for i in range(0, len(missing), self.max_batch):
                chunk = missing[i : i + self.max_batch]
                with self._compute_scope():
                    emb = l2_normalize(self._encode_text_batch(chunk))
                self._tower_calls += 1
                for t, e in zip(chunk, emb, strict=True):
                    e.flags.writeable = False  # cached rows are shared; callers get copies below
                    fresh[t] = e
            out = np.stack([fresh[t] if t in fresh else cache[t] for t in texts])
            for t in texts:  # LRU bookkeeping, done after lookup so eviction cannot drop a needed row
                if t in fresh:
                    cache[t] = fresh.pop(t)
                if t in cache:
                    cache.move_to_end(t)
            while len(cache) > self._text_cache_size:
                cache.popitem(last=False)
        return out

    def text_cache_info(self) -> TextCacheInfo:
        with self._text_lock:
            return TextCacheInfo(self._hits, self._misses, len(self._text_cache), self._tower_calls)

    def clear_text_cache(self) -> None:
        with self._text_lock:
            self._text_cache.clear()

    @property
    def weights_id(self) -> str | None:
        """What identifies the weights beyond the spec, for files keyed on them (calibration): None where the
        spec names them fully (an open_clip ``arch@pretrained`` tag, ``tiny-random``'s fixed seed). Encoders
        whose weights can change under the same spec (``mini`` across package versions, a folder retrained
        in place) return their weights' sha256, so a threshold made with other weights is not reused."""
        return None

    def __repr__(self) -> str:
        fields = f"spec={self.spec!r}, embed_dim={self.embed_dim}, device={self.device!r}, precision={self.precision!r}"
        return f"{type(self).__name__}({fields})"


__all__ = [
    "ENV_RUNTIME",
    "PRECISIONS",
    "RUNTIMES",
    "BackboneError",
    "BackboneUnavailable",
    "Encoder",
    "TextCacheInfo",
    "as_image_batch",
    "check_precision",
    "check_runtime",
    "l2_normalize",
]

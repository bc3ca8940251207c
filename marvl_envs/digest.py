"""The checksums marvl_envs writes into its files and keys its caches by, in one place.

Their formulas are part of the file formats (goal manifests, calibration files, weights and fine-tune
configs already on disk): change one and every file written before fails its check.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from typing import Any

import numpy as np


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: str | os.PathLike[str]) -> str:
    """Of a file's bytes, read in 1 MiB chunks (weights files are tens of MB)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def canonical_json(obj: Any, *, allow_nan: bool = True) -> str:
    """Sorted keys, no spaces, ASCII: equal data gives equal text whatever the key order."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=allow_nan)


def sha256_json(obj: Any, *, allow_nan: bool = True) -> str:
    """Of :func:`canonical_json`."""
    return sha256_bytes(canonical_json(obj, allow_nan=allow_nan).encode("ascii"))


def sha256_image(image: np.ndarray) -> str:
    """Of the pixels (not the PNG bytes), so re-encoding an identical image keeps its hash."""
    arr = np.ascontiguousarray(image, dtype=np.uint8)
    return sha256_bytes(repr(arr.shape).encode() + arr.tobytes())


def short_digest(items: Sequence[str], length: int = 16) -> str:
    """A short digest of a list of strings (joined by the unit separator, which no text contains)."""
    return sha256_bytes("\x1f".join(items).encode())[:length]


__all__ = ["canonical_json", "sha256_bytes", "sha256_file", "sha256_image", "sha256_json", "short_digest"]

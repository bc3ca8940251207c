"""Image/text encoders (CLIP backbones) for MARVL rewards.

Importing this package is cheap: torch and open_clip load only when an encoder is built.

Example:
    >>> import numpy as np
    >>> from marvl_envs.encoders import get_encoder
    >>> enc = get_encoder("tiny-random", device="cpu")
    >>> enc.encode_images(np.zeros((2, 64, 64, 3), np.uint8)).shape
    (2, 64)
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .base import BackboneError, BackboneUnavailable, Encoder, TextCacheInfo
    from .spec import (
        DEFAULT_BACKBONE,
        BackboneSpec,
        clear_encoder_cache,
        get_encoder,
        parse_backbone,
        register_backbone_kind,
        resolve_backbone,
    )

_EXPORTS = {
    "Encoder": "base",
    "TextCacheInfo": "base",
    "BackboneError": "base",
    "BackboneUnavailable": "base",
    "BackboneSpec": "spec",
    "DEFAULT_BACKBONE": "spec",
    "clear_encoder_cache": "spec",
    "get_encoder": "spec",
    "parse_backbone": "spec",
    "register_backbone_kind": "spec",
    "resolve_backbone": "spec",
}
__all__ = [
    "DEFAULT_BACKBONE",
    "BackboneError",
    "BackboneSpec",
    "BackboneUnavailable",
    "Encoder",
    "TextCacheInfo",
    "clear_encoder_cache",
    "get_encoder",
    "parse_backbone",
    "register_backbone_kind",
    "resolve_backbone",
]


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        value = getattr(importlib.import_module(f".{_EXPORTS[name]}", __name__), name)
        globals()[name] = value  # later lookups skip __getattr__
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))

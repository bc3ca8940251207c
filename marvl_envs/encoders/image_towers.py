"""Trainable copies of a backbone's image tower, behind one interface (imports torch).

Here, not in the training package, because inference needs them too: a ``finetuned:<dir>`` encoder
rebuilds its base backbone's tower with :func:`image_tower` and loads the fine-tuned weights into it.

Scene-view decomposition initialises both the scene encoder E_s and the view encoder E_v from the
backbone's image tower. Backbones differ in how their tower is built and preprocessed, so each kind
gets a small wrapper that takes float frames in [0, 1] at the tower's input size and returns its
(unnormalised) embedding, and that names its *tail*: the layers stage 2 unfreezes (the last four
transformer blocks of a ViT plus its output norm and projection, or the last four conv blocks plus
the head of the ``mini`` CNN).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from .base import BackboneError, Encoder
from .resize import resize_frames

TAIL_BLOCKS = 4  # the paper unfreezes the last four transformer blocks in stage 2


class ClipVisualTower(nn.Module):
    """open_clip's ``model.visual`` with its input normalisation folded in."""

    def __init__(self, visual: nn.Module, mean: tuple[float, ...], std: tuple[float, ...]) -> None:
        super().__init__()
        self.visual = visual
        self.register_buffer("mean", torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.visual((x - self.get_buffer("mean")) / self.get_buffer("std"))

    def tail(self) -> list[nn.Parameter]:
        v: Any = self.visual
        blocks = getattr(getattr(v, "transformer", None), "resblocks", None)
        if blocks is None:
            raise BackboneError(
                f"fine-tuning needs a ViT image tower with transformer.resblocks; {type(v).__name__} has none"
            )
        params = [p for b in list(blocks)[-TAIL_BLOCKS:] for p in b.parameters()]
        for name in ("ln_post", "attn_pool", "head"):  # what follows the blocks in open_clip's ViT
            mod = getattr(v, name, None)
            if isinstance(mod, nn.Module):
                params += list(mod.parameters())
        if isinstance(getattr(v, "proj", None), nn.Parameter):
            params.append(v.proj)
        return params


class MiniTower(nn.Module):
    """The ``mini`` CNN (it normalises its input itself)."""

    def __init__(self, tower: nn.Module) -> None:
        super().__init__()
        self.tower = tower

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.tower(x)

    def tail(self) -> list[nn.Parameter]:
        t: Any = self.tower
        blocks = list(t.features)[-TAIL_BLOCKS:]  # the CNN's analogue of "the last four blocks"
        return [p for b in blocks for p in b.parameters()] + list(t.head.parameters())


@dataclass
class TowerInfo:
    """What fine-tuning needs to know about a backbone's image tower."""

    kind: str  # "openclip" or "mini"
    input_size: int
    embed_dim: int
    n_params: int


def image_tower(encoder: Encoder) -> tuple[nn.Module, TowerInfo]:
    """A fresh, trainable deep copy of ``encoder``'s image tower (the encoder itself is left untouched)."""
    from .mini import MiniEncoder
    from .openclip import OpenClipEncoder

    module: nn.Module
    if isinstance(encoder, OpenClipEncoder):
        visual: Any = encoder.model.visual
        size = visual.image_size
        size = int(size[0] if isinstance(size, tuple | list) else size)
        mean = tuple(float(m) for m in getattr(visual, "image_mean", None) or _transform_stat(encoder, "mean"))
        std = tuple(float(s) for s in getattr(visual, "image_std", None) or _transform_stat(encoder, "std"))
        module, kind = ClipVisualTower(copy.deepcopy(visual), mean, std), "openclip"
    elif isinstance(encoder, MiniEncoder):
        module, kind, size = MiniTower(copy.deepcopy(encoder.tower)), "mini", encoder.input_size
    else:
        raise BackboneError(
            f"cannot fine-tune backbone {encoder.spec!r} ({type(encoder).__name__}): scene-view decomposition "
            "supports open_clip ViTs ('openclip:...', 'tiny-random') and 'mini'"
        )
    module = module.float().train().requires_grad_(True)
    n = sum(p.numel() for p in module.parameters())
    return module, TowerInfo(kind=kind, input_size=int(size), embed_dim=encoder.embed_dim, n_params=n)


def _transform_stat(encoder: Any, which: str) -> tuple[float, ...]:
    """Mean/std from the encoder's open_clip eval transform (its Normalize step)."""
    for t in getattr(encoder.preprocess, "transforms", []):
        if hasattr(t, which):
            return tuple(getattr(t, which))
    raise BackboneError(f"{encoder.spec}: cannot find the image normalisation of its preprocessing")


def frames_to_input(frames: Any, size: int) -> torch.Tensor:
    """uint8 (N, H, W, 3) frames -> float (N, 3, size, size) in [0, 1]: one resize for training and inference."""
    return resize_frames(frames, size)


__all__ = [
    "TAIL_BLOCKS",
    "ClipVisualTower",
    "MiniTower",
    "TowerInfo",
    "frames_to_input",
    "image_tower",
]

"""The ``mini`` image tower: a small CNN from frames into all-MiniLM-L6-v2's 384-d text space.

Frames are resized to ``input_size`` (64 px) here, not by the caller, so the encoder, the data
collector and training all share one resize (bilinear with antialias, in uint8).
Normalisation constants are buffers of the model, so they travel with the weights.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

DEFAULT_ARCH: dict[str, Any] = {
    "name": "mini-cnn-v1",
    "input_size": 64,
    "stem_channels": 24,  # 5x5 stride-2 stem: 64 -> 32 px
    "channels": [32, 64, 128, 256],  # one stage per entry; stride 2 at the start of each but the first
    "blocks_per_stage": [1, 2, 2, 1],  # -> 32, 16, 8, 4 px
    "head_hidden": 384,
    "embed_dim": 384,
    # RGB mean / std of Meta-World frames (measured on the training set); refreshed by training
    "mean": [0.45, 0.42, 0.40],
    "std": [0.25, 0.25, 0.25],
}


def _conv_bn(c_in: int, c_out: int, stride: int, kernel: int = 3) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(c_in, c_out, kernel, stride, kernel // 2, bias=False),
        nn.BatchNorm2d(c_out),
        nn.ReLU(inplace=True),
    )


class MiniImageTower(nn.Module):
    """Plain conv-BN-ReLU stages, average + max pooling, a 2-layer MLP head (output not normalised)."""

    def __init__(self, arch: dict[str, Any]) -> None:
        super().__init__()
        self.arch = dict(arch)
        self.input_size = int(arch["input_size"])
        layers: list[nn.Module] = [_conv_bn(3, int(arch["stem_channels"]), stride=2, kernel=5)]
        c = int(arch["stem_channels"])
        for i, (width, blocks) in enumerate(zip(arch["channels"], arch["blocks_per_stage"], strict=True)):
            for j in range(int(blocks)):
                layers.append(_conv_bn(c, int(width), stride=2 if (j == 0 and i > 0) else 1))
                c = int(width)
        self.features = nn.Sequential(*layers)
        # avg pooling says "what is in the scene", max pooling "is there a strong local cue" (gripper at handle)
        self.head = nn.Sequential(
            nn.Linear(2 * c, int(arch["head_hidden"])),
            nn.ReLU(inplace=True),
            nn.Linear(int(arch["head_hidden"]), int(arch["embed_dim"])),
        )
        self.register_buffer("mean", torch.tensor(arch["mean"], dtype=torch.float32).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor(arch["std"], dtype=torch.float32).view(1, 3, 1, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: float (N, 3, S, S) in [0, 1] at ``input_size`` -> (N, embed_dim) unnormalised features."""
        mean, std = self.get_buffer("mean"), self.get_buffer("std")
        h = self.features((x - mean) / std)
        pooled = torch.cat([h.mean(dim=(2, 3)), h.amax(dim=(2, 3))], dim=1)
        return self.head(pooled)


def resize_uint8(frames: np.ndarray | torch.Tensor, size: int) -> torch.Tensor:
    """uint8 (N, H, W, 3) frames -> uint8 (N, 3, size, size), bilinear with antialias.

    Resizing in uint8 on the channels-last layout the frames already have is torch's fast path
    (~0.1 ms per 224 px frame on one core, ~25x the float path), and its output is exactly what the
    data collector stores, so training and inference see bit-identical inputs.
    """
    t = torch.as_tensor(np.ascontiguousarray(frames)) if isinstance(frames, np.ndarray) else frames
    x = t.permute(0, 3, 1, 2)  # a channels-last view, no copy
    if x.shape[-2:] == (size, size):
        return x.contiguous()
    return F.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False)


def resize_frames(frames: np.ndarray | torch.Tensor, size: int) -> torch.Tensor:
    """uint8 (N, H, W, 3) frames -> float (N, 3, size, size) in [0, 1], the tower's input."""
    return resize_uint8(frames, size).float().div_(255.0)


def resize_to_uint8(frames: np.ndarray, size: int) -> np.ndarray:
    """What the data collector stores: the tower's input as uint8 (N, size, size, 3)."""
    return resize_uint8(frames, size).permute(0, 2, 3, 1).contiguous().numpy()


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters())


def build_tower(arch: dict[str, Any] | None = None, **overrides: Any) -> MiniImageTower:
    merged = {**DEFAULT_ARCH, **(arch or {}), **overrides}
    return MiniImageTower(merged)


def check_arch(arch: dict[str, Any], required: Sequence[str] = tuple(DEFAULT_ARCH)) -> list[str]:
    """Names of required architecture keys that ``arch`` lacks (empty when complete)."""
    return [k for k in required if k not in arch]

"""The ``mini`` image tower: a small CNN from frames into all-MiniLM-L6-v2's 384-d text space (imports torch).

The encoder (``marvl_envs.encoders.mini``) and its training (``marvl_envs.training.mini``) both build
it from here. Frames reach it through :mod:`marvl_envs.encoders.resize` at ``input_size`` (64 px), one
resize for the encoder, the data collector and training. Normalisation constants are buffers of the
model, so they travel with the weights.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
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


def check_arch(arch: dict[str, Any], required: Sequence[str] = tuple(DEFAULT_ARCH)) -> list[str]:
    """Names of required architecture keys that ``arch`` lacks (empty when complete)."""
    return [k for k in required if k not in arch]


__all__ = [
    "DEFAULT_ARCH",
    "MiniImageTower",
    "check_arch",
]

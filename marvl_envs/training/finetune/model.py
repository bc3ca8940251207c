"""Scene encoder E_s, view encoder E_v and the reconstruction decoder D (paper Appendix C, fine-tuning table).

The decoder concatenates z_s and z_v, projects them to a small feature map, and upsamples it to the
image through transposed-convolution blocks with batch norm, CBAM attention and dropout; a final
bilinear resize gives the exact input size. The paper's decoder (ViT-B-32, 224 px, 512-d codes) starts
from 7x7 with channels [256, 128, 64, 32] over five blocks. For smaller towers the channels are scaled
down by a power of two so the decoder stays near 10% of one encoder's parameters (the paper's ratio);
the projection goes through a narrow hidden layer, without which a dense 1024 -> 256x7x7 layer alone
would be 15% of ViT-B-32.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import torch
from torch import nn
from torch.nn import functional as F

PAPER_CHANNELS = (256, 128, 64, 32)
TARGET_RATIO = 0.10  # decoder parameters / one encoder's parameters (paper: "approx. 10%")


class CBAM(nn.Module):
    """Convolutional Block Attention Module (Woo et al. 2018): channel, then spatial attention."""

    def __init__(self, channels: int, reduction: int = 16, kernel: int = 7) -> None:
        super().__init__()
        hidden = max(1, channels // reduction)
        self.mlp = nn.Sequential(nn.Conv2d(channels, hidden, 1), nn.ReLU(inplace=True), nn.Conv2d(hidden, channels, 1))
        self.spatial = nn.Conv2d(2, 1, kernel, padding=kernel // 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        channel = torch.sigmoid(self.mlp(x.mean((2, 3), keepdim=True)) + self.mlp(x.amax((2, 3), keepdim=True)))
        x = x * channel
        stats = torch.cat([x.mean(1, keepdim=True), x.amax(1, keepdim=True)], dim=1)
        return x * torch.sigmoid(self.spatial(stats))


class UpBlock(nn.Module):
    """x2 transposed conv (kernel 3) -> batch norm -> ReLU -> CBAM -> dropout."""

    def __init__(self, c_in: int, c_out: int, dropout: float) -> None:
        super().__init__()
        self.conv = nn.ConvTranspose2d(c_in, c_out, 3, stride=2, padding=1, output_padding=1, bias=False)
        self.bn = nn.BatchNorm2d(c_out)
        self.cbam = CBAM(c_out)
        self.drop = nn.Dropout2d(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.drop(self.cbam(F.relu(self.bn(self.conv(x)), inplace=True)))


@dataclass(frozen=True)
class DecoderConfig:
    embed_dim: int  # each code's size; the decoder's input is 2 * embed_dim (paper: 1024)
    image_size: int
    channels: tuple[int, ...] = PAPER_CHANNELS
    start: int = 7  # side of the first feature map
    blocks: int = 5
    hidden: int = 256  # the projection's bottleneck
    dropout: float = 0.1

    @staticmethod
    def scaled(embed_dim: int, image_size: int, encoder_params: int) -> DecoderConfig:
        """The paper's layout, its channels scaled so the decoder is closest to 10% of ``encoder_params``."""
        start = 7 if image_size % 7 == 0 else 4
        blocks = max(1, round(math.log2(max(image_size / start, 2))))
        candidates = [
            DecoderConfig(
                embed_dim, image_size, tuple(max(8, c >> shift) for c in PAPER_CHANNELS), start, blocks,
                hidden=max(32, 256 >> shift),
            )
            for shift in range(6)
        ]  # fmt: skip

        def distance(cfg: DecoderConfig) -> float:  # how far from 10%, on a log scale
            return abs(math.log(count_parameters(Decoder(cfg)) / max(1, encoder_params) / TARGET_RATIO))

        return min(candidates, key=distance)  # the first of equals, as the paper's widths come first

    def to_json(self) -> dict[str, Any]:
        d = asdict(self)
        d["channels"] = list(self.channels)
        return d

    @staticmethod
    def from_json(d: dict[str, Any]) -> DecoderConfig:
        return DecoderConfig(**{**d, "channels": tuple(d["channels"])})


class Decoder(nn.Module):
    """D(z_s, z_v) -> image in [0, 1] at ``image_size``."""

    def __init__(self, cfg: DecoderConfig) -> None:
        super().__init__()
        self.cfg = cfg
        c0 = cfg.channels[0]
        self.project = nn.Sequential(
            nn.Linear(2 * cfg.embed_dim, cfg.hidden), nn.ReLU(inplace=True), nn.Dropout(cfg.dropout),
            nn.Linear(cfg.hidden, c0 * cfg.start * cfg.start),
        )  # fmt: skip
        # channels per block: the paper's list, the first width repeated up front and the last one held
        widths = [c0, *cfg.channels, cfg.channels[-1]]
        widths = (widths + [cfg.channels[-1]] * cfg.blocks)[: cfg.blocks + 1]
        self.blocks = nn.Sequential(*[UpBlock(widths[i], widths[i + 1], cfg.dropout) for i in range(cfg.blocks)])
        self.head = nn.Conv2d(widths[-1], 3, 3, padding=1)

    def forward(self, z_s: torch.Tensor, z_v: torch.Tensor) -> torch.Tensor:
        cfg = self.cfg
        h = self.project(torch.cat([z_s, z_v], dim=1)).view(-1, cfg.channels[0], cfg.start, cfg.start)
        out = self.head(self.blocks(h))
        if out.shape[-1] != cfg.image_size:
            out = F.interpolate(out, size=(cfg.image_size, cfg.image_size), mode="bilinear", align_corners=False)
        return torch.sigmoid(out)


class SceneViewModel(nn.Module):
    """E_s, E_v (copies of one image tower) and D."""

    def __init__(self, scene: nn.Module, view: nn.Module, decoder: Decoder) -> None:
        super().__init__()
        self.scene = scene
        self.view = view
        self.decoder = decoder

    def encode(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.scene(x), self.view(x)


def count_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


__all__ = [
    "CBAM",
    "PAPER_CHANNELS",
    "TARGET_RATIO",
    "Decoder",
    "DecoderConfig",
    "SceneViewModel",
    "UpBlock",
    "count_parameters",
]

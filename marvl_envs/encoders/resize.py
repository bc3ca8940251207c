"""The one frame resize every image tower input goes through (imports torch).

The ``mini`` encoder, the fine-tuned encoder, the ``mini`` data collector and fine-tuning all call
these, so training and inference see bit-identical inputs: bilinear with antialias, in uint8.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F


def resize_uint8(frames: np.ndarray | torch.Tensor, size: int) -> torch.Tensor:
    """uint8 (N, H, W, 3) frames -> uint8 (N, 3, size, size), bilinear with antialias.

    Resizing in uint8 on the channels-last layout the frames already have is torch's fast path
    (~0.1 ms per 224 px frame on one core, ~25x the float path), and its output is exactly what the
    data collector stores, so training and inference see bit-identical inputs.
    """
    if isinstance(frames, np.ndarray):
        array = np.ascontiguousarray(frames)
        # torch warns on a read-only array (cached goal images are frozen); nothing here writes to it, but the
        # same-size path returns a tensor a caller may modify, so a frozen array is copied, never shared
        t = torch.as_tensor(array if array.flags.writeable else array.copy())
    else:
        t = frames
    x = t.permute(0, 3, 1, 2)  # a channels-last view, no copy
    if x.shape[-2:] == (size, size):
        return x.contiguous()
    return F.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False)


def resize_frames(frames: np.ndarray | torch.Tensor, size: int) -> torch.Tensor:
    """uint8 (N, H, W, 3) frames -> float (N, 3, size, size) in [0, 1], an image tower's input."""
    return resize_uint8(frames, size).float().div_(255.0)


def resize_to_uint8(frames: np.ndarray, size: int) -> np.ndarray:
    """What the data collector stores: the tower's input as uint8 (N, size, size, 3)."""
    return resize_uint8(frames, size).permute(0, 2, 3, 1).contiguous().numpy()


__all__ = [
    "resize_frames",
    "resize_to_uint8",
    "resize_uint8",
]

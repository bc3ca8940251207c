"""The base of encoders whose towers run in torch: precision, autocast and inference mode in one place.

Importing this module does not import torch (``marvl_envs.encoders.mini`` must stay cheap to import);
torch loads when an encoder is built.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from .base import Encoder


class TorchEncoder(Encoder):
    """An :class:`Encoder` whose towers are torch modules.

    Weights stay fp32; ``bf16`` / ``fp16`` come from autocast, so LayerNorm and softmax keep fp32
    accuracy. Every forward pass runs under ``torch.inference_mode`` (no autograd bookkeeping) and
    its features come back as float32 numpy on the CPU.
    """

    def __init__(self, **kwargs: Any) -> None:
        import torch

        super().__init__(**kwargs)
        self._torch = torch
        self._dtype = {"fp32": None, "bf16": torch.bfloat16, "fp16": torch.float16}[self.precision]

    def _autocast(self) -> Any:
        """The precision's autocast context (a no-op for ``fp32``)."""
        torch = self._torch
        dev = "cuda" if self.device.startswith("cuda") else "cpu"
        return torch.autocast(dev, dtype=self._dtype or torch.bfloat16, enabled=self._dtype is not None)

    @contextlib.contextmanager
    def _inference(self, *, autocast: bool = True) -> Iterator[None]:
        """Inference mode, plus the precision's autocast unless ``autocast=False`` (a tower that sets its own)."""
        with self._torch.inference_mode(), self._autocast() if autocast else contextlib.nullcontext():
            yield

    def _features(self, forward: Callable[[Any], Any], inputs: Any) -> np.ndarray:
        """``forward(inputs on the device)`` under :meth:`_inference` -> float32 numpy (n, D)."""
        x = inputs.to(self.device)
        with self._inference():
            feats = forward(x)
        return feats.float().cpu().numpy()

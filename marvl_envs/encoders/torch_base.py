"""The base of encoders whose towers run in torch: precision, autocast, inference mode and threads in one place.

Importing this module does not import torch (``marvl_envs.encoders.mini`` must stay cheap to import);
torch loads when an encoder is built.

Threads: on the CPU every encode runs on a budget of :data:`DEFAULT_ENCODER_THREADS` (1) torch threads, set
for the call and restored after it, whatever torch's process-wide count is. An RL loop encodes one frame (or
one frame per sub-env) at a time, and torch's default (one thread per core) then falls off a cliff as soon as
anything else wants a core: on a busy 2-core machine one ``mini`` frame took 0.46 s with the default against
5-8 ms on one thread, and a ViT-B-32 frame 1.4 s against 0.14 s (spinning OpenMP workers waiting for each
other at every op; ``bench/bench_encoder_threads.py`` measures it side by side). Override with the
environment variable ``MARVL_ENCODER_THREADS`` (a whole number, or ``torch`` to use torch's own count) or an
encoder's ``threads`` attribute.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from marvl_envs.errors import MarvlInputError

from .base import Encoder

ENV_ENCODER_THREADS = "MARVL_ENCODER_THREADS"
DEFAULT_ENCODER_THREADS = 1


def encoder_threads_from_env() -> int | None:
    """The CPU thread budget of an encode: ``$MARVL_ENCODER_THREADS`` (None for ``torch``: torch's own count),
    default :data:`DEFAULT_ENCODER_THREADS`."""
    raw = os.environ.get(ENV_ENCODER_THREADS, "").strip()
    if not raw:
        return DEFAULT_ENCODER_THREADS
    if raw.lower() == "torch":
        return None
    if not raw.isdigit() or int(raw) < 1:
        raise MarvlInputError(
            f"{ENV_ENCODER_THREADS}={raw!r}: expected a whole number of threads >= 1, or 'torch' to use torch's "
            "own thread count"
        )
    return int(raw)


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
        # torch threads per encode on the CPU (None: torch's own count); see the module docstring
        self.threads: int | None = encoder_threads_from_env()

    @contextlib.contextmanager
    def _compute_scope(self) -> Iterator[None]:
        """Run on ``self.threads`` torch threads (CPU only), restoring the process's count afterwards."""
        torch, threads = self._torch, self.threads
        if threads is None or not self.device.startswith("cpu") or torch.get_num_threads() == threads:
            yield
            return
        before = torch.get_num_threads()
        torch.set_num_threads(threads)
        try:
            yield
        finally:
            torch.set_num_threads(before)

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


__all__ = [
    "DEFAULT_ENCODER_THREADS",
    "ENV_ENCODER_THREADS",
    "TorchEncoder",
    "encoder_threads_from_env",
]

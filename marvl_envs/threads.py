"""One knob for the CPU thread pools of an RL loop: XLA (sbx/JAX), torch, OpenMP/BLAS and Mesa's llvmpipe.

Each of those libraries sizes its pool to every core by default. In an RL loop they run one after
another (render, encode, update) or, with several runs side by side, at once, and their spinning
workers then fight over the same cores: on this project's 2-core machine sbx's 2.5x faster update
bought nothing inside the real loop until every pool was capped (docs/site/performance.md, "Training loop").

Call :func:`limit_threads` before jax / torch / a simulator is first imported: XLA and llvmpipe read
their settings once, when they start. torch, if already imported, is capped on the spot.

Example:
    >>> from marvl_envs.threads import limit_threads
    >>> limit_threads(1)  # one core per run: two runs side by side on two cores
"""

from __future__ import annotations

import contextlib
import os
import sys

from marvl_envs.errors import MarvlInputError

THREAD_VARS = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS", "LP_NUM_THREADS")


def limit_threads(n: int) -> None:
    """Cap OpenMP, MKL, OpenBLAS, llvmpipe (``LP_NUM_THREADS``), XLA and torch at ``n`` threads each."""
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise MarvlInputError(f"limit_threads: n must be a whole number >= 1, got {n!r}")
    for var in THREAD_VARS:
        os.environ[var] = str(n)
    # XLA's CPU client: one intra-op thread and no Eigen pool when n == 1 (its pool spins between ops)
    flags = [f for f in os.environ.get("XLA_FLAGS", "").split() if not f.startswith(_XLA_PREFIXES)]
    flags += [f"--xla_cpu_multi_thread_eigen={'true' if n > 1 else 'false'}", f"intra_op_parallelism_threads={n}"]
    os.environ["XLA_FLAGS"] = " ".join(flags)
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(n)
        # only settable before torch's first parallel op; the intra-op cap is what matters
        with contextlib.suppress(RuntimeError):
            torch.set_num_interop_threads(n)


_XLA_PREFIXES = ("--xla_cpu_multi_thread_eigen", "intra_op_parallelism_threads")

__all__ = ["THREAD_VARS", "limit_threads"]

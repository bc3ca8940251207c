"""Figures without pyplot: ``matplotlib.figure.Figure`` saves to a file by itself.

No global ``matplotlib.use`` (a caller's interactive backend is left alone) and no pyplot figure manager
to close (a figure is freed with its last reference). matplotlib is imported only when a figure is made.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from matplotlib.figure import Figure


def subplots(
    nrows: int = 1, ncols: int = 1, *, figsize: tuple[float, float] | None = None, **kwargs: Any
) -> tuple[Figure, Any]:
    """``plt.subplots`` without pyplot: (figure, axes); ``kwargs`` go to ``Figure.subplots``."""
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    return fig, fig.subplots(nrows, ncols, **kwargs)


__all__ = ["subplots"]

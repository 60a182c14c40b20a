"""The grid of per-cell panels the report's figures share (four cells to a row)."""

from __future__ import annotations

import math
from typing import Any


def cell_axes(n: int) -> tuple[Any, Any]:
    """A figure with at least ``n`` axes, four to a row, the unused ones hidden; (figure, the first n axes)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ncol = min(4, n)
    nrow = math.ceil(n / ncol)
    fig, axes = plt.subplots(nrow, ncol, figsize=(max(5.5, 4.8 * ncol), 4.2 * nrow), squeeze=False)
    for ax in axes.flat[n:]:
        ax.axis("off")
    return fig, list(axes.flat[:n])


def close(fig: Any) -> None:
    import matplotlib.pyplot as plt

    plt.close(fig)

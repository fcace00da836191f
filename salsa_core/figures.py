"""Headless matplotlib for the PNG figures the tools write (training curves, trajectories, recall)."""

from __future__ import annotations

from pathlib import Path


def pyplot():
    """matplotlib.pyplot on the non-interactive Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    return plt


def save_figure(figure, png_path: str | Path, dpi: int = 100) -> Path:
    """Lay out ``figure``, write it to ``png_path`` (parent folders created) and close it."""
    figure.tight_layout()
    png_path = Path(png_path)
    png_path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(png_path, dpi=dpi)
    pyplot().close(figure)
    return png_path

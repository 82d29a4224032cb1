"""Matplotlib helpers shared by the tables, figures and previews."""

from __future__ import annotations

from pathlib import Path

__all__ = ["save_figure"]


def save_figure(fig, path) -> Path:
    """Lay out, write and close a matplotlib figure.

    The file is written under a temporary name and renamed (``AtomicFiles``), so an
    interrupted run leaves no half-written image; its folder is created. The format follows
    the suffix (PNG when there is none), and the figure is closed even when writing fails.

    Parameters
    ----------
    fig : matplotlib.figure.Figure
        The figure to write.
    path : str or pathlib.Path
        Where to write it; the suffix picks the format (``.png``, ``.pdf``, ``.svg`` ...).

    Returns
    -------
    pathlib.Path
        ``path`` as written.
    """
    import matplotlib.pyplot as plt

    from starbench.sim import AtomicFiles

    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        with AtomicFiles() as files:
            fig.savefig(files.add(path), format=path.suffix.lstrip(".").lower() or "png")
    finally:
        plt.close(fig)
    return path

"""Matplotlib helpers shared by the tables, figures and previews."""

from __future__ import annotations

from pathlib import Path

__all__ = ["save_figure"]


def save_figure(fig, path) -> Path:
    """Lay out, write (creating the folder; under a temporary name, then renamed) and close a
    figure; return its path."""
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

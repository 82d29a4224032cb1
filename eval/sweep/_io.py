"""Files of sweeps and datasets: atomic writes (write, fsync, rename: a reader never sees a
partial file) and the per-point file names."""

from __future__ import annotations

import os
from pathlib import Path

import pandas as pd

__all__ = ["atomic_write_parquet", "atomic_write_text", "point_paths"]


def atomic_write_parquet(df: pd.DataFrame, path: Path) -> None:
    """Write, fsync and rename: a reader never sees a partial file under ``path``."""
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    df.to_parquet(tmp, index=False)
    with open(tmp, "rb") as fh:
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def atomic_write_text(text: str, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "w", encoding="utf-8") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def point_paths(out: Path, i: int) -> tuple[Path, Path]:
    d = out / "points"
    return d / f"p{i:05d}.frames.parquet", d / f"p{i:05d}.stars.parquet"

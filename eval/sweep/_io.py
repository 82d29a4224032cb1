"""Files of sweeps and datasets: atomic writes (write, fsync, rename: a reader never sees a
partial file) and the per-point file names. Temporary files are named by the writing process
(:func:`starbench.sim.temporary_path`), so a clean-up can tell them from a user's files."""

from __future__ import annotations

import os
from pathlib import Path

import pandas as pd

from starbench.sim import temporary_path

__all__ = ["atomic_write_parquet", "atomic_write_text", "point_paths", "read_parquet_tag",
           "TAG_KEY"]

#: the Parquet schema-metadata key of the tag a point file carries (what it was computed for)
TAG_KEY = b"starbench_point"


def atomic_write_parquet(df: pd.DataFrame, path: Path, *, tag: str | None = None) -> None:
    """Write a table to Parquet, fsync and rename: a reader never sees a partial file under
    ``path``, and an interrupted write leaves only a temporary file named by this process.

    Parameters
    ----------
    df : pandas.DataFrame
        The table (its index is not written).
    path : pathlib.Path
        The file to write or replace; its folder must exist.
    tag : str, optional
        Stored in the file's schema metadata under ``TAG_KEY`` (:func:`read_parquet_tag`
        reads it back): what a point file was computed for, so a resumed run can tell a
        stale one.
    """
    import pyarrow as pa
    import pyarrow.parquet as pq

    tmp = temporary_path(path)
    try:
        table = pa.Table.from_pandas(df, preserve_index=False)
        if tag is not None:
            table = table.replace_schema_metadata({**(table.schema.metadata or {}),
                                                   TAG_KEY: tag.encode()})
        pq.write_table(table, tmp)
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def read_parquet_tag(path: Path) -> str | None:
    """The tag :func:`atomic_write_parquet` stored in a Parquet file (only the schema is read).

    Parameters
    ----------
    path : pathlib.Path
        The Parquet file.

    Returns
    -------
    str or None
        The tag, or None when the file carries none.
    """
    import pyarrow.parquet as pq

    meta = pq.read_schema(path).metadata or {}
    tag = meta.get(TAG_KEY)
    return None if tag is None else tag.decode()


def atomic_write_text(text: str, path: Path) -> None:
    """Write ``text`` (UTF-8), fsync and rename, like :func:`atomic_write_parquet`.

    Parameters
    ----------
    text : str
        The file's whole content.
    path : pathlib.Path
        The file to write or replace; its folder must exist.
    """
    tmp = temporary_path(path)
    try:
        with open(tmp, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def point_paths(out: Path, i: int) -> tuple[Path, Path]:
    """The two files of sweep point ``i`` under a results folder: its per-frame and per-star
    tables.

    Parameters
    ----------
    out : pathlib.Path
        The results folder of ``eval run``.
    i : int
        Point index in the sweep grid.

    Returns
    -------
    tuple of pathlib.Path
        ``out/points/pNNNNN.frames.parquet`` and ``out/points/pNNNNN.stars.parquet``.
    """
    d = out / "points"
    return d / f"p{i:05d}.frames.parquet", d / f"p{i:05d}.stars.parquet"

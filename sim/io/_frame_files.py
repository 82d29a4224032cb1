"""Frame files: OpenEXR (float32 channels ``clean_e`` and ``noisy_dn``, metadata in the
header) and the labels as Parquet beside it (same stem), both written atomically.

Temporary files are named by the process that writes them, ``.NAME.starbench-tmp.PID``
(:func:`temporary_path`), so a clean-up removes starbench's own debris and nothing of a
user's (``TEMPORARY_GLOB``). A frame's files are checked before any is written
(:func:`check_output_paths`) and renamed into place together, last of all.
"""

from __future__ import annotations

import errno
import json
import os
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from ..renderers._analytic import Frame

__all__ = ["write_frame", "read_frame", "labels_path", "temporary_path", "TEMPORARY_GLOB",
           "check_output_paths", "check_frame_siblings", "AtomicFiles"]

_META_KEY = "starbench_meta"
#: the schema-metadata key that marks a Parquet file beside a frame as starbench's own
_OWNED_KEY = b"starbench_frame"
_LEGACY_DEFECT_COLUMNS = {"row", "col", "kind", "charge_e"}
#: the names of starbench's temporary files (what a clean-up may remove)
TEMPORARY_TAG = ".starbench-tmp."
TEMPORARY_GLOB = f".*{TEMPORARY_TAG}*"
"""Glob of starbench's temporary files (:func:`temporary_path`), for cleaning up after a killed
run.
"""


def labels_path(exr_path: str | os.PathLike[str]) -> Path:
    """The label table's path beside a frame: ``FRAME.exr`` -> ``FRAME.parquet``.

    Parameters
    ----------
    exr_path : str or os.PathLike

    Returns
    -------
    pathlib.Path
    """
    return Path(exr_path).with_suffix(".parquet")


def temporary_path(path: str | os.PathLike[str]) -> Path:
    """The temporary name ``path`` is written under before its rename: ``.NAME.starbench-tmp.PID``.

    It lies in the same folder, since a rename within one file system is atomic.

    Parameters
    ----------
    path : str or os.PathLike

    Returns
    -------
    pathlib.Path
    """
    path = Path(path)
    return path.with_name(f".{path.name}{TEMPORARY_TAG}{os.getpid()}")


def check_output_paths(*paths: str | os.PathLike[str], option: str = "--out") -> None:
    """Fail before anything is written when one of ``paths`` cannot be written as a file.

    Each must not be an existing folder, and the nearest existing folder above it must be a
    writable folder (on a file system that takes new files: not ``/proc`` or ``/sys``).

    Parameters
    ----------
    *paths : str or os.PathLike
        The files to be written.
    option : str
        The command-line option named in the error.

    Raises
    ------
    IsADirectoryError, NotADirectoryError, PermissionError
        Naming the option and the path.
    """
    for raw in paths:
        path = Path(raw)
        if path.is_dir():
            msg = f"{option} {path}: it would be written as a file, but it is a folder"
            raise IsADirectoryError(errno.EISDIR, msg)
        probe = path.parent
        while not probe.exists() and probe.parent != probe:
            probe = probe.parent
        if not probe.is_dir():
            msg = f"{option} {path}: {probe} is not a folder"
            raise NotADirectoryError(errno.ENOTDIR, msg)
        real = probe.resolve()
        if real.parts[:2] in (("/", "proc"), ("/", "sys")) or not os.access(
                probe, os.W_OK | os.X_OK):
            msg = f"{option} {path}: the folder {probe} does not take new files"
            raise PermissionError(errno.EACCES, msg)


def check_frame_siblings(path: str | os.PathLike[str], *suffixes: str,
                         option: str = "--out") -> None:
    """Fail unless the files written beside a frame are absent or starbench's own.

    ``write_frame(path, ...)`` writes FRAME.parquet and FRAME<suffix> for each of ``suffixes``;
    each must be absent or a starbench frame's file (Parquet with starbench's schema metadata),
    so a user's ``notes.parquet`` is not overwritten by ``render --out notes.exr``.

    Parameters
    ----------
    path : str or os.PathLike
        The frame (``FRAME.exr``).
    *suffixes : str
        Further sibling suffixes (``".defects.parquet"``).
    option : str
        The command-line option named in the error.

    Raises
    ------
    FileExistsError
        Naming the file and what to do.
    """
    path = Path(path)
    for sib in (labels_path(path), *(path.with_suffix(s) for s in suffixes)):
        if not sib.exists() or sib.is_dir():  # a folder is check_output_paths' to refuse
            continue
        try:
            schema = pq.read_schema(sib)
        except Exception:  # not Parquet, or damaged: not known to be ours
            schema = None
        meta = (schema.metadata or {}) if schema is not None else {}
        # (a defects table without the marker is known by its columns)
        legacy = schema is not None and set(schema.names) == _LEGACY_DEFECT_COLUMNS
        if _META_KEY.encode() not in meta and _OWNED_KEY not in meta and not legacy:
            msg = (f"{option} {path}: {sib} exists and is not a starbench frame's file; "
                   f"writing the frame would replace it: move it or choose another {option}")
            raise FileExistsError(errno.EEXIST, msg)


class AtomicFiles:
    """Write several files as one step.

    Each file is written under its :func:`temporary_path` and renamed into place only when all
    were written; on any error the temporary files are removed and no final file is touched.
    ``with AtomicFiles() as files: tmp = files.add(final); write(tmp)``.
    """

    def __init__(self):
        self._pending: list[tuple[Path, Path]] = []

    def add(self, final: str | os.PathLike[str]) -> Path:
        """Register ``final`` and return the temporary path to write it to.

        Parameters
        ----------
        final : str or os.PathLike
            Where the file should end up.

        Returns
        -------
        pathlib.Path
        """
        final = Path(final)
        tmp = temporary_path(final)
        self._pending.append((tmp, final))
        return tmp

    def __enter__(self) -> AtomicFiles:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            try:
                for tmp, _ in self._pending:
                    with open(tmp, "rb") as fh:
                        os.fsync(fh.fileno())
                for tmp, final in self._pending:
                    os.replace(tmp, final)
            except BaseException:
                self._discard()
                raise
        else:
            self._discard()

    def _discard(self) -> None:
        for tmp, _ in self._pending:
            tmp.unlink(missing_ok=True)


def write_frame(path: str | os.PathLike[str], frame: Frame, noisy_dn: np.ndarray | None = None,
                *, extra_meta: dict | None = None,
                extra_tables: dict[str, pd.DataFrame] | None = None) -> tuple[Path, Path]:
    """Write FRAME.exr (the clean frame, and the noisy one) and FRAME.parquet (the labels).

    Every target is checked first (:func:`check_output_paths`); then each file is written to
    its temporary name and all are renamed into place at the end, so a failure leaves no file
    changed and no temporary file behind.

    Parameters
    ----------
    path : str or os.PathLike
        ``FRAME.exr``; the labels go to ``FRAME.parquet``.
    frame : Frame
        The rendered frame.
    noisy_dn : numpy.ndarray, optional
        Its noisy read-out, DN; None writes the clean frame only.
    extra_meta : dict, optional
        Added to the metadata header.
    extra_tables : dict of str to pandas.DataFrame, optional
        ``{suffix: table}`` written beside as ``FRAME<suffix>`` (``".defects.parquet"``)
        in the same step.

    Returns
    -------
    exr_path : pathlib.Path
        The frame.
    labels_path : pathlib.Path
        The labels (``.parquet``).

    Raises
    ------
    ValueError
        ``path`` does not end in ``.exr``.
    """
    import OpenEXR

    path = Path(path)
    if path.suffix.lower() != ".exr":
        msg = f"frame path must end in .exr, got {str(path)!r}"
        raise ValueError(msg)
    lpath = labels_path(path)
    extras = {path.with_suffix(suffix): df for suffix, df in (extra_tables or {}).items()}
    check_output_paths(path, lpath, *extras)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = dict(frame.meta)
    if extra_meta:
        meta.update(extra_meta)
    meta_json = json.dumps(meta, default=jsonable)
    channels = {"clean_e": np.ascontiguousarray(frame.clean_e, dtype=np.float32)}
    if noisy_dn is not None:
        if noisy_dn.shape != frame.clean_e.shape:
            msg = f"noisy_dn shape {noisy_dn.shape} differs from clean_e {frame.clean_e.shape}"
            raise ValueError(msg)
        channels["noisy_dn"] = np.ascontiguousarray(noisy_dn, dtype=np.float32)
    header = {
        "compression": OpenEXR.ZIP_COMPRESSION,
        "type": OpenEXR.scanlineimage,
        _META_KEY: meta_json,
        "scene_name": str(meta.get("scene_name", "")),
    }
    table = pa.Table.from_pandas(frame.labels, preserve_index=False)
    table = table.replace_schema_metadata({**(table.schema.metadata or {}),
                                           _META_KEY.encode(): meta_json.encode()})
    with AtomicFiles() as files:
        for extra, df in extras.items():
            t = pa.Table.from_pandas(df, preserve_index=False)
            t = t.replace_schema_metadata({**(t.schema.metadata or {}),
                                           _OWNED_KEY: path.name.encode()})
            pq.write_table(t, files.add(extra))
        pq.write_table(table, files.add(lpath))
        tmp = files.add(path)  # the EXR is renamed last: it marks a complete frame
        try:
            with OpenEXR.File(header, channels) as f:
                f.write(str(tmp))
        except RuntimeError as exc:  # OpenEXR's error for a file it cannot create
            msg = f"cannot write {path}: {exc}"
            raise OSError(errno.EIO, msg) from None
    return path, lpath


def read_frame(path: str | os.PathLike[str]) -> tuple[Frame, np.ndarray | None]:
    """Read a frame written by :func:`write_frame`.

    Parameters
    ----------
    path : path
        ``FRAME.exr``; its labels are read from ``FRAME.parquet`` when present.

    Returns
    -------
    Frame
        Clean signal, labels and metadata.
    ndarray or None
        The noisy read-out (DN), if the file has one.
    """
    import OpenEXR

    path = Path(path)
    if not path.exists():
        msg = f"frame file not found: {path}"
        raise FileNotFoundError(msg)
    try:
        with OpenEXR.File(str(path), separate_channels=True) as f:
            # Read the header values while the file is open: the header dict does not keep
            # them after close (seen with openexr 3.5).
            meta_text = str(f.header().get(_META_KEY, "{}"))
            ch = f.channels()
            if "clean_e" not in ch:
                msg = (f"{path}: an EXR without the channel clean_e (has {sorted(ch)}): not a "
                       f"starbench frame")
                raise OSError(errno.EINVAL, msg)
            clean = np.array(ch["clean_e"].pixels, dtype=np.float32)
            noisy = (np.array(ch["noisy_dn"].pixels, dtype=np.float32) if "noisy_dn" in ch
                     else None)
    except (RuntimeError, ValueError) as exc:  # OpenEXR's errors for a file it cannot parse
        # (a truncated file: "Invalid part index '0': file has 0 parts", a ValueError)
        msg = f"{path}: not a readable OpenEXR file (truncated or damaged: {exc})"
        raise OSError(errno.EIO, msg) from None
    try:
        meta = json.loads(meta_text)
    except ValueError:
        msg = f"{path}: the frame metadata header is not JSON"
        raise OSError(errno.EIO, msg) from None
    lpath = labels_path(path)
    labels = pd.read_parquet(lpath) if lpath.exists() else pd.DataFrame()
    return Frame(clean, labels, meta), noisy


def jsonable(o):
    """A JSON-serialisable stand-in for ``o`` (numpy scalars and arrays; anything else as str).

    For ``json.dumps(..., default=jsonable)``.

    Parameters
    ----------
    o : object

    Returns
    -------
    int, float, list or str
    """
    if isinstance(o, np.integer):
        return int(o)
    if isinstance(o, np.floating):
        return float(o)
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)

"""A small on-disk cache for deterministic tables (the noise model's dark-pixel CDFs).

A table is stored under a key that hashes its inputs, the source code of the functions that
compute it and the numpy/scipy versions, so a change to any of them computes it anew instead
of reading a stale file. A table is a folder of .npy files (read as copy-on-write memory
maps, so what a process does not use is never read), written under a temporary name and
renamed into place (atomic: parallel workers may race, none reads half a table); a folder that
cannot be read back with the expected key and arrays is recomputed and replaced.
``STARBENCH_CACHE_DIR`` moves the cache (as for the catalogue's Parquet cache);
``STARBENCH_NO_TABLE_CACHE=1`` turns it off.
"""

from __future__ import annotations

import hashlib
import inspect
import os
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

__all__ = ["cached_arrays", "table_cache_dir"]


def table_cache_dir() -> Path:
    """Folder of the cached tables (``$STARBENCH_CACHE_DIR/tables`` if that is set)."""
    env = os.environ.get("STARBENCH_CACHE_DIR")
    if env:
        return Path(env) / "tables"
    import platformdirs

    return Path(platformdirs.user_cache_dir("starbench")) / "tables"


def _code_text(fn) -> str:
    fn = getattr(fn, "py_func", fn)  # numba dispatchers: their Python source
    try:
        return inspect.getsource(fn)
    except (OSError, TypeError):
        return repr(fn)


def cached_arrays(kind: str, inputs: tuple, compute: Callable[[], Sequence[np.ndarray]], *,
                  code: Sequence = ()) -> tuple[np.ndarray, ...]:
    """``compute()`` (a tuple of arrays), read from the cache when the same ``inputs`` and
    ``code`` (functions whose source enters the key) were computed before.

    The key is a SHA-256 of ``kind``, ``inputs``, the numpy and scipy versions and the
    source of ``code``; entries are ``.npy`` files under :func:`table_cache_dir`, written to
    a temporary folder and renamed, so a reader never sees a half-written entry. An
    unreadable or read-only cache just recomputes; ``STARBENCH_NO_TABLE_CACHE=1`` skips it.

    Parameters
    ----------
    kind : str
        A name for the table (the entry folder's prefix).
    inputs : tuple
        Everything the result depends on, by its ``repr``.
    compute : callable
        Builds the arrays when there is no entry.
    code : sequence of callable
        Functions whose source text enters the key (a code change invalidates it).

    Returns
    -------
    tuple of numpy.ndarray
        The arrays; from the cache as copy-on-write memory maps.
    """
    if os.environ.get("STARBENCH_NO_TABLE_CACHE") == "1":
        return tuple(compute())
    import scipy

    h = hashlib.sha256()
    h.update(repr((kind, inputs, np.__version__, scipy.__version__)).encode())
    for fn in code:
        h.update(_code_text(fn).encode())
    key = h.hexdigest()
    folder = table_cache_dir() / f"{kind}-{key[:32]}"
    try:
        if (folder / "key").read_text() == key:
            n = int((folder / "n").read_text())
            # Copy-on-write maps: nothing is read until used, and a caller that writes gets
            # its own pages (the file never changes).
            return tuple(np.asarray(np.load(folder / f"a{i}.npy", mmap_mode="c",
                                            allow_pickle=False)) for i in range(n))
    except (OSError, ValueError, EOFError):
        pass  # absent or unreadable: compute it
    out = tuple(np.asarray(a) for a in compute())
    tmp = folder.parent / f".{folder.name}.{os.getpid()}.tmp"
    try:
        folder.parent.mkdir(parents=True, exist_ok=True)
        if tmp.exists():
            shutil.rmtree(tmp)
        tmp.mkdir()
        for i, a in enumerate(out):
            np.save(tmp / f"a{i}.npy", a, allow_pickle=False)
        (tmp / "n").write_text(str(len(out)))
        (tmp / "key").write_text(key)  # written last: a folder with its key is complete
        if folder.exists():  # unreadable or stale: replace it
            shutil.rmtree(folder, ignore_errors=True)
        os.replace(tmp, folder)
    except OSError:
        shutil.rmtree(tmp, ignore_errors=True)  # read-only cache, or a racing writer won
    return out

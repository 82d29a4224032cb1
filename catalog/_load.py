"""Finding the catalogue files, parsing them once, and caching the table as Parquet."""

from __future__ import annotations

import hashlib
import logging
import os
import re
import time
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING

import platformdirs

if TYPE_CHECKING:  # pandas loads on first use: a pattern-database solve never needs it
    import pandas as pd

from ._parse import COLUMNS, CatalogError, parse_file

__all__ = [
    "CatalogSource",
    "resolve_source",
    "load_tycho2",
    "embedded_dir",
    "user_catalog_dir",
    "cache_dir",
    "PARSER_VERSION",
]

log = logging.getLogger("starbench")

# Bump when the parsed columns or their meaning change: it is part of the cache key.
PARSER_VERSION = "1"

_MAIN_RE = re.compile(r"^tyc2(\.dat(\.\d\d)?|_.*\.dat)(\.gz)?$")
_SUPPL_RE = re.compile(r"^suppl_1\.dat(\.gz)?$")


def embedded_dir() -> Path:
    """The folder of the embedded subset (VT < 9.0 main records and all of Supplement-1).

    Returns
    -------
    pathlib.Path
    """
    return Path(str(resources.files("starbench.catalog") / "data"))


def user_catalog_dir() -> Path:
    """Where ``starbench catalog fetch`` puts the full catalogue by default (the user cache).

    Returns
    -------
    pathlib.Path
    """
    return Path(platformdirs.user_cache_dir("starbench")) / "tycho2"


def cache_dir() -> Path:
    """Where parsed tables and pattern databases are cached (``$STARBENCH_CACHE_DIR`` overrides).

    Returns
    -------
    pathlib.Path
    """
    env = os.environ.get("STARBENCH_CACHE_DIR")
    return Path(env) if env else Path(platformdirs.user_cache_dir("starbench")) / "parsed"


@dataclass(frozen=True)
class CatalogSource:
    """The files a catalogue is read from, and which rule chose them.

    Attributes
    ----------
    kind : str
        ``"argument"``, ``"environment"``, ``"user-cache"`` or ``"embedded"``.
    path : pathlib.Path
        The file or folder given or found.
    files : tuple of pathlib.Path
        The Tycho-2 files read from it (the uncompressed copy where both X and X.gz exist).
    """

    kind: str  # "argument", "environment", "user-cache", "embedded"
    path: Path
    files: tuple[Path, ...] = field(default=())


def _catalog_files(path: Path) -> tuple[Path, ...]:
    if path.is_file():
        return (path,)
    if not path.is_dir():
        msg = f"catalogue path does not exist: {path}"
        raise CatalogError(msg)
    names = sorted(p for p in path.iterdir() if _MAIN_RE.match(p.name) or _SUPPL_RE.match(p.name))
    # Prefer the uncompressed copy when both X and X.gz are present.
    stems = {p.name for p in names}
    files = tuple(p for p in names if not (p.suffix == ".gz" and p.name[:-3] in stems))
    if not any(_MAIN_RE.match(p.name) for p in files):
        msg = (
            f"{path}: no Tycho-2 main-catalogue file (tyc2.dat, tyc2.dat.NN[.gz]) found; "
            "run `starbench catalog fetch` or pass --catalog"
        )
        raise CatalogError(msg)
    return files


def resolve_source(catalog: str | os.PathLike[str] | None = None) -> CatalogSource:
    """Which catalogue to read: ``catalog`` > ``$STARBENCH_CATALOG`` > user cache > embedded subset.

    Parameters
    ----------
    catalog : str or os.PathLike, optional
        A Tycho-2 file or a folder holding ``tyc2.dat[.NN][.gz]`` (and ``suppl_1.dat``).

    Returns
    -------
    CatalogSource

    Raises
    ------
    CatalogError
        The path does not exist or holds no main-catalogue file.
    """
    if catalog is not None:
        p = Path(catalog)
        return CatalogSource("argument", p, _catalog_files(p))
    env = os.environ.get("STARBENCH_CATALOG")
    if env:
        p = Path(env)
        return CatalogSource("environment", p, _catalog_files(p))
    user = user_catalog_dir()
    if user.is_dir() and any(_MAIN_RE.match(p.name) for p in user.iterdir()):
        return CatalogSource("user-cache", user, _catalog_files(user))
    emb = embedded_dir()
    return CatalogSource("embedded", emb, _catalog_files(emb))


def _sha256_of(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


#: the memo of catalogue files' sha256 in cache_dir(): {resolved path: [size, mtime_ns,
#: inode, sha256]}
SHA_MEMO = "sha256-memo.json"


def _sha256(path: Path) -> str:
    """A file's sha256, memoised by its size, modification time (ns) and inode: hashing the
    embedded 8 MB catalogue is 14 ms of every ``starbench solve`` process, which only needs
    the key of its cached pattern database. A file changed in any of the three is hashed
    again (as git's index trusts a file's stat); a memo that cannot be read or written is
    ignored."""
    import json

    try:
        st = path.stat()
        key = str(path.resolve())
    except OSError:
        return _sha256_of(path)
    stamp = [int(st.st_size), int(st.st_mtime_ns), int(st.st_ino)]
    memo_path = cache_dir() / SHA_MEMO
    try:
        memo = json.loads(memo_path.read_text())
        if not isinstance(memo, dict):
            memo = {}
    except (OSError, ValueError):
        memo = {}
    got = memo.get(key)
    if isinstance(got, list) and len(got) == 4 and got[:3] == stamp and isinstance(got[3], str):
        return got[3]
    digest = _sha256_of(path)
    memo[key] = [*stamp, digest]
    try:
        memo_path.parent.mkdir(parents=True, exist_ok=True)
        tmp = memo_path.with_name(f".{SHA_MEMO}.tmp{os.getpid()}")
        tmp.write_text(json.dumps(memo))
        os.replace(tmp, memo_path)
    except OSError:
        pass
    return digest


def catalog_cache_key(files: tuple[Path, ...], errors: str) -> str:
    h = hashlib.sha256(f"starbench-tycho2-v{PARSER_VERSION}-{errors}".encode())
    for f in files:
        h.update(f.name.encode())
        h.update(_sha256(f).encode())
    return h.hexdigest()[:32]


def _parse_all(files: tuple[Path, ...], errors: str) -> pd.DataFrame:
    import pandas as pd
    parts = [parse_file(f, errors=errors) for f in files]
    table = pd.concat(parts, ignore_index=True)[COLUMNS]
    table["source"] = table["source"].astype("category")
    table["pos_flag"] = table["pos_flag"].astype("category")
    table["mag_flag"] = table["mag_flag"].astype("category")
    return table


def _check_cached(table: pd.DataFrame) -> None:
    """The Parquet cache holds the parser's columns with numeric positions and magnitudes."""
    import pandas as pd
    missing = [c for c in COLUMNS if c not in table.columns]
    if missing:
        msg = f"missing columns {missing}"
        raise ValueError(msg)
    for col in ("ra_deg", "dec_deg", "v_mag"):
        if not pd.api.types.is_float_dtype(table[col]):
            msg = f"column {col} has dtype {table[col].dtype}, expected float"
            raise ValueError(msg)


def load_tycho2(
    catalog: str | os.PathLike[str] | None = None,
    *,
    errors: str = "raise",
    use_cache: bool = True,
    timing: dict | None = None,
    allow_empty: bool = False,
) -> pd.DataFrame:
    """Load Tycho-2 (main + Supplement-1) as one DataFrame, positions ICRS at J2000.0.

    Parameters
    ----------
    catalog
        A file or folder; when None, ``$STARBENCH_CATALOG``, then the folder
        ``starbench catalog fetch`` fills, then the embedded subset.
    errors
        ``"raise"`` (default) stops at the first malformed record; ``"skip"`` drops such
        records with one warning giving the count.
    use_cache
        Read/write the parsed table as Parquet keyed by the files' sha256.
    timing
        If a dict is given, ``{"seconds": .., "cached": bool}`` is stored in it.
    allow_empty
        Accept a catalogue with no records (default: a CatalogError, so that an empty file
        cannot render starless frames unnoticed).

    Returns
    -------
    pandas.DataFrame
        Columns :data:`COLUMNS`; ``attrs`` holds ``source`` and ``path``.
    """
    import pandas as pd
    t0 = time.perf_counter()
    src = resolve_source(catalog)
    table = None
    cached = False
    cpath = None
    if use_cache:
        cpath = cache_dir() / f"tycho2-{catalog_cache_key(src.files, errors)}.parquet"
        if cpath.exists():
            try:
                table = pd.read_parquet(cpath)
                _check_cached(table)
                cached = True
            except Exception as exc:  # a damaged cache is rebuilt, never trusted
                log.warning("ignoring unreadable catalogue cache %s: %s", cpath, exc)
                table = None
    if table is None:
        table = _parse_all(src.files, errors)
        if cpath is not None:
            try:
                cpath.parent.mkdir(parents=True, exist_ok=True)
                tmp = cpath.with_suffix(f".tmp{os.getpid()}")
                table.to_parquet(tmp, index=False)
                os.replace(tmp, cpath)  # atomic: a half-written cache is never read
            except OSError as exc:  # a read-only cache costs time, never correctness
                log.warning("could not write the catalogue cache %s: %s", cpath, exc)
    if len(table) == 0 and not allow_empty:
        msg = (f"catalogue {src.path} ({src.kind}) holds no star records; give a Tycho-2 "
               f"file or folder with stars (allow_empty=True accepts an empty one)")
        raise CatalogError(msg)
    table.attrs["source"] = src.kind
    table.attrs["path"] = str(src.path)
    if timing is not None:
        timing["seconds"] = time.perf_counter() - t0
        timing["cached"] = cached
    return table

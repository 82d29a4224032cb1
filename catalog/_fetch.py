"""Downloading the full Tycho-2 from CDS, and rebuilding the embedded subset from it."""

from __future__ import annotations

import gzip
import hashlib
import logging
import os
import re
import urllib.error
import urllib.request
from collections.abc import Iterable, Mapping
from pathlib import Path

from tqdm.auto import tqdm

from ._load import embedded_dir
from ._parse import CatalogError
from ._spec import TYC2_LAYOUT

__all__ = ["CDS_BASE_URL", "CDS_FILES", "known_checksums", "fetch", "build_subset", "sha256_of"]

log = logging.getLogger("starbench")

CDS_BASE_URL = "https://cdsarc.cds.unistra.fr/ftp/I/259/"
"""Where CDS serves Tycho-2 (catalogue I/259)."""
CDS_FILES = (
    ("ReadMe",)
    + tuple(f"tyc2.dat.{i:02d}.gz" for i in range(20))
    + ("suppl_1.dat.gz", "suppl_2.dat.gz", "index.dat.gz")
)
"""The I/259 files :func:`fetch` downloads: the ReadMe, the 20 main-catalogue parts, both
supplements and the index (the PostScript/PDF guide is documentation only).
"""


def known_checksums() -> dict[str, str]:
    """The sha256 of the uncompressed CDS originals, read from the shipped PROVENANCE.md.

    Returns
    -------
    dict of str to str
        File name (without ``.gz``) -> hex sha256.
    """
    text = (embedded_dir() / "PROVENANCE.md").read_text(encoding="utf-8")
    return {m.group(2): m.group(1) for m in re.finditer(r"^([0-9a-f]{64})\s+(\S+)$", text, re.M)}


def sha256_of(path: Path) -> str:
    """The sha256 of a file's content, of the uncompressed bytes if it is gzipped.

    Parameters
    ----------
    path : pathlib.Path
        The file.

    Returns
    -------
    str
        Hex digest.

    Raises
    ------
    CatalogError
        If the file cannot be read (including a truncated gzip stream).
    """
    h = hashlib.sha256()
    with path.open("rb") as raw:
        magic = raw.read(2)
    opener = gzip.open if magic == b"\x1f\x8b" else open
    try:
        with opener(path, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 20), b""):
                h.update(chunk)
    except (EOFError, OSError) as exc:
        msg = f"{path}: cannot read ({exc})"
        raise CatalogError(msg) from None
    return h.hexdigest()


def _original_name(name: str) -> str:
    return name[:-3] if name.endswith(".gz") else name


def _download(url: str, part: Path, *, timeout_s: float, progress: bool) -> None:
    """Download url into part, resuming from its current size with an HTTP Range request."""
    have = part.stat().st_size if part.exists() else 0
    req = urllib.request.Request(url)
    if have:
        req.add_header("Range", f"bytes={have}-")
    try:
        resp = urllib.request.urlopen(req, timeout=timeout_s)
    except urllib.error.HTTPError as exc:
        if exc.code == 416 and have:  # nothing left to fetch
            return
        msg = f"download of {url} failed: HTTP {exc.code} {exc.reason}"
        raise CatalogError(msg) from None
    except urllib.error.URLError as exc:
        msg = f"download of {url} failed: {exc.reason}"
        raise CatalogError(msg) from None
    with resp:
        if have and resp.status != 206:  # server ignored Range: start over
            have = 0
        total = resp.headers.get("Content-Length")
        total = int(total) + have if total is not None else None
        mode = "ab" if have else "wb"
        with part.open(mode) as out, tqdm(
            total=total, initial=have, unit="B", unit_scale=True, desc=part.name[:-5],
            disable=not progress, leave=False,
        ) as bar:
            while True:
                chunk = resp.read(1 << 16)
                if not chunk:
                    break
                out.write(chunk)
                bar.update(len(chunk))
    if total is not None and part.stat().st_size < total:
        msg = f"connection closed after {part.stat().st_size} of {total} bytes"
        raise OSError(msg)


def fetch(
    dest: str | os.PathLike[str],
    *,
    base_url: str = CDS_BASE_URL,
    files: Iterable[str] = CDS_FILES,
    checksums: Mapping[str, str] | None = None,
    timeout_s: float = 60.0,
    retries: int = 3,
    progress: bool = True,
) -> list[Path]:
    """Download Tycho-2 into ``dest``: resumable, each file checked against its sha256.

    A file already present with the right checksum is skipped. A partial download is kept
    as ``NAME.part`` and resumed with an HTTP Range request; a finished file whose checksum is
    wrong is removed and an error raised. Checksums are of the uncompressed originals
    (PROVENANCE.md).

    Parameters
    ----------
    dest : str or os.PathLike
        Folder to download into (created if missing).
    base_url : str
        Where the files are served.
    files : iterable of str
        File names under ``base_url``.
    checksums : mapping of str to str, optional
        Name -> sha256 of the uncompressed file; None: :func:`known_checksums`.
    timeout_s : float
        Socket timeout per request, seconds.
    retries : int
        Tries per file before giving up.
    progress : bool
        Show a progress bar on stderr.

    Returns
    -------
    list of pathlib.Path
        The downloaded (or already present) files, in ``files`` order.

    Raises
    ------
    CatalogError
        A file with no known checksum, a download that fails ``retries`` times, or a checksum
        mismatch.
    """
    dest = Path(dest)
    dest.mkdir(parents=True, exist_ok=True)
    sums = dict(known_checksums() if checksums is None else checksums)
    done = []
    for name in files:
        target = dest / name
        want = sums.get(_original_name(name))
        if want is None:
            msg = f"no known sha256 for {name}; refusing to fetch an unchecked file"
            raise CatalogError(msg)
        if target.exists() and sha256_of(target) == want:
            log.info("%s: present, checksum ok", name)
            done.append(target)
            continue
        part = dest / f"{name}.part"
        url = base_url.rstrip("/") + "/" + name
        for attempt in range(1, retries + 1):
            try:
                _download(url, part, timeout_s=timeout_s, progress=progress)
                break
            except (CatalogError, OSError, TimeoutError) as exc:
                if attempt == retries:
                    raise CatalogError(f"{name}: {exc} (after {retries} tries; rerun to resume)"
                                       ) from None
                log.warning("%s: %s; retrying (%d/%d)", name, exc, attempt, retries)
        got = sha256_of(part)
        if got != want:
            part.unlink()
            msg = f"{name}: sha256 mismatch (expected {want}, got {got}); removed the download"
            raise CatalogError(msg)
        os.replace(part, target)
        done.append(target)
    return done


def build_subset(
    src_dir: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    vt_max: float = 9.0,
    checksums: Mapping[str, str] | None = None,
) -> dict:
    """Rebuild the embedded subset: main records with VT (bytes 124-129) < ``vt_max``.

    The full files in ``src_dir`` (``tyc2.dat.00``..``19``, gzipped or not) are first checked
    against their sha256. Lines are kept byte for byte, in the original order, and written
    with gzip level 9 and no name or time stamp (``gzip -n -9``), so the output is
    reproducible.

    Parameters
    ----------
    src_dir : str or os.PathLike
        Folder with the full main catalogue.
    out : str or os.PathLike
        The gzipped subset file to write (atomically).
    vt_max : float
        Keep records with Tycho VT magnitude below this.
    checksums : mapping of str to str, optional
        Name -> sha256; None: :func:`known_checksums`.

    Returns
    -------
    dict
        ``out``, ``records`` (total kept), ``per_file`` (kept per input file) and
        ``sha256_uncompressed`` of the output.

    Raises
    ------
    CatalogError
        ``out`` is a folder, or an input file is missing or has the wrong checksum.
    """
    src_dir = Path(src_dir)
    sums = dict(known_checksums() if checksums is None else checksums)
    names = sorted(n for n in sums if re.fullmatch(r"tyc2\.dat\.\d\d", n))
    vt = TYC2_LAYOUT.field("VTmag")
    kept_per_file: dict[str, int] = {}
    h = hashlib.sha256()
    out = Path(out)
    if out.is_dir():
        msg = f"--out {out}: the subset is written as a file, but it is a folder"
        raise CatalogError(msg)
    # named by this process (as starbench.sim.temporary_path): never a user's OUT.tmp
    tmp = out.with_name(f".{out.name}.starbench-tmp.{os.getpid()}")
    with tmp.open("wb") as raw, gzip.GzipFile(filename="", mode="wb", compresslevel=9,
                                              fileobj=raw, mtime=0) as gz:
        for name in names:
            path = src_dir / name
            if not path.exists():
                path = src_dir / f"{name}.gz"
            if not path.exists():
                tmp.unlink()
                msg = f"{src_dir}: missing {name} (or {name}.gz) of the full catalogue"
                raise CatalogError(msg)
            got = sha256_of(path)
            if got != sums[name]:
                tmp.unlink()
                msg = f"{path}: sha256 {got} does not match the original's {sums[name]}"
                raise CatalogError(msg)
            opener = gzip.open if path.suffix == ".gz" else open
            kept = 0
            with opener(path, "rb") as fh:
                for line in fh:
                    text = line[vt.first - 1 : vt.last].strip()
                    if text and float(text) < vt_max:
                        gz.write(line)
                        h.update(line)
                        kept += 1
            kept_per_file[name] = kept
    os.replace(tmp, out)
    return {"out": str(out), "records": sum(kept_per_file.values()), "per_file": kept_per_file,
            "sha256_uncompressed": h.hexdigest()}

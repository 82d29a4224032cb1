"""A star-pattern database for lost-in-space identification (4-star geometric hashing).

The scheme is the one of TETRA (Brown & Stubis, "TETRA: Star Identification with Hash
Tables", 34th AIAA/USU Small Satellite Conference, 2017): the catalogue is thinned to a nearly
uniform density of bright "pattern stars" (brightest first, a star is kept only if no kept
star lies within ``separation``), every set of four pattern stars whose six separations are
all at most the pattern size becomes a pattern, and a pattern is filed under the five ratios
of its sorted separations to its largest one. The ratios do not depend on the focal length,
so a field of view known only roughly costs nothing at look-up; the largest separation then
gives the scale. This code is written here from the paper's description.

Several scale levels cover a field-of-view range: level k has pattern size ``L_k`` (from the
smallest field up in steps of :data:`LEVEL_RATIO`) and a separation proportional to it.

The database also holds every catalogue star brighter than the magnitude limit (the
verification stars, unit vectors at J2000.0) with a KD-tree built at load time.

Cached as a folder of ``.npy`` arrays in :func:`~starbench.catalog.cache_dir` (read
memory-mapped), keyed by the catalogue files' sha256 and every build input, like the Parquet
table; the inputs recorded in it are checked on load.
"""

from __future__ import annotations

import hashlib
import itertools
import logging
import math
import os
import time
from dataclasses import dataclass, field

import numpy as np

__all__ = ["PatternDB", "build_pattern_db", "load_pattern_db", "pattern_keys",
           "canonical_order", "PATTERN_DB_VERSION", "RATIO_BIN", "LEVEL_RATIO",
           "PATTERN_STARS_PER_FOV", "STARS_PER_FOV_RANGE"]

log = logging.getLogger("starbench")

# Bump when the layout or the meaning of the arrays changes: it is part of the cache key.
PATTERN_DB_VERSION = "1"
RATIO_BIN = 0.01
"""Width of a ratio bin of the hash key. A look-up searches the 2^5 bins around a key, so any
pattern whose ratios are all within RATIO_BIN / 2 of the query's is found.
"""
LEVEL_RATIO = 1.4
"""Pattern size of successive scale levels grows by this factor."""
PATTERN_STARS_PER_FOV = 30.0
"""Default pattern-star density: the separation is set for about this many pattern stars per
(level size)^2.
"""
STARS_PER_FOV_RANGE = (4.0, 40.0)
"""Allowed range of ``stars_per_fov``. A pattern needs 4 stars in a field, and the number of
patterns grows as ~stars_per_fov^4.7 (fov 10..30 deg, V < 7.5: 924 patterns at 4, 12.3
million (294 MB, 61 s to build) at 30), so 40 (~1 GB) is the most allowed.
"""
_N_BINS = int(math.ceil(1.0 / RATIO_BIN)) + 2


def _chord(angle_rad):
    return 2.0 * np.sin(np.asarray(angle_rad) / 2.0)


def pattern_keys(edges_rad: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sorted-edge ratios of patterns.

    Parameters
    ----------
    edges_rad : ndarray (n, 6)
        The six separations of each pattern (any order, radians or any common unit).

    Returns
    -------
    ratios : ndarray (n, 5)
        The five smaller separations divided by the largest, ascending.
    largest : ndarray (n,)
        The largest separation.
    """
    e = np.sort(np.asarray(edges_rad, dtype=float), axis=1)
    largest = e[:, 5]
    return e[:, :5] / largest[:, None], largest


def key_of_bins(bins: np.ndarray) -> np.ndarray:
    """The int64 hash key of integer ratio bins (base-``N`` digits, one per ratio).

    Parameters
    ----------
    bins : array_like of int, shape (..., 5)
        Bin index of each of the five ratios (ratio // :data:`RATIO_BIN`).

    Returns
    -------
    numpy.ndarray of int64, shape (...)
    """
    b = np.asarray(bins, dtype=np.int64)
    k = np.zeros(b.shape[:-1], dtype=np.int64)
    for i in range(5):
        k = k * _N_BINS + b[..., i]
    return k


def canonical_order(vecs: np.ndarray) -> np.ndarray:
    """Order the four stars of each pattern by distance from the pattern's mean direction.

    The same rule is applied to catalogue and image patterns, so the orders correspond (a
    near tie may swap two stars; the image-side check then rejects that candidate).

    Parameters
    ----------
    vecs : array_like, shape (n, 4, 3) or (n, 4, 2)
        Unit vectors, or plane positions, of each pattern's stars.

    Returns
    -------
    numpy.ndarray of int, shape (n, 4)
        Indices into axis 1, nearest the mean first.
    """
    v = np.asarray(vecs, dtype=float)
    c = v.mean(axis=1, keepdims=True)
    d = np.sum((v - c) ** 2, axis=2)
    return np.argsort(d, axis=1, kind="stable")


@dataclass(eq=False)
class PatternDB:
    """The arrays of a pattern database (see the module notes).

    Attributes
    ----------
    star_xyz : ndarray (m, 3)
        Unit vectors (ICRS, J2000.0) of all catalogue stars with V < ``mag_limit``, brightest
        first.
    star_v_mag, star_tyc : ndarray (m,)
        Their V magnitudes and Tycho identifiers (``"TYC1-TYC2-TYC3"`` strings).
    pattern_stars : ndarray (p, 4) int32
        Indices into ``star_*`` of each pattern's stars, in :func:`canonical_order`.
    pattern_key : ndarray (p,) int64
        The hash key (ascending: the patterns are sorted by it).
    pattern_largest_rad : ndarray (p,) float32
        The largest separation of each pattern.
    pattern_level : ndarray (p,) int8
        Scale level of each pattern.
    level_size_deg, level_separation_deg : ndarray (levels,)
        Pattern size (largest allowed separation) and pattern-star separation per level.
    meta : dict
        Build inputs, counts and timings.
    """

    star_xyz: np.ndarray
    star_v_mag: np.ndarray
    star_tyc: np.ndarray
    pattern_stars: np.ndarray
    pattern_key: np.ndarray
    pattern_largest_rad: np.ndarray
    pattern_level: np.ndarray
    level_size_deg: np.ndarray
    level_separation_deg: np.ndarray
    meta: dict = field(default_factory=dict)
    _tree: object = field(default=None, repr=False)

    @property
    def tree(self):
        """cKDTree on ``star_xyz`` (built on first use)."""
        if self._tree is None:
            from scipy.spatial import cKDTree

            self._tree = cKDTree(self.star_xyz)
        return self._tree

    @property
    def fov_range_deg(self) -> tuple[float, float]:
        """The (min, max) field of view the database was built for, degrees."""
        return float(self.meta["fov_min_deg"]), float(self.meta["fov_max_deg"])

    def lookup(self, keys: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Every pattern filed under one of ``keys``.

        Parameters
        ----------
        keys : array_like of int64
            Hash keys (:func:`key_of_bins`).

        Returns
        -------
        query : numpy.ndarray of int
            Index into ``keys`` of each hit.
        pattern : numpy.ndarray of int
            Index of the pattern hit (into ``pattern_*``).
        """
        keys = np.asarray(keys, dtype=np.int64).ravel()
        lo = np.searchsorted(self.pattern_key, keys, side="left")
        hi = np.searchsorted(self.pattern_key, keys, side="right")
        n = hi - lo
        q = np.repeat(np.arange(keys.size), n)
        start = np.repeat(lo - np.cumsum(n) + n, n)
        p = start + np.arange(int(n.sum()))
        return q, p


def _thin(xyz: np.ndarray, separation_rad: float) -> np.ndarray:
    """Greedy thinning, brightest first (``xyz`` is sorted by brightness): indices kept."""
    from scipy.spatial import cKDTree

    tree = cKDTree(xyz)
    pairs = tree.query_pairs(float(_chord(separation_rad)), output_type="ndarray")
    # For each star, the brighter stars (lower index) within the separation.
    order = np.argsort(pairs[:, 1], kind="stable")
    brighter = pairs[order, 0]
    starts = np.searchsorted(pairs[order, 1], np.arange(len(xyz) + 1))
    keep = np.zeros(len(xyz), dtype=bool)
    for i in range(len(xyz)):
        s, e = starts[i], starts[i + 1]
        if s == e or not keep[brighter[s:e]].any():
            keep[i] = True
    return np.flatnonzero(keep)


def _quads(xyz: np.ndarray, size_rad: float) -> np.ndarray:
    """All 4-star sets of ``xyz`` whose six separations are <= ``size_rad`` (cliques)."""
    from scipy.spatial import cKDTree

    tree = cKDTree(xyz)
    pairs = tree.query_pairs(float(_chord(size_rad)), output_type="ndarray")
    n = len(xyz)
    adj = [[] for _ in range(n)]
    for a, b in pairs:
        lo_, hi_ = (a, b) if a < b else (b, a)
        adj[lo_].append(hi_)
    cos_lim = math.cos(size_rad)
    out = []
    for i in range(n):
        nb = np.array(sorted(adj[i]), dtype=np.int64)
        if nb.size < 3:
            continue
        g = xyz[nb] @ xyz[nb].T >= cos_lim  # neighbours of i that are close to each other
        tri = np.array(list(itertools.combinations(range(nb.size), 3)), dtype=np.int64)
        ok = g[tri[:, 0], tri[:, 1]] & g[tri[:, 0], tri[:, 2]] & g[tri[:, 1], tri[:, 2]]
        tri = tri[ok]
        if tri.size:
            out.append(np.column_stack([np.full(len(tri), i), nb[tri]]))
    if not out:
        return np.zeros((0, 4), dtype=np.int64)
    return np.concatenate(out)


def _edges(v4: np.ndarray) -> np.ndarray:
    """(n, 4, 3) unit vectors -> (n, 6) separations in radians."""
    iu = [(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)]
    dots = np.stack([np.sum(v4[:, a] * v4[:, b], axis=1) for a, b in iu], axis=1)
    return np.arccos(np.clip(dots, -1.0, 1.0))


def _levels(fov_min_deg: float, fov_max_deg: float) -> np.ndarray:
    sizes = [fov_min_deg]
    while sizes[-1] * LEVEL_RATIO < fov_max_deg * (1 - 1e-9):
        sizes.append(sizes[-1] * LEVEL_RATIO)
    return np.asarray(sizes)


def _check_inputs(fov_min_deg, fov_max_deg, mag_limit, stars_per_fov=PATTERN_STARS_PER_FOV):
    for name, v in (("fov_min_deg", fov_min_deg), ("fov_max_deg", fov_max_deg)):
        if not (isinstance(v, int | float) and math.isfinite(v) and 0.5 <= v <= 90.0):
            msg = f"{name} must be within 0.5 <= {name} <= 90 deg, got {v!r}"
            raise ValueError(msg)
    if fov_max_deg < fov_min_deg:
        msg = (f"fov_max_deg must be >= fov_min_deg, got {fov_max_deg!r} deg < "
               f"{fov_min_deg!r} deg")
        raise ValueError(msg)
    if not (isinstance(mag_limit, int | float) and math.isfinite(mag_limit)
            and -2.0 < mag_limit <= 16.0):
        msg = f"mag_limit must be within -2 < mag_limit <= 16 (V), got {mag_limit!r}"
        raise ValueError(msg)
    lo, hi = STARS_PER_FOV_RANGE
    if not (isinstance(stars_per_fov, int | float) and not isinstance(stars_per_fov, bool)
            and math.isfinite(stars_per_fov) and lo <= stars_per_fov <= hi):
        msg = (f"stars_per_fov must be within {lo:g} <= stars_per_fov <= {hi:g} pattern stars "
               f"per (level size)^2 (the database grows as ~stars_per_fov^4.7), got "
               f"{stars_per_fov!r}")
        raise ValueError(msg)


def build_pattern_db(table, *, fov_min_deg: float, fov_max_deg: float, mag_limit: float,
                     stars_per_fov: float = PATTERN_STARS_PER_FOV) -> PatternDB:
    """Build a :class:`PatternDB` from a catalogue table (``load_tycho2``'s columns).

    Parameters
    ----------
    table : pandas.DataFrame
        Catalogue with ``ra_deg``, ``dec_deg``, ``v_mag``, ``tyc_id``.
    fov_min_deg, fov_max_deg : float
        Range of the (smaller) side of the fields of view to serve, degrees.
    mag_limit : float
        Stars with V < mag_limit are used.
    stars_per_fov : float
        Target number of pattern stars per (level size)^2; their separation is
        ``size / sqrt(stars_per_fov)``. Within :data:`STARS_PER_FOV_RANGE`.

    Returns
    -------
    PatternDB

    Raises
    ------
    ValueError
        An input outside its range.
    """
    return _build(table, fov_min_deg, fov_max_deg, mag_limit, stars_per_fov)


def _build(table, fov_min_deg, fov_max_deg, mag_limit, stars_per_fov) -> PatternDB:
    from ._astrometry import radec_to_unit

    _check_inputs(fov_min_deg, fov_max_deg, mag_limit, stars_per_fov)
    t0 = time.perf_counter()
    v = table["v_mag"].to_numpy(dtype=float)
    sel = np.flatnonzero(np.isfinite(v) & (v < mag_limit))
    sel = sel[np.argsort(v[sel], kind="stable")]
    xyz = radec_to_unit(table["ra_deg"].to_numpy(float)[sel], table["dec_deg"].to_numpy(float)[sel])
    tyc = table["tyc_id"].to_numpy().astype(str)[sel]
    sizes = _levels(float(fov_min_deg), float(fov_max_deg))
    seps = sizes / math.sqrt(stars_per_fov)
    parts_stars, parts_key, parts_big, parts_lvl = [], [], [], []
    counts = []
    for k, (size, sep) in enumerate(zip(sizes, seps, strict=True)):
        keep = _thin(xyz, math.radians(sep))
        q = keep[_quads(xyz[keep], math.radians(size))]
        v4 = xyz[q]
        order = canonical_order(v4)
        q = np.take_along_axis(q, order, axis=1)
        ratios, largest = pattern_keys(_edges(xyz[q]))
        key = key_of_bins(np.floor(ratios / RATIO_BIN).astype(np.int64))
        parts_stars.append(q.astype(np.int32))
        parts_key.append(key)
        parts_big.append(largest.astype(np.float32))
        parts_lvl.append(np.full(len(q), k, dtype=np.int8))
        counts.append({"size_deg": float(size), "separation_deg": float(sep),
                       "pattern_stars": int(len(keep)), "patterns": int(len(q))})
    key = np.concatenate(parts_key)
    order = np.argsort(key, kind="stable")
    meta = {"fov_min_deg": float(fov_min_deg), "fov_max_deg": float(fov_max_deg),
            "mag_limit": float(mag_limit), "stars_per_fov": float(stars_per_fov),
            "ratio_bin": RATIO_BIN, "level_ratio": LEVEL_RATIO, "version": PATTERN_DB_VERSION,
            "stars": int(len(sel)), "levels": counts, "patterns": int(len(key)),
            "build_s": time.perf_counter() - t0}
    return PatternDB(star_xyz=xyz, star_v_mag=v[sel].astype(np.float32), star_tyc=tyc,
                     pattern_stars=np.concatenate(parts_stars)[order], pattern_key=key[order],
                     pattern_largest_rad=np.concatenate(parts_big)[order],
                     pattern_level=np.concatenate(parts_lvl)[order],
                     level_size_deg=sizes, level_separation_deg=seps, meta=meta)


_ARRAYS = ("star_xyz", "star_v_mag", "star_tyc", "pattern_stars", "pattern_key",
           "pattern_largest_rad", "pattern_level", "level_size_deg", "level_separation_deg")


def _db_key(files_key: str, fov_min_deg, fov_max_deg, mag_limit, stars_per_fov) -> str:
    text = (f"starbench-patterndb-v{PATTERN_DB_VERSION}-{files_key}-{float(fov_min_deg)!r}-"
            f"{float(fov_max_deg)!r}-{float(mag_limit)!r}-{float(stars_per_fov)!r}-"
            f"{RATIO_BIN!r}-{LEVEL_RATIO!r}")
    return hashlib.sha256(text.encode()).hexdigest()[:24]


def _check_loaded(db: PatternDB, fov_min_deg, fov_max_deg, mag_limit, stars_per_fov) -> None:
    """A cached database is used only if it was built for these inputs and its arrays agree
    in length and dtype (ValueError otherwise: the caller rebuilds)."""
    want = {"fov_min_deg": float(fov_min_deg), "fov_max_deg": float(fov_max_deg),
            "mag_limit": float(mag_limit), "stars_per_fov": float(stars_per_fov),
            "version": PATTERN_DB_VERSION, "ratio_bin": RATIO_BIN, "level_ratio": LEVEL_RATIO}
    got = {k: db.meta.get(k) for k in want}
    if got != want:
        msg = f"built for {got}, not {want}"
        raise ValueError(msg)
    m, p = db.star_xyz.shape[0], db.pattern_key.shape[0]
    shapes = {"star_xyz": (m, 3), "star_v_mag": (m,), "star_tyc": (m,),
              "pattern_stars": (p, 4), "pattern_largest_rad": (p,), "pattern_level": (p,)}
    for k, shp in shapes.items():
        if getattr(db, k).shape != shp:
            msg = f"{k} has shape {getattr(db, k).shape}, expected {shp}"
            raise ValueError(msg)
    if db.pattern_stars.dtype.kind != "i" or (p and (int(db.pattern_stars.max()) >= m
                                                      or int(db.pattern_stars.min()) < 0)):
        msg = "pattern_stars index outside the star table"
        raise ValueError(msg)


def _read_cache(path, fov_min_deg, fov_max_deg, mag_limit, stars_per_fov) -> PatternDB:
    """The database in folder ``path``: one ``.npy`` per array, memory-mapped (a solve
    touches a few hundred patterns of millions: the operating system reads just those
    pages), and ``meta.json``."""
    import json

    arrays = {k: np.load(path / f"{k}.npy", mmap_mode="r", allow_pickle=False)
              for k in _ARRAYS}
    meta = json.loads((path / "meta.json").read_text())
    if not isinstance(meta, dict):
        msg = "meta.json is not an object"
        raise ValueError(msg)
    db = PatternDB(**arrays, meta=meta)
    _check_loaded(db, fov_min_deg, fov_max_deg, mag_limit, stars_per_fov)
    return db


def _write_cache(path, db: PatternDB) -> None:
    """Write the folder under a temporary name and rename it into place (atomic: a
    half-written cache is never read; a concurrent writer's identical folder wins)."""
    import json
    import shutil

    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        for k in _ARRAYS:
            np.save(tmp / f"{k}.npy", np.ascontiguousarray(getattr(db, k)), allow_pickle=False)
        (tmp / "meta.json").write_text(json.dumps({k: v for k, v in db.meta.items()
                                                   if k != "path"}))
        if path.exists():
            shutil.rmtree(path, ignore_errors=True)  # a damaged cache, being replaced
        os.replace(tmp, path)
    except OSError:
        if not path.exists():
            raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def load_pattern_db(catalog=None, *, fov_min_deg: float, fov_max_deg: float,
                    mag_limit: float, stars_per_fov: float = PATTERN_STARS_PER_FOV,
                    use_cache: bool = True, timing: dict | None = None) -> PatternDB:
    """The pattern database for these inputs: read from the cache, or built and cached.

    The cache is the folder ``cache_dir()/patterndb-KEY/`` (one ``.npy`` per array, read
    memory-mapped, and ``meta.json``) with KEY a hash of the catalogue files' sha256 (the
    Parquet cache key), the build inputs and the database layout version. A damaged cache, or
    one whose recorded inputs are not these, is rebuilt, never trusted.

    Parameters
    ----------
    catalog : str or os.PathLike, optional
        Catalogue file or folder (:func:`resolve_source`); None: the default source.
    fov_min_deg, fov_max_deg, mag_limit, stars_per_fov : float
        As for :func:`build_pattern_db`.
    use_cache : bool
        Read and write the cache.
    timing : dict, optional
        Receives ``seconds``, ``cached`` (bool) and ``path``.

    Returns
    -------
    PatternDB
        With ``meta["path"]`` the cache folder.

    Raises
    ------
    ValueError
        An input outside its range.
    """
    from ._load import cache_dir, catalog_cache_key, load_tycho2, resolve_source

    _check_inputs(fov_min_deg, fov_max_deg, mag_limit, stars_per_fov)
    if not (isinstance(stars_per_fov, int | float) and math.isfinite(stars_per_fov)
            and 4.0 <= stars_per_fov <= 1000.0):
        msg = f"stars_per_fov must be within 4 <= stars_per_fov <= 1000, got {stars_per_fov!r}"
        raise ValueError(msg)
    t0 = time.perf_counter()
    src = resolve_source(catalog)
    key = _db_key(catalog_cache_key(src.files, "raise"), fov_min_deg, fov_max_deg, mag_limit,
                  stars_per_fov)
    path = cache_dir() / f"patterndb-{key}"
    db = None
    if use_cache and path.is_dir():
        try:
            db = _read_cache(path, fov_min_deg, fov_max_deg, mag_limit, stars_per_fov)
        except Exception as exc:  # noqa: BLE001 - a damaged cache is rebuilt, never trusted
            log.warning("ignoring unreadable pattern database %s: %s", path, exc)
            db = None
    cached = db is not None
    if db is None:
        db = _build(load_tycho2(catalog), fov_min_deg, fov_max_deg, mag_limit, stars_per_fov)
        if use_cache:
            _write_cache(path, db)
    db.meta["path"] = str(path)
    if timing is not None:
        timing.update(seconds=time.perf_counter() - t0, cached=cached, path=str(path))
    return db

"""Field queries on unit vectors with a KD-tree (scipy.spatial.cKDTree)."""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np
import pandas as pd

from ._astrometry import epoch_to_jyear, propagate_radec, radec_to_unit

__all__ = ["StarIndex", "query_field", "star_index_for", "tangent_plane"]

# Largest proper motion in Tycho-2 is ~10 arcsec/yr (Barnard's star); query with this margin
# per year of epoch difference so that no star that moves into the field is missed.
_MAX_PM_DEG_YR = 11.0 / 3600.0


def _check_angle(name: str, value: float, lo: float, hi: float, *, lo_open: bool = False) -> float:
    v = float(value)
    ok = (lo < v if lo_open else lo <= v) and v <= hi
    if not (math.isfinite(v) and ok):
        op = "<" if lo_open else "<="
        msg = f"{name} must be within {lo} {op} {name} <= {hi} deg, got {value!r}"
        raise ValueError(msg)
    return v


def _check_mag(value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        v = math.nan
    if not math.isfinite(v):
        msg = (f"mag_limit must be a finite V magnitude (stars with V < mag_limit are kept), "
               f"got {value!r}")
        raise ValueError(msg)
    return v


def tangent_plane(ra_deg, dec_deg, ra0_deg: float, dec0_deg: float, roll_deg: float = 0.0):
    """Gnomonic coordinates in the sensor's image axes, in units of the focal length.

    x points to the right of the displayed image, y down, both tan-projected; at roll 0 north
    is up (-y) and east left (-x); a positive roll turns north counter-clockwise on the
    displayed image.

    Parameters
    ----------
    ra_deg, dec_deg : array_like
        Star positions, degrees.
    ra0_deg, dec0_deg : float
        Boresight (tangent point), degrees.
    roll_deg : float
        Roll about the boresight, degrees.

    Returns
    -------
    x : numpy.ndarray
        Tangent-plane coordinate to the right, focal lengths (times f / pixel pitch: px).
    y : numpy.ndarray
        Tangent-plane coordinate downwards, focal lengths.
    cos_sep : numpy.ndarray
        Cosine of each star's angle to the boresight (negative: behind the sensor, where x and y
        are meaningless).
    """
    u = radec_to_unit(ra_deg, dec_deg)
    a0, d0 = math.radians(ra0_deg), math.radians(dec0_deg)
    b = np.array([math.cos(d0) * math.cos(a0), math.cos(d0) * math.sin(a0), math.sin(d0)])
    e = np.array([-math.sin(a0), math.cos(a0), 0.0])
    n = np.cross(b, e)
    c = u @ b
    xi = (u @ e) / c  # standard coordinates: xi towards east, eta towards north
    eta = (u @ n) / c
    cr, sr = math.cos(math.radians(roll_deg)), math.sin(math.radians(roll_deg))
    return -xi * cr - eta * sr, xi * sr - eta * cr, c


class StarIndex:
    """A catalogue table with a KD-tree on its J2000 unit vectors, for repeated field queries.

    The tree is built at the second cone query: building it costs ~20x a brute-force
    scan of the unit vectors, so a process that asks once (``starbench render``) scans, and
    one that asks many times (sweeps, datasets) pays for the tree once.

    Parameters
    ----------
    table : pandas.DataFrame
        A catalogue with :data:`~starbench.catalog.COLUMNS` (as :func:`load_tycho2` returns).
    """

    def __init__(self, table: pd.DataFrame):
        self.table = table
        self._xyz = radec_to_unit(table["ra_deg"].to_numpy(), table["dec_deg"].to_numpy())
        self._tree = None  # a scipy.spatial.cKDTree once built
        self._cone_queries = 0
        self._v = table["v_mag"].to_numpy()
        self._ra = table["ra_deg"].to_numpy()
        self._dec = table["dec_deg"].to_numpy()
        self._pmra = np.nan_to_num(table["pmra_mas_yr"].to_numpy(dtype=float))
        self._pmde = np.nan_to_num(table["pmdec_mas_yr"].to_numpy(dtype=float))
        self._mean = (table["pos_flag"] == "mean").to_numpy()

    def cone_indices(self, ra_deg: float, dec_deg: float, radius_deg: float) -> np.ndarray:
        """Row indices of the stars within ``radius_deg`` of (``ra_deg``, ``dec_deg``) at J2000.0.

        Parameters
        ----------
        ra_deg, dec_deg : float
            Cone centre, degrees.
        radius_deg : float
            Cone radius, degrees (clipped at 180).

        Returns
        -------
        numpy.ndarray of int64
            Ascending row indices into ``table``.
        """
        centre = radec_to_unit(ra_deg, dec_deg)
        chord = 2.0 * math.sin(math.radians(min(radius_deg, 180.0)) / 2.0) * (1 + 1e-12)
        self._cone_queries += 1
        if self._tree is None and self._cone_queries == 1:
            # The same set as the tree's ball query (chord distance <= chord); the 1e-12
            # slack keeps rounding from dropping a star the exact cut after this keeps.
            d2 = np.einsum("ij,ij->i", self._xyz - centre, self._xyz - centre)
            return np.flatnonzero(d2 <= chord * chord).astype(np.int64)
        if self._tree is None:
            from scipy.spatial import cKDTree  # imported with the tree (0.2 s)

            self._tree = cKDTree(self._xyz)
        idx = np.asarray(self._tree.query_ball_point(centre, chord), dtype=np.int64)
        idx.sort()
        return idx

    def query(
        self,
        ra_deg: float,
        dec_deg: float,
        *,
        radius_deg: float | None = None,
        fov_deg: float | None = None,
        roll_deg: float = 0.0,
        mag_limit: float | None = None,
        margin_deg: float = 0.0,
        epoch=None,
    ) -> pd.DataFrame:
        """Stars in a cone (``radius_deg``) or square field (``fov_deg``, side length).

        The square field is the sensor's: |x|, |y| <= tan(fov/2 + margin) in the tangent plane
        rotated by ``roll_deg`` (see :func:`tangent_plane`). Positions are propagated to
        ``epoch`` before the cut, so a star that moves into the field is found.

        Parameters
        ----------
        ra_deg, dec_deg : float
            Field centre, degrees (RA in -360..360, Dec in -90..90).
        radius_deg : float, optional
            Cone radius, degrees (0 < r <= 180). Give this or ``fov_deg``.
        fov_deg : float, optional
            Side of the square field, degrees (0 < fov <= 170; fov/2 * sqrt(2) + margin < 89).
        roll_deg : float
            Roll of the square field about the boresight, degrees.
        mag_limit : float, optional
            Keep stars with V < ``mag_limit``; None keeps all.
        margin_deg : float
            Extra angle added around the field, degrees (0..90).
        epoch : float, str or astropy.time.Time, optional
            Epoch of the returned positions (see :func:`epoch_to_jyear`); None: J2000.0.

        Returns
        -------
        pandas.DataFrame
            The selected rows, sorted by V magnitude (brightest first), with ``ra_deg``/``dec_deg``
            (and ``pos_epoch_yr`` of mean positions) at ``epoch``.

        Raises
        ------
        ValueError
            An angle outside its range, both or neither of ``radius_deg`` and ``fov_deg``, or a
            non-finite ``mag_limit``.
        """
        ra_deg = _check_angle("ra_deg", ra_deg, -360.0, 360.0)
        dec_deg = _check_angle("dec_deg", dec_deg, -90.0, 90.0)
        roll_deg = _check_angle("roll_deg", roll_deg, -360.0, 360.0)
        margin_deg = _check_angle("margin_deg", margin_deg, 0.0, 90.0)
        if (radius_deg is None) == (fov_deg is None):
            msg = "give exactly one of radius_deg (cone) or fov_deg (square field)"
            raise ValueError(msg)
        if radius_deg is not None:
            radius_deg = _check_angle("radius_deg", radius_deg, 0.0, 180.0, lo_open=True)
            reach = radius_deg + margin_deg
        else:
            fov_deg = _check_angle("fov_deg", fov_deg, 0.0, 170.0, lo_open=True)
            half = math.atan(math.tan(math.radians(fov_deg / 2.0)) * math.sqrt(2.0))
            reach = math.degrees(half) + margin_deg
        if fov_deg is not None and reach >= 89.0:
            msg = (f"fov_deg/2 * sqrt(2) + margin_deg must stay below 89 deg (the tangent plane "
                   f"ends at 90 deg), got {reach:.3f} deg")
            raise ValueError(msg)
        jyear = 2000.0 if epoch is None else epoch_to_jyear(epoch)
        dt = abs(jyear - 2000.0)
        idx = self.cone_indices(ra_deg, dec_deg, min(reach + _MAX_PM_DEG_YR * dt, 180.0))
        if mag_limit is not None:
            idx = idx[self._v[idx] < _check_mag(mag_limit)]
        # Everything below works on numpy arrays; the table is indexed once at the end.
        ra, dec = self._ra[idx], self._dec[idx]
        moved = jyear != 2000.0
        if moved:
            has = self._mean[idx]
            ra, dec = propagate_radec(ra, dec, np.where(has, self._pmra[idx], 0.0),
                                      np.where(has, self._pmde[idx], 0.0), 2000.0, jyear)
        if radius_deg is not None:
            u = radec_to_unit(ra, dec)
            cosr = math.cos(math.radians(radius_deg + margin_deg))
            keep = u @ radec_to_unit(ra_deg, dec_deg) >= cosr
        else:
            x, y, c = tangent_plane(ra, dec, ra_deg, dec_deg, roll_deg)
            lim = math.tan(math.radians(fov_deg / 2.0 + margin_deg))
            keep = (c > 0) & (np.abs(x) <= lim) & (np.abs(y) <= lim)
        sel = np.flatnonzero(keep)
        sel = sel[np.argsort(self._v[idx[sel]], kind="stable")]
        out = self.table.iloc[idx[sel]].reset_index(drop=True)
        if moved:
            out["ra_deg"] = ra[sel]
            out["dec_deg"] = dec[sel]
            out.loc[self._mean[idx[sel]], "pos_epoch_yr"] = jyear
        return out

def query_field(table: pd.DataFrame, ra_deg: float, dec_deg: float, **kwargs) -> pd.DataFrame:
    """One-off field query (builds a :class:`StarIndex`; keep one for repeated queries).

    Parameters
    ----------
    table : pandas.DataFrame
        A catalogue table (:func:`load_tycho2`).
    ra_deg, dec_deg : float
        Field centre, degrees.
    **kwargs
        The keyword arguments of :meth:`StarIndex.query` (``radius_deg`` or ``fov_deg``,
        ``roll_deg``, ``mag_limit``, ``margin_deg``, ``epoch``).

    Returns
    -------
    pandas.DataFrame
        The stars in the field, brightest first.
    """
    return StarIndex(table).query(ra_deg, dec_deg, **kwargs)


@lru_cache(maxsize=2)
def star_index_for(catalog):
    """The :class:`StarIndex` of a catalogue source, built once per process.

    The last two sources are kept (``star_index_for.cache_clear()`` drops them), so a sweep over
    many scenes of one catalogue loads and indexes it once.

    Parameters
    ----------
    catalog : str, os.PathLike or None
        A catalogue file or folder; None: the source :func:`resolve_source` picks.

    Returns
    -------
    StarIndex
    """
    from ._load import load_tycho2

    return StarIndex(load_tycho2(catalog))

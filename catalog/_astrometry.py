"""Small, vectorised astrometry: unit vectors, proper-motion propagation, epochs."""

from __future__ import annotations

import numpy as np

__all__ = ["radec_to_unit", "unit_to_radec", "propagate_radec", "epoch_to_jyear", "MAS_TO_RAD"]

MAS_TO_RAD = np.pi / (180.0 * 3600.0 * 1000.0)
#: Julian years a catalogue position may be propagated to
EPOCH_RANGE_YR = (1000.0, 3000.0)


def radec_to_unit(ra_deg, dec_deg) -> np.ndarray:
    """ICRS (RA, Dec) -> unit vectors in the equatorial frame.

    Parameters
    ----------
    ra_deg, dec_deg : float or array_like
        Right ascension and declination, degrees; broadcast against each other.

    Returns
    -------
    numpy.ndarray
        Unit vectors, shape ``(..., 3)``: (cos δ cos α, cos δ sin α, sin δ).
    """
    ra = np.radians(np.asarray(ra_deg, dtype=float))
    dec = np.radians(np.asarray(dec_deg, dtype=float))
    cd = np.cos(dec)
    return np.stack([cd * np.cos(ra), cd * np.sin(ra), np.sin(dec)], axis=-1)


def unit_to_radec(u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Unit vectors -> ICRS (RA, Dec), the inverse of :func:`radec_to_unit`.

    Parameters
    ----------
    u : array_like, shape (..., 3)
        Direction vectors (need not be normalised).

    Returns
    -------
    ra_deg : numpy.ndarray
        Right ascension in [0, 360) degrees.
    dec_deg : numpy.ndarray
        Declination in [-90, 90] degrees.
    """
    u = np.asarray(u, dtype=float)
    ra = np.degrees(np.arctan2(u[..., 1], u[..., 0])) % 360.0
    dec = np.degrees(np.arctan2(u[..., 2], np.hypot(u[..., 0], u[..., 1])))
    return ra, dec


def epoch_to_jyear(epoch) -> float:
    """An epoch in any of the accepted spellings -> Julian year.

    Parameters
    ----------
    epoch : float, str or astropy.time.Time
        A Julian year (``2016.0``), a string (``'J2016.0'``, ``'2016-01-01'``) or an astropy
        ``Time``.

    Returns
    -------
    float
        The Julian year (TT), e.g. 2016.0.

    Raises
    ------
    ValueError
        If the epoch cannot be parsed, is not finite, or lies outside 1000..3000: positions move
        linearly along their proper motions, which holds over centuries, not millennia.
    """
    # astropy.time is imported only for what needs it (0.15 s of every command's start-up).
    if type(epoch).__module__.startswith("astropy."):
        from astropy.time import Time

        if isinstance(epoch, Time):
            return float(epoch.jyear)
    if isinstance(epoch, str):
        s = epoch.strip()
        if s[:1] in "Jj":
            from astropy.time import Time

            return float(Time(s.upper(), format="jyear_str").jyear)
        try:
            value = float(s)
        except ValueError:
            from astropy.time import Time

            try:
                value = float(Time(s).jyear)
            except ValueError:
                msg = (f"epoch must be a Julian year (2016.0), 'J2016.0' or an ISO date, "
                       f"got {epoch!r}")
                raise ValueError(msg) from None
    else:
        value = float(epoch)
    if not np.isfinite(value):  # 'nan' and 'inf' parse as floats: refuse them here
        msg = f"epoch must be a finite Julian year, got {epoch!r}"
        raise ValueError(msg)
    if not EPOCH_RANGE_YR[0] <= value <= EPOCH_RANGE_YR[1]:
        # Positions move linearly along their proper motions (no parallax, radial velocity or
        # perspective acceleration): fine over centuries, meaningless over millennia.
        msg = (f"epoch must be a Julian year within {EPOCH_RANGE_YR[0]:g}..{EPOCH_RANGE_YR[1]:g}"
               f" (linear proper motion), got {epoch!r}")
        raise ValueError(msg)
    return value


def propagate_radec(ra_deg, dec_deg, pmra_mas_yr, pmdec_mas_yr, from_jyear, to_jyear):
    """Move positions along their proper motions (linear space motion, no parallax or RV).

    u(t) = normalise(u0 + (p mu_a* + q mu_d) dt) with p, q the unit vectors towards
    increasing RA and Dec at u0 (ESA 1997, SP-1200 Vol. 1, Sect. 1.5.5, with the parallax
    and radial-velocity terms set to zero). This is what astropy's
    ``SkyCoord.apply_space_motion`` computes for a star without distance or RV; the tests
    check the two against each other.

    Parameters
    ----------
    ra_deg, dec_deg : array_like
        Positions at ``from_jyear``, degrees.
    pmra_mas_yr, pmdec_mas_yr : array_like
        Proper motions, mas/yr; ``pmra`` is mu_a* (already times cos δ), as Tycho-2 gives it.
    from_jyear, to_jyear : float or array_like
        Epochs of the given and the wanted positions, Julian years.

    Returns
    -------
    ra_deg : numpy.ndarray
        Right ascension at ``to_jyear`` in [0, 360) degrees.
    dec_deg : numpy.ndarray
        Declination at ``to_jyear``, degrees.
    """
    ra = np.radians(np.asarray(ra_deg, dtype=float))
    dec = np.radians(np.asarray(dec_deg, dtype=float))
    dt = np.asarray(to_jyear, dtype=float) - np.asarray(from_jyear, dtype=float)
    mua = np.asarray(pmra_mas_yr, dtype=float) * MAS_TO_RAD
    mud = np.asarray(pmdec_mas_yr, dtype=float) * MAS_TO_RAD
    sa, ca, sd, cd = np.sin(ra), np.cos(ra), np.sin(dec), np.cos(dec)
    u = np.stack([cd * ca, cd * sa, sd], axis=-1)
    p = np.stack([-sa, ca, np.zeros_like(sa)], axis=-1)
    q = np.stack([-sd * ca, -sd * sa, cd], axis=-1)
    moved = u + (p * mua[..., None] + q * mud[..., None]) * dt[..., None]
    moved /= np.linalg.norm(moved, axis=-1, keepdims=True)
    return unit_to_radec(moved)

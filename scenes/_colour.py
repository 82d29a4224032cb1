"""Star colour: the photon flux a sensor collects from a star of given V and B-V.

A star of colour B-V is a blackbody of temperature T(B-V) from Ballesteros (2012, EPL 97,
34008, Eq. 14):

    T = 4600 K (1 / (0.92 (B-V) + 1.7) + 1 / (0.92 (B-V) + 0.62)).

Its V magnitude fixes its photon rate in the Johnson V band (Bessell 1990, PASP 102, 1181,
Table 2, read as a photon-counting response); the sensor counts photons through its own
response QE(lambda) x transmission(lambda). So for the same V, a star of colour c gives

    colour_factor(c) = kappa(c) / kappa(0),
    kappa(c) = int N(lambda, T(c)) QE tau dlambda / int N(lambda, T(c)) S_V dlambda,

with N the blackbody photon radiance (B_lambda / (h c / lambda)). At B-V = 0 (an A0V star)
the factor is 1, so the scene's zero point (photons/s/cm^2 of a V = 0 star, with the
band-averaged scalar QE and transmission) is kept. Integrals: trapezoid rule on a 1 nm grid,
tabulated once per sensor on a 0.01 mag B-V grid over :data:`BV_RANGE` and interpolated.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

__all__ = ["BV_RANGE", "V_BAND_NM", "V_BAND", "temperature_for_bv", "colour_factor",
           "check_bv", "photon_radiance"]

#: B-V range of the colour table (mag): Ballesteros (2012) fit main-sequence and giant
#: colours over about this range; redder catalogue colours are clipped to its edge by the
#: renderer (mostly long-period variables and carbon stars, whose spectra are no blackbody).
BV_RANGE = (-0.4, 2.0)

#: Johnson V passband, Bessell (1990, PASP 102, 1181) Table 2 (nm, relative response)
V_BAND_NM = tuple(float(x) for x in range(470, 710, 10))
V_BAND = (0.000, 0.030, 0.163, 0.458, 0.780, 0.967, 1.000, 0.973, 0.898, 0.792, 0.684, 0.574,
          0.461, 0.359, 0.270, 0.197, 0.135, 0.081, 0.045, 0.025, 0.017, 0.013, 0.009, 0.000)

_H = 6.62607015e-34  # J s (SI, exact)
_C = 2.99792458e8  # m/s (exact)
_K = 1.380649e-23  # J/K (exact)


def check_bv(bv, name: str = "bv_mag") -> None:
    """Check B-V colour indices against the colour table's range, :data:`BV_RANGE`.

    Parameters
    ----------
    bv : float or array_like
        B-V colour index (mag), one or many.
    name : str
        The parameter's name in the error message.

    Raises
    ------
    ConfigError
        (a ValueError) If a value is not a number or lies outside :data:`BV_RANGE`.
    """
    from ._errors import ConfigError

    try:
        a = np.asarray(bv, dtype=float)
    except (TypeError, ValueError):
        msg = f"{name} must be a B-V colour index (mag), a number, got {bv!r}"
        raise ConfigError(msg) from None
    bad = ~((a >= BV_RANGE[0]) & (a <= BV_RANGE[1]))
    if bad.any():
        v = a[bad].ravel()[0]
        msg = (f"{name} must be within the colour table [{BV_RANGE[0]}, {BV_RANGE[1]}] mag "
               f"(Ballesteros 2012 B-V -> T), got {v} mag")
        raise ConfigError(msg)


def temperature_for_bv(bv):
    """Blackbody temperature of a star of colour B-V (Ballesteros 2012, Eq. 14).

    Parameters
    ----------
    bv : float or array_like
        B-V colour index (mag), within :data:`BV_RANGE`.

    Returns
    -------
    float or ndarray
        Temperature (K).
    """
    bv = np.asarray(bv, dtype=float)
    return 4600.0 * (1.0 / (0.92 * bv + 1.7) + 1.0 / (0.92 * bv + 0.62))


def photon_radiance(lam_nm, temp_k):
    """Blackbody photon radiance per nm, up to a constant: lambda^-4 / (exp(hc/lambda k T) - 1).

    Parameters
    ----------
    lam_nm : array_like
        Wavelength (nm).
    temp_k : array_like
        Temperature (K).

    Returns
    -------
    ndarray
    """
    lam = np.asarray(lam_nm, dtype=float) * 1e-9
    x = _H * _C / (lam * _K * np.asarray(temp_k, dtype=float))
    return (lam * 1e6) ** -4 / np.expm1(x)


def _grid_curve(lam, nm, val):
    if not nm:
        return np.ones_like(lam)
    return np.interp(lam, nm, val, left=0.0, right=0.0)


@lru_cache(maxsize=16)
def _table(qe_nm, qe, tr_nm, tr) -> tuple[np.ndarray, np.ndarray]:
    lo = min([300.0] + list(qe_nm[:1]) + list(tr_nm[:1]))
    hi = max([1100.0] + list(qe_nm[-1:]) + list(tr_nm[-1:]))
    lam = np.arange(math.floor(lo), math.ceil(hi) + 1.0, 1.0)
    sensor = _grid_curve(lam, qe_nm, qe) * _grid_curve(lam, tr_nm, tr)
    vband = np.interp(lam, V_BAND_NM, V_BAND, left=0.0, right=0.0)
    n = int(round((BV_RANGE[1] - BV_RANGE[0]) / 0.01)) + 1
    bv = np.linspace(BV_RANGE[0], BV_RANGE[1], n)
    rad = photon_radiance(lam[None, :], temperature_for_bv(bv)[:, None])
    kappa = np.trapezoid(rad * sensor, lam, axis=1) / np.trapezoid(rad * vband, lam, axis=1)
    i0 = int(np.argmin(np.abs(bv)))  # B-V = 0 lies on the grid
    return bv, kappa / kappa[i0]


def colour_factor(bv_mag, sensor):
    """Sensor electrons of a star of colour ``bv_mag`` over those of an A0V star of the same V
    (module notes): the ratio of the sensor's photon counts to the V band's, over a
    Ballesteros (2012) blackbody of that colour, normalised at B-V = 0.

    Parameters
    ----------
    bv_mag : float or array_like
        B-V colour index (mag), within :data:`BV_RANGE`.
    sensor : Sensor
        The sensor; its ``qe_curve`` and ``transmission_curve`` (on their nm grids) give
        the response. Without either curve every factor is 1.

    Returns
    -------
    numpy.ndarray
        The factor (dimensionless), the shape of ``bv_mag``.

    Raises
    ------
    ConfigError
        (a ValueError) If a value lies outside :data:`BV_RANGE`.
    """
    check_bv(bv_mag)
    if not sensor.qe_curve and not sensor.transmission_curve:
        return np.ones(np.shape(bv_mag))
    grid, factor = _table(sensor.qe_curve_nm, sensor.qe_curve, sensor.transmission_curve_nm,
                          sensor.transmission_curve)
    return np.interp(np.asarray(bv_mag, dtype=float), grid, factor)

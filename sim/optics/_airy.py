"""Diffraction PSF for the analytic renderer: the Airy pattern of the circular aperture at one
stated wavelength, convolved with the thin lens' defocus disk and optionally a Gaussian
(charge diffusion), tabulated for the renderer's table path (:class:`~._psf.PSFTable`).

Notes
-----
Fraunhofer diffraction by a circular aperture of diameter D at focal length f (Born & Wolf,
*Principles of Optics*, 7th ed., Sec. 8.5.2, Eqs. 8.5(14) and 8.5(18)), normalised to unit
integral over the focal plane, in pixel units of pitch p:

    P(r) = k^2 / (4 pi) [2 J1(k r) / (k r)]^2,   k = pi D p / (lambda f)  (rad per px)

so v = k r = pi D r / (lambda f). The energy within radius r is 1 - J0(v)^2 - J1(v)^2 (Born &
Wolf Eq. 8.5(21), Rayleigh). The first dark ring is at v = 3.8317 (r = 1.22 lambda f / D),
the FWHM is 1.029 lambda f / D. The encircled energy converges slowly (1 - EE ~ 2 / (pi v)):
the table keeps the disk that holds ``energy_inside`` (99 % by default) of the Airy light,
i.e. v = 63.6, and states the fraction it leaves out (``energy_outside``). The table is then
normalised to 1, so a rendered star keeps all its electrons and the left-out wings are put
back, in proportion, inside the table's support.

The paper's sensor (Table 1: D = 40 mm, f = 54.646 mm, p = 15 um, f/1.37) has lambda f / D =
0.050 px at 550 nm: its in-focus Airy disk is far smaller than a pixel, and the 99 % radius is
1.0 px. The table's cells are fine enough to resolve the narrowest component
(:func:`oversample_for`); the cell values are cell averages over sub-points at most 1/16 of
lambda f / D apart. Discrete convolution of cell averages adds a one-cell triangle blur,
negligible at these cell sizes (<= 1/16 of lambda f / D or of sigma).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ._psf_tables import PSFTable, pillbox_table, psf_table_from_array

__all__ = [
    "AIRY_ENERGY_INSIDE", "DiffractionPSF", "airy_encircled_energy", "airy_intensity",
    "airy_radius_for_energy", "airy_scale_px", "diffraction_psf", "diffraction_psf_for",
    "oversample_for",
]

AIRY_ENERGY_INSIDE = 0.99
"""Fraction of the Airy light kept inside a diffraction table's radius; the table is
normalised to 1, so the 1 % beyond is put back inside.
"""
#: sub-samples per table cell and axis for the Airy cell averages (at least; more where the
#: cells are wider than lambda f / D / CELLS_PER_FEATURE)
AIRY_SUBSAMPLE = 4
#: table cells per narrowest feature (lambda f / D, sigma, or 1/16 of the disk radius)
CELLS_PER_FEATURE = 16
#: oversampling bounds (cells per px): the pillbox tables' 8, and a memory cap
OVERSAMPLE_MIN, OVERSAMPLE_MAX = 8, 320
#: largest table side, cells (a 4096^2 float64 table and its CDF hold 268 MB)
MAX_TABLE_CELLS = 4096


def airy_scale_px(*, wavelength_nm: float, aperture_mm: float, focal_length_mm: float,
                  pixel_pitch_um: float) -> float:
    """lambda f / D in pixels: the Airy pattern's length unit (first dark ring at 1.22 x).

    Parameters
    ----------
    wavelength_nm : float
        Wavelength, nm.
    aperture_mm : float
        Entrance-pupil diameter D, mm.
    focal_length_mm : float
        Focal length f, mm.
    pixel_pitch_um : float
        Pixel pitch, µm.

    Returns
    -------
    float
        lambda f / D, px.

    Raises
    ------
    ValueError
        An input is not finite and positive.
    """
    for name, value in (("wavelength_nm", wavelength_nm), ("aperture_mm", aperture_mm),
                        ("focal_length_mm", focal_length_mm),
                        ("pixel_pitch_um", pixel_pitch_um)):
        if not (math.isfinite(value) and value > 0):
            unit = name.rsplit("_", 1)[1]
            msg = f"{name} must be > 0 {unit}, got {value!r}"
            raise ValueError(msg)
    lam_f_over_d_um = wavelength_nm * 1e-3 * focal_length_mm / aperture_mm
    return lam_f_over_d_um / pixel_pitch_um


def airy_intensity(r_px, scale_px: float) -> np.ndarray:
    """The Airy PSF of a circular aperture at radius ``r_px``, normalised to unit integral.

    k^2/(4 pi) [2 J1(kr)/(kr)]^2 with k = pi / scale_px (Born & Wolf Eq. 8.5(14)).

    Parameters
    ----------
    r_px : float or array_like
        Radius from the centre, px.
    scale_px : float
        lambda f / D, px (:func:`airy_scale_px`).

    Returns
    -------
    numpy.ndarray
        Intensity per px^2.
    """
    from scipy.special import j1

    k = math.pi / scale_px
    v = k * np.asarray(r_px, dtype=float)
    small = v < 1e-8
    vs = np.where(small, 1.0, v)
    amp = np.where(small, 1.0, 2.0 * j1(vs) / vs)  # 2 J1(v)/v -> 1 as v -> 0
    return k * k / (4.0 * math.pi) * amp * amp


def airy_encircled_energy(r_px, scale_px: float) -> np.ndarray:
    """Fraction of the Airy light within radius ``r_px``.

    1 - J0(v)^2 - J1(v)^2 with v = pi r / scale_px (Born & Wolf Eq. 8.5(21)).

    Parameters
    ----------
    r_px : float or array_like
        Radius, px.
    scale_px : float
        lambda f / D, px.

    Returns
    -------
    numpy.ndarray
        Encircled energy in [0, 1).
    """
    from scipy.special import j0, j1

    v = math.pi * np.asarray(r_px, dtype=float) / scale_px
    return 1.0 - j0(v) ** 2 - j1(v) ** 2


def airy_radius_for_energy(energy: float, scale_px: float) -> float:
    """Smallest radius holding ``energy`` of the Airy light (encircled energy rises monotonically).

    Parameters
    ----------
    energy : float
        Fraction of the light, in (0, 1).
    scale_px : float
        lambda f / D, px.

    Returns
    -------
    float
        Radius, px.

    Raises
    ------
    ValueError
        ``energy`` is outside (0, 1).
    """
    from scipy.optimize import brentq

    if not (0.0 < energy < 1.0):
        msg = f"energy_inside must be in (0, 1), got {energy!r}"
        raise ValueError(msg)
    # 1 - EE ~ 2/(pi v) (+ oscillation < that) : v = 4 / (pi (1 - energy)) brackets the root
    v_hi = 4.0 / (math.pi * (1.0 - energy)) + 10.0
    v = brentq(lambda x: (1.0 - _j0j1(x)) - energy, 1e-9, v_hi, xtol=1e-12)
    return v * scale_px / math.pi


def _j0j1(v: float) -> float:
    from scipy.special import j0, j1

    return float(j0(v) ** 2 + j1(v) ** 2)


def oversample_for(scale_px: float, *, pillbox_radius_px: float = 0.0,
                   sigma_px: float = 0.0) -> int:
    """Table cells per pixel for a diffraction PSF.

    ``CELLS_PER_FEATURE`` (16) cells across the widest of lambda f / D, sigma and 1/16 of the disk
    radius: the narrowest feature the sum keeps, since a wider Gaussian or disk smooths the Airy
    core away. Clipped to the renderer's oversampling range.

    Parameters
    ----------
    scale_px : float
        lambda f / D, px.
    pillbox_radius_px : float
        Defocus-disk radius, px (0: none).
    sigma_px : float
        Gaussian sigma, px (0: none).

    Returns
    -------
    int
    """
    feature = max(scale_px, sigma_px, pillbox_radius_px / 16.0)
    os_ = math.ceil(CELLS_PER_FEATURE / feature)
    return int(min(max(os_, OVERSAMPLE_MIN), OVERSAMPLE_MAX))


@dataclass(frozen=True, eq=False)
class DiffractionPSF:
    """A tabulated diffraction PSF and what it leaves out.

    Attributes
    ----------
    table : PSFTable
        The PSF, summing to 1 (the renderer's table path).
    scale_px : float
        lambda f / D, px.
    airy_radius_px : float
        Radius of the circle holding ``energy_inside`` of the Airy light (the table's inscribed
        circle), px.
    energy_outside : float
        Fraction of the Airy light beyond the square table (<= 1 - ``energy_inside``), which the
        normalisation puts back inside.
    pillbox_radius_px, sigma_px : float
        The defocus disk and Gaussian convolved in, px (0: none).
    """

    table: PSFTable
    scale_px: float
    airy_radius_px: float
    energy_outside: float
    pillbox_radius_px: float
    sigma_px: float

    @property
    def time_step_px(self) -> float:
        """The renderer's largest step between a trail's time samples: 0.25 px as for the
        other tables, or half the PSF's widest component when that is narrower (an in-focus
        Airy core of 0.05 px sampled every 0.25 px would leave a 0.25 px ripple along the
        trail's pixels)."""
        return min(0.25, 0.5 * max(self.scale_px, self.sigma_px, self.pillbox_radius_px))


@lru_cache(maxsize=16)
def diffraction_psf(scale_px: float, *, pillbox_radius_px: float = 0.0, sigma_px: float = 0.0,
                    energy_inside: float = AIRY_ENERGY_INSIDE,
                    oversample: int | None = None) -> DiffractionPSF:
    """Airy ⊛ uniform disk ⊛ Gaussian, as an oversampled table summing to 1 (16 kept in memory).

    The Airy cells are averages of :func:`airy_intensity` over ``AIRY_SUBSAMPLE``^2 points
    within the square that circumscribes the ``energy_inside`` circle; the disk is
    :func:`pillbox_table` on the same cells; the Gaussian is ``scipy.ndimage``'s
    (truncated at 5 sigma, 6e-7 of its mass per axis). Every component is symmetric about
    the table's centre, so the table's centroid is its centre.

    Parameters
    ----------
    scale_px : float
        lambda f / D, px (> 0).
    pillbox_radius_px : float
        Defocus-disk radius, px (0: no disk).
    sigma_px : float
        Gaussian sigma, px (0: no Gaussian).
    energy_inside : float
        Fraction of the Airy light the table's inscribed circle holds.
    oversample : int, optional
        Cells per px; None: :func:`oversample_for`.

    Returns
    -------
    DiffractionPSF

    Raises
    ------
    ValueError
        A negative or non-finite radius or sigma, or a non-positive ``scale_px``.
    """
    from scipy import ndimage, signal

    for name, value in (("pillbox_radius_px", pillbox_radius_px), ("sigma_px", sigma_px)):
        if not (math.isfinite(value) and value >= 0):
            msg = f"{name} must be >= 0 px, got {value!r}"
            raise ValueError(msg)
    if not (math.isfinite(scale_px) and scale_px > 0):
        msg = f"scale_px (lambda f / D) must be > 0 px, got {scale_px!r}"
        raise ValueError(msg)
    os_ = oversample or oversample_for(scale_px, pillbox_radius_px=pillbox_radius_px,
                                       sigma_px=sigma_px)
    r_airy = airy_radius_for_energy(energy_inside, scale_px)
    half = int(math.ceil(r_airy * os_))
    # sub-points at most lambda f / D / CELLS_PER_FEATURE apart, whatever the cell size
    sub = max(AIRY_SUBSAMPLE, math.ceil(CELLS_PER_FEATURE / (os_ * scale_px)))
    side = 2 * half + 2 * int(math.ceil((pillbox_radius_px + 0.5 + 5 * sigma_px) * os_))
    if side > MAX_TABLE_CELLS:
        msg = (f"diffraction PSF table would be {side} cells across (> {MAX_TABLE_CELLS}) at "
               f"{os_} cells/px: lambda f / D = {scale_px:.4g} px, defocus disk radius "
               f"{pillbox_radius_px:.4g} px, sigma {sigma_px:.4g} px")
        raise ValueError(msg)
    if 2 * half * sub > MAX_TABLE_CELLS:
        msg = (f"diffraction PSF: lambda f / D = {scale_px:.4g} px needs "
               f"{2 * half * sub} sub-points across the Airy table (> {MAX_TABLE_CELLS}); "
               f"the wavelength or aperture is out of range")
        raise ValueError(msg)
    # cell averages of the Airy PSF: cell centres at (i + 1/2)/os - half/os, sub-points inside
    s = (np.arange(2 * half * sub) + 0.5) / (sub * os_) - half / os_
    airy = airy_intensity(np.hypot(s[None, :], s[:, None]), scale_px)
    cells = airy.reshape(2 * half, sub, 2 * half, sub).mean(axis=(1, 3)) / os_ ** 2
    energy_outside = float(1.0 - cells.sum())
    v = cells
    if pillbox_radius_px > 0:
        disk = pillbox_table(pillbox_radius_px, oversample=os_,
                             subsample=max(2, math.ceil(64 / os_)))
        # FFT round-off leaves ~1e-17 negatives in the dark corners: clip them to 0
        v = np.clip(signal.fftconvolve(v, disk.values, mode="full"), 0.0, None)
    if sigma_px > 0:
        pad = int(math.ceil(5 * sigma_px * os_))
        v = ndimage.gaussian_filter(np.pad(v, pad), sigma_px * os_, mode="constant",
                                    truncate=5.0)
    table = psf_table_from_array(v, oversample=os_)
    return DiffractionPSF(table, float(scale_px), float(r_airy), energy_outside,
                          float(pillbox_radius_px), float(sigma_px))


def diffraction_psf_for(sensor) -> DiffractionPSF:
    """The diffraction PSF of a sensor whose ``psf_kind`` is 'airy' or 'airy_pillbox'.

    At ``psf_wavelength_nm``; 'airy_pillbox' adds the defocus disk ``pillbox_radius_px``, and the
    Gaussian ``psf_sigma_px`` is convolved in when it is > 0.

    Parameters
    ----------
    sensor : starbench.scenes.Sensor

    Returns
    -------
    DiffractionPSF

    Raises
    ------
    ValueError
        ``psf_kind`` is not a diffraction kind.
    """
    if sensor.psf_kind not in ("airy", "airy_pillbox"):
        msg = ("diffraction_psf_for needs psf_kind 'airy' or 'airy_pillbox', got "
               f"{sensor.psf_kind!r}")
        raise ValueError(msg)
    scale = airy_scale_px(wavelength_nm=sensor.psf_wavelength_nm, aperture_mm=sensor.aperture_mm,
                          focal_length_mm=sensor.focal_length_mm,
                          pixel_pitch_um=sensor.pixel_pitch_um)
    radius = sensor.pillbox_radius_px if sensor.psf_kind == "airy_pillbox" else 0.0
    return diffraction_psf(scale, pillbox_radius_px=float(radius),
                           sigma_px=float(sensor.psf_sigma_px))

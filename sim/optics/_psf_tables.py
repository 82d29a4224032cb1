"""PSF models for the analytic renderer: Gaussian (exact erf), pillbox, Gaussian*pillbox,
and user tables (e.g. a PSF rendered by Mitsuba)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .._kernels import cumulative_table

__all__ = ["PSFTable", "pillbox_table", "gauss_pillbox_table", "psf_table_from_array"]


@dataclass(frozen=True, eq=False)
class PSFTable:
    """A PSF sampled in square cells of ``1/oversample`` px, summing to 1.

    Attributes
    ----------
    values : numpy.ndarray
        The square table.
    oversample : int
        Cells per px.
    centre_px : float
        The PSF's centre from the table's top-left corner, px (the same along both axes).
    """

    values: np.ndarray
    oversample: int
    centre_px: float

    @property
    def radius_px(self) -> int:
        """A bound on the support's radius, whole px."""
        return int(math.ceil(self.values.shape[0] / self.oversample / 2.0)) + 1

    @property
    def cdf(self) -> np.ndarray:
        """The cumulative table the renderer samples photon positions from."""
        return cumulative_table(self.values)


def _square_table(values: np.ndarray, oversample: int) -> PSFTable:
    values = np.asarray(values, dtype=np.float64)
    total = values.sum()
    if not np.all(np.isfinite(values)) or total <= 0 or np.any(values < 0):
        msg = "psf table must be finite, non-negative and have a positive sum"
        raise ValueError(msg)
    if values.ndim != 2 or values.shape[0] != values.shape[1]:
        msg = f"psf table must be a square 2-D array, got shape {values.shape}"
        raise ValueError(msg)
    return PSFTable(values / total, int(oversample), values.shape[0] / oversample / 2.0)


def pillbox_table(radius_px: float, *, oversample: int = 8, subsample: int = 8) -> PSFTable:
    """Uniform disk of ``radius_px`` (geometric defocus, thin lens).

    Each cell's coverage is computed from ``subsample``^2 points. The table is symmetric about
    its centre, so its centroid is exactly the centre.

    Parameters
    ----------
    radius_px : float
        Disk radius, px (> 0).
    oversample : int
        Cells per px.
    subsample : int
        Points per cell and axis.

    Returns
    -------
    PSFTable

    Raises
    ------
    ValueError
        ``radius_px`` is not finite and positive.
    """
    if not (radius_px > 0 and math.isfinite(radius_px)):
        msg = f"pillbox radius_px must be > 0 px, got {radius_px!r}"
        raise ValueError(msg)
    half_cells = int(math.ceil((radius_px + 0.5) * oversample))
    n = 2 * half_cells
    s = (np.arange(n * subsample) + 0.5) / (subsample * oversample) - half_cells / oversample
    inside = (s[None, :] ** 2 + s[:, None] ** 2) <= radius_px ** 2
    cells = inside.reshape(n, subsample, n, subsample).mean(axis=(1, 3))
    return _square_table(cells, oversample)


def gauss_pillbox_table(radius_px: float, sigma_px: float, *, oversample: int = 8) -> PSFTable:
    """Defocus disk convolved with a Gaussian of ``sigma_px`` (residual aberrations).

    Parameters
    ----------
    radius_px : float
        Disk radius, px (> 0).
    sigma_px : float
        Gaussian sigma, px (truncated at 5 sigma).
    oversample : int
        Cells per px.

    Returns
    -------
    PSFTable
    """
    disk = pillbox_table(radius_px, oversample=oversample)
    pad = int(math.ceil(5 * sigma_px * oversample))
    v = np.pad(disk.values, pad)
    from scipy import ndimage  # here: only Gaussian-pillbox tables need it

    v = ndimage.gaussian_filter(v, sigma_px * oversample, mode="constant", truncate=5.0)
    return _square_table(v, oversample)


def psf_table_from_array(psf: np.ndarray, *, oversample: int = 1) -> PSFTable:
    """A user PSF as a table: a square array whose centre is the star position, normalised to sum 1.

    Parameters
    ----------
    psf : numpy.ndarray
        Square, non-negative array.
    oversample : int
        Cells per px of ``psf`` (a whole number >= 1).

    Returns
    -------
    PSFTable

    Raises
    ------
    ValueError
        ``oversample`` is not a whole number >= 1, or the array is not a valid PSF.
    """
    if int(oversample) != oversample or oversample < 1:
        msg = f"oversample must be a whole number >= 1, got {oversample!r}"
        raise ValueError(msg)
    return _square_table(np.asarray(psf), int(oversample))

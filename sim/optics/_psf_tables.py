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
    """A PSF sampled in cells of ``1/oversample`` px, summing to 1.

    ``centre_px`` is the PSF's centre measured from the table's top-left corner, in px (the
    same along both axes; tables are square). ``radius_px`` bounds the support.
    """

    values: np.ndarray
    oversample: int
    centre_px: float

    @property
    def radius_px(self) -> int:
        return int(math.ceil(self.values.shape[0] / self.oversample / 2.0)) + 1

    @property
    def cdf(self) -> np.ndarray:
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
    """Uniform disk of ``radius_px`` (geometric defocus, thin lens), cell coverage computed by
    ``subsample``^2 points per cell. Symmetric about the table centre, so its centroid is
    exactly the centre."""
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
    """Defocus disk convolved with a Gaussian of ``sigma_px`` (residual aberrations)."""
    disk = pillbox_table(radius_px, oversample=oversample)
    pad = int(math.ceil(5 * sigma_px * oversample))
    v = np.pad(disk.values, pad)
    from scipy import ndimage  # here: only Gaussian-pillbox tables need it

    v = ndimage.gaussian_filter(v, sigma_px * oversample, mode="constant", truncate=5.0)
    return _square_table(v, oversample)


def psf_table_from_array(psf: np.ndarray, *, oversample: int = 1) -> PSFTable:
    """A user PSF (square array whose centre is the star position), normalised to sum 1."""
    if int(oversample) != oversample or oversample < 1:
        msg = f"oversample must be a whole number >= 1, got {oversample!r}"
        raise ValueError(msg)
    return _square_table(np.asarray(psf), int(oversample))

"""Image checks and the separable Gaussian filter that detection and restoration share."""

from __future__ import annotations

from functools import lru_cache

import numba
import numpy as np
from scipy.special import erf

__all__ = ["check_image", "fixed_order_matmul", "gauss_taps", "smooth_sep"]


def check_image(image, name: str = "image") -> np.ndarray:
    """The frame as an array, checked: 2-D, not empty, real numeric, finite if floating.

    Parameters
    ----------
    image : array_like
        The frame (rows, columns), any real numeric dtype.
    name : str
        The parameter's name in the error message.

    Returns
    -------
    numpy.ndarray
        ``np.asarray(image)`` (no copy where none is needed).

    Raises
    ------
    ValueError
        If the array is not 2-D, is empty, is not real numeric, or holds NaN/inf (the
        message gives their count and the first one's row and column).
    """
    arr = np.asarray(image)
    if arr.ndim != 2:
        msg = f"{name} must be a 2-D array, got {arr.ndim} dimension(s) (shape {arr.shape})"
        raise ValueError(msg)
    if arr.size == 0:
        msg = f"{name} must not be empty, got shape {arr.shape}"
        raise ValueError(msg)
    if not (np.issubdtype(arr.dtype, np.number) and not np.iscomplexobj(arr)):
        msg = f"{name} must be a real numeric array, got dtype {arr.dtype}"
        raise ValueError(msg)
    if np.issubdtype(arr.dtype, np.floating):
        bad = ~np.isfinite(arr)
        if bad.any():
            i, j = np.argwhere(bad)[0]
            msg = (f"{name} must be finite everywhere, got {int(bad.sum())} NaN/inf pixel(s), "
                   f"first at (row {i}, col {j}) = {arr[i, j]}")
            raise ValueError(msg)
    return arr


def fixed_order_matmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a @ b`` summed over the inner index in a fixed order, without BLAS.

    A threaded BLAS (OpenBLAS, MKL) may split or block the inner sum differently for another
    thread count, so ``a @ b`` can change in its last bits with ``OPENBLAS_NUM_THREADS``.
    Here every output element is the sum over k = 0, 1, ... in that order, each step a
    rounded multiply and a rounded add (compiled without fast-math: no fused multiply-add,
    no reassociation), so the result is bit-identical for any thread count and on any CPU.

    Parameters
    ----------
    a : numpy.ndarray
        Left factor, shape (m, k).
    b : numpy.ndarray
        Right factor, shape (k, n).

    Returns
    -------
    numpy.ndarray
        The product, shape (m, n); float32 if both are float32, else float64.

    Raises
    ------
    ValueError
        If the arrays are not 2-D or their inner sizes differ.
    """
    a = np.asarray(a)
    b = np.asarray(b)
    if a.ndim != 2 or b.ndim != 2 or a.shape[1] != b.shape[0]:
        msg = f"fixed_order_matmul needs (m, k) and (k, n) arrays, got {a.shape} and {b.shape}"
        raise ValueError(msg)
    dtype = np.result_type(a, b)
    if dtype not in (np.float32, np.float64):
        dtype = np.dtype(np.float64)
    return _matmul_kernel(np.ascontiguousarray(a, dtype=dtype),
                          np.ascontiguousarray(b, dtype=dtype))


@numba.njit(cache=True, nogil=True)
def _matmul_kernel(a, b):  # pragma: no cover - compiled
    m, kk = a.shape
    n = b.shape[1]
    out = np.zeros((m, n), dtype=a.dtype)
    for i in range(m):
        for k in range(kk):
            aik = a[i, k]
            for j in range(n):
                out[i, j] += aik * b[k, j]
    return out


@lru_cache(maxsize=32)
def gauss_taps(sigma_px: float) -> np.ndarray:
    """Pixel-integrated Gaussian taps out to 3 sigma (at least +-1), summing to 1 (cached per
    sigma: read-only).

    Tap k is the integral of the unit Gaussian over pixel [k - 1/2, k + 1/2] (a difference of
    error functions), so a sub-pixel sigma still gives a kernel that conserves flux.

    Parameters
    ----------
    sigma_px : float
        Gaussian standard deviation, pixels.

    Returns
    -------
    numpy.ndarray
        The 2r + 1 taps, r = max(1, ceil(3 sigma)), float64, read-only.
    """
    r = max(1, int(np.ceil(3.0 * sigma_px)))
    x = np.arange(-r, r + 1)
    s = np.sqrt(2.0) * sigma_px
    taps = 0.5 * (erf((x + 0.5) / s) - erf((x - 0.5) / s))
    taps = taps / taps.sum()
    taps.flags.writeable = False
    return taps


@numba.njit(cache=True, nogil=True, fastmath=True)
def smooth_sep(data, taps):  # pragma: no cover - compiled
    """Separable correlation with a symmetric 1-D kernel, edges replicated.

    Rows first, then columns, in float32 (numba-compiled).

    Parameters
    ----------
    data : numpy.ndarray
        The frame, 2-D (rows, columns), any real dtype (summed as float32).
    taps : numpy.ndarray
        The odd-length, symmetric 1-D kernel (e.g. :func:`gauss_taps`).

    Returns
    -------
    numpy.ndarray
        The smoothed frame, float32, same shape as ``data``.
    """
    h, w = data.shape
    r = taps.size // 2
    row = np.empty(w + 2 * r, np.float32)
    tmp = np.empty((h, w), np.float32)
    out = np.zeros((h, w), np.float32)
    for i in range(h):
        row[r:r + w] = data[i]
        row[:r] = data[i, 0]
        row[r + w:] = data[i, w - 1]
        acc = tmp[i]
        acc[:] = 0.0
        for q in range(2 * r + 1):
            t = np.float32(taps[q])
            for j in range(w):
                acc[j] += t * row[j + q]
    for i in range(h):
        acc = out[i]
        for q in range(2 * r + 1):
            ii = min(max(i + q - r, 0), h - 1)
            t = np.float32(taps[q])
            src = tmp[ii]
            for j in range(w):
                acc[j] += t * src[j]
    return out

"""Compiled loops of the trail detector (:mod:`~starbench.processing.detection._trail_detect`):
the summed-area table and the 3x3 local-maximum scan, each the numpy expression it
replaces to the bit (the same additions in the same order, the same comparisons), in one
pass instead of several whole-array temporaries."""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["maxima_3x3", "summed_area", "tile_z"]


@numba.njit(cache=True, nogil=True)
def summed_area(a):  # pragma: no cover
    """``out[1:, 1:] = cumsum(cumsum(a, axis=0, dtype=float64), axis=1)`` with a leading row
    and column of zeros (the running sums in numpy's order: down the columns, then along
    the rows).

    Parameters
    ----------
    a : ndarray (h, w)
        The array to sum (any real dtype; summed in float64).

    Returns
    -------
    ndarray (h + 1, w + 1)
        The summed-area table.
    """
    h, w = a.shape
    out = np.zeros((h + 1, w + 1))
    for c in range(w):
        s = 0.0
        for r in range(h):
            s += np.float64(a[r, c])
            out[r + 1, c + 1] = s
    for r in range(1, h + 1):
        s = 0.0
        for c in range(1, w + 1):
            s += out[r, c]
            out[r, c] = s
    return out


@numba.njit(cache=True, nogil=True)
def maxima_3x3(z, lo, mask, use_mask):  # pragma: no cover
    """The pixels of ``z`` above ``lo`` (and in ``mask`` with ``use_mask``) that are >= their
    8 neighbours, all of which are finite and inside the map, and equal to none of those
    before them in row-major order (a plateau keeps its first pixel); non-finite values
    count as -inf.

    Parameters
    ----------
    z : ndarray (h, w), float32
        The map (the detector's z).
    lo : float32
        Only pixels above it.
    mask : ndarray (h, w) of bool
        Only pixels where True (with ``use_mask``; any array otherwise).
    use_mask : bool
        Apply ``mask``.

    Returns
    -------
    rows, cols : ndarray of int64
        The maxima, row-major order.
    nbs : ndarray (n, 9), float64
        Their 3x3 neighbourhoods, row-major.
    """
    h, w = z.shape
    n = 0
    cap = 64
    rows = np.empty(cap, np.int64)
    cols = np.empty(cap, np.int64)
    nbs = np.empty((cap, 9))
    vals = np.empty(9, z.dtype)
    for r in range(h):
        for c in range(w):
            zc = z[r, c]
            if not (zc > lo) or not math.isfinite(zc):
                continue
            if use_mask and not mask[r, c]:
                continue
            if r == 0 or c == 0 or r == h - 1 or c == w - 1:
                continue  # a neighbour outside the map (-inf)
            ok = True
            k = 0
            for dy in range(-1, 2):
                for dx in range(-1, 2):
                    v = z[r + dy, c + dx]
                    if not math.isfinite(v) or v > zc or (k < 4 and v == zc):
                        ok = False
                    vals[k] = v
                    k += 1
            if not ok:
                continue
            if n == cap:
                cap *= 2
                rows2 = np.empty(cap, np.int64)
                cols2 = np.empty(cap, np.int64)
                nbs2 = np.empty((cap, 9))
                rows2[:n] = rows[:n]
                cols2[:n] = cols[:n]
                nbs2[:n] = nbs[:n]
                rows, cols, nbs = rows2, cols2, nbs2
            rows[n] = r
            cols[n] = c
            for k in range(9):
                nbs[n, k] = np.float64(vals[k])
            n += 1
    return rows[:n], cols[:n], nbs[:n]


@numba.njit(cache=True, nogil=True)
def tile_z(num, den_k, den_k_map, use_map, ok, use_ok, wvar, ly, lx):  # pragma: no cover
    """A tile's z and amplitude: ``den = wvar[ly, lx] den_k``, ``z = num / sqrt(den)`` and
    ``Phi = num / den`` where ``ok`` and ``den > 0``, NaN elsewhere; float64 as numpy's
    ``float32 * float64`` promotion gives.

    Parameters
    ----------
    num : ndarray (ny, nx)
        The tile's correlation (the normal equation's right-hand side).
    den_k : float
        The template's normaliser where the tile's templates are whole.
    den_k_map : ndarray (ny, nx)
        Per-position normalisers (templates cut by the frame's edge), with ``use_map``.
    use_map : bool
        Take ``den_k_map`` instead of ``den_k``.
    ok : ndarray (ny, nx) of bool
        Tested positions, with ``use_ok``.
    use_ok : bool
        Apply ``ok``.
    wvar : ndarray (H, W)
        The frame's inverse variance.
    ly, lx : ndarray of int64
        The rows and columns of ``wvar`` at each position's light centre.

    Returns
    -------
    z, phi : ndarray (ny, nx), float64
        The matched-filter SNR and the least-squares amplitude.
    """
    ny, nx = num.shape
    z = np.empty((ny, nx))
    f = np.empty((ny, nx))
    for r in range(ny):
        for c in range(nx):
            dk = den_k_map[r, c] if use_map else den_k
            den = np.float64(wvar[ly[r], lx[c]]) * dk
            if (use_ok and not ok[r, c]) or not den > 0:
                z[r, c] = np.nan
                f[r, c] = np.nan
            else:
                v = np.float64(num[r, c])
                z[r, c] = v / math.sqrt(den)
                f[r, c] = v / den
    return z, f

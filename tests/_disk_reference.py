"""Test-only reference: a uniform disk integrated over square pixels, by direct numerical
quadrature (independent of starbench.sim: no PSF tables, kernels or renderers).

Pixel (i, j) spans [j - 0.5, j + 0.5] x [i - 0.5, i + 0.5]. A disk of radius R centred at
(cx, cy) covers, over the column x, the chord |y - cy| <= h(x) = sqrt(R^2 - (x - cx)^2); its
area in a pixel is the integral over x of the overlap of that chord with the pixel's rows,
evaluated by the midpoint rule on ``n_x`` points per pixel (error O(n_x^-1.5) at the disk's
vertical tangents: the total is 1 + 5e-6 for R = 2 px, n_x = 400). A track is the average
of such disks over its time samples.
"""

from __future__ import annotations

import math

import numpy as np


def disk_pixels(cx, cy, radius_px, j0, i0, shape, n_x=400, weights=None):
    """(shape) array: the fraction of a unit-flux uniform disk (radius_px), averaged over
    the centres (cx, cy) (weighted by ``weights``, default equal), falling in each pixel of
    the window whose top-left pixel is (row i0, column j0)."""
    h_px, w_px = shape
    cx = np.atleast_1d(np.asarray(cx, dtype=float))
    cy = np.atleast_1d(np.asarray(cy, dtype=float))
    wts = np.ones(len(cx)) if weights is None else np.asarray(weights, dtype=float)
    out = np.zeros(shape)
    half = int(math.ceil(radius_px)) + 1
    side = 2 * half + 1
    off = (np.arange(side * n_x) + 0.5) / n_x - 0.5  # across the local window, from its
    edges = np.arange(side + 1) - 0.5                # first pixel centre
    for x_c, y_c, wt in zip(cx, cy, wts, strict=True):
        jc, ic = int(round(x_c)) - half, int(round(y_c)) - half
        xs = jc + off
        h = np.sqrt(np.clip(radius_px ** 2 - (xs - x_c) ** 2, 0.0, None))
        lo, hi = y_c - h, y_c + h
        e = ic + edges
        ov = np.clip(np.minimum(hi[None, :], e[1:, None]) - np.maximum(lo[None, :], e[:-1, None]),
                     0.0, None)
        local = ov.reshape(side, side, n_x).sum(axis=2) / n_x
        # add the local window into the output window where they overlap
        r0, c0 = ic - i0, jc - j0
        rs, cs = max(0, -r0), max(0, -c0)
        re, ce = min(side, h_px - r0), min(side, w_px - c0)
        if re > rs and ce > cs:
            out[r0 + rs:r0 + re, c0 + cs:c0 + ce] += wt * local[rs:re, cs:ce]
    return out / (np.pi * radius_px ** 2) / len(cx)


def moments(img, j0, i0):
    """(sum, x centroid, y centroid, <r^2> about the centroid) of a window (pixel centres)."""
    img = np.asarray(img, dtype=np.float64)
    yy, xx = np.mgrid[i0:i0 + img.shape[0], j0:j0 + img.shape[1]]
    tot = img.sum()
    xm, ym = (img * xx).sum() / tot, (img * yy).sum() / tot
    return tot, xm, ym, (img * ((xx - xm) ** 2 + (yy - ym) ** 2)).sum() / tot

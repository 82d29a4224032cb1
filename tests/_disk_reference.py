"""Test-only reference: a uniform disk integrated over square pixels, by direct numerical
quadrature (independent of starbench.sim: no PSF tables, kernels or renderers).

Pixel (i, j) spans [j - 0.5, j + 0.5] x [i - 0.5, i + 0.5]. A disk of radius R centred at
(cx, cy) covers, over the column strip x in [x0, x1], the chord |y - cy| <= h(x) =
sqrt(R^2 - (x - cx)^2); its area in the pixel is the integral over x of the overlap of that
chord with [y0, y1], evaluated by the midpoint rule on ``n_x`` points per pixel (error
O(n_x^-1.5) at the disk's vertical tangents: < 1e-5 of the pixel for n_x = 400).
"""

from __future__ import annotations

import numpy as np


def disk_pixels(cx, cy, radius_px, j0, i0, shape, n_x=400):
    """(shape) array: the fraction of a unit-flux uniform disk (radius_px, centre cx, cy)
    falling in each pixel of the window whose top-left pixel is (i0, j0)."""
    h_px, w_px = shape
    cx = np.atleast_1d(np.asarray(cx, dtype=float))
    cy = np.atleast_1d(np.asarray(cy, dtype=float))
    xs = j0 - 0.5 + (np.arange(w_px * n_x) + 0.5) / n_x  # midpoints across the window
    out = np.zeros(shape)
    edges = i0 - 0.5 + np.arange(h_px + 1)
    for x_c, y_c in zip(cx, cy, strict=True):
        h = np.sqrt(np.clip(radius_px ** 2 - (xs - x_c) ** 2, 0.0, None))
        lo, hi = y_c - h, y_c + h
        # overlap of [lo, hi] with each row's [e_k, e_k + 1]
        ov = np.clip(np.minimum(hi[None, :], edges[1:, None])
                     - np.maximum(lo[None, :], edges[:-1, None]), 0.0, None)
        out += ov.reshape(h_px, w_px, n_x).sum(axis=2) / n_x
    return out / (np.pi * radius_px ** 2) / len(cx)

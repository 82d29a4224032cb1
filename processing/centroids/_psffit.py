"""Fine centroids of many compact stars at once: a vectorised maximum-likelihood PSF fit.

Each star's ``(2 h + 1)^2`` window is fitted with a pixel-integrated Gaussian of known sigma
plus a constant, ``mu_k = F g_k(x, y) + B`` (the renderer's PSF), by Gauss-Newton steps
weighted with the pixel variances of the sensor's noise model, re-evaluated from the model at
each step (iteratively reweighted least squares, which converges to the Gaussian-likelihood
maximum):

    var_k = var0 + s_k / gain + (prnu s_k)^2,    s_k = F g_k (DN)

``var0`` (DN^2) holds the signal-independent terms (read noise, dark and sky shot noise, DSNU,
quantisation). Saturated pixels carry no information about the position and get zero
weight, and after the first steps pixels more than :data:`OUTLIER_SIGMA` from the model (hot
pixels, cosmic-ray hits) are dropped.
:func:`gaussian_fisher` gives the Fisher information of the same model, so the Cramér-Rao
bound and the estimator share one noise model (compare ``starbench.eval.crlb_centroid_px``,
the single-star form without PRNU and saturation).

All stars are fitted together in numpy (no per-star optimiser calls): ~1 ms for 100 stars.
"""

from __future__ import annotations

import math

import numpy as np

from ..detection._quickdetect import median

__all__ = ["fit_gaussian_batch", "gaussian_fisher"]

_SQRT_PI = np.sqrt(np.pi)
#: after the first steps, pixels this many sigma from the model are dropped from the fit
OUTLIER_SIGMA = 5.0
#: convergence: the largest position step, px (two orders below the bound of a bright star)
STEP_TOL_PX = 1e-4
#: a pixel this many times brighter than all its neighbours is a spike, not a star
SPIKE_RATIO = 5.0


#: the error function elementwise (the C library's, through Python's math module): the few
#: thousand pixel edges of a solve's fits take 0.2 ms, where importing scipy.special for it
#: costs a process 0.2 s
_erf = np.frompyfunc(math.erf, 1, 1)


def erf(x) -> np.ndarray:
    """The error function of an array (float64)."""
    return _erf(np.asarray(x, dtype=float)).astype(float)


def _profile(c, x0, sigma):
    """Pixel-integrated 1-D Gaussian at consecutive pixel centres c (n, w) and its d/dx0
    (the error function at the w + 1 pixel edges, each shared by two pixels)."""
    s = np.sqrt(2.0) * sigma
    edges = np.concatenate([c - 0.5, c[:, -1:] + 0.5], axis=1)
    t = (edges - x0[:, None]) / s
    e = erf(t)
    g = 0.5 * (e[:, 1:] - e[:, :-1])
    ex = np.exp(-t * t)
    dg = -(ex[:, 1:] - ex[:, :-1]) / (_SQRT_PI * s)
    return g, dg


def _var(signal, var0, gain, prnu):
    s = np.maximum(signal, 0.0)
    v = var0 + (s / gain if gain else 0.0) + (prnu * s) ** 2
    return np.maximum(v, 1e-12)


def gaussian_fisher(flux, x, y, background, *, sigma_px, var0, gain=None, prnu=0.0,
                    saturation=None, half_px=4) -> np.ndarray:
    """Fisher matrices of (x, y, F, B) for pixel-integrated Gaussian stars.

    Parameters
    ----------
    flux, x, y, background : array_like (n,)
        Flux and background in the image unit (DN); positions in pixel coordinates.
    sigma_px : float
        Gaussian PSF sigma (px).
    var0 : float
        Signal-independent pixel variance (DN^2).
    gain : float, optional
        e-/DN for the signal's shot noise; None: none.
    prnu : float
        The rms gain non-uniformity.
    saturation : float, optional
        The level at and above which a pixel carries no information.
    half_px : int
        Windows of ``2 half_px + 1`` pixels centred on the nearest pixel.

    Returns
    -------
    ndarray (n, 4, 4)
    """
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    fl = np.asarray(flux, float)
    bg = np.broadcast_to(np.asarray(background, float), x.shape)
    off = np.arange(-half_px, half_px + 1, dtype=float)
    cx = np.round(x)[:, None] + off[None, :]
    cy = np.round(y)[:, None] + off[None, :]
    gx, dgx = _profile(cx, x, sigma_px)
    gy, dgy = _profile(cy, y, sigma_px)
    g = gy[:, :, None] * gx[:, None, :]
    sig = fl[:, None, None] * g
    mu = sig + bg[:, None, None]
    w = 1.0 / _var(sig, var0, gain, prnu)
    if saturation is not None:
        w = np.where(mu >= saturation, 0.0, w)
    d = np.stack([fl[:, None, None] * gy[:, :, None] * dgx[:, None, :],
                  fl[:, None, None] * dgy[:, :, None] * gx[:, None, :],
                  g, np.ones_like(g)], axis=1).reshape(len(x), 4, -1)
    return (d * w.reshape(len(x), 1, -1)) @ d.transpose(0, 2, 1)


def _spikes(data, bg, var0):
    """Isolated spikes (hot pixels, cosmic-ray hits) in (n, w, w) windows: a pixel more than
    SPIKE_RATIO x its brightest 8-neighbour above the background (a 1 px sigma PSF gives
    its neighbours >= 0.2 of the peak even for a star at a pixel corner) and 5 sigma up."""
    d = data - bg[:, None, None]
    pad = np.pad(d, ((0, 0), (1, 1), (1, 1)), mode="edge")
    w = d.shape[1]
    nb = np.full(d.shape, -np.inf)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy or dx:
                nb = np.maximum(nb, pad[:, 1 + dy:1 + dy + w, 1 + dx:1 + dx + w])
    return (d > SPIKE_RATIO * np.maximum(nb, 0.0)) & (d > OUTLIER_SIGMA * np.sqrt(var0))


def fit_gaussian_batch(image, x0, y0, *, sigma_px: float, var0: float, gain=None,
                       prnu: float = 0.0, saturation=None, half_px: int = 4,
                       n_iter: int = 7) -> dict:
    """Fit a pixel-integrated Gaussian (known sigma) + constant to many stars at once.

    Parameters
    ----------
    image : ndarray (H, W)
        The frame (DN).
    x0, y0 : array_like (n,)
        Starting positions (px), e.g. centre-of-gravity centroids.
    sigma_px : float
        PSF sigma (px).
    var0, gain, prnu, saturation
        The noise model of the weights (module notes).
    half_px : int
        Window half size; windows that leave the frame are not fitted (NaN).

    Returns
    -------
    dict of ndarrays (n,)
        ``x, y, flux, background`` and ``ok`` (converged inside the window, flux > 0).
    """
    img = np.asarray(image, dtype=float)
    h, w = img.shape
    x = np.asarray(x0, float).copy()
    y = np.asarray(y0, float).copy()
    n = x.size
    out = {k: np.full(n, np.nan) for k in ("x", "y", "flux", "background")}
    out["ok"] = np.zeros(n, bool)
    if n == 0:
        return out
    ix = np.round(np.nan_to_num(x, nan=-1e9)).astype(np.int64)
    iy = np.round(np.nan_to_num(y, nan=-1e9)).astype(np.int64)
    inside = (ix - half_px >= 0) & (ix + half_px < w) & (iy - half_px >= 0) & (
        iy + half_px < h)
    k = np.flatnonzero(inside)
    if k.size == 0:
        return out
    off = np.arange(-half_px, half_px + 1)
    cx = (ix[k, None] + off[None, :]).astype(float)
    cy = (iy[k, None] + off[None, :]).astype(float)
    data = img[(iy[k, None] + off[None, :])[:, :, None], (ix[k, None] + off[None, :])[:, None, :]]
    border = np.concatenate([data[:, 0], data[:, -1], data[:, 1:-1, 0], data[:, 1:-1, -1]],
                            axis=1)
    bg = median(border, axis=1)
    fl = np.maximum(np.sum(data - bg[:, None, None], axis=(1, 2)), 1e-6)
    xs, ys = x[k], y[k]
    bad = np.zeros(data.shape, bool) if saturation is None else data >= saturation
    bad |= _spikes(data, bg, var0)
    for it in range(int(n_iter)):
        gx, dgx = _profile(cx, xs, sigma_px)
        gy, dgy = _profile(cy, ys, sigma_px)
        g = gy[:, :, None] * gx[:, None, :]
        sig = fl[:, None, None] * g
        var = _var(sig, var0, gain, prnu)
        r3 = data - sig - bg[:, None, None]
        if it in (2, 4):  # hot pixels, cosmic-ray hits, a neighbour's core: reject
            bad |= np.abs(r3) > OUTLIER_SIGMA * np.sqrt(var)
        resid = r3.reshape(k.size, -1)
        wt = np.where(bad, 0.0, 1.0 / var).reshape(k.size, -1)
        d = np.stack([fl[:, None, None] * gy[:, :, None] * dgx[:, None, :],
                      fl[:, None, None] * dgy[:, :, None] * gx[:, None, :],
                      g, np.ones_like(g)], axis=1).reshape(k.size, 4, -1)
        dw = d * wt[:, None, :]
        jtj = dw @ d.transpose(0, 2, 1) + 1e-9 * np.eye(4)[None]
        jtr = np.einsum("nak,nk->na", dw, resid)
        try:
            step = np.linalg.solve(jtj, jtr[:, :, None])[:, :, 0]
        except np.linalg.LinAlgError:
            break
        step[:, :2] = np.clip(step[:, :2], -1.0, 1.0)  # damp: at most a pixel a step
        xs, ys = xs + step[:, 0], ys + step[:, 1]
        fl, bg = fl + step[:, 2], bg + step[:, 3]
        if it >= 4 and np.all(np.abs(step[:, :2]) < STEP_TOL_PX):
            break  # after the outlier passes, once no star moves by more than STEP_TOL_PX
    ok = (np.abs(xs - ix[k]) <= half_px - 1) & (np.abs(ys - iy[k]) <= half_px - 1) & (fl > 0)
    ok &= np.isfinite(xs) & np.isfinite(ys)
    out["x"][k], out["y"][k], out["flux"][k], out["background"][k] = xs, ys, fl, bg
    out["ok"][k] = ok
    return out

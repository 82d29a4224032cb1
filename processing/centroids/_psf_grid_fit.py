"""Light centroids by fitting the camera's local PSF (a :class:`starbench.scenes.PSFGrid`):
the centroid method ``psf_fit``.

Where the PSF is not symmetric (a lens's coma flare) a centre of gravity that cuts the faint
wings (the thresholded CoG) or a symmetric model (the Gaussian fit) lands off the light
centroid, on the bright core. Fitting the PSF itself measures where its light centroid is.

Model of a star whose light centroid is at (x0, y0): ``flux * Q(x - x0, y - y0) + background``
on each pixel centre (x, y), Q the local PSF (``PSFGrid.stamp_at``: the grid nodes' stamps
blended at the star's radius and turned to its azimuth) integrated over a 1 px square (the
fine stamp correlated with a box of one pixel: trapezoid taps over ``1 / sample_px`` samples)
and interpolated between the fine samples by a cubic spline. The stamps carry their light
centroid at the centre sample, so the fitted (x0, y0) is the light centroid (the labels'
definition), and ``flux`` the star's whole flux (including the light outside the window).

Fit: weighted least squares on a square window around the detection, per-pixel variance the
detection's background rms^2 plus, with ``gain``, the model's shot noise (model / gain, one
reweighting pass); parameters x0, y0, flux, background, the two linear ones solved in closed
form at each position (variable projection) and the position by
``scipy.optimize.least_squares`` within ``MAX_SHIFT_PX`` of the start (a free four-parameter
Levenberg-Marquardt start from the window's sum stepped off the star on bright ones).
The window's half side is the radius holding 95 % of the local PSF's light + 1 px, within
[``MIN_HALF_PX``, ``MAX_HALF_PX``].
"""

from __future__ import annotations

import math

import numpy as np
from scipy.ndimage import correlate1d, map_coordinates, spline_filter
from scipy.optimize import least_squares

__all__ = ["MAX_HALF_PX", "MAX_SHIFT_PX", "MIN_HALF_PX", "fit_psf_grid", "pixel_psf"]

#: the fit window's half side bounds (px)
MIN_HALF_PX = 4
MAX_HALF_PX = 10
#: a fit that moves farther than this from its start (px) found a neighbour: NaN
MAX_SHIFT_PX = 3.0
#: share of the local PSF's light the window is sized to hold (about the centroid)
WINDOW_ENERGY = 0.95


def pixel_psf(fine: np.ndarray, sample_px: float) -> np.ndarray:
    """The PSF integrated over a 1 px square, on the fine lattice: ``fine`` (n, n, sample
    masses summing to 1) summed along both axes over a box of one pixel (trapezoid taps:
    1/sample_px + 1 samples of weight 1, the end ones 1/2), so that the value at an offset is
    the share of the light that a pixel centred there collects."""
    m = 1.0 / sample_px
    k = int(round(m))
    if abs(k - m) > 1e-9:
        msg = f"sample_px must be 1 / a whole number for pixel_psf, got {sample_px!r}"
        raise ValueError(msg)
    taps = np.ones(k + 1)
    taps[0] = taps[-1] = 0.5  # the samples are masses: a pixel holds the sum of its own
    out = correlate1d(fine, taps, axis=0, mode="constant")
    return correlate1d(out, taps, axis=1, mode="constant")


def _half_px(fine: np.ndarray, sample_px: float) -> int:
    n = fine.shape[0]
    u = (np.arange(n) - 0.5 * (n - 1)) * sample_px
    r = np.hypot(u[:, None], u[None, :]).ravel()
    order = np.argsort(r)
    cum = np.cumsum(fine.ravel()[order])
    r95 = float(r[order][np.searchsorted(cum, WINDOW_ENERGY * cum[-1])])
    return int(np.clip(math.ceil(r95) + 1, MIN_HALF_PX, MAX_HALF_PX))


def fit_psf_grid(image, x_px, y_px, psf, *, rms, gain=None, saturation=None,
                 half_px: int | None = None):
    """Fit the local PSF of ``psf`` to each star of ``image`` (module notes).

    Parameters
    ----------
    image : array_like (H, W)
        The frame (image units).
    x_px, y_px : array_like (n,)
        Starting positions (px; e.g. the detections' centres of gravity).
    psf : starbench.scenes.PSFGrid
        The camera's local PSF.
    rms : float or array_like (n,)
        Each star's background noise rms (image units): the weights' floor.
    gain : float, optional
        Image units -> Poisson counts (e-/DN) for the model's shot noise in the weights.
    saturation : float, optional
        Pixels at or above it are left out of the fit (image units).
    half_px : int, optional
        The fit window's half side (px); default from the local PSF's 95 % radius.

    Returns
    -------
    dict of ndarray (n,)
        ``x, y`` (the light centroid, px), ``flux`` (the star's total, image units),
        ``background``, ``sigma_px`` (the fit's position sigma per axis, px: the root mean
        of the x and y variances of the weighted fit's covariance, the Cramér-Rao bound of the
        model at its weights), ``ok`` (converged, positive flux, within ``MAX_SHIFT_PX`` of
        the start); ``x, y, flux, sigma_px`` NaN where not ok.
    """
    img = np.asarray(image, dtype=float)
    h, w = img.shape
    xs = np.atleast_1d(np.asarray(x_px, dtype=float))
    ys = np.atleast_1d(np.asarray(y_px, dtype=float))
    rms_a = np.broadcast_to(np.asarray(rms, dtype=float), xs.shape)
    n = xs.size
    out = {k: np.full(n, np.nan) for k in ("x", "y", "flux", "background", "sigma_px")}
    out["ok"] = np.zeros(n, bool)
    s = psf.sample_px
    for k in range(n):
        if not (np.isfinite(xs[k]) and np.isfinite(ys[k])):
            continue
        fine = psf.stamp_at(xs[k], ys[k])
        hw = int(half_px) if half_px is not None else _half_px(fine, s)
        jc, ic = int(round(xs[k])), int(round(ys[k]))
        y0, y1 = max(0, ic - hw), min(h, ic + hw + 1)
        x0, x1 = max(0, jc - hw), min(w, jc + hw + 1)
        if y1 - y0 < 3 or x1 - x0 < 3:
            continue
        sub = img[y0:y1, x0:x1]
        yy, xx = np.mgrid[y0:y1, x0:x1].astype(float)
        # the pixel-integrated PSF, cropped to the offsets the window can reach, as a spline
        c = 0.5 * (fine.shape[0] - 1)
        m = min(int(math.ceil((hw + MAX_SHIFT_PX + 2) / s)), int(c))
        q = pixel_psf(fine, s)[int(c) - m:int(c) + m + 1, int(c) - m:int(c) + m + 1]
        coef = spline_filter(q, order=3)

        def unit(p, coef=coef, xx=xx, yy=yy, m=m):
            return map_coordinates(coef, [(yy - p[1]) / s + m, (xx - p[0]) / s + m], order=3,
                                   prefilter=False, mode="constant", cval=0.0)

        var0 = np.full(sub.shape, max(float(rms_a[k]) ** 2, 1e-12))
        if saturation is not None:
            var0 = np.where(sub >= float(saturation), np.inf, var0)  # weight 0
        var = var0
        res = None
        start = np.array([xs[k], ys[k]])
        lo, hi = start - MAX_SHIFT_PX, start + MAX_SHIFT_PX
        p = start.copy()
        lin = np.array([0.0, 0.0])
        for _ in range(1 if gain is None else 2):
            wts = 1.0 / np.sqrt(var)

            def linear(pos, wts=wts, sub=sub, unit=unit):
                """(flux, background) of the weighted linear fit at ``pos``, and its
                weighted residual (the linear parameters profiled out)."""
                a = (np.stack([unit(pos).ravel(), np.ones(sub.size)], axis=1)
                     * wts.ravel()[:, None])
                bw = sub.ravel() * wts.ravel()
                coef, *_ = np.linalg.lstsq(a, bw, rcond=None)
                return coef, a @ coef - bw

            res = least_squares(lambda pos, linear=linear: linear(pos)[1], p, bounds=(lo, hi),
                                method="trf", x_scale=np.full(2, 0.1), diff_step=1e-6)
            p = res.x
            lin = linear(p)[0]
            if gain is not None:
                var = var0 + np.maximum(lin[0] * unit(p), 0.0) / float(gain)
        p = np.r_[p, lin]
        ok = bool(res.success and p[2] > 0 and math.hypot(p[0] - xs[k], p[1] - ys[k])
                  <= MAX_SHIFT_PX)
        out["background"][k] = p[3]
        out["ok"][k] = ok
        if ok:
            out["x"][k], out["y"][k], out["flux"][k] = p[0], p[1], p[2]
            # the profiled residual's Jacobian gives the positions' covariance (variable
            # projection: the linear parameters' uncertainty is folded in)
            jac = res.jac
            try:
                cov = np.linalg.inv(jac.T @ jac)
                out["sigma_px"][k] = math.sqrt(max(0.5 * (cov[0, 0] + cov[1, 1]), 0.0))
            except np.linalg.LinAlgError:
                out["sigma_px"][k] = np.nan
    return out

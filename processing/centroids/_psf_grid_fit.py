"""Light centroids by fitting the camera's local PSF (a :class:`starbench.scenes.PSFGrid`):
the centroid method ``psf_fit``.

Where the PSF is not symmetric (a lens's coma flare) a centre of gravity that cuts the faint
wings (the thresholded CoG) or a symmetric model (the Gaussian fit) lands off the light
centroid, on the bright core. Fitting the PSF itself measures where its light centroid is.

Model of a star whose light centroid is at (x0, y0): ``flux * Q(x - x0, y - y0) + background``
on each pixel centre (x, y), Q the local PSF (``PSFGrid.stamp_at``: the grid nodes' stamps
blended at the star's radius and turned to its azimuth) integrated over a 1 px square (the
``1 / sample_px`` whole cells a pixel covers, :func:`pixel_psf`) and interpolated between
those lattice offsets by a cubic spline. The stamps carry their light centroid at the centre
sample, so the fitted (x0, y0) is the light centroid (the labels' definition), and ``flux``
the star's whole flux (including the light outside the window).

Fit: weighted least squares on a square window around the detection, per-pixel variance the
detection's background rms^2 plus, with ``gain``, the model's shot noise (model / gain,
refreshed at each step); parameters x0, y0, flux, background: the two linear ones in closed
form at the start, then Levenberg-Marquardt on all four (a result more than
``MAX_SHIFT_PX`` from the start is rejected); the position sigma from the fit's covariance.
The window's half side is the radius holding 95 % of the local PSF's light + 1 px, within
[``MIN_HALF_PX``, ``MAX_HALF_PX``]. Started from the detection's background-subtracted centre
of gravity (method 'psf_fit'); a detection whose fit fails keeps its thresholded CoG in
``centroid_detections``.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.ndimage import map_coordinates, spline_filter

__all__ = ["MAX_HALF_PX", "MAX_SHIFT_PX", "MIN_HALF_PX", "fit_psf_grid", "pixel_psf"]

#: the fit window's half side bounds (px)
MIN_HALF_PX = 4
MAX_HALF_PX = 10
#: a fit that moves farther than this from its start (px) found a neighbour: NaN
MAX_SHIFT_PX = 3.0
#: share of the local PSF's light the window is sized to hold (about the centroid)
WINDOW_ENERGY = 0.95


def pixel_psf(fine: np.ndarray, sample_px: float) -> tuple[np.ndarray, float]:
    """The PSF integrated over a 1 px square, on a lattice of ``sample_px``: the samples
    summed over the k = 1 / sample_px whole cells a pixel covers when its edges lie on cell
    edges (exact for samples that hold their cells' light).

    Parameters
    ----------
    fine : ndarray (n, n)
        The PSF's samples, each the light of its cell of side ``sample_px``; the centre
        sample (n - 1) / 2 at offset 0.
    sample_px : float
        The sample spacing (px), 1 / a whole number.

    Returns
    -------
    q : ndarray
        q[i, j]: the light in the pixel centred at offset ((j + lo) sample_px,
        (i + lo) sample_px) from the centre sample.
    lo : float
        -(n - 1) / 2 - 1/2 for even k (the pixel centres on cell edges), -(n - 1) / 2 for
        odd k.
    """
    m = 1.0 / sample_px
    k = int(round(m))
    if abs(k - m) > 1e-9:
        msg = f"sample_px must be 1 / a whole number for pixel_psf, got {sample_px!r}"
        raise ValueError(msg)
    n = fine.shape[0]
    half = (n - 1) / 2.0
    if k % 2 == 0:  # pixel i spans cells i - k/2 .. i + k/2 - 1 (edge i - 1/2 at its centre)
        idx = np.arange(n + 1)
        hi, lo_i, lo = np.minimum(idx + k // 2, n), np.maximum(idx - k // 2, 0), -half - 0.5
    else:  # pixel i spans cells i - (k - 1)/2 .. i + (k - 1)/2
        idx = np.arange(n)
        hi = np.minimum(idx + (k + 1) // 2, n)
        lo_i, lo = np.maximum(idx - (k - 1) // 2, 0), -half
    c = np.concatenate([np.zeros((1, n)), np.cumsum(fine, axis=0)], axis=0)
    rows = c[hi] - c[lo_i]
    c = np.concatenate([np.zeros((rows.shape[0], 1)), np.cumsum(rows, axis=1)], axis=1)
    return c[:, hi] - c[:, lo_i], lo


#: Levenberg-Marquardt: at most MAX_ITER steps, done when the position step is under
#: STEP_TOL_PX; the position derivatives by forward differences of DIFF_PX (the cubic
#: spline's own; its truncation ~1e-4 relative)
MAX_ITER = 200
#: ... or when a kept step lowers chi^2 by less than this fraction
CHI2_RTOL = 1e-10
STEP_TOL_PX = 1e-5
DIFF_PX = 1e-4


def _levenberg_marquardt(unit, data, var0, x0, y0, gain):
    """Weighted least squares of ``flux * unit(x, y) + background`` to ``data`` over
    (x, y, flux, background): flux and background first solved in closed form at the start,
    then Levenberg-Marquardt steps on all four (the Jacobian's position columns by forward
    differences), a step kept only where it lowers chi^2. With ``gain`` the variance is
    var0 + model / gain, refreshed after each kept step (iteratively reweighted).
    Returns (x, y, flux, background), the 4 x 4 covariance (J^T W J)^-1, converged."""
    ones = np.ones_like(data)
    u = unit(x0, y0)
    wts = 1.0 / np.sqrt(var0)
    lin, *_ = np.linalg.lstsq(np.stack([u, ones], axis=1) * wts[:, None], data * wts,
                              rcond=None)
    p = np.array([float(x0), float(y0), lin[0], lin[1]])
    var = var0 if gain is None else var0 + np.maximum(p[2] * u, 0.0) / float(gain)
    lam = 1e-3
    conv = False
    cov = np.full((4, 4), np.nan)

    def chi2(q, wts):
        return float(np.sum(((q[2] * unit(q[0], q[1]) + q[3] - data) * wts) ** 2))

    for _ in range(MAX_ITER):
        wts = 1.0 / np.sqrt(var)
        u = unit(p[0], p[1])
        r = (p[2] * u + p[3] - data) * wts
        c0 = float(r @ r)
        jx = p[2] * (unit(p[0] + DIFF_PX, p[1]) - u) / DIFF_PX
        jy = p[2] * (unit(p[0], p[1] + DIFF_PX) - u) / DIFF_PX
        jac = np.column_stack([jx, jy, u, ones]) * wts[:, None]
        a = jac.T @ jac
        g = jac.T @ r
        moved = False
        for _ in range(12):
            try:
                d = np.linalg.solve(a + lam * np.diag(np.diag(a)), -g)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            q = p + d
            c1 = chi2(q, wts)
            if c1 <= c0:
                p, lam, moved = q, max(lam / 10.0, 1e-9), True
                break
            lam *= 10.0
        step = math.hypot(d[0], d[1]) if moved else 0.0
        if moved and c0 - c1 <= CHI2_RTOL * c0:
            step = 0.0  # chi^2 no longer falls: done
        if gain is not None:
            var = var0 + np.maximum(p[2] * unit(p[0], p[1]), 0.0) / float(gain)
        if not moved or step < STEP_TOL_PX:
            # no step lowers chi^2 (a minimum to the damping's resolution) or a tiny one
            conv = True
            try:
                cov = np.linalg.inv(a)
            except np.linalg.LinAlgError:
                conv = False
            break
    return p, cov, conv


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
        if half_px is None:
            rho = math.hypot(xs[k] - psf.principal_point_px[0], ys[k] - psf.principal_point_px[1])
            r95 = psf.encircled_radius_px(rho, WINDOW_ENERGY)
            hw = int(np.clip(math.ceil(r95) + 1, MIN_HALF_PX, MAX_HALF_PX))
        else:
            hw = int(half_px)
        jc, ic = int(round(xs[k])), int(round(ys[k]))
        y0, y1 = max(0, ic - hw), min(h, ic + hw + 1)
        x0, x1 = max(0, jc - hw), min(w, jc + hw + 1)
        if y1 - y0 < 3 or x1 - x0 < 3:
            continue
        sub = img[y0:y1, x0:x1].ravel()
        yy, xx = (a.ravel() for a in np.mgrid[y0:y1, x0:x1].astype(float))
        # the pixel-integrated PSF over the offsets the window can reach, as a cubic spline
        fine = psf.stamp_at(xs[k], ys[k], half_px=hw + MAX_SHIFT_PX + 2.0)
        q, lo = pixel_psf(fine, s)
        coef = spline_filter(q, order=3)

        def unit(px, py, coef=coef, xx=xx, yy=yy, lo=lo):
            return map_coordinates(coef, [(yy - py) / s - lo, (xx - px) / s - lo], order=3,
                                   prefilter=False, mode="constant", cval=0.0)

        var0 = np.full(sub.shape, max(float(rms_a[k]) ** 2, 1e-12))
        if saturation is not None:
            var0 = np.where(sub >= float(saturation), np.inf, var0)  # weight 0
        p, cov, conv = _levenberg_marquardt(unit, sub, var0, xs[k], ys[k], gain)
        ok = bool(conv and p[2] > 0 and math.hypot(p[0] - xs[k], p[1] - ys[k]) <= MAX_SHIFT_PX)
        out["background"][k] = p[3]
        out["ok"][k] = ok
        if ok:
            out["x"][k], out["y"][k], out["flux"][k] = p[0], p[1], p[2]
            out["sigma_px"][k] = math.sqrt(max(0.5 * (cov[0, 0] + cov[1, 1]), 0.0))
    return out

"""Star centroids from detections: thresholded / intensity-weighted CoG, Gaussian fit, sep.

Every method returns positions in the pixel convention of docs/conventions.md (the centre of pixel
(row i, col j) is at (x = j, y = i)). On a blurred trail every method measures the trail's
light centre, which sits near the mid-exposure position; on a frame restored with an Eq. 12
kernel (anchor "start") the star sits at its exposure-start position (see ``motion_psf``).
"""

from __future__ import annotations

import numba
import numpy as np
import pandas as pd
from scipy.optimize import least_squares
from scipy.special import erf

from .._registry import Method, Registry
from ..detection._detect import as_float

__all__ = ["CENTROID_METHODS", "centroid", "centroid_detections", "fit_gaussian"]


def _windows(det: pd.DataFrame, margin_px: int, h: int, w: int):
    y0 = np.clip(det["y_min"].to_numpy(int) - margin_px, 0, h - 1)
    y1 = np.clip(det["y_max"].to_numpy(int) + margin_px, 0, h - 1) + 1
    x0 = np.clip(det["x_min"].to_numpy(int) - margin_px, 0, w - 1)
    x1 = np.clip(det["x_max"].to_numpy(int) + margin_px, 0, w - 1) + 1
    return y0, y1, x0, x1


def _cog(img, det, *, margin_px, threshold_sigma):
    h, w = img.shape
    y0, y1, x0, x1 = _windows(det, margin_px, h, w)
    bkg = det["background"].to_numpy(float)
    rms = det["rms"].to_numpy(float)
    thr = -1.0 if threshold_sigma is None else float(threshold_sigma)
    return _cog_kernel(np.ascontiguousarray(img), y0.astype(np.int64), y1.astype(np.int64),
                       x0.astype(np.int64), x1.astype(np.int64), bkg, rms, thr)


@numba.njit(cache=True, nogil=True)
def _cog_kernel(img, y0, y1, x0, x1, bkg, rms, thr):  # pragma: no cover
    """Centre of gravity in each window. thr < 0: weights I - B; else the thresholded CoG
    ([2] of the paper): weights I - T over the pixels with I > T, T = B + thr rms."""
    n = y0.size
    xs = np.full(n, np.nan)
    ys = np.full(n, np.nan)
    fl = np.full(n, np.nan)
    for k in range(n):
        cut = bkg[k] + thr * rms[k] if thr >= 0 else bkg[k]
        tot = 0.0
        sx = 0.0
        sy = 0.0
        flux = 0.0
        for i in range(y0[k], y1[k]):
            for j in range(x0[k], x1[k]):
                v = float(img[i, j])
                flux += v - bkg[k]
                wgt = v - cut
                if thr >= 0 and wgt < 0.0:
                    wgt = 0.0
                tot += wgt
                sx += wgt * (j - x0[k])
                sy += wgt * (i - y0[k])
        if tot > 0:
            xs[k] = x0[k] + sx / tot
            ys[k] = y0[k] + sy / tot
            fl[k] = flux
    return xs, ys, fl


def _pix_gauss(x0, y0, sigma, xx, yy):
    """Pixel-integrated unit-flux Gaussian on pixel centres xx (cols), yy (rows) (erf form)."""
    s = np.sqrt(2.0) * sigma
    gx = 0.5 * (erf((xx + 0.5 - x0) / s) - erf((xx - 0.5 - x0) / s))
    gy = 0.5 * (erf((yy + 0.5 - y0) / s) - erf((yy - 0.5 - y0) / s))
    return gy[:, None] * gx[None, :]


def fit_gaussian(stamp, x_guess, y_guess, *, sigma_px=None, variance=None, gain_e_per_adu=None):
    """Least-squares fit of a pixel-integrated 2-D Gaussian plus a constant to a stamp.

    Parameters
    ----------
    stamp : ndarray, shape (h, w)
        Pixel values; positions are in the stamp's pixel coordinates.
    x_guess, y_guess : float
        Starting position.
    sigma_px : float, optional
        Fix the Gaussian sigma (px); free when None.
    variance : float or ndarray, optional
        Per-pixel noise variance for the weights (read + background). With ``gain_e_per_adu``
        the model's own shot noise ``model / gain`` is added and the fit is iterated twice
        (iteratively reweighted least squares, which approaches the ML estimate).
    gain_e_per_adu : float, optional
        Gain in e-/ADU for the shot-noise term of the weights.

    Returns
    -------
    dict
        ``x, y, flux, sigma, background, success``.
    """
    stamp = np.asarray(stamp, dtype=float)
    h, w = stamp.shape
    xx, yy = np.arange(w, dtype=float), np.arange(h, dtype=float)
    b0 = float(np.median(np.r_[stamp[0], stamp[-1], stamp[:, 0], stamp[:, -1]]))
    f0 = max(float(np.sum(stamp - b0)), 1e-6)
    fixed = sigma_px is not None
    p0 = [x_guess, y_guess, f0, b0] + ([] if fixed else [1.0])

    def model(p):
        sig = sigma_px if fixed else abs(p[4]) + 1e-3
        return p[2] * _pix_gauss(p[0], p[1], sig, xx, yy) + p[3]

    var = np.ones_like(stamp) if variance is None else np.broadcast_to(variance, stamp.shape)
    n_pass = 1 if gain_e_per_adu is None else 2
    p = np.asarray(p0, dtype=float)
    res = None
    for _ in range(n_pass):
        wts = 1.0 / np.sqrt(np.maximum(var, 1e-12))

        def resid(q, wts=wts):
            return ((model(q) - stamp) * wts).ravel()

        res = least_squares(resid, p, method="lm", x_scale="jac")
        p = res.x
        if gain_e_per_adu is not None:
            base = np.zeros_like(stamp) if variance is None else np.broadcast_to(
                np.asarray(variance, dtype=float), stamp.shape)
            var = base + np.maximum(model(p) - p[3], 0.0) / gain_e_per_adu
    sig = sigma_px if fixed else abs(p[4]) + 1e-3
    ok = bool(res.success and 0 <= p[0] < w and 0 <= p[1] < h and p[2] > 0)
    return {"x": p[0], "y": p[1], "flux": p[2], "sigma": sig, "background": p[3], "success": ok}


def _gauss(img, det, *, half_px, sigma_px):
    h, w = img.shape
    n = len(det)
    out = np.full((n, 3), np.nan)
    px = det["x_peak"].to_numpy(int)
    py = det["y_peak"].to_numpy(int)
    for k in range(n):
        y0, y1 = max(0, py[k] - half_px), min(h, py[k] + half_px + 1)
        x0, x1 = max(0, px[k] - half_px), min(w, px[k] + half_px + 1)
        if y1 - y0 < 4 or x1 - x0 < 4:
            continue
        sub = img[y0:y1, x0:x1]
        r = fit_gaussian(sub, px[k] - x0, py[k] - y0, sigma_px=sigma_px,
                         variance=float(det["rms"].iat[k]) ** 2)
        if r["success"]:
            out[k] = (r["x"] + x0, r["y"] + y0, r["flux"])
    return out[:, 0], out[:, 1], out[:, 2]


def _sep(img, det, *, sigma_px):
    try:
        import sep
    except ImportError as exc:  # pragma: no cover - sep is a test dependency
        msg = "method='sep' needs the optional package sep (pip install sep)"
        raise ImportError(msg) from exc
    data = np.ascontiguousarray(img, dtype=np.float64)
    x = det["x"].to_numpy(float)
    y = det["y"].to_numpy(float)
    bkg = sep.Background(data)  # sep's own background, as an outside baseline
    sub = data - bkg.back()
    xw, yw, flag = sep.winpos(sub, x, y, sigma_px)
    xw = np.where(flag == 0, xw, np.nan)
    yw = np.where(flag == 0, yw, np.nan)
    return xw, yw, det["flux"].to_numpy(float)


def _by_cog(img, det, *, margin_px):
    return _cog(img, det, margin_px=margin_px, threshold_sigma=None)


def _by_cog_threshold(img, det, *, margin_px, threshold_sigma):
    return _cog(img, det, margin_px=margin_px, threshold_sigma=threshold_sigma)


def _by_gauss(img, det, *, fit_half_px, psf_sigma_px):
    return _gauss(img, det, half_px=int(fit_half_px), sigma_px=psf_sigma_px)


def _by_psf_fit(img, det, *, psf):
    if psf is None:
        msg = ("method='psf_fit' needs psf (a starbench.scenes.PSFGrid, e.g. camera.psf), "
               "got None")
        raise ValueError(msg)
    from ._psf_grid_fit import fit_psf_grid

    # started from each detection's centre of gravity (background-subtracted, its box)
    x0, y0, _ = _cog(img, det, margin_px=2, threshold_sigma=None)
    x0 = np.where(np.isfinite(x0), x0, det["x"].to_numpy(float))
    y0 = np.where(np.isfinite(y0), y0, det["y"].to_numpy(float))
    fit = fit_psf_grid(img, x0, y0, psf, rms=det["rms"].to_numpy(float))
    return fit["x"], fit["y"], fit["flux"]


def _by_sep(img, det, *, psf_sigma_px):
    return _sep(img, det, sigma_px=1.0 if psf_sigma_px is None else psf_sigma_px)


#: the centroid estimators by name; each takes (image, detections) and its options of
#: :func:`centroid`'s keywords, and returns x, y, flux arrays
_CENTROIDS = Registry("method", [
    Method.of("cog", _by_cog),
    Method.of("cog_threshold", _by_cog_threshold),
    Method.of("gauss", _by_gauss),
    Method.of("sep", _by_sep),
    Method.of("psf_fit", _by_psf_fit),
])
#: names accepted by :func:`centroid`'s ``method``
CENTROID_METHODS: tuple[str, ...] = _CENTROIDS.names


def centroid(
    image,
    detections: pd.DataFrame,
    method: str = "cog_threshold",
    *,
    threshold_sigma: float = 3.0,
    margin_px: int = 2,
    psf_sigma_px: float | None = None,
    fit_half_px: int = 4,
    psf=None,
) -> pd.DataFrame:
    """Centroids of detected stars.

    Parameters
    ----------
    image : array_like, shape (H, W)
        The frame the detections came from.
    detections : pandas.DataFrame
        Output of :func:`detect` (uses the bounding box, peak, ``background`` and ``rms``).
    method : {'cog', 'cog_threshold', 'gauss', 'sep', 'psf_fit'}
        'cog_threshold' (default; the paper's [2]): centre of gravity of ``I - T`` over the
        pixels above ``T = background + threshold_sigma * rms`` in the detection's box grown by
        ``margin_px``. 'cog': background-subtracted intensity-weighted CoG over the same box.
        'gauss': least-squares fit of a pixel-integrated Gaussian + constant on a
        ``2 fit_half_px + 1`` window around the peak (``psf_sigma_px`` fixed, or free when
        None); meaningful for compact (static or restored) stars, not for trails.
        'sep': ``sep.winpos`` (windowed positions, SExtractor's XWIN) with ``sig =
        psf_sigma_px`` (default 1 px), started from the detections' barycentres.
        'psf_fit': weighted least-squares fit of the camera's local PSF (``psf``, pixel-
        integrated, shifted by the sub-pixel position) + constant, started from the
        detection's centre of gravity; reports the light centroid and the star's total flux
        (``starbench.processing.fit_psf_grid``).
    threshold_sigma : float
        For 'cog_threshold', the threshold above the local background in rms.
    psf : starbench.scenes.PSFGrid, optional
        For 'psf_fit' (required there): the camera's local PSF (``camera.psf``).

    Returns
    -------
    pandas.DataFrame
        Same index as ``detections``; columns ``x, y`` (px; NaN where a method failed) and
        ``flux``.
    """
    entry = _CENTROIDS.lookup(method)
    img, _ = as_float(image)
    need = {"x", "y", "x_peak", "y_peak", "x_min", "x_max", "y_min", "y_max", "background",
            "rms"}
    missing = sorted(need - set(detections.columns))
    if missing:
        msg = f"detections must have the columns of detect(); missing {missing}"
        raise ValueError(msg)
    if len(detections) == 0:
        return pd.DataFrame({"x": [], "y": [], "flux": []}, index=detections.index, dtype=float)
    given = {"threshold_sigma": threshold_sigma, "margin_px": margin_px,
             "psf_sigma_px": psf_sigma_px, "fit_half_px": fit_half_px, "psf": psf}
    x, y, f = entry.func(img, detections, **entry.pick(given))
    return pd.DataFrame({"x": x, "y": y, "flux": f}, index=detections.index)


def centroid_detections(image, detections: pd.DataFrame, *,
                        replace_flux: bool = True, psf=None) -> pd.DataFrame:
    """The detections with their centroids in front (thresholded CoG; the local PSF's fit,
    'psf_fit', when ``psf`` is given): the step after detection that
    :func:`~starbench.processing.process` and ``solve_image`` share.

    Parameters
    ----------
    image : array_like (H, W)
        The frame the detections were found on (DN).
    detections : pandas.DataFrame
        Rows of :func:`~starbench.processing.detect`.
    replace_flux : bool
        The centroid's background-subtracted flux replaces the detection's ``flux``.
    psf : starbench.scenes.PSFGrid, optional
        The camera's local PSF (``camera.psf``): the centroids are then its fit's light
        centroids (method 'psf_fit'); rows where the fit fails keep the thresholded CoG.

    Returns
    -------
    pandas.DataFrame
        ``x_px, y_px`` (and ``flux``) first, then the detection columns; rows whose centroid
        is not finite dropped, index reset.
    """
    det = detections
    if len(det):
        cen = centroid(image, det)
        if psf is not None:
            fit = centroid(image, det, "psf_fit", psf=psf)
            good = np.isfinite(fit["x"]) & np.isfinite(fit["y"])
            cen = cen.where(~good, fit)
        new = {"x_px": cen["x"].to_numpy(), "y_px": cen["y"].to_numpy()}
        if replace_flux:
            new["flux"] = cen["flux"].to_numpy()
        det = det.assign(**new)
        det = det[np.isfinite(det["x_px"]) & np.isfinite(det["y_px"])].reset_index(drop=True)
    else:
        det = det.assign(x_px=pd.Series(dtype=float), y_px=pd.Series(dtype=float))
    first = ["x_px", "y_px", "flux"] if "flux" in det.columns else ["x_px", "y_px"]
    return det[first + [c for c in det.columns if c not in first]]

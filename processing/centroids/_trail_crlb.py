"""The Cramér-Rao bound of a trailed star: Fisher information of its pixel-integrated trail.

A star trailed over the exposure deposits, in pixel k, the time average of the optical PSF
along its track (the paper's Eq. 8-12, ``g = f * h`` with ``h`` the track's line density):

    mu_k(theta) = F g_k(theta) + B,    g_k = sum_t w_t o_k(t) G_k(p(t; theta)),

with ``p(t; theta)`` the star's focal-plane position at time sample t (weight ``w_t``: the
fraction of the exposure it stands for), ``G_k`` the pixel-integrated Gaussian PSF,
``o_k(t)`` whether the row of pixel k is integrating at t (1 on a global shutter; a rolling
shutter opens each row for its own window), F the star's signal (DN) and B the local
background (DN). The track parameters theta are the position at a reference instant
(exposure start or mid-exposure) and whatever moves the star: the angular rate omega (its
three components, rad/s) for a frame, or the focal-plane velocity for a straight synthetic
trail. The caller gives the track samples and their Jacobian ``dp(t)/dtheta``; this module
knows no camera, rotation axis or scene (processing takes plain arrays), so one model serves
the bound here and a maximum-likelihood trail fit later.

For independent pixels of variance ``var_k = var0 + s_k / gain + (prnu s_k)^2`` (s_k = F g_k,
DN; ``var0`` the signal-independent variance: read, dark and sky shot noise, quantisation and
whatever the master dark leaves of the dark-signal non-uniformity) the Fisher information is

    I_ab = sum_k (d mu_k / d theta_a) (d mu_k / d theta_b) / var_k

(the Poisson/Gaussian form; the term of a variance that depends on theta, which a Poisson
count does not carry, is left out). Saturated pixels carry no information. The bound of some
parameters with the others unknown (nuisance: F, B, the rate) is the block of the inverse,
i.e. the inverse of the Schur complement ``I_pp - I_pn I_nn^-1 I_np``
(:func:`marginal_covariance`); a prior (a gyro's reading of the rate with covariance
Sigma) adds ``Sigma^-1`` to the nuisance block first.

The attitude bound from per-star position covariances extends the static one
(:func:`starbench.processing.attitude_crlb`, isotropic sigma per star) to the elongated
error ellipses of trails: :func:`attitude_fisher_px`.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.special import erf

__all__ = ["TrailModel", "attitude_crlb_px", "attitude_fisher_px", "linear_track",
           "marginal_covariance", "matched_filter_snr", "pixel_fisher", "trail_model",
           "trail_window"]

_SQRT_PI = math.sqrt(math.pi)
#: the window around a track reaches this many PSF sigmas (+ 1 px) beyond it: the Gaussian's
#: pixel-integrated tail beyond 5 sigma is < 3e-7 of its flux
WINDOW_SIGMAS = 5.0
#: eigenvalues of a nuisance block below this fraction of its largest are treated as
#: unidentified directions (a rate component that does not move the star) and dropped
NUISANCE_RCOND = 1e-10


class TrailModel:
    """The unit-flux trail ``g`` (h, w) on pixel rows ``rows`` and columns ``cols`` and its
    derivatives ``dg`` (p, h, w) with respect to the p track parameters."""

    __slots__ = ("g", "dg", "rows", "cols")

    def __init__(self, g, dg, rows, cols):
        self.g, self.dg, self.rows, self.cols = g, dg, rows, cols


def _profile(c, x, sigma):
    """Pixel-integrated 1-D Gaussian at pixel centres c (w,) for centres x (n,): values and
    d/dx, each (n, w). Contiguous centres share their pixel edges (one erf per edge)."""
    s = math.sqrt(2.0) * sigma
    if c.size > 1 and np.all(np.diff(c) == 1.0):
        u = (np.append(c - 0.5, c[-1] + 0.5)[None, :] - x[:, None]) / s
        e = erf(u)
        q = np.exp(-u * u)
        return 0.5 * (e[:, 1:] - e[:, :-1]), -(q[:, 1:] - q[:, :-1]) / (_SQRT_PI * s)
    a = (c[None, :] + 0.5 - x[:, None]) / s
    b = (c[None, :] - 0.5 - x[:, None]) / s
    g = 0.5 * (erf(a) - erf(b))
    dg = -(np.exp(-a * a) - np.exp(-b * b)) / (_SQRT_PI * s)
    return g, dg


def trail_window(x_px, y_px, *, psf_sigma_px: float, shape=None) -> tuple[np.ndarray, np.ndarray]:
    """The pixels within ``WINDOW_SIGMAS`` PSF sigmas (+ 1 px) of a track.

    Parameters
    ----------
    x_px, y_px : array_like (n,)
        The track's samples (px).
    psf_sigma_px : float
        Optical PSF sigma (px).
    shape : tuple of int, optional
        (h, w) of the frame to clip to.

    Returns
    -------
    rows, cols : ndarray
        Pixel indices of the window.
    """
    x = np.asarray(x_px, float)
    y = np.asarray(y_px, float)
    r = WINDOW_SIGMAS * float(psf_sigma_px) + 1.0
    x0, x1 = math.floor(np.nanmin(x) - r), math.ceil(np.nanmax(x) + r)
    y0, y1 = math.floor(np.nanmin(y) - r), math.ceil(np.nanmax(y) + r)
    if shape is not None:
        h, w = shape
        x0, x1 = max(x0, 0), min(x1, w - 1)
        y0, y1 = max(y0, 0), min(y1, h - 1)
    return np.arange(y0, y1 + 1), np.arange(x0, x1 + 1)


def trail_model(x_px, y_px, *, psf_sigma_px: float, rows, cols, weights=None, jac=None,
                row_open=None) -> TrailModel:
    """The noiseless unit-flux trail on a pixel window and its track derivatives.

    Parameters
    ----------
    x_px, y_px : array_like (n,)
        The star's focal-plane position at n time samples (px).
    psf_sigma_px : float
        Gaussian optical PSF sigma (px), pixel-integrated.
    rows, cols : array_like of int
        The window's pixel rows (y) and columns (x).
    weights : array_like (n,), optional
        Fraction of the exposure each sample stands for (default 1/n each: a fully open row
        collects the whole signal).
    jac : array_like (n, 2, p), optional
        ``d(x, y)(t) / d theta`` of the p track parameters.
    row_open : array_like (len(rows), n), optional
        1 where the row integrates at the sample, 0 where it does not (rolling shutter);
        default all open.

    Returns
    -------
    TrailModel
        ``g`` (sum over the window: the fraction of the signal collected) and ``dg`` (p, h, w).
    """
    x = np.asarray(x_px, float).ravel()
    y = np.asarray(y_px, float).ravel()
    n = x.size
    if n == 0 or y.size != n:
        msg = f"x_px and y_px must be non-empty and of one length, got {x.size} and {y.size}"
        raise ValueError(msg)
    if not (math.isfinite(psf_sigma_px) and psf_sigma_px > 0):
        msg = f"psf_sigma_px must be > 0 px, got {psf_sigma_px!r}"
        raise ValueError(msg)
    w = np.full(n, 1.0 / n) if weights is None else np.asarray(weights, float).ravel()
    rows = np.asarray(rows, float)
    cols = np.asarray(cols, float)
    gx, dgx = _profile(cols, x, psf_sigma_px)   # (n, w)
    gy, dgy = _profile(rows, y, psf_sigma_px)   # (n, h)
    gate = np.ones((rows.size, n)) if row_open is None else np.asarray(row_open, float)
    gyw = gy * w[:, None] * gate.T              # (n, h): weight and gate folded in
    g = gyw.T @ gx
    if jac is None:
        return TrailModel(g, np.zeros((0,) + g.shape), rows, cols)
    jac = np.asarray(jac, float)
    if jac.shape[:2] != (n, 2):
        msg = f"jac must have shape (n, 2, p) = ({n}, 2, p), got {jac.shape}"
        raise ValueError(msg)
    dgyw = dgy * w[:, None] * gate.T
    # d g / d theta_a = sum_t [dGx/dx dx/da Gy + Gx dGy/dy dy/da]
    p = jac.shape[2]
    h, nw = rows.size, cols.size
    # two matrix products over the time samples: (h p, n) @ (n, w)
    ax = (gyw[:, :, None] * jac[:, 0, None, :]).reshape(n, h * p)
    ay = (dgyw[:, :, None] * jac[:, 1, None, :]).reshape(n, h * p)
    dg = (ax.T @ dgx + ay.T @ gx).reshape(h, p, nw).transpose(1, 0, 2)
    return TrailModel(g, np.ascontiguousarray(dg), rows, cols)


def pixel_fisher(model: TrailModel, flux: float, background: float, *, var0: float,
                 gain: float | None = None, prnu: float = 0.0, saturation: float | None = None,
                 dsnu_var=None) -> np.ndarray:
    """Fisher matrix of (theta_1..p, F, B) of one trail (module notes).

    Parameters
    ----------
    model : TrailModel
        The trail and its Jacobian in the track parameters theta (:func:`trail_model`).
    flux, background : float
        F and B (DN).
    var0 : float
        Signal-independent pixel variance (DN^2).
    gain : float, optional
        e-/DN for the star's shot noise; None: no shot noise.
    prnu : float
        The rms gain non-uniformity.
    saturation : float, optional
        The level (DN) at which a pixel carries no information.
    dsnu_var : float or ndarray (h, w), optional
        Extra signal-independent variance (DN^2): the dark pattern the master dark leaves.

    Returns
    -------
    ndarray (p + 2, p + 2)
    """
    s = float(flux) * model.g
    var = var0 + (0.0 if dsnu_var is None else np.asarray(dsnu_var, float))
    var = var + (np.maximum(s, 0.0) / gain if gain else 0.0) + (prnu * s) ** 2
    wt = 1.0 / np.maximum(var, 1e-12)
    if saturation is not None:
        wt = np.where(s + background >= saturation, 0.0, wt)
    d = np.concatenate([float(flux) * model.dg, model.g[None], np.ones_like(model.g)[None]])
    d = d.reshape(d.shape[0], -1)
    return (d * wt.ravel()[None, :]) @ d.T


def marginal_covariance(fisher, keep, *, prior=None) -> np.ndarray:
    """Covariance bound of the parameters ``keep`` with all others unknown (nuisance).

    The inverse of the Schur complement ``I_kk - I_kn I_nn^+ I_nk``, where ``I_nn^+`` drops
    nuisance directions with eigenvalues below :data:`NUISANCE_RCOND` of the largest (a rate
    component that does not move the star informs nothing and costs nothing).

    Parameters
    ----------
    fisher : ndarray (m, m)
        Fisher information of all parameters.
    keep : sequence of int
        Indices of the parameters of interest.
    prior : ndarray (m, m), optional
        Information added first (e.g. a gyro's ``Sigma^-1`` on the rate entries).

    Returns
    -------
    ndarray (k, k)
        The covariance bound of ``keep``.
    """
    f = np.asarray(fisher, float)
    if prior is not None:
        f = f + np.asarray(prior, float)
    keep = np.asarray(keep, int)
    other = np.setdiff1d(np.arange(f.shape[0]), keep)
    a = f[np.ix_(keep, keep)]
    if other.size:
        b = f[np.ix_(keep, other)]
        c = f[np.ix_(other, other)]
        ev, evec = np.linalg.eigh(0.5 * (c + c.T))
        top = max(float(ev.max()), 0.0)
        ok = ev > NUISANCE_RCOND * top
        cinv = (evec[:, ok] / ev[ok]) @ evec[:, ok].T
        a = a - b @ cinv @ b.T
    return np.linalg.inv(a)


def matched_filter_snr(model: TrailModel, flux: float, *, var0: float, dsnu_var=None) -> float:
    """SNR of the matched filter of the trail's own noiseless signal: ``F sqrt(sum g^2 / var)``
    (prewhitened; the mean of the normalised statistic z over the star, as in
    :func:`~starbench.processing.detect_trails`).

    Parameters
    ----------
    model : TrailModel
        The trail (:func:`trail_model`).
    flux : float
        F (DN).
    var0 : float
        Signal-independent pixel variance (DN^2).
    dsnu_var : float or ndarray (h, w), optional
        Extra signal-independent variance (DN^2).

    Returns
    -------
    float
    """
    var = var0 + (0.0 if dsnu_var is None else np.asarray(dsnu_var, float))
    return float(flux) * math.sqrt(float(np.sum(model.g ** 2 / var)))


def linear_track(x_ref: float, y_ref: float, vx_px_s: float, vy_px_s: float, *,
                 exposure_s: float, anchor: float = 0.5, n: int | None = None,
                 step_px: float = 0.25):
    """Samples of a straight trail at constant velocity, and their Jacobian.

    Position ``p(t) = p_ref + v (t - anchor T)`` at the midpoints of n equal steps of [0, T].

    Parameters
    ----------
    x_ref, y_ref : float
        The reference position (px) at ``anchor T``.
    vx_px_s, vy_px_s : float
        The image velocity (px/s).
    exposure_s : float
        T (s).
    anchor : float
        Fraction of T the reference stands for: 0 the exposure start, 0.5 mid-exposure.
    n : int, optional
        Number of samples; default such that they are at most ``step_px`` apart.
    step_px : float
        Largest step between samples (px) when ``n`` is None.

    Returns
    -------
    x, y, weights : ndarray (n,)
        Sample positions (px) and their weights (sum 1).
    jac : ndarray (n, 2, 4)
        d(x, y)/d(x_ref, y_ref, vx, vy).
    """
    length = math.hypot(vx_px_s, vy_px_s) * exposure_s
    if n is None:
        n = max(1, math.ceil(length / step_px))
    t = (np.arange(n) + 0.5) / n * exposure_s - anchor * exposure_s
    x = x_ref + vx_px_s * t
    y = y_ref + vy_px_s * t
    jac = np.zeros((n, 2, 4))
    jac[:, 0, 0] = 1.0
    jac[:, 1, 1] = 1.0
    jac[:, 0, 2] = t
    jac[:, 1, 3] = t
    return x, y, np.full(n, 1.0 / n), jac


def attitude_fisher_px(jac_px_rad, cov_px2) -> np.ndarray:
    """Fisher information (3, 3, per rad^2) of the attitude's small rotation angles (sensor
    frame) from per-star focal-plane position covariances.

    ``jac_px_rad`` (n, 2, 3): ``d p_i / d phi`` of each star's pixel position under a small
    rotation phi of the sensor (the camera's projection Jacobian times ``[b_i]_x``);
    ``cov_px2`` (n, 2, 2) each star's position covariance. ``I = sum_i H_i^T C_i^-1 H_i``;
    for an isotropic ``C_i = sigma_i^2`` on the pinhole's axis it is the static bound's
    ``sum (I - b b^T) / (sigma_i / f)^2`` (Shuster & Oh 1981).

    Parameters
    ----------
    jac_px_rad : array_like
        Shape (n, 2, 3): each star's pixel-position Jacobian, px per rad.
    cov_px2 : array_like
        Shape (n, 2, 2): each star's position covariance, px^2 (invertible).

    Returns
    -------
    numpy.ndarray
        The Fisher information, shape (3, 3), per rad^2; its inverse bounds the attitude
        angles' covariance.
    """
    h = np.asarray(jac_px_rad, float)
    c = np.asarray(cov_px2, float)
    cinv = np.linalg.inv(c)
    return np.einsum("nai,nab,nbj->ij", h, cinv, h)


def attitude_crlb_px(jac_px_rad, cov_px2) -> dict:
    """The attitude's Cramér-Rao bound (arcsec) from the stars' position covariances.

    Parameters
    ----------
    jac_px_rad : ndarray (n, 2, 3)
        d(x, y)/d(rotation vector) of each star (px/rad), as :func:`attitude_fisher_px` takes.
    cov_px2 : ndarray (n, 2, 2)
        Each star's position covariance (px^2).

    Returns
    -------
    dict
        ``cross_boresight_arcsec`` = sqrt(P_xx + P_yy), ``roll_arcsec`` = sqrt(P_zz),
        ``total_arcsec`` = sqrt(trace P), P the inverse Fisher, as
        :func:`starbench.processing.attitude_crlb`.
    """
    p = np.linalg.inv(attitude_fisher_px(jac_px_rad, cov_px2))
    k = 180.0 / math.pi * 3600.0
    return {"cross_boresight_arcsec": float(math.sqrt(p[0, 0] + p[1, 1]) * k),
            "roll_arcsec": float(math.sqrt(p[2, 2]) * k),
            "total_arcsec": float(math.sqrt(np.trace(p)) * k)}

"""Monte Carlo check of the trailed-star Cramér-Rao bound
(:mod:`starbench.processing.centroids._trail_crlb`).

Synthetic straight trails of a Gaussian PSF (sigma 1 px) at a random angle and sub-pixel
position are drawn with the star1000's calibrated noise in electrons (gain 1 e-/e-): Poisson
counts of star + background (the dark signal, :data:`BACKGROUND_E`) plus Gaussian read noise
(:data:`READ_NOISE_E`). Each trail's signal is set so that its oracle matched-filter SNR,
``F sqrt(sum g^2 / var0)`` on the background noise alone, is the requested SNR. An
efficient estimator is fitted, started at the truth: maximum likelihood in its Gaussian
approximation (weighted least squares, ``scipy.optimize.least_squares``, MINPACK's
Levenberg-Marquardt, with the pixel variances of the model re-evaluated at the estimate:
iteratively reweighted least squares, :data:`IRLS_PASSES` passes), for

- ``known``: (x_mid, y_mid, F, B), the velocity known exactly;
- ``free``: (x_mid, y_mid, v_x, v_y, F, B), the velocity unknown too; the exposure-start
  position ``p_mid - v T / 2`` follows from the same fit.

Each fitted position error is divided by the trail's own bound along and across the trail,
and :func:`mc_point` reports the RMS of those ratios (1 for an efficient estimator; its
standard error is ~ 1 / sqrt(2 n)). Fits that leave the window or do not converge count as
failures and are reported (``failed``), not hidden: their error is kept.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["BACKGROUND_E", "READ_NOISE_E", "mc_point", "simulate_trail"]

#: star1000 dark signal over 0.2 s (3227 e-/s): the background's Poisson mean per pixel (e-)
BACKGROUND_E = 645.4
#: star1000 read noise (e- rms)
READ_NOISE_E = 47.0
PSF_SIGMA_PX = 1.0
EXPOSURE_S = 1.0
#: time samples along the model's track at most this far apart (px)
STEP_PX = 0.5
IRLS_PASSES = 2


def _model(theta, free: bool, rows, cols, n_t):
    from starbench.processing import linear_track, trail_model

    x, y, vx, vy = theta[0], theta[1], theta[2], theta[3]
    xs, ys, w, jac = linear_track(x, y, vx, vy, exposure_s=EXPOSURE_S, anchor=0.5, n=n_t)
    return trail_model(xs, ys, psf_sigma_px=PSF_SIGMA_PX, rows=rows, cols=cols, weights=w,
                       jac=jac if free else jac[:, :, :2])


def _residuals(data, sd, unpack, free, rows, cols, n_t):
    """(residual, Jacobian) functions of the weighted least squares, sharing one model per
    parameter point (least_squares asks for both at the same points)."""
    memo: dict = {}

    def at(q):
        key = q.tobytes()
        if key not in memo:
            memo.clear()
            th, fl, bg = unpack(q)
            memo[key] = (_model(th, free, rows, cols, n_t), fl, bg)
        return memo[key]

    def resid(q):
        mq, fl, bg = at(q)
        return (data - fl * mq.g - bg).ravel() / sd

    def jac(q):
        mq, fl, _ = at(q)
        cols_ = [fl * mq.dg[k].ravel() for k in range(mq.dg.shape[0])]
        cols_ += [mq.g.ravel(), np.ones(mq.g.size)]
        return -np.column_stack(cols_) / sd[:, None]

    return resid, jac


def simulate_trail(snr: float, length_px: float, rng, *, free: bool):
    """Draw one synthetic trail and fit it, returning its position errors and their bounds.

    The trail (Gaussian PSF, sigma 1 px, exposure 1 s) lies at a random angle and sub-pixel
    position; its flux is set so that the oracle matched-filter SNR on the background noise
    is ``snr``. The noisy window (Poisson star + dark background plus Gaussian read noise, in
    e-) is fitted by reweighted least squares started at the truth (module notes), and the
    errors are projected on the trail's direction and its normal.

    Parameters
    ----------
    snr : float
        Oracle matched-filter SNR of the trail.
    length_px : float
        Trail length over the exposure, px.
    rng : numpy.random.Generator
        Source of the angle, position and noise.
    free : bool
        Fit the velocity as well (``free``) instead of knowing it (``known``).

    Returns
    -------
    err_mid : numpy.ndarray
        Mid-exposure position error (along, across), px.
    err_start : numpy.ndarray
        Exposure-start position error (along, across), px; the mid error when the rate is
        known.
    bound : numpy.ndarray
        Cramér-Rao bound (standard deviation) of the mid position (along, across), px.
    bound_start : numpy.ndarray
        The same for the exposure-start position, px (the mid bound when the rate is known).
    ok : bool
        Every fit pass converged and the estimate stayed in the window.
    """
    from scipy.optimize import least_squares

    from starbench.processing import marginal_covariance, pixel_fisher, trail_window

    ang = rng.uniform(0.0, math.pi)
    d = np.array([math.cos(ang), math.sin(ang)])
    e = np.array([-d[1], d[0]])
    v = d * length_px / EXPOSURE_S
    x0, y0 = 40.0 + rng.uniform(-0.5, 0.5), 40.0 + rng.uniform(-0.5, 0.5)
    n_t = max(1, math.ceil(length_px / STEP_PX))
    half = 0.5 * length_px
    rows, cols = trail_window([x0 - half * abs(d[0]), x0 + half * abs(d[0])],
                              [y0 - half * abs(d[1]), y0 + half * abs(d[1])],
                              psf_sigma_px=PSF_SIGMA_PX)
    rows = np.arange(rows[0] - 1, rows[-1] + 2)
    cols = np.arange(cols[0] - 1, cols[-1] + 2)
    var0 = READ_NOISE_E ** 2 + BACKGROUND_E
    truth = np.array([x0, y0, v[0], v[1]])
    m = _model(truth, True, rows, cols, n_t)
    flux = snr / math.sqrt(float(np.sum(m.g ** 2)) / var0)
    mu = flux * m.g + BACKGROUND_E
    data = rng.poisson(mu).astype(float) + rng.normal(0.0, READ_NOISE_E, mu.shape)
    fisher = pixel_fisher(m, flux, BACKGROUND_E, var0=var0, gain=1.0)  # x, y, vx, vy, F, B
    if free:
        cov = marginal_covariance(fisher, [0, 1])
        full = np.linalg.inv(fisher)
        a = np.array([[1, 0, -0.5 * EXPOSURE_S, 0], [0, 1, 0, -0.5 * EXPOSURE_S]])
        cov_start = a @ full[:4, :4] @ a.T
    else:
        sub = fisher[np.ix_([0, 1, 4, 5], [0, 1, 4, 5])]
        cov = cov_start = marginal_covariance(sub, [0, 1])

    def unpack(p):
        th = truth.copy()
        th[:2] = p[:2]
        if free:
            th[2:4] = p[2:4]
        return th, p[-2], p[-1]

    p0 = np.concatenate([truth[:2], truth[2:4] if free else [], [flux, BACKGROUND_E]])
    p = p0.copy()
    ok = True
    for _ in range(IRLS_PASSES):
        th, fl, bg = unpack(p)
        mm = _model(th, free, rows, cols, n_t)
        sd = np.sqrt(var0 + np.maximum(fl * mm.g, 0.0)).ravel()
        resid, jac = _residuals(data, sd, unpack, free, rows, cols, n_t)
        r = least_squares(resid, p, jac=jac, method="lm", xtol=1e-10, ftol=1e-12,
                          max_nfev=200)
        ok &= bool(r.success)
        p = r.x
    dxy = p[:2] - truth[:2]
    err_mid = np.array([dxy @ d, dxy @ e])
    if free:
        ds = dxy - 0.5 * EXPOSURE_S * (p[2:4] - truth[2:4])
        err_start = np.array([ds @ d, ds @ e])
    else:
        err_start = err_mid
    inside = abs(dxy @ d) < half + 5 and abs(dxy @ e) < 5
    bound = np.sqrt([d @ cov @ d, e @ cov @ e])
    bound_start = np.sqrt([d @ cov_start @ d, e @ cov_start @ e])
    return err_mid, err_start, bound, bound_start, ok and inside


def mc_point(snr: float, length_px: float, n: int, *, free: bool = False, seed=0) -> dict:
    """The fitted error over the Cramér-Rao bound, as RMS over ``n`` synthetic trails.

    An efficient estimator gives ratios of 1 (standard error ~ 1 / sqrt(2 n)). Failed fits
    (not converged, or out of the window) keep their error in the ratios and are counted.
    The trails are drawn from ``SeedSequence([seed, int(10 snr), int(10 length_px),
    free])``, so each point is reproducible on its own.

    Parameters
    ----------
    snr : float
        Oracle matched-filter SNR of every trail.
    length_px : float
        Trail length over the exposure, px.
    n : int
        Number of trails.
    free : bool
        Fit the velocity as well (else it is known exactly).
    seed : int
        Base seed.

    Returns
    -------
    dict
        ``snr``, ``length_px``, ``rate`` (``"free"`` or ``"known"``), ``n``;
        ``ratio_along``, ``ratio_across`` (RMS of error / bound at mid-exposure),
        ``ratio_start_along``, ``ratio_start_across`` (at the exposure start; equal to the mid
        ones when the rate is known); ``core_along``, ``core_across`` (1.4826 x the median of
        abs(error / bound): the core's width, 1 for a Gaussian, against which the RMS shows the
        tails); ``bound_along_px``, ``bound_across_px`` (median bounds, px); ``failed``.
    """
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), int(snr * 10),
                                                        int(length_px * 10), int(free)]))
    z = np.empty((n, 4))
    b = np.empty((n, 2))
    failed = 0
    for i in range(int(n)):
        em, es, bd, bs, ok = simulate_trail(snr, length_px, rng, free=free)
        z[i, :2] = em / bd
        z[i, 2:] = es / bs
        b[i] = bd
        failed += not ok
    r = np.sqrt(np.mean(z ** 2, axis=0))
    # the core of the distribution: 1.4826 x the median |error / bound| (1 for a Gaussian)
    core = 1.4826 * np.median(np.abs(z), axis=0)
    return {"snr": snr, "length_px": length_px, "rate": "free" if free else "known",
            "n": int(n), "ratio_along": float(r[0]), "ratio_across": float(r[1]),
            "ratio_start_along": float(r[2]), "ratio_start_across": float(r[3]),
            "core_along": float(core[0]), "core_across": float(core[1]),
            "bound_along_px": float(np.median(b[:, 0])),
            "bound_across_px": float(np.median(b[:, 1])), "failed": int(failed)}

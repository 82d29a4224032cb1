"""Cramér-Rao lower bound on the centroid of a pixel-integrated Gaussian star."""

from __future__ import annotations

import numpy as np
from scipy.special import erf

__all__ = ["MAX_DRAWS", "PEAK_SNR", "PEAK_SNR_RANGE", "crlb_centroid_px", "crlb_monte_carlo"]


def crlb_centroid_px(
    *,
    flux_e: float,
    psf_sigma_px: float,
    background_e: float = 0.0,
    dark_e: float = 0.0,
    read_noise_e: float = 0.0,
    window_px: int | None = None,
    x_frac_px: float = 0.0,
    y_frac_px: float = 0.0,
    estimate: tuple[str, ...] = ("flux", "background"),
) -> float:
    """CRLB on the x centroid (px, 1 sigma) for a star on a pixel grid.

    Parameters
    ----------
    flux_e : float
        Total star signal in electrons (> 0).
    psf_sigma_px : float
        Gaussian PSF sigma in px (> 0); the PSF is integrated over each pixel (erf form).
    background_e, dark_e : float
        Sky background and dark signal per pixel over the exposure (e-, >= 0).
    read_noise_e : float
        Read noise per pixel (e- rms, >= 0).
    window_px : int, optional
        Side of the square window used by the estimator; default ``2 ceil(4 sigma) + 1``.
    x_frac_px, y_frac_px : float
        Sub-pixel position of the star relative to the window's central pixel centre.
    estimate : tuple of {'flux', 'background'}
        Nuisance parameters estimated jointly with (x, y); their uncertainty widens the bound.

    Returns
    -------
    float
        ``sqrt([I^-1]_xx)`` in px.

    Notes
    -----
    Pixel k has mean ``mu_k = F g_k(x0, y0) + B`` with ``B = background + dark`` and noise
    variance ``mu_k + read^2`` (shot noise on signal, background and dark; Gaussian read noise
    treated as an added Poisson-like variance, the usual approximation, e.g. Winick 1986,
    JOSA A 3:1809; Mendez et al. 2014, PASP 126:798). The Fisher matrix is
    ``I_ab = sum_k (d mu_k / d a)(d mu_k / d b) / (mu_k + read^2)`` over the parameters
    (x0, y0, and the nuisances).
    """
    for name, val, lo in (("flux_e", flux_e, 0.0), ("psf_sigma_px", psf_sigma_px, 0.0)):
        if not (np.isfinite(val) and val > lo):
            msg = f"{name} must be > {lo:g}, got {val!r}"
            raise ValueError(msg)
    for name, val in (("background_e", background_e), ("dark_e", dark_e),
                      ("read_noise_e", read_noise_e)):
        if not (np.isfinite(val) and val >= 0):
            msg = f"{name} must be >= 0 e-, got {val!r}"
            raise ValueError(msg)
    bad = sorted(set(estimate) - {"flux", "background"})
    if bad:
        msg = f"estimate only takes values from: ['background', 'flux'], got {bad}"
        raise ValueError(msg)
    if window_px is None:
        window_px = 2 * int(np.ceil(4 * psf_sigma_px)) + 1
    half = window_px // 2
    c = np.arange(-half, window_px - half, dtype=float)
    s = np.sqrt(2.0) * psf_sigma_px

    def prof(x0):
        return 0.5 * (erf((c + 0.5 - x0) / s) - erf((c - 0.5 - x0) / s))

    def dprof(x0):
        g = np.exp(-((c + 0.5 - x0) ** 2) / s**2) - np.exp(-((c - 0.5 - x0) ** 2) / s**2)
        return -g / (np.sqrt(np.pi) * s)

    gx, gy = prof(x_frac_px), prof(y_frac_px)
    dgx, dgy = dprof(x_frac_px), dprof(y_frac_px)
    bkg = background_e + dark_e
    mu = flux_e * np.outer(gy, gx) + bkg
    var = mu + read_noise_e**2
    derivs = [flux_e * np.outer(gy, dgx), flux_e * np.outer(dgy, gx)]
    if "flux" in estimate:
        derivs.append(np.outer(gy, gx))
    if "background" in estimate:
        derivs.append(np.ones_like(mu))
    d = np.stack([v.ravel() for v in derivs])
    fisher = (d / var.ravel()) @ d.T
    return float(np.sqrt(np.linalg.inv(fisher)[0, 0]))


#: Table 1's "SNR after defocused": the faint-star peak SNR of the accuracy check
PEAK_SNR = 5.5


def _ml_fit_batch(data, x0, y0, *, psf_sigma_px, read_noise_e, n_iter=12):
    """Vectorised ML fit (IRLS Gauss-Newton) of (x, y, flux, background) to many stamps.

    ``data`` (n, m, m) in e-; the model is a pixel-integrated Gaussian of known sigma plus a
    constant, the weights ``1 / (model + read^2)`` (shot + read noise, the bound's model),
    refreshed every iteration. Steps are damped to 0.5 px and positions kept in the stamp.
    """
    from scipy.special import erf as _erf

    n, m, _ = data.shape
    c = np.arange(m, dtype=float)[None, :]
    s = np.sqrt(2.0) * psf_sigma_px
    x, y = np.array(x0, float), np.array(y0, float)
    b = np.median(np.concatenate([data[:, 0], data[:, -1]], axis=1), axis=1)
    f = np.maximum((data - b[:, None, None]).sum(axis=(1, 2)), 1.0)
    for _ in range(n_iter):
        ax, bx = (c + 0.5 - x[:, None]) / s, (c - 0.5 - x[:, None]) / s
        ay, by = (c + 0.5 - y[:, None]) / s, (c - 0.5 - y[:, None]) / s
        gx, gy = 0.5 * (_erf(ax) - _erf(bx)), 0.5 * (_erf(ay) - _erf(by))
        dgx = -(np.exp(-ax**2) - np.exp(-bx**2)) / (np.sqrt(np.pi) * s)
        dgy = -(np.exp(-ay**2) - np.exp(-by**2)) / (np.sqrt(np.pi) * s)
        prof = gy[:, :, None] * gx[:, None, :]
        model = f[:, None, None] * prof + b[:, None, None]
        wgt = 1.0 / (np.maximum(model, 0.0) + read_noise_e**2)
        jac = np.stack([f[:, None, None] * gy[:, :, None] * dgx[:, None, :],
                        f[:, None, None] * dgy[:, :, None] * gx[:, None, :],
                        prof, np.ones_like(prof)], axis=-1).reshape(n, m * m, 4)
        r = (data - model).reshape(n, m * m)
        w = wgt.reshape(n, m * m)
        jtw = jac * w[:, :, None]
        a = np.einsum("npi,npj->nij", jtw, jac) + 1e-9 * np.eye(4)
        g = np.einsum("npi,np->ni", jtw, r)
        step = np.linalg.solve(a, g[:, :, None])[:, :, 0]
        step[:, :2] = np.clip(step[:, :2], -0.5, 0.5)
        x = np.clip(x + step[:, 0], 0.0, m - 1.0)
        y = np.clip(y + step[:, 1], 0.0, m - 1.0)
        f = np.maximum(f + step[:, 2], 1.0)
        b = b + step[:, 3]
    return x, y


#: peak SNRs where the Monte Carlo RMS can be compared with the bound: measured ratios
#: (4000 draws) 1.13 at 1, 1.02 at 5.5, 1.00 from 10 to 1e4; at 0.01 the bound (~80 px) is
#: wider than the window and the ratio falls to 0.004, at 1e9 the fit's floor gives 1e5
PEAK_SNR_RANGE = (1.0, 1e4)
#: most Monte Carlo draws (memory: ~4 kB each)
MAX_DRAWS = 100_000


def crlb_monte_carlo(*, peak_snr: float = PEAK_SNR, psf_sigma_px: float = 1.0,
                     read_noise_e: float = 56.0, background_e: float = 0.0,
                     window_px: int = 9, n_draws: int = 4000, seed: int = 0) -> dict:
    """RMS centroid error of static faint stars vs :func:`crlb_centroid_px` (Monte Carlo).

    Each draw places one pixel-integrated Gaussian star at a uniformly random sub-pixel offset
    from the centre of a ``window_px`` square, with the flux set so that the peak pixel of a
    centred star over its noise rms ``sqrt(peak + background + read^2)`` is ``peak_snr``;
    pixels get Poisson shot noise on star + background and Gaussian read noise (the noise
    model of the bound). The default read noise, 56 e-, is the paper's sigma = 80 DN at
    star1000's 0.7 e-/DN.

    Methods: 'ml' = a maximum-likelihood fit (:func:`_ml_fit_batch`: PSF sigma known, flux and
    background free, shot + read variance weights, started from the plain CoG);
    'cog_threshold' / 'cog' = the thresholded (3 sigma) and plain centre of gravity over the
    window. Errors are x_est - x_true (the bound is per axis); nothing is clipped or dropped.

    Parameters
    ----------
    peak_snr : float
        Peak-pixel SNR of a centred star, within :data:`PEAK_SNR_RANGE`.
    psf_sigma_px : float
        Gaussian PSF sigma, px (known to the fit).
    read_noise_e : float
        Read noise, e- rms.
    background_e : float
        Background per pixel, e- (Poisson).
    window_px : int
        Side of the square window the star is drawn and measured in, px.
    n_draws : int
        Number of stars drawn, 10 .. :data:`MAX_DRAWS`.
    seed : int
        Seed of the draws (its own stream: ``SeedSequence([seed, "CRLB"])``).

    Returns
    -------
    dict
        ``rms_px`` (best method), ``crlb_px`` (RMS of the bound over the same offsets),
        ``ratio``, ``method`` (the best), and ``methods`` with every method's RMS (px);
        the inputs ``peak_snr``, ``flux_e`` (the star's total flux, e-), ``read_noise_e``,
        ``background_e`` and ``n_draws``.

    Raises
    ------
    ValueError
        ``peak_snr`` outside :data:`PEAK_SNR_RANGE` or ``n_draws`` outside 10 ..
        :data:`MAX_DRAWS`.
    """
    from scipy.special import erf as _erf

    lo, hi = PEAK_SNR_RANGE
    if not (np.isfinite(peak_snr) and lo <= peak_snr <= hi):
        msg = (f"peak_snr must be within {lo:g} <= peak_snr <= {hi:g} (below, the bound is wider "
               f"than the {window_px} px window the estimates are confined to; above, the "
               f"fit's numerical floor dominates the bound), got {peak_snr!r}")
        raise ValueError(msg)
    if not (int(n_draws) == n_draws and 10 <= n_draws <= MAX_DRAWS):
        msg = (f"n_draws must be a whole number within 10 <= n_draws <= {MAX_DRAWS} (each draw "
               f"holds ~4 kB of {window_px} x {window_px} px arrays), got {n_draws!r}")
        raise ValueError(msg)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x43524C42]))  # "CRLB"
    n = int(n_draws)
    half = window_px // 2
    c = np.arange(window_px, dtype=float)
    s = np.sqrt(2.0) * psf_sigma_px
    peak_frac = float(_erf(0.5 / s) ** 2)  # centred pixel's share of the flux
    # peak / sqrt(peak + B + r^2) = snr  ->  peak = (snr^2 + snr sqrt(snr^2 + 4 (B + r^2))) / 2
    noise2 = background_e + read_noise_e**2
    peak = 0.5 * (peak_snr**2 + peak_snr * np.sqrt(peak_snr**2 + 4.0 * noise2))
    flux = peak / peak_frac
    frac = rng.uniform(-0.5, 0.5, (n, 2))
    xt, yt = half + frac[:, 0], half + frac[:, 1]
    gx = 0.5 * (_erf((c[None] + 0.5 - xt[:, None]) / s) - _erf((c[None] - 0.5 - xt[:, None]) / s))
    gy = 0.5 * (_erf((c[None] + 0.5 - yt[:, None]) / s) - _erf((c[None] - 0.5 - yt[:, None]) / s))
    mean = flux * gy[:, :, None] * gx[:, None, :] + background_e
    data = rng.poisson(mean) + rng.normal(0.0, read_noise_e, mean.shape)
    bounds = np.array([crlb_centroid_px(flux_e=flux, psf_sigma_px=psf_sigma_px,
                                        background_e=background_e, read_noise_e=read_noise_e,
                                        window_px=window_px, x_frac_px=fx, y_frac_px=fy)
                       for fx, fy in frac])
    est = {}
    sub = data - background_e
    for name, w in (("cog", sub), ("cog_threshold",
                                   np.clip(sub - 3.0 * np.sqrt(noise2), 0.0, None))):
        tot = w.sum(axis=(1, 2))
        cx = np.einsum("nij,j->n", w, c) / np.where(tot > 0, tot, 1.0)
        cy = np.einsum("nij,i->n", w, c) / np.where(tot > 0, tot, 1.0)
        est[name] = np.where(tot > 0, cx, half), np.where(tot > 0, cy, half)
    start = (np.clip(est["cog_threshold"][0], 0, window_px - 1),
             np.clip(est["cog_threshold"][1], 0, window_px - 1))
    est["ml"] = _ml_fit_batch(data, *start, psf_sigma_px=psf_sigma_px,
                              read_noise_e=read_noise_e)
    rms = {k: float(np.sqrt(np.mean((v[0] - xt) ** 2))) for k, v in est.items()}
    best = min(rms, key=rms.get)
    crlb = float(np.sqrt(np.mean(bounds**2)))
    return {"rms_px": rms[best], "crlb_px": crlb, "ratio": rms[best] / crlb, "method": best,
            "methods": rms, "peak_snr": float(peak_snr), "flux_e": float(flux),
            "read_noise_e": float(read_noise_e), "background_e": float(background_e),
            "n_draws": n}

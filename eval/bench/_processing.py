"""Timings of restoration and detection against their baselines (``starbench bench ...``)."""

from __future__ import annotations

import numpy as np
import scipy.fft as sfft
from scipy.special import erf

from starbench.eval.bench._timing import median_ms

__all__ = ["bench_detect", "bench_restore", "synthetic_star_frame"]


def _best_ms(fn, repeats: int) -> float:
    """Median wall time in ms (see :func:`starbench.eval.bench._timing.median_ms`)."""
    return median_ms(fn, repeats)[0]


def synthetic_star_frame(*, size: int = 1024, n_stars: int = 100, psf_sigma_px: float = 1.0,
                         background: float = 100.0, noise_sigma: float = 10.0, rng=None):
    """A static float32 frame with ``n_stars`` erf-integrated Gaussian stars and white noise.

    Parameters
    ----------
    size : int
        Frame side, px.
    n_stars : int
        Stars, placed uniformly at least 8 px from the edges, fluxes 10^3 .. 10^4.5 DN
        (log-uniform).
    psf_sigma_px : float
        Gaussian PSF sigma, px.
    background : float
        Constant background, DN.
    noise_sigma : float
        White noise sigma, DN.
    rng : numpy.random.Generator or int, optional
        Source of positions, fluxes and noise (``numpy.random.default_rng``'s argument).

    Returns
    -------
    frame : ndarray, float32, shape (size, size)
        The frame, DN.
    xy : ndarray, shape (n_stars, 2)
        The true (x, y) positions, px.
    """
    rng = np.random.default_rng(rng)
    xy = rng.uniform(8, size - 8, (n_stars, 2))
    flux = 10 ** rng.uniform(3.0, 4.5, n_stars)
    img = np.zeros((size, size))
    s = np.sqrt(2.0) * psf_sigma_px
    r = int(np.ceil(5 * psf_sigma_px))
    for (x0, y0), f in zip(xy, flux, strict=True):
        j0, i0 = int(x0) - r, int(y0) - r
        xs = np.arange(j0, j0 + 2 * r + 2)
        ys = np.arange(i0, i0 + 2 * r + 2)
        gx = 0.5 * (erf((xs + 0.5 - x0) / s) - erf((xs - 0.5 - x0) / s))
        gy = 0.5 * (erf((ys + 0.5 - y0) / s) - erf((ys - 0.5 - y0) / s))
        img[i0:i0 + 2 * r + 2, j0:j0 + 2 * r + 2] += f * np.outer(gy, gx)
    img += background + rng.normal(0.0, noise_sigma, img.shape)
    return img.astype(np.float32), xy


def bench_restore(*, size: int = 1024, repeats: int = 7, workers: int | None = None) -> dict:
    """Wiener restoration of a ``size`` x ``size`` float32 frame vs a bare rfft2 + irfft2.

    The Wiener run uses a fixed constant (filter cached, as for a frame sequence); the
    ``wiener_default_balance_ms`` key times the default, noise-derived constant.

    Parameters
    ----------
    size : int
        Frame side, px.
    repeats : int
        Timed calls per figure (medians).
    workers : int, optional
        FFT worker threads.

    Returns
    -------
    dict
        ``wiener_ms``, ``fft_roundtrip_ms``, ``ratio`` (wiener / FFT round trip),
        ``wiener_default_balance_ms``, ``wiener_127px_trail_ms`` (ms) and ``size``.
    """
    from starbench.processing import motion_psf, restore
    from starbench.scenes import Rate

    frame, _ = synthetic_star_frame(size=size, rng=0)
    psf = motion_psf(omega_rad_s=Rate.from_deg_s(10.0, "x").omega_rad_s, exposure_s=0.2,
                     focal_length_px=3643.0)
    psf_short = motion_psf(omega_rad_s=Rate.from_deg_s(2.0, "x").omega_rad_s, exposure_s=0.2,
                           focal_length_px=3643.0)

    def roundtrip():
        sfft.irfft2(sfft.rfft2(frame, workers=workers), s=frame.shape, workers=workers)

    def wiener():
        restore(frame, psf_short, balance=1e-2, noise_sigma=10.0, workers=workers)

    def wiener_default():
        restore(frame, psf_short, workers=workers)

    fft_ms = _best_ms(roundtrip, repeats)
    wiener_ms = _best_ms(wiener, repeats)
    default_ms = _best_ms(wiener_default, repeats)
    long_ms = _best_ms(lambda: restore(frame, psf, balance=1e-2, noise_sigma=10.0,
                                       workers=workers), repeats)
    return {"wiener_ms": wiener_ms, "fft_roundtrip_ms": fft_ms, "ratio": wiener_ms / fft_ms,
            "wiener_default_balance_ms": default_ms, "wiener_127px_trail_ms": long_ms,
            "size": size}


def bench_detect(*, repeats: int = 7, size: int = 1024, n_stars: int = 100) -> dict:
    """Detection + thresholded-CoG centroiding vs sep (Background + extract) on one frame.

    ``sep_ms`` includes ``sep.Background`` because ``detect`` estimates its own background;
    ``sep_extract_only_ms`` is ``sep.extract`` alone on the background-subtracted frame.

    Parameters
    ----------
    repeats : int
        Timed calls per figure (medians).
    size : int
        Frame side, px (:func:`synthetic_star_frame`).
    n_stars : int
        Stars in the frame.

    Returns
    -------
    dict
        ``detect_ms``, ``sep_ms``, ``ratio`` (detect / sep), ``sep_extract_only_ms`` (ms) and
        ``n_detected``.
    """
    import sep

    from starbench.processing import centroid, detect

    frame, _ = synthetic_star_frame(size=size, n_stars=n_stars, rng=1)

    def ours():
        det = detect(frame)
        centroid(frame, det, method="cog_threshold")

    def theirs():
        bkg = sep.Background(frame)
        sep.extract(frame - bkg, 5.0, err=bkg.globalrms)

    bkg = sep.Background(frame)
    sub = frame - bkg
    rms = bkg.globalrms
    detect_ms = _best_ms(ours, repeats)
    sep_ms = _best_ms(theirs, repeats)
    sep_only = _best_ms(lambda: sep.extract(sub, 5.0, err=rms), repeats)
    return {"detect_ms": detect_ms, "sep_ms": sep_ms, "ratio": detect_ms / sep_ms,
            "sep_extract_only_ms": sep_only, "n_detected": int(len(detect(frame)))}

"""``starbench bench denoise``: median wall time of every denoising method on one synthetic
1024 x 1024 float32 star frame, with a bare PyWavelets round trip and scikit-image's BayesShrink
timed in the same run as yardsticks.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.special import erf

from starbench.eval.bench._timing import median_ms

__all__ = ["bench_denoise"]

#: ADC full scale of the default scene (STAR1000, 10 bit), DN.
_FULL_SCALE_DN = 1023.0


def _synthetic_star_frame(
    size: int, rng: np.random.Generator, *, n_stars: int, sigma_psf_px: float, sigma_dn: float
) -> np.ndarray:
    """Pixel-integrated (erf) Gaussian stars on a zero background plus white Gaussian noise,
    clipped to the 10-bit range, float32. Self-contained so that the benchmark does not depend
    on the renderer."""
    frame = np.zeros((size, size), dtype=np.float64)
    half = int(math.ceil(5 * sigma_psf_px))
    s = sigma_psf_px * math.sqrt(2.0)
    xs = rng.uniform(half, size - 1 - half, n_stars)
    ys = rng.uniform(half, size - 1 - half, n_stars)
    peaks = rng.uniform(150.0, 1000.0, n_stars)
    offs = np.arange(-half, half + 1)
    for x, y, peak in zip(xs, ys, peaks, strict=True):
        ix, iy = round(x), round(y)
        cols, rows = ix + offs, iy + offs
        px = 0.5 * (erf((cols + 0.5 - x) / s) - erf((cols - 0.5 - x) / s))
        py = 0.5 * (erf((rows + 0.5 - y) / s) - erf((rows - 0.5 - y) / s))
        flux = peak * 2 * math.pi * sigma_psf_px**2
        frame[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1] += flux * np.outer(py, px)
    frame += rng.normal(0.0, sigma_dn, frame.shape)
    np.clip(frame, 0.0, _FULL_SCALE_DN, out=frame)
    return frame.astype(np.float32)


def _median_ms(fn, repeats: int) -> float:
    """Median wall time in ms (see :func:`starbench.eval.bench._timing.median_ms`)."""
    return median_ms(fn, repeats)[0]


def bench_denoise(*, size: int = 1024, repeats: int = 7, seed: int = 0) -> dict:
    """Time every method of :func:`starbench.processing.denoise` on one synthetic frame.

    The frame: ``size`` x ``size`` float32, 300 Gaussian stars (sigma_PSF = 1 px, peaks
    150-1000 DN) on a zero background, white Gaussian noise of sigma = 70 DN, clipped to
    0..1023 DN. Each timing is the median of ``repeats`` calls after one warm-up call, all in
    this process.

    Parameters
    ----------
    size : int
        Frame side in px (>= 240, what a level-4 sym8 decomposition needs).
    repeats : int
        Timed calls per method (>= 1).
    seed : int
        Seed of the frame's stars and noise.

    Returns
    -------
    dict
        ``{"methods_ms": {method: median_ms, ...}, "pywt_roundtrip_ms": ...,
        "skimage_bayes_ms": ..., "ratio_adaptthr_vs_pywt": ...}`` plus ``"size"``,
        ``"repeats"``, ``"seed"``. ``pywt_roundtrip_ms`` is a bare ``wavedec2`` + ``waverec2``
        (sym8, level 4, ``symmetric`` mode, as ``adaptthr``'s defaults) on the same float32
        frame; ``skimage_bayes_ms`` is ``skimage.restoration.denoise_wavelet`` with
        BayesShrink, sym8, 4 levels, soft, sigma estimated, as ``bayes`` does by default.
    """
    import pywt
    from skimage.restoration import denoise_wavelet

    from starbench.processing import DENOISE_METHODS, denoise

    if isinstance(size, bool) or not isinstance(size, int) or size < 240:
        msg = f"size must be an integer >= 240 px, got {size!r}"
        raise ValueError(msg)
    if isinstance(repeats, bool) or not isinstance(repeats, int) or repeats < 1:
        msg = f"repeats must be an integer >= 1, got {repeats!r}"
        raise ValueError(msg)
    rng = np.random.default_rng(seed)
    frame = _synthetic_star_frame(size, rng, n_stars=300, sigma_psf_px=1.0, sigma_dn=70.0)

    def roundtrip():
        c = pywt.wavedec2(frame, "sym8", mode="symmetric", level=4)
        return pywt.waverec2(c, "sym8", mode="symmetric")

    def skimage_bayes():
        return denoise_wavelet(
            frame, wavelet="sym8", mode="soft", wavelet_levels=4, method="BayesShrink"
        )

    # The yardstick is timed right before and right after the methods, and the two medians are
    # pooled, so that a drift in machine load during the run biases the ratio less.
    rt_before = _median_ms(roundtrip, repeats)
    methods_ms = {m: _median_ms(lambda m=m: denoise(frame, m), repeats) for m in DENOISE_METHODS}
    rt_after = _median_ms(roundtrip, repeats)
    skimage_ms = _median_ms(skimage_bayes, repeats)
    roundtrip_ms = 0.5 * (rt_before + rt_after)
    return {
        "methods_ms": methods_ms,
        "pywt_roundtrip_ms": roundtrip_ms,
        "skimage_bayes_ms": skimage_ms,
        "ratio_adaptthr_vs_pywt": methods_ms["adaptthr"] / roundtrip_ms,
        "size": size,
        "repeats": repeats,
        "seed": seed,
    }

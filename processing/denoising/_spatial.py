"""Image-domain and Fourier-domain denoisers: the fixed background threshold, the low-pass
filter and the Gaussian matched filter. Inputs are validated by
:func:`starbench.processing.denoise`.
"""

from __future__ import annotations

import numpy as np
from scipy import fft, ndimage


def fixed(image: np.ndarray, *, threshold_dn: float = 128.0) -> np.ndarray:
    """Hard background threshold (Table 2's "Fixed threshold (Th = 128)").

    Pixels below ``threshold_dn`` are set to 0 DN, the others are kept unchanged. It assumes
    a zero ("black") background, as the paper's simulated frames have; on a frame with a dark
    offset it removes nothing useful.
    """
    out = image.copy()
    out[image < threshold_dn] = 0
    return out


def lowpass(
    image: np.ndarray, *, cutoff_cyc_per_px: float = 0.25, order: int = 2, pad_px: int = 16
) -> np.ndarray:
    """Frequency-domain Butterworth low-pass filter (Table 2's "Lowpass filter").

    ``H(f) = 1 / (1 + (f / f_c)^(2 n))`` with ``f`` the radial spatial frequency in cycles/px,
    ``f_c = cutoff_cyc_per_px`` (default 0.25, half the Nyquist frequency; the paper states no
    filter or cutoff) and ``n = order`` (default 2, the textbook choice that avoids the ringing
    of an ideal filter). A Gaussian star of sigma_PSF = 1 px keeps 29 % of its amplitude at
    0.25 cyc/px, white noise loses all power above it but the tail. The frame is padded by
    ``pad_px`` reflected pixels (up to a fast FFT length) so that the FFT's periodic wrap does
    not mix opposite edges. H(0) = 1: flux and mean level are kept.
    """
    h, w = image.shape
    ph = fft.next_fast_len(h + 2 * pad_px, real=True)
    pw = fft.next_fast_len(w + 2 * pad_px, real=True)
    top, left = (ph - h) // 2, (pw - w) // 2
    padded = np.pad(image, ((top, ph - h - top), (left, pw - w - left)), mode="symmetric")
    fy = fft.fftfreq(ph).astype(image.dtype)[:, None]
    fx = fft.rfftfreq(pw).astype(image.dtype)[None, :]
    ratio_sq = (fy * fy + fx * fx) / image.dtype.type(cutoff_cyc_per_px**2)
    transfer = 1 / (1 + ratio_sq**order)
    spectrum = fft.rfft2(padded)
    spectrum *= transfer
    out = fft.irfft2(spectrum, s=(ph, pw))
    return np.ascontiguousarray(out[top : top + h, left : left + w], dtype=image.dtype)


def matched(image: np.ndarray, *, sigma_psf_px: float = 1.0, truncate: float = 4.0) -> np.ndarray:
    """Gaussian matched filter: correlation with the (sampled) PSF, a Gaussian of
    ``sigma_psf_px``, normalised to unit sum so that flux and background level are kept.

    For a known PSF in white noise this maximises the peak signal-to-noise ratio (the star
    tracker engineer's default detector pre-filter); it is not an MSE-optimal denoiser, and it
    widens each star to sigma * sqrt(2). Borders are reflected; the kernel is cut at
    ``truncate`` sigma. Symmetric, so it does not move centroids.
    """
    return ndimage.gaussian_filter(image, sigma_psf_px, mode="reflect", truncate=truncate)

"""Star-image denoising: one entry point, :func:`denoise`, over a registry of methods (paper §3
and the baselines of §5.1, Table 2), and the robust noise estimator of Eq. 5.
"""

from __future__ import annotations

import math

import numpy as np
import pywt

from .._registry import Method, Registry
from ._spatial import fixed, lowpass, matched
from ._wavelet import adaptthr, bayes, sigma_from_hh1, sure, visu

__all__ = ["DENOISE_METHODS", "WAVELET_METHODS", "denoise", "estimate_noise_sigma"]

#: the denoisers by name (sorted); each takes the float image and its keyword options
_DENOISERS = Registry("method", [
    Method.of("adaptthr", adaptthr, family="wavelet"),
    Method.of("bayes", bayes, family="wavelet"),
    Method.of("fixed", fixed, family="spatial"),
    Method.of("lowpass", lowpass, family="spatial"),
    Method.of("matched", matched, family="spatial"),
    Method.of("sure", sure, family="wavelet"),
    Method.of("visu", visu, family="wavelet"),
])

#: Names accepted by :func:`denoise`'s ``method``, sorted.
DENOISE_METHODS: tuple[str, ...] = _DENOISERS.names

#: the wavelet-shrinkage methods (paper §3.2-3.3), whose options are checked together
WAVELET_METHODS = frozenset(_DENOISERS.family("wavelet"))


# --------------------------------------------------------------------------- validation
def _as_float_image(image) -> np.ndarray:
    """2-D finite float array: float32 stays float32, float16 becomes float32, anything else
    real becomes float64."""
    arr = np.asarray(image)
    if arr.ndim != 2:
        msg = f"image must be 2-D, got shape {arr.shape}"
        raise ValueError(msg)
    if arr.dtype.kind not in "biuf":
        msg = f"image must be real-valued (bool, int or float), got dtype {arr.dtype}"
        raise ValueError(msg)
    if arr.dtype == np.float16:
        arr = arr.astype(np.float32)
    elif arr.dtype not in (np.float32, np.float64):
        arr = arr.astype(np.float64)
    if arr.size == 0:
        msg = f"image must not be empty, got shape {arr.shape}"
        raise ValueError(msg)
    if arr.dtype.kind == "f":
        n_bad = arr.size - int(np.count_nonzero(np.isfinite(arr)))
        if n_bad:
            msg = f"image must contain only finite values, got {n_bad} NaN/inf pixel(s)"
            raise ValueError(msg)
    return arr


def _check_wavelet(wavelet) -> pywt.Wavelet:
    if not isinstance(wavelet, str) or wavelet not in pywt.wavelist(kind="discrete"):
        msg = (
            "wavelet must be a discrete wavelet name from pywt.wavelist(kind='discrete') "
            f"(e.g. 'db4', 'haar', 'sym8'), got {wavelet!r}"
        )
        raise ValueError(msg)
    w = pywt.Wavelet(wavelet)
    if not w.orthogonal:
        msg = (
            "wavelet must be orthogonal (the noise level per subband and the thresholds assume "
            f"an orthonormal transform), got {wavelet!r}"
        )
        raise ValueError(msg)
    return w


def _check_mode(mode) -> None:
    if mode not in pywt.Modes.modes:
        msg = f"mode must be one of {sorted(pywt.Modes.modes)}, got {mode!r}"
        raise ValueError(msg)


def _check_level(level, shape, w: pywt.Wavelet) -> None:
    if isinstance(level, bool) or not isinstance(level, int | np.integer) or level < 1:
        msg = f"level must be an integer >= 1, got {level!r}"
        raise ValueError(msg)
    if pywt.dwt_max_level(min(shape), w.dec_len) < level:
        need = (w.dec_len - 1) * 2**level
        msg = (
            f"image is too small for a level-{level} {w.name!r} decomposition: each side must be "
            f">= {need} px, got shape {tuple(shape)}"
        )
        raise ValueError(msg)


def _check_number(name: str, value, *, unit: str, minimum: float, strict: bool) -> None:
    ok = isinstance(value, int | float | np.integer | np.floating) and not isinstance(value, bool)
    if ok:
        ok = math.isfinite(value) and (value > minimum if strict else value >= minimum)
    if not ok:
        rel = ">" if strict else ">="
        msg = f"{name} must be a finite number {rel} {minimum:g}{unit}, got {value!r}"
        raise ValueError(msg)


def _check_int(name: str, value, *, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < minimum:
        msg = f"{name} must be an integer >= {minimum}, got {value!r}"
        raise ValueError(msg)


def _check_options(method: str, image: np.ndarray, options: dict) -> None:
    entry = _DENOISERS[method]
    valid = sorted(entry.options)
    unknown = sorted(set(options) - set(valid))
    if unknown:
        msg = f"unknown option(s) {unknown} for method {method!r}; valid options: {valid}"
        raise TypeError(msg)
    opts = dict(entry.options) | options
    if entry.family == "wavelet":
        w = _check_wavelet(opts["wavelet"])
        _check_mode(opts["mode"])
        _check_level(opts["level"], image.shape, w)
        if opts["sigma_dn"] is not None:
            _check_number("sigma_dn", opts["sigma_dn"], unit=" DN", minimum=0, strict=False)
        _check_number("threshold_scale", opts["threshold_scale"], unit="", minimum=0, strict=False)
    if "window" in opts:
        _check_int("window", opts["window"], minimum=1)
    if "threshold_dn" in opts:
        _check_number(
            "threshold_dn", opts["threshold_dn"], unit=" DN", minimum=-math.inf, strict=True
        )
    if "cutoff_cyc_per_px" in opts:
        c = opts["cutoff_cyc_per_px"]
        _check_number("cutoff_cyc_per_px", c, unit=" cycles/px", minimum=0, strict=True)
    if "order" in opts:
        _check_int("order", opts["order"], minimum=1)
    if "pad_px" in opts:
        _check_int("pad_px", opts["pad_px"], minimum=0)
    if "sigma_psf_px" in opts:
        _check_number("sigma_psf_px", opts["sigma_psf_px"], unit=" px", minimum=0, strict=True)
    if "truncate" in opts:
        _check_number("truncate", opts["truncate"], unit=" sigma", minimum=0, strict=True)


# --------------------------------------------------------------------------- public API
def estimate_noise_sigma(image, *, wavelet: str = "sym8", mode: str = "symmetric") -> float:
    """Robust noise standard deviation of a frame, in the image's units (DN).

    ``sigma = median(|HH_1|) / 0.6745``, with ``HH_1`` the diagonal detail subband of a one-level
    DWT (Donoho & Johnstone 1994). The paper's Eq. 5 prints this as ``sigma^2``; the estimator
    gives the standard deviation. Coefficients exactly equal to zero (constant, clipped or
    masked regions) are ignored; an image with no non-zero ``HH_1`` coefficient gives 0.

    Parameters
    ----------
    image : array_like, shape (H, W)
        Frame in DN; each side must be at least the wavelet's filter length minus one.
    wavelet : str
        Orthogonal PyWavelets wavelet.
    mode : str
        PyWavelets signal-extension mode.

    Returns
    -------
    float
        Estimated sigma in DN.

    References
    ----------
    D. L. Donoho, I. M. Johnstone, "Ideal spatial adaptation by wavelet shrinkage",
    Biometrika 81 (1994) 425-455, §4.2.
    """
    arr = _as_float_image(image)
    w = _check_wavelet(wavelet)
    _check_mode(mode)
    _check_level(1, arr.shape, w)
    _, (_, _, hh1) = pywt.dwt2(arr, w, mode=mode)
    return sigma_from_hh1(hh1)


def denoise(image, method: str = "adaptthr", *, presegment_dn: float | None = None, **options):
    """Denoise a star frame with one of :data:`DENOISE_METHODS`.

    Pure: the input is not modified. A float32 image comes back float32, float64 as float64;
    integer and bool images are computed (and returned) in float64, float16 in float32. Values
    are not clipped (soft thresholding and filtering can leave small negative values).

    Parameters
    ----------
    image : array_like, shape (H, W)
        Noisy frame in DN, finite.
    method : str
        ``"adaptthr"``
            The paper's adaptive wavelet threshold (§3, Eqs. 3-7); options ``wavelet="sym8"``,
            ``level=4``, ``mode="symmetric"``, ``window=4`` (M, in coarsest-scale
            coefficients), ``sigma_dn=None``, ``threshold_scale=1.0``, ``paper_literal=False``.
            The reading of the paper's open points is documented in
            :func:`starbench.processing.denoising._wavelet.adaptthr`.
        ``"bayes"``, ``"sure"``, ``"visu"``
            BayesShrink, SureShrink (hybrid), VisuShrink soft thresholding of every detail
            subband; options ``wavelet``, ``level``, ``mode``, ``sigma_dn``,
            ``threshold_scale`` as above.
        ``"fixed"``
            Hard background threshold, pixels below ``threshold_dn=128.0`` set to 0 (Table 2).
        ``"lowpass"``
            Butterworth low-pass in the Fourier domain, ``cutoff_cyc_per_px=0.25``,
            ``order=2``, ``pad_px=16``.
        ``"matched"``
            Correlation with a unit-sum Gaussian PSF of ``sigma_psf_px=1.0``,
            ``truncate=4.0``.
    presegment_dn : float or None
        §5.1: "The fixed threshold Th is used first to segment the background and the star
        object. Based on Th, different denoising methods are employed". If given (the paper:
        128 DN), pixels whose *noisy* value is below it are background and set to 0 DN in the
        output; the method's estimate is kept on the star pixels. The method itself still sees
        the whole noisy frame, so its noise estimate is unaffected. Assumes a zero background.
    **options
        Method options, keyword-only; see ``method``. Unknown ones raise ``TypeError``.

    Returns
    -------
    ndarray
        Denoised frame, same shape as ``image``.

    Raises
    ------
    ValueError
        Non-2-D, non-real or non-finite image; unknown method or wavelet; an image too small
        for the decomposition level; an out-of-range option.
    """
    entry = _DENOISERS.lookup(method)
    arr = _as_float_image(image)
    _check_options(method, arr, options)
    if presegment_dn is not None:
        _check_number("presegment_dn", presegment_dn, unit=" DN", minimum=-math.inf, strict=True)
    out = entry.func(arr, **options)
    if presegment_dn is not None:
        out[arr < presegment_dn] = 0
    return out

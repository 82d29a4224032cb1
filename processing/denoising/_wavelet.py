"""Wavelet-shrinkage denoisers: the paper's AdaptThr and the BayesShrink, SureShrink and
VisuShrink baselines.

All four share one path: one ``pywt.wavedec2``, thresholds computed from cheap statistics of the
subbands, soft thresholding in place (Eq. 7), one ``pywt.waverec2``. The approximation subband
``LL_K`` is never shrunk except by the paper-literal AdaptThr variant. Inputs are validated by
:func:`starbench.processing.denoise`; the functions here assume a finite 2-D float array.
"""

from __future__ import annotations

import math

import numpy as np
import pywt
from scipy import ndimage

#: Median absolute deviation of a standard normal, Phi^-1(3/4) to the four digits printed in
#: Eq. 5 and in Donoho & Johnstone (1994).
MAD_TO_SIGMA = 0.6745

_Coeffs = list  # [LL_K, (HL_K, LH_K, HH_K), ..., (HL_1, LH_1, HH_1)] as pywt.wavedec2 returns


# --------------------------------------------------------------------------- helpers
def _median(values: np.ndarray) -> float:
    """Median of a 1-D array via ``np.partition`` (several times faster than ``np.median``)."""
    n = values.size
    if n == 0:
        return 0.0
    k = n // 2
    if n % 2:
        return float(np.partition(values, k)[k])
    part = np.partition(values, (k - 1, k))
    return 0.5 * (float(part[k - 1]) + float(part[k]))


def sigma_from_hh1(hh1: np.ndarray) -> float:
    """Robust noise standard deviation from the finest diagonal subband (Eq. 5, as sigma).

    ``median(|HH_1|) / 0.6745``. Coefficients that are exactly zero are left out: they come from
    constant (e.g. clipped or masked) regions and carry no information about the noise.
    """
    a = np.abs(hh1).ravel()
    a = a[a != 0]
    return _median(a) / MAD_TO_SIGMA


def _soft_inplace(d: np.ndarray, threshold) -> None:
    """Soft thresholding, Eq. 7: ``sgn(x) * max(|x| - T, 0)``, written into ``d``.

    ``threshold`` is a scalar or an array broadcastable to ``d``.
    """
    a = np.abs(d)
    a -= threshold
    np.maximum(a, 0, out=a)
    np.copysign(a, d, out=d)


def _rms(d: np.ndarray) -> float:
    """Root mean square about zero. Detail coefficients have zero mean by construction (the
    wavelet has a vanishing moment), so this is their standard deviation."""
    # a fixed-order (pairwise) float64 sum, not BLAS: the same bits with any thread count
    flat = np.asarray(d, dtype=np.float64).ravel()
    return math.sqrt(float(np.add.reduce(flat * flat)) / flat.size)


def _floor(sigma_dn: float) -> float:
    """Smallest denominator used in ``sigma**2 / s``: keeps thresholds finite (no overflow
    warnings) and gives exactly zero thresholds when ``sigma_dn == 0``."""
    return max(1e-12 * sigma_dn, np.finfo(np.float64).tiny)


def _decompose(image: np.ndarray, wavelet: str, level: int, mode: str) -> _Coeffs:
    return pywt.wavedec2(image, wavelet, mode=mode, level=level)


def _reconstruct(coeffs: _Coeffs, wavelet: str, mode: str, shape, dtype) -> np.ndarray:
    out = pywt.waverec2(coeffs, wavelet, mode=mode)
    # Odd-sized inputs come back one sample longer per odd axis (pywt's documented behaviour).
    if out.shape != tuple(shape):
        out = out[: shape[0], : shape[1]]
    return np.ascontiguousarray(out, dtype=dtype)


def _noise_sigma(coeffs: _Coeffs, sigma_dn: float | None) -> float:
    return sigma_from_hh1(coeffs[-1][2]) if sigma_dn is None else float(sigma_dn)


def _beta(shape, k: int, n_levels: int) -> float:
    """Eq. 4: ``beta = sqrt(log(L_k / J))``.

    ``L_k`` is the nominal side length of a scale-``k`` subband, ``ceil(N / 2**k)`` with ``N`` the
    longer image side (the paper's ``N/2^k``; MATLAB's ``length`` of a matrix is its longer side),
    and ``J`` the number of levels. The natural log, as MATLAB's ``log``. Clamped at 0 where
    ``L_k <= J``.
    """
    l_k = math.ceil(max(shape) / 2**k)
    return math.sqrt(max(math.log(l_k / n_levels), 0.0))


def _tile_variance(a: np.ndarray, m: int) -> np.ndarray:
    """Variance of ``a`` over non-overlapping ``m x m`` tiles (ragged tiles at the far edges use
    the coefficients they have), broadcast back to ``a``'s shape."""
    starts0 = np.arange(0, a.shape[0], m)
    starts1 = np.arange(0, a.shape[1], m)
    a64 = a.astype(np.float64)
    s1 = np.add.reduceat(np.add.reduceat(a64, starts0, axis=0), starts1, axis=1)
    s2 = np.add.reduceat(np.add.reduceat(a64 * a64, starts0, axis=0), starts1, axis=1)
    n0 = np.diff(np.append(starts0, a.shape[0]))
    n1 = np.diff(np.append(starts1, a.shape[1]))
    count = np.outer(n0, n1)
    var = np.maximum(s2 / count - (s1 / count) ** 2, 0.0)
    return np.repeat(np.repeat(var, n0, axis=0), n1, axis=1)


def _sliding_variance(a: np.ndarray, m: int) -> np.ndarray:
    """Variance of ``a`` over the ``m x m`` window around each coefficient, borders reflected
    (half-sample symmetric, as the DWT's ``symmetric`` extension)."""
    a64 = a.astype(np.float64)
    mean = ndimage.uniform_filter(a64, size=m, mode="reflect")
    mean_sq = ndimage.uniform_filter(a64 * a64, size=m, mode="reflect")
    return np.maximum(mean_sq - mean * mean, 0.0)


# --------------------------------------------------------------------------- AdaptThr
def adaptthr(
    image: np.ndarray,
    *,
    wavelet: str = "sym8",
    level: int = 4,
    mode: str = "symmetric",
    window: int = 4,
    sigma_dn: float | None = None,
    threshold_scale: float = 1.0,
    paper_literal: bool = False,
) -> np.ndarray:
    """The paper's adaptive wavelet threshold (AdaptThr, §3.2-3.3, Eqs. 3-7).

    Parameters
    ----------
    image : ndarray, shape (H, W), float
        Noisy frame in DN.
    wavelet : str
        Orthogonal PyWavelets wavelet; the paper uses ``"sym8"``.
    level : int
        Decomposition level ``K`` (the paper: 4). ``J`` of Eq. 4 is ``K``.
    mode : str
        PyWavelets signal-extension mode. ``"symmetric"`` is MATLAB's default ``'sym'``, which
        the paper's toolbox used.
    window : int
        Side ``M`` of the local window in the coarsest scale, in scale-``K`` coefficients
        (§3.3 step 4: 4). §3.2 derives ``M`` from the star's footprint in pixels (at most 7),
        but at ``K = 4`` one coefficient already spans 16 x 16 px, so the paper's fixed 4 is
        the default.
    sigma_dn : float or None
        Noise standard deviation in DN; ``None`` estimates it from ``HH_1`` (Eq. 5).
    threshold_scale : float
        Multiplies every threshold; 0 gives the identity (a perfect-reconstruction check).
    paper_literal : bool
        Use Eq. 6 exactly as printed (see Notes) instead of the dimensionally consistent form.

    Returns
    -------
    ndarray
        Denoised frame, same shape and dtype as ``image``.

    Notes
    -----
    Steps (§3.3): ``K``-level DWT; noise ``sigma`` (Eq. 5); ``beta_k`` (Eq. 4); thresholds;
    soft thresholding (Eq. 7); inverse DWT. The choices the paper leaves open, default first:

    1. Eq. 5 prints ``sigma^2 = Median(|HH_1|)/0.6745``. The estimator (Donoho & Johnstone
       1994) gives ``sigma``, so ``sigma`` is computed and squared where the equations need
       ``sigma^2``. Taking the print literally would shrink every threshold by ~``sigma``
       (about 70x at sigma = 70 DN): no denoising at all, so both variants use ``sigma``.
    2. Scales ``k = 1..K-1``: each detail subband (HL, LH, HH) gets the subband threshold of
       Eq. 3, ``T_N = beta_k sigma^2 / sigma_y`` (NormalShrink, the paper's ref. [16]), with
       ``beta_k`` from Eq. 4 at that scale and ``sigma_y`` the subband's standard deviation.
       The paper only says it "pays attention to T_N in scale J"; Eq. 3 is what it defines for
       the rest. Both variants do this.
    3. Scale ``K`` (default): the local statistic is taken, as step 4 says, in ``LL_K``: the
       variance ``sigma_lJ^2`` of the ``LL_K`` coefficients in the ``M x M`` window centred on
       each coefficient (a sliding window, so that "each coefficient in scale J" gets its own
       threshold). Eq. 6 is used in Eq. 3's dimensionally consistent form,
       ``Th_l = beta_K sigma^2 / sigma_lJ`` (a local standard deviation; as printed, with
       ``sigma_lJ^2``, the threshold is dimensionless and ~1 DN, i.e. almost no shrinkage).
       On background ``sigma_lJ ~ sigma`` (an orthonormal DWT keeps white noise at ``sigma``
       in every subband), so ``Th_l ~ beta_K sigma``; around a star ``sigma_lJ`` is large and
       the star's coefficients are kept.
    4. ``Th_l`` shrinks the three detail subbands of scale ``K`` (HL_K, LH_K, HH_K); ``LL_K``
       itself is not shrunk: soft-thresholding the approximation subtracts ``Th_l`` from the
       local mean level (stars and background alike), which no wavelet-shrinkage method does.
    5. Borders: the sliding window reflects at the subband edges (half-sample symmetric, the
       same extension as the ``symmetric`` DWT mode).
    6. The local variance is about the window mean (the paper's "coefficients variance");
       ``sigma_y`` of Eq. 3 is the RMS about zero, which equals the standard deviation of a
       detail subband, whose mean is zero by construction.

    ``paper_literal=True`` changes only scale ``K``: ``sigma_lJ^2`` over non-overlapping
    ``M x M`` tiles of ``LL_K`` ("window l"), ``Th_l = beta_K sigma^2 / sigma_lJ^2`` as printed,
    applied to every coefficient of scale ``K``, ``LL_K`` included ("process coefficients in
    scale K").

    References
    ----------
    L. Kaur, S. Gupta, R. C. Chauhan, "Image denoising using wavelet thresholding", ICVGIP 2002
    (NormalShrink, Eq. 3-4). D. L. Donoho, I. M. Johnstone, Biometrika 81 (1994) 425-455 (Eq. 5).
    """
    coeffs = _decompose(image, wavelet, level, mode)
    sigma = _noise_sigma(coeffs, sigma_dn)
    var_noise = sigma * sigma
    floor = _floor(sigma)
    n_levels = len(coeffs) - 1
    # coeffs[i] for i >= 1 holds scale k = n_levels + 1 - i.
    for i in range(2, n_levels + 1):  # scales K-1 .. 1: Eq. 3
        k = n_levels + 1 - i
        coef = threshold_scale * _beta(image.shape, k, n_levels) * var_noise
        for d in coeffs[i]:
            _soft_inplace(d, coef / max(_rms(d), floor))  # Eq. 3 then Eq. 7
    # Scale K: Eq. 6 with the local statistic taken in LL_K (§3.3 step 4).
    ll = coeffs[0]
    coef = threshold_scale * _beta(image.shape, n_levels, n_levels) * var_noise
    if paper_literal:
        local_var = _tile_variance(ll, window)
        th = (coef / np.maximum(local_var, floor)).astype(ll.dtype)  # Eq. 6 as printed
        targets = (ll, *coeffs[1])
    else:
        local_sd = np.sqrt(_sliding_variance(ll, window))
        th = (coef / np.maximum(local_sd, floor)).astype(ll.dtype)  # Eq. 6, sigma_lJ
        targets = coeffs[1]
    for d in targets:
        _soft_inplace(d, th)  # Eq. 7
    return _reconstruct(coeffs, wavelet, mode, image.shape, image.dtype)


# --------------------------------------------------------------------------- baselines
def _shrink_subbands(image, rule, *, wavelet, level, mode, sigma_dn, threshold_scale):
    """The baselines' common path: DWT, noise sigma (Eq. 5 unless given), every detail
    subband ``d`` soft-thresholded at ``threshold_scale * rule(d, sigma)``, inverse DWT
    (``LL_K`` kept)."""
    coeffs = _decompose(image, wavelet, level, mode)
    sigma = _noise_sigma(coeffs, sigma_dn)
    for details in coeffs[1:]:
        for d in details:
            _soft_inplace(d, threshold_scale * rule(d, sigma))
    return _reconstruct(coeffs, wavelet, mode, image.shape, image.dtype)


def bayes(
    image: np.ndarray,
    *,
    wavelet: str = "sym8",
    level: int = 4,
    mode: str = "symmetric",
    sigma_dn: float | None = None,
    threshold_scale: float = 1.0,
) -> np.ndarray:
    """BayesShrink (Chang, Yu & Vetterli 2000): one soft threshold per detail subband.

    ``T = sigma^2 / sigma_x`` with ``sigma_x = sqrt(max(sigma_y^2 - sigma^2, 0))`` and
    ``sigma_y^2`` the subband's mean square; where ``sigma_x = 0`` the subband is taken as pure
    noise and zeroed (``T = max|d|``), as in the paper. Every detail subband of every level is
    shrunk; ``LL_K`` is kept. ``sigma`` from ``HH_1`` (Eq. 5) unless ``sigma_dn`` is given.

    References
    ----------
    S. G. Chang, B. Yu, M. Vetterli, "Adaptive wavelet thresholding for image denoising and
    compression", IEEE Trans. Image Process. 9 (2000) 1532-1546.
    """
    def rule(d, sigma):
        var_noise = sigma * sigma
        sigma_x = math.sqrt(max(_rms(d) ** 2 - var_noise, 0.0))
        if sigma_x > 0:
            return var_noise / sigma_x
        return float(np.max(np.abs(d))) if var_noise > 0 else 0.0

    return _shrink_subbands(image, rule, wavelet=wavelet, level=level, mode=mode,
                            sigma_dn=sigma_dn, threshold_scale=threshold_scale)


def visu(
    image: np.ndarray,
    *,
    wavelet: str = "sym8",
    level: int = 4,
    mode: str = "symmetric",
    sigma_dn: float | None = None,
    threshold_scale: float = 1.0,
) -> np.ndarray:
    """VisuShrink (Donoho & Johnstone 1994): the universal threshold ``sigma sqrt(2 ln N)``,
    ``N`` the number of pixels, soft-applied to every detail subband; ``LL_K`` kept.

    References
    ----------
    D. L. Donoho, I. M. Johnstone, "Ideal spatial adaptation by wavelet shrinkage",
    Biometrika 81 (1994) 425-455.
    """
    universal = math.sqrt(2.0 * math.log(image.size))
    return _shrink_subbands(image, lambda d, sigma: sigma * universal, wavelet=wavelet,
                            level=level, mode=mode, sigma_dn=sigma_dn,
                            threshold_scale=threshold_scale)


def sure_threshold(x: np.ndarray) -> float:
    """SureShrink's hybrid threshold for coefficients ``x`` already divided by ``sigma``.

    SURE(t) = n - 2 #{|x_i| <= t} + sum min(x_i^2, t^2) is minimised over t in
    {0} U {|x_i|} with t <= sqrt(2 ln n); the hybrid rule uses the universal threshold
    sqrt(2 ln n) instead when the subband is sparse,
    (sum x_i^2 - n) / n <= (log2 n)^(3/2) / sqrt(n) (Donoho & Johnstone 1995, §2.3).
    """
    n = x.size
    t_universal = math.sqrt(2.0 * math.log(n))
    sq = np.square(x.ravel(), dtype=np.float64)
    energy = float(sq.sum())
    if (energy - n) / n <= math.log2(n) ** 1.5 / math.sqrt(n):
        return t_universal
    sq.sort()
    sq = sq[sq <= t_universal**2]
    if sq.size == 0:
        return 0.0
    i = np.arange(1, sq.size + 1, dtype=np.float64)  # #{x^2 <= t^2} at t^2 = sq[i-1]
    risk = n - 2.0 * i + np.cumsum(sq) + (n - i) * sq
    best = int(np.argmin(risk))
    if risk[best] >= n:  # SURE(0) = n: keeping everything is no worse
        return 0.0
    return math.sqrt(float(sq[best]))


def sure(
    image: np.ndarray,
    *,
    wavelet: str = "sym8",
    level: int = 4,
    mode: str = "symmetric",
    sigma_dn: float | None = None,
    threshold_scale: float = 1.0,
) -> np.ndarray:
    """SureShrink with the hybrid rule (Donoho & Johnstone 1995): per detail subband, the
    soft threshold minimising Stein's unbiased risk estimate, or the universal threshold where
    the subband is sparse (:func:`sure_threshold`); ``LL_K`` kept.

    References
    ----------
    D. L. Donoho, I. M. Johnstone, "Adapting to unknown smoothness via wavelet shrinkage",
    J. Amer. Statist. Assoc. 90 (1995) 1200-1224.
    """
    return _shrink_subbands(
        image, lambda d, sigma: sigma * sure_threshold(d / sigma) if sigma > 0 else 0.0,
        wavelet=wavelet, level=level, mode=mode, sigma_dn=sigma_dn,
        threshold_scale=threshold_scale)

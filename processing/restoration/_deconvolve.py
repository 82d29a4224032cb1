"""The deconvolution engine behind :func:`starbench.processing.restore`: PSF kernels and their
cached transfer functions, the Eq. 13 Wiener filter, Richardson-Lucy, apodisation, and the
tiled restoration of a spatially varying blur. Window restoration (one window per star) is in
processing/restoration/_windowed.py; the candidate pass that finds the trails in
processing/detection/_candidates.py.

All FFTs are real ``scipy.fft.rfft2`` / ``irfft2`` in float32; the optical transfer function
(OTF) and the Wiener filter are cached per (PSF, FFT shape, constant) and reused
(:func:`starbench.processing.clear_caches`).
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import scipy.fft as sfft

from .._caches import BoundedCache
from .._registry import Method, Registry
from ._motion_psf import MotionBlur, MotionPSF

__all__ = ["APODIZE", "BALANCE_MAX", "BALANCE_MIN", "METHODS", "RESTORERS", "SPATIAL",
           "WienerFilter",
           "as_kernel", "auto_tile_px", "check_fits", "diff_noise_sigma", "restore_frame",
           "rl_frame", "tiled", "wiener_frame"]

SPATIAL = ("tiles", "windows")
APODIZE = ("none", "pad", "tukey")
#: smallest Wiener constant: a noiseless frame gets a (nearly) inverse filter
BALANCE_MIN = 1e-6
#: largest Wiener constant used when a frame shows no signal above the noise
BALANCE_MAX = 1e3
#: transfer functions and Wiener filters kept per (kernel, FFT shape[, constant])
_CACHE_SIZE = 64
OTF_CACHE = BoundedCache(_CACHE_SIZE)
WIENER_FILTER_CACHE = BoundedCache(_CACHE_SIZE)


# ----------------------------------------------------------------------------- inputs
@dataclass(frozen=True, eq=False)
class _Kernel:
    kernel: np.ndarray  # float64, sum 1
    origin_rc: tuple[int, int]
    key: bytes


def as_kernel(psf) -> _Kernel:
    """The restoration's kernel of ``psf``: normalised to sum 1, with its origin pixel and a
    cache key (so transfer functions and Wiener filters are built once per kernel).

    Parameters
    ----------
    psf : MotionPSF or array_like
        A motion PSF (its own origin), or a 2-D kernel (origin at its centre pixel).

    Returns
    -------
    _Kernel
        The kernel (float64, sum 1), origin (row, col) and key; ``psf`` itself if it is one.

    Raises
    ------
    ValueError
        If the array is not 2-D, is empty, holds NaN/inf, or does not sum to > 0.
    """
    if isinstance(psf, _Kernel):
        return psf
    if isinstance(psf, MotionPSF):
        return _Kernel(psf.kernel, psf.origin_rc, psf.cache_key())
    k = np.asarray(psf, dtype=float)
    if k.ndim != 2 or k.size == 0:
        msg = f"psf must be a non-empty 2-D array or a MotionPSF, got shape {k.shape}"
        raise ValueError(msg)
    if not np.all(np.isfinite(k)):
        msg = "psf must be finite everywhere, got NaN/inf values"
        raise ValueError(msg)
    total = k.sum()
    if not total > 0:
        msg = f"psf must have a positive sum, got {total}"
        raise ValueError(msg)
    k = k / total
    origin = (k.shape[0] // 2, k.shape[1] // 2)
    key = hashlib.blake2b(k.tobytes() + np.asarray(k.shape + origin).tobytes()).digest()
    return _Kernel(k, origin, key)


def check_fits(kern: _Kernel, shape) -> None:
    """Check that the kernel is no larger than the frame in either axis.

    Parameters
    ----------
    kern : _Kernel
        The kernel (from :func:`as_kernel`).
    shape : tuple of int
        The frame's (rows, columns).

    Raises
    ------
    ValueError
        If the kernel is longer than the frame in either axis.
    """
    if kern.kernel.shape[0] > shape[0] or kern.kernel.shape[1] > shape[1]:
        msg = (f"psf shape {kern.kernel.shape} must not exceed the image shape {tuple(shape)} "
               "in either axis (the blur would be longer than the frame)")
        raise ValueError(msg)


def _otf(kern: _Kernel, shape: tuple[int, int], workers) -> np.ndarray:
    """rfft2 of the kernel wrapped so that its origin sits at index (0, 0) (cached)."""

    def build():
        kh, kw = kern.kernel.shape
        padded = np.zeros(shape, dtype=np.float32)
        rows = (np.arange(kh) - kern.origin_rc[0]) % shape[0]
        cols = (np.arange(kw) - kern.origin_rc[1]) % shape[1]
        padded[np.ix_(rows, cols)] = kern.kernel
        otf = sfft.rfft2(padded, workers=workers)
        otf.flags.writeable = False
        return otf

    return OTF_CACHE.get((kern.key, shape), build)


# ----------------------------------------------------------------------------- noise, windows
def diff_noise_sigma(image, *, max_samples: int = 65536) -> float:
    """Robust per-pixel noise sigma from horizontal first differences.

    ``1.4826 * MAD(d) / sqrt(2)`` over ``d = g[i, j+1] - g[i, j]`` (on a row subsample of at most
    ``max_samples`` pixels): insensitive to smooth backgrounds and to sparse stars.

    Parameters
    ----------
    image : array_like
        The frame, 2-D, image units.
    max_samples : int
        The most pixels used (every k-th row is taken).

    Returns
    -------
    float
        The noise sigma, image units; 0.0 for a frame of one column.
    """
    g = np.asarray(image)
    step = max(1, int(np.ceil(g.size / max_samples)))
    d = np.diff(g[::step].astype(np.float32, copy=False), axis=1).ravel()
    if d.size == 0:
        return 0.0
    med = np.median(d)
    return float(1.4826 * np.median(np.abs(d - med)) / np.sqrt(2.0))


@lru_cache(maxsize=256)
def tukey_ramp(n: int, taper: int) -> np.ndarray:
    """1-D Tukey-type weights: 1 in the interior, sin^2 ramps of ``taper`` pixels at both ends
    (cached per (n, taper): read-only)."""
    w = np.ones(n, dtype=np.float32)
    taper = min(taper, n // 2)
    if taper > 0:
        r = np.sin(0.5 * np.pi * (np.arange(taper) + 0.5) / taper).astype(np.float32) ** 2
        w[:taper] = r
        w[n - taper:] = r[::-1]
    w.flags.writeable = False
    return w


def _prepare(image: np.ndarray, kern: _Kernel, apodize: str, taper_px, workers):
    """Subtract the background level, apodise; return (g, level, crop, taper weights)."""
    g = image.astype(np.float32, copy=True)
    sub = g[:: max(1, g.shape[0] // 256), :: max(1, g.shape[1] // 256)]
    level = np.float32(np.median(sub))
    g -= level
    kh, kw = kern.kernel.shape
    if taper_px is None:
        ty, tx = kh + 2, kw + 2
    else:
        ty = tx = int(taper_px)
    h, w = g.shape
    if apodize == "pad":
        # reflect-pad by the blur extent, taper the padding only: interior weights stay 1
        py, px = min(ty, h - 1), min(tx, w - 1)
        shape = (sfft.next_fast_len(h + 2 * py, real=True),
                 sfft.next_fast_len(w + 2 * px, real=True))
        ey, ex = shape[0] - h - py, shape[1] - w - px
        g = np.pad(g, ((py, ey), (px, ex)), mode="symmetric")
        wy = np.ones(shape[0], np.float32)
        wy[:py] = tukey_ramp(2 * py, py)[:py]
        wy[h + py:] = tukey_ramp(2 * ey, ey)[ey:] if ey > 0 else wy[h + py:]
        wx = np.ones(shape[1], np.float32)
        wx[:px] = tukey_ramp(2 * px, px)[:px]
        wx[w + px:] = tukey_ramp(2 * ex, ex)[ex:] if ex > 0 else wx[w + px:]
        g *= wy[:, None]
        g *= wx[None, :]
        return g, level, (slice(py, py + h), slice(px, px + w)), (wy, wx)
    if apodize == "tukey":
        wy, wx = tukey_ramp(h, ty), tukey_ramp(w, tx)
        g *= wy[:, None]
        g *= wx[None, :]
        return g, level, (slice(0, h), slice(0, w)), (wy, wx)
    return g, level, (slice(0, h), slice(0, w)), (np.ones(h, np.float32), np.ones(w, np.float32))


@lru_cache(maxsize=256)
def low_band(ny: int, nx: int, n_cols: int):
    """Rows, column count and the frequency mask |u| <= 0.1 cycles/px (DC excluded) of the
    low-frequency corner blocks of an rfft2 grid (cached per shape, read-only)."""
    ky, kx = max(1, int(0.1 * ny)), max(1, int(0.1 * nx))
    rows = np.unique(np.r_[0:ky + 1, ny - ky:ny] % ny)
    cols = np.arange(min(kx + 1, n_cols))
    fy = np.abs(sfft.fftfreq(ny))[rows][:, None]
    fx = sfft.rfftfreq(nx)[cols][None, :]
    fband = fy**2 + fx**2 <= 0.1**2
    fband[0, 0] = False
    rows.flags.writeable = False
    fband.flags.writeable = False
    return rows, int(cols.size), fband


def _default_balance(spectrum: np.ndarray, otf: np.ndarray, sigma: float, weights) -> float:
    """Wiener constant a = noise PSD / low-frequency signal PSD (see ``restore`` Notes)."""
    if sigma <= 0:
        return BALANCE_MIN
    wy, wx = weights
    n_eff = float(np.sum(wy.astype(float) ** 2) * np.sum(wx.astype(float) ** 2))
    ny, nx = spectrum.shape[0], (spectrum.shape[1] - 1) * 2
    # only the low-frequency corner blocks |u| <= 0.1 cycles/px are needed
    rows, n_cols, fband = low_band(ny, nx, spectrum.shape[1])
    spectrum = spectrum[rows, :n_cols]
    otf = otf[rows, :n_cols]
    h2 = otf.real.astype(float) ** 2 + otf.imag.astype(float) ** 2
    band = fband & (h2 >= 0.5)
    if not band.any():
        return BALANCE_MAX
    p = (spectrum.real[band] ** 2 + spectrum.imag[band] ** 2) / n_eff
    signal = np.mean((p - sigma**2) / h2[band])
    if not signal > 0:
        return BALANCE_MAX
    a = sigma**2 / signal
    return float(np.clip(float(f"{a:.2g}"), BALANCE_MIN, BALANCE_MAX))


class WienerFilter:
    """Eq. 13's filter ``H* / (|H|^2 + a)`` for one PSF, FFT shape and constant, reusable.

    Parameters
    ----------
    psf : ndarray or MotionPSF
        The blur kernel (normalised to sum 1; an array's origin is its centre pixel).
    shape : (int, int)
        FFT shape (rows, columns) of the frames it will filter.
    balance : float
        The constant a of Eq. 13 (> 0).
    workers : int, optional
        Threads for scipy.fft.
    """

    def __init__(self, psf, shape, *, balance: float, workers=None):
        if not (np.isfinite(balance) and balance > 0):
            msg = f"balance must be > 0, got {balance!r}"
            raise ValueError(msg)
        self.kernel = as_kernel(psf)
        self.shape = (int(shape[0]), int(shape[1]))
        check_fits(self.kernel, self.shape)
        self.balance = float(balance)
        self.workers = workers
        otf = _otf(self.kernel, self.shape, workers)
        self.otf = otf

        def build():
            h2 = otf.real**2 + otf.imag**2
            filt = (np.conj(otf) / (h2 + np.float32(self.balance))).astype(np.complex64)
            filt.flags.writeable = False
            return filt

        self.filter = WIENER_FILTER_CACHE.get((self.kernel.key, self.shape, self.balance), build)

    def apply_spectrum(self, spectrum: np.ndarray) -> np.ndarray:
        """Filter an rfft2 spectrum in place and return the real image.

        Parameters
        ----------
        spectrum : numpy.ndarray of complex
            ``scipy.fft.rfft2`` of a prepared frame of this filter's shape (overwritten).

        Returns
        -------
        numpy.ndarray of float32
            The restored frame.
        """
        spectrum *= self.filter
        return sfft.irfft2(spectrum, s=self.shape, workers=self.workers, overwrite_x=True)

    def __call__(self, g: np.ndarray) -> np.ndarray:
        """Deconvolve a prepared (background-subtracted, apodised) float32 frame."""
        spec = sfft.rfft2(np.asarray(g, dtype=np.float32), workers=self.workers)
        return self.apply_spectrum(spec)


# ----------------------------------------------------------------------------- whole frame
def wiener_frame(image, kern, *, balance, sigma, apodize, taper_px, workers):
    """One frame restored by the Wiener filter of Eq. 13 with one kernel.

    Parameters
    ----------
    image : array_like
        The frame, 2-D, image units.
    kern : _Kernel
        The blur kernel (from :func:`as_kernel`).
    balance : float or None
        The Wiener constant a (> 0); None: estimated from the noise and the low-frequency
        signal power.
    sigma : float
        Per-pixel noise sigma, image units.
    apodize : {'none', 'pad', 'tukey'}
        Edge treatment before the DFT (see :func:`~starbench.processing.restore`).
    taper_px : int or None
        Width of the border ramps, px; None: the kernel extent + 2 px.
    workers : int or None
        Threads for scipy.fft.

    Returns
    -------
    restored : numpy.ndarray
        The restored frame, float32, the frame's shape, background level restored.
    filter : WienerFilter
        The filter used (its constant the estimated one when ``balance`` is None).

    Raises
    ------
    ValueError
        If the kernel is larger than the (padded) frame.
    """
    g, level, crop, weights = _prepare(image, kern, apodize, taper_px, workers)
    check_fits(kern, g.shape)
    spec = sfft.rfft2(g, workers=workers, overwrite_x=True)
    if balance is None:
        balance = _default_balance(spec, _otf(kern, g.shape, workers), sigma, weights)
    filt = WienerFilter(kern, g.shape, balance=balance, workers=workers)
    out = filt.apply_spectrum(spec)[crop]
    out += level
    return out, filt


def _convolve(x: np.ndarray, otf: np.ndarray, shape, workers, conj=False) -> np.ndarray:
    spec = sfft.rfft2(x, workers=workers)
    spec *= np.conj(otf) if conj else otf
    return sfft.irfft2(spec, s=shape, workers=workers, overwrite_x=True)


def rl_frame(image, kern, *, sigma, apodize, taper_px, workers, max_iter, tol):
    """One frame restored by Richardson-Lucy iterations with one kernel.

    The frame is made positive (its level plus a floor of max(1e-3, 3 sigma)) for the
    multiplicative update; iterations stop when the residual variance reaches ``sigma**2``
    (discrepancy principle) or the relative change of the estimate falls below ``tol``.

    Parameters
    ----------
    image : array_like
        The frame, 2-D, image units.
    kern : _Kernel
        The blur kernel (from :func:`as_kernel`).
    sigma : float
        Per-pixel noise sigma, image units.
    apodize : {'none', 'pad', 'tukey'}
        Edge treatment before the DFT (see :func:`~starbench.processing.restore`).
    taper_px : int or None
        Width of the border ramps, px; None: the kernel extent + 2 px.
    workers : int or None
        Threads for scipy.fft.
    max_iter : int
        The most iterations.
    tol : float
        Relative change of the estimate below which the iterations stop.

    Returns
    -------
    restored : numpy.ndarray
        The restored frame, float32, the frame's shape, image units.
    n_iter : int
        The iterations run.

    Raises
    ------
    ValueError
        If the kernel is larger than the (padded) frame.
    """
    g, level, crop, _ = _prepare(image, kern, apodize, taper_px, workers)
    check_fits(kern, g.shape)
    # Richardson-Lucy needs a positive image: restore the level (and a floor) that was removed
    floor = np.float32(max(1e-3, 3.0 * sigma))
    offset = np.float32(max(float(level), 0.0)) + floor
    g += offset
    np.maximum(g, floor, out=g)
    otf = _otf(kern, g.shape, workers)
    conj_otf = np.conj(otf)
    est = np.full_like(g, g.mean())
    n = g.size
    n_iter = 0
    for _ in range(max_iter):
        n_iter += 1
        model = _convolve(est, otf, g.shape, workers)
        np.maximum(model, np.float32(1e-12), out=model)
        resid2 = float(np.sum((g - model) ** 2, dtype=np.float64)) / n
        if sigma > 0 and resid2 <= sigma**2:
            break  # discrepancy principle: the model explains the data down to the noise
        ratio = g / model
        spec = sfft.rfft2(ratio, workers=workers)
        spec *= conj_otf
        new = est * sfft.irfft2(spec, s=g.shape, workers=workers, overwrite_x=True)
        change = float(np.linalg.norm(new - est) / max(np.linalg.norm(est), 1e-30))
        est = new
        if change < tol:
            break
    out = est[crop] - offset + level
    return out.astype(np.float32, copy=False), n_iter


#: the restorations by name; each takes (image, kernel) and its keyword options and returns
#: (restored frame, details)
RESTORERS = Registry("method", [
    Method.of("richardson_lucy", rl_frame),
    Method.of("wiener", wiener_frame),
])
#: restoration methods (Eq. 13 Wiener, Richardson-Lucy)
METHODS: tuple[str, ...] = RESTORERS.names


def restore_frame(image, kern, method, *, balance, sigma, apodize, taper_px, workers,
                   rl_opts) -> np.ndarray:
    """One frame (or tile) restored with one kernel by ``method``.

    Parameters
    ----------
    image : array_like
        The frame or tile, 2-D, image units.
    kern : _Kernel
        The blur kernel (from :func:`as_kernel`).
    method : str
        A name of :data:`RESTORERS` (``"wiener"``, ``"richardson_lucy"``).
    balance : float or None
        Wiener constant (ignored by Richardson-Lucy); None: estimated.
    sigma : float
        Per-pixel noise sigma, image units.
    apodize : {'none', 'pad', 'tukey'}
        Edge treatment before the DFT (see :func:`~starbench.processing.restore`).
    taper_px : int or None
        Width of the border ramps, px; None: the kernel extent + 2 px.
    workers : int or None
        Threads for scipy.fft.
    rl_opts : dict
        Richardson-Lucy's ``max_iter`` and ``tol`` (ignored by Wiener).

    Returns
    -------
    numpy.ndarray
        The restored frame, float32, the input's shape.

    Raises
    ------
    ValueError
        If ``method`` is not a registered name, or the kernel is larger than the frame.
    """
    entry = RESTORERS.lookup(method)
    given = {"balance": balance, "sigma": sigma, "apodize": apodize, "taper_px": taper_px,
             "workers": workers, **rl_opts}
    return entry.func(image, kern, **entry.pick(given))[0]


# ----------------------------------------------------------------------------- tiles
def auto_tile_px(blur: MotionBlur, shape) -> int:
    """Tile spacing over which the local trail changes by at most 0.5 px (clipped 16..64).

    The change of the trail (end minus start offset) per pixel of position is measured at the
    corners and centre of the frame, 32 px steps in x and y; the largest sets the spacing.

    Parameters
    ----------
    blur : MotionBlur
        The field-dependent motion blur.
    shape : tuple of int
        The frame's (rows, columns).

    Returns
    -------
    int
        The spacing, px, a multiple of 8 in [16, 64]; 64 for a blur that does not change.
    """
    h, w = shape
    step = 32.0
    grad = 0.0
    for x, y in ((0.0, 0.0), (w - 1.0, 0.0), (0.0, h - 1.0), (w - 1.0, h - 1.0),
                 ((w - 1) / 2.0, (h - 1) / 2.0)):
        p = np.subtract(blur.psf_at(x, y).end_offset_px, blur.psf_at(x, y).start_offset_px)
        for dx, dy in ((step, 0.0), (0.0, step)):
            q = blur.psf_at(x + dx, y + dy)
            dq = np.subtract(q.end_offset_px, q.start_offset_px)
            grad = max(grad, float(np.hypot(*(dq - p))) / step)
    if grad == 0:
        return 64
    return int(np.clip(8 * round(0.5 / grad / 8), 16, 64))


def _tile_centres(n: int, step: int) -> np.ndarray:
    k = int(np.ceil((n - 1) / step)) if n > 1 else 0
    return np.arange(k + 1) * step


def _tent_weights(coords: np.ndarray, centre: int, step: int) -> np.ndarray:
    d = np.abs(coords - centre) / step
    return np.clip(1.0 - d, 0.0, None).astype(np.float32)


def tiled(image, blur, method, *, tile_px, balance, sigma, apodize, workers, rl_opts):
    """The frame restored in overlapping tiles, each with the blur's local PSF at its centre.

    Tile centres lie ``tile_px`` apart; each tile restores a window of ``2 tile_px`` plus a
    margin of the longest local kernel, and the restored cores are blended with tent weights
    (which sum to 1 everywhere), so the result varies smoothly across tile borders.

    Parameters
    ----------
    image : numpy.ndarray
        The frame, 2-D, image units.
    blur : MotionBlur
        The field-dependent motion blur.
    method : str
        A name of :data:`RESTORERS`.
    tile_px : int
        Spacing of the tile centres, px.
    balance : float or None
        Wiener constant; None: one estimated for the whole frame.
    sigma : float
        Per-pixel noise sigma, image units.
    apodize : {'none', 'pad', 'tukey'}
        Edge treatment of each tile before its DFT.
    workers : int or None
        Threads for scipy.fft.
    rl_opts : dict
        Richardson-Lucy's ``max_iter`` and ``tol``.

    Returns
    -------
    numpy.ndarray
        The restored frame, float32, the frame's shape.
    """
    h, w = image.shape
    step = int(tile_px)
    ys, xs = _tile_centres(h, step), _tile_centres(w, step)
    psfs = {}
    for cy in ys:
        for cx in xs:
            psf = blur.psf_at(float(min(cx, w - 1)), float(min(cy, h - 1)))
            psfs[cy, cx] = as_kernel(psf)
    # one margin for all tiles: the longest local kernel (so tiles share FFT shapes)
    margin = max(max(k.kernel.shape) for k in psfs.values()) + 4
    if balance is None and method == "wiener":
        longest = max(psfs.values(), key=lambda k: k.kernel.size)
        g, _, _, weights = _prepare(image, longest, "tukey", margin, workers)
        spec = sfft.rfft2(g, workers=workers, overwrite_x=True)
        balance = _default_balance(spec, _otf(longest, g.shape, workers), sigma, weights)
    out = np.zeros((h, w), dtype=np.float32)
    rows_all, cols_all = np.arange(h), np.arange(w)
    for cy in ys:
        r0, r1 = max(0, cy - step - margin), min(h, cy + step + margin + 1)
        c_r0, c_r1 = max(0, cy - step + 1), min(h, cy + step)
        wy = _tent_weights(rows_all[c_r0:c_r1], cy, step)
        for cx in xs:
            c0, c1 = max(0, cx - step - margin), min(w, cx + step + margin + 1)
            c_c0, c_c1 = max(0, cx - step + 1), min(w, cx + step)
            wx = _tent_weights(cols_all[c_c0:c_c1], cx, step)
            sub = image[r0:r1, c0:c1]
            kern = psfs[cy, cx]
            rest = restore_frame(sub, kern, method, balance=balance, sigma=sigma,
                                  apodize=apodize, taper_px=margin, workers=workers,
                                  rl_opts=rl_opts)
            core = rest[c_r0 - r0:c_r1 - r0, c_c0 - c0:c_c1 - c0]
            out[c_r0:c_r1, c_c0:c_c1] += core * wy[:, None] * wx[None, :]
    return out

"""Restoration of motion-blurred star images (paper Sec. 4.2, Eqs. 13-14).

``restore(image, psf_or_motion, method=...)`` deconvolves a frame with

- a single PSF for the whole frame (an array, or a :class:`~starbench.processing.MotionPSF`), or
- a :class:`~starbench.processing.MotionBlur`, whose local PSF varies over the field (roll),
  in one of two ways (``spatial=``):

  * ``"windows"`` (default, fast): one small window per trail at ``positions_px`` (the
    candidate pass on the blurred frame finds them: processing/detection/_candidates.py; restoration
    itself detects nothing), each restored with the exact
    local PSF of *its own* star and composed back into the frame (:func:`restore_windows`);
    ~0.8 ms per window, 41 ms for the 49 windows of the ``star1000`` field at 10 deg/s roll.
  * ``"tiles"``: the whole frame in overlapping tiles, each with the PSF at its centre,
    blended with a tent partition of unity (no seams); seconds per 1024^2 frame because the
    tile spacing must stay ~16 px for roll (the trail changes by ``omega_z T`` px per px of
    position). It restores faint stars that no detection pass saw; windows do not.

The engine (kernels, Wiener, Richardson-Lucy, tiles) is processing/restoration/_deconvolve.py, the
windows
processing/restoration/_windowed.py.
"""

from __future__ import annotations

import numpy as np

from .._filters import check_image
from ._deconvolve import (
    APODIZE,
    RESTORERS,
    SPATIAL,
    WienerFilter,
    as_kernel,
    auto_tile_px,
    check_fits,
    diff_noise_sigma,
    restore_frame,
    tiled,
)
from ._motion_psf import MotionBlur
from ._windowed import WindowRestore, restore_windows

__all__ = ["WienerFilter", "WindowRestore", "restore", "restore_windows"]


def restore(
    image,
    psf_or_motion,
    method: str = "wiener",
    *,
    balance: float | None = None,
    noise_sigma: float | None = None,
    apodize: str = "tukey",
    taper_px: int | None = None,
    tile_px: int | None = None,
    spatial: str = "windows",
    positions_px=None,
    max_iter: int = 50,
    tol: float = 1e-4,
    workers: int | None = None,
) -> np.ndarray:
    """Deconvolve a motion-blurred star image.

    Parameters
    ----------
    image : array_like, shape (H, W)
        The blurred frame (any real dtype; DN or electrons). Must be finite.
    psf_or_motion : ndarray, MotionPSF or MotionBlur
        An array or :class:`MotionPSF`: one PSF for the whole frame (an array's origin is its
        centre pixel ``(kh // 2, kw // 2)``; a MotionPSF's is ``origin_rc``).
        A :class:`MotionBlur`: spatially varying blur, restored per star window or in
        overlapping tiles (``spatial``).
    method : {'richardson_lucy', 'wiener'}
        'wiener': Eq. 13. 'richardson_lucy': the iterative baseline.
    balance : float, optional
        Wiener constant a of Eq. 13 (> 0). Default: estimated from the noise (Notes).
    noise_sigma : float, optional
        Per-pixel noise sigma in image units; default :func:`diff_noise_sigma`.
    apodize : {'none', 'pad', 'tukey'}
        Edge treatment before the DFT (the paper's "optimal window", Sec. 4.2, step 2).
        'tukey' (default): after subtracting the median level, multiply by a separable
        Tukey-type window: weight 1 everywhere except sin^2 ramps at the borders as wide as the
        blur (``taper_px``, default the kernel extent + 2 px). 'pad': reflect-pad by the blur
        extent and taper only the padding (edge stars keep full weight; larger FFT).
        'none': plain periodic DFT (edge ringing).
    taper_px : int, optional
        Width of the border ramps.
    spatial : {'windows', 'tiles'}
        For a MotionBlur: 'windows' (default) restores each candidate trail in its own window
        with its own PSF (:func:`restore_windows`; fast; the frame outside the windows is
        returned unchanged); 'tiles' restores the whole frame in overlapping tiles (slow,
        seconds per 1024^2 frame, but it also restores stars no candidate pass found).
    positions_px : array_like, shape (n, 2), optional
        For a MotionBlur with ``spatial='windows'`` (required there): the trails' light
        centres (x, y) in px, e.g. :func:`~starbench.processing.find_candidates` (restoration
        runs no detection itself).
    tile_px : int, optional
        For a MotionBlur with ``spatial="tiles"``: spacing of the tile centres in pixels
        (>= 8); each tile restores a
        window of ``2 tile_px`` plus a margin of the longest local blur on each side. Default:
        the spacing over which the local trail changes by 0.5 px (``0.5 / g`` with g the
        change of the trail's end offset per pixel of position, ``omega_z T`` for roll),
        clipped to [16, 64] px.
    max_iter, tol : int, float
        Richardson-Lucy: at most ``max_iter`` iterations; stop earlier when the residual
        variance reaches ``noise_sigma**2`` (discrepancy principle) or the relative change of
        the estimate falls below ``tol``.
    workers : int, optional
        Threads for scipy.fft.

    Returns
    -------
    ndarray, float32, shape (H, W)
        The restored frame, in the input's units and background level. A star appears at its
        position at the PSF's anchor time (exposure start for the paper's Eq. 12 convention).

    Notes
    -----
    Wiener (Eq. 13): ``F = H* G / (|H|^2 + a)``. The default a is the noise-to-signal power
    ratio at low spatial frequencies, both taken from the frame: ``a = sigma^2 / S0`` with
    ``sigma`` the per-pixel noise and ``S0`` the mean of ``(|G(u)|^2 / N - sigma^2) / |H(u)|^2``
    over frequencies ``0 < |u| <= 0.1`` cycles/px where ``|H|^2 >= 0.5`` (the signal power
    density of the star field before blurring). It is rounded to two significant digits so
    consecutive frames reuse the cached filter, and clipped to
    [``BALANCE_MIN``, ``BALANCE_MAX``] (noiseless frame -> nearly the inverse filter).
    A constant a is the paper's choice; it under-regularises high frequencies where the star
    spectrum falls, so sweep it (with the detection threshold) for a given noise level.

    Edge apodisation departs from the paper's full-frame window: a Hann-like "optimal" window
    over the whole frame would scale every star's flux by its position; the Tukey-type border
    taper leaves the interior untouched and only suppresses the wrap-around step where a
    trail is cut by the frame edge anyway.

    Tiles (spatially varying blur): tile centres lie on a grid of spacing ``s = tile_px``;
    tile k's weight is the tent ``max(0, 1 - d / s)`` along each axis (d = distance to its
    centre). The tents sum to exactly 1 (a partition of unity: a flat frame stays flat, no
    seams), and the blend is a bilinear interpolation between the tiles' restorations, so
    for a blur that varies linearly over the field (roll) the position errors of neighbouring
    tiles (each restores with the PSF at its centre) cancel to first order; smooth cos^2
    weights would not cancel them. Each tile is apodised over its margin, which the blend
    gives zero weight, so tile borders never reach the output.
    """
    RESTORERS.lookup(method)
    if apodize not in APODIZE:
        msg = f"apodize only takes values from: {sorted(APODIZE)}, got {apodize!r}"
        raise ValueError(msg)
    if balance is not None and not (np.isfinite(balance) and balance > 0):
        msg = f"balance must be > 0, got {balance!r}"
        raise ValueError(msg)
    if noise_sigma is not None and not (np.isfinite(noise_sigma) and noise_sigma >= 0):
        msg = f"noise_sigma must be >= 0 (image units), got {noise_sigma!r}"
        raise ValueError(msg)
    if not (int(max_iter) == max_iter and max_iter >= 1):
        msg = f"max_iter must be an integer >= 1, got {max_iter!r}"
        raise ValueError(msg)
    img = check_image(image)
    sigma = diff_noise_sigma(img) if noise_sigma is None else float(noise_sigma)
    rl_opts = {"max_iter": int(max_iter), "tol": float(tol)}
    if spatial not in SPATIAL:
        msg = f"spatial only takes values from: {sorted(SPATIAL)}, got {spatial!r}"
        raise ValueError(msg)
    if isinstance(psf_or_motion, MotionBlur) and spatial == "windows":
        res = restore_windows(img, psf_or_motion, positions_px, method, balance=balance,
                              noise_sigma=sigma, max_iter=int(max_iter), tol=float(tol),
                              workers=workers)
        return res.image
    if isinstance(psf_or_motion, MotionBlur):
        if tile_px is None:
            tile_px = auto_tile_px(psf_or_motion, img.shape)
        if not (int(tile_px) == tile_px and tile_px >= 8):
            msg = f"tile_px must be an integer >= 8 px, got {tile_px!r}"
            raise ValueError(msg)
        return tiled(img, psf_or_motion, method, tile_px=tile_px, balance=balance, sigma=sigma,
                      apodize=apodize, workers=workers, rl_opts=rl_opts)
    kern = as_kernel(psf_or_motion)
    check_fits(kern, img.shape)
    out = restore_frame(img, kern, method, balance=balance, sigma=sigma, apodize=apodize,
                         taper_px=taper_px, workers=workers, rl_opts=rl_opts)
    return np.ascontiguousarray(out)

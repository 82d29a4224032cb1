"""Window restoration: each star restored in its own window with the exact local motion PSF
of that star (:func:`restore_windows`), for spatially varying blur (roll) and rolling
read-out. It restores where it is told (``positions_px``, from the candidate pass in
processing/detection/_candidates.py) and detects nothing itself."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import scipy.fft as sfft

from .._filters import check_image, gauss_taps, smooth_sep
from ._deconvolve import RESTORERS, as_kernel, diff_noise_sigma, rl_frame, wiener_frame
from ._motion_psf import MotionBlur

__all__ = ["HALO_PX", "WindowRestore", "restore_windows"]

#: pixels added around a trail's footprint (4 sigma of a 1 px optical PSF + centroid slack)
HALO_PX = 5


@dataclass(frozen=True, eq=False)
class WindowRestore:
    """Result of :func:`restore_windows`.

    Attributes
    ----------
    image : ndarray, float32 (H, W)
        The input frame with every window's interior replaced by its restoration.
    rms : ndarray, float32 (H, W)
        Per-pixel noise rms of ``image``: the input ``noise_sigma`` outside the windows, the
        propagated (Wiener: ``sigma sqrt(mean |W|^2)``) or measured (Richardson-Lucy: MAD)
        rms inside.
    smoothed_rms : ndarray, float32 (H, W)
        Noise rms after a Gaussian of ``filter_sigma_px`` (the detection filter) inside the
        windows, NaN outside (the caller knows the input frame's smoothed noise).
    mask : ndarray of bool (H, W)
        Pixels taken from a window.
    windows : pandas.DataFrame
        One row per window: anchor position estimate ``x_anchor_px, y_anchor_px``, interior
        bounds ``x0, x1, y0, y1`` (half-open), ``length_px``, ``balance`` (NaN for RL),
        ``noise_gain`` (rms out / rms in).
    """

    image: np.ndarray
    rms: np.ndarray
    smoothed_rms: np.ndarray
    mask: np.ndarray
    windows: object


def _image_velocity_px_s(blur: MotionBlur, x, y) -> np.ndarray:
    """(n, 2) image velocity (px/s) at pixel positions (x, y) for the blur's angular rate."""
    omega = np.asarray(blur.omega_rad_s, dtype=float)
    f = float(blur.focal_length_px)
    cx, cy = blur.principal_point_px
    v = np.stack([(np.asarray(x, float) - cx) / f, (np.asarray(y, float) - cy) / f,
                  np.ones(np.size(x))], axis=1)
    dv = -np.cross(omega[None, :], v)
    return f * (dv[:, :2] - v[:, :2] * dv[:, 2:3])


def _reflect_index(idx: np.ndarray, n: int) -> np.ndarray:
    """Indices reflected at the frame edges (``numpy.pad`` mode 'symmetric')."""
    m = np.mod(idx, 2 * n)
    return np.where(m >= n, 2 * n - 1 - m, m)


def _rfft_mean(power: np.ndarray, nx: int) -> float:
    """Mean over the full 2-D spectrum of a quantity given on the rfft half-plane."""
    wcol = np.full(power.shape[1], 2.0)
    wcol[0] = 1.0
    if nx % 2 == 0:
        wcol[-1] = 1.0
    return float(np.sum(power * wcol[None, :]) / (power.shape[0] * nx))


@lru_cache(maxsize=256)
def gauss_power(sigma_px: float, shape) -> np.ndarray:
    """|G(u)|^2 of the separable detection Gaussian on an rfft2 grid of ``shape`` (cached
    per (sigma, shape): read-only)."""
    taps = gauss_taps(sigma_px)
    ny, nx = shape
    gy = np.abs(np.fft.fft(taps, n=max(ny, taps.size))[:ny]) ** 2 if ny >= taps.size else None
    gx = np.abs(np.fft.rfft(taps, n=max(nx, taps.size))) ** 2 if nx >= taps.size else None
    if gy is None or gx is None:  # window smaller than the taps: no reduction assumed
        power = np.ones((ny, nx // 2 + 1))
    else:
        power = gy[:, None] * gx[None, : nx // 2 + 1]
    power.flags.writeable = False
    return power


def restore_windows(
    image,
    blur: MotionBlur,
    positions_px,
    method: str = "wiener",
    *,
    balance: float | None = None,
    noise_sigma: float | None = None,
    filter_sigma_px: float = 1.0,
    halo_px: int = HALO_PX,
    max_iter: int = 50,
    tol: float = 1e-4,
    workers: int | None = None,
) -> WindowRestore:
    """Restore a spatially varying blur star by star, each in its own window.

    Parameters
    ----------
    image : array_like, shape (H, W)
        The blurred frame.
    blur : MotionBlur
        The sensor's motion; each window uses ``blur.psf_at`` at its own star (exact track).
    positions_px : array_like, shape (n, 2)
        Light centres (x, y) of the blurred trails, e.g. a detection pass's barycentres
        (:func:`~starbench.processing.find_candidates`). Required: restoration runs no
        detection itself.
    method : {'wiener', 'richardson_lucy'}
    balance : float, optional
        Wiener constant a for every window; default per window, the noise-to-signal power ratio
        of that window (``restore`` Notes), i.e. Eq. 13's a from the star's local SNR.
    noise_sigma : float, optional
        Per-pixel input noise rms (image units); default the robust difference estimate.
    filter_sigma_px : float
        The detection filter whose output noise ``smoothed_rms`` describes (0 = none).
    halo_px : int
        Pixels kept around each trail's footprint.

    Returns
    -------
    WindowRestore

    Notes
    -----
    For each candidate at light centre c, the anchor position is estimated from the local
    image velocity v (c is the trail's mid-exposure point): ``p = c + v (t_anchor - T/2)``,
    and the window uses ``blur.psf_at(p)``, the exact Eq. 8 track of a star at p (so the
    local Eq. 10/12 trail is right for *this* star, not for a tile centre). The window's
    interior is the kernel's footprint around p grown by ``halo_px``; around it a pad as wide
    as the kernel (so the restored light does not wrap around) is tapered with the same
    Tukey-type ramps as the whole-frame restore (the paper's "optimal window", Sec. 4.2),
    with the frame mirrored where the pad leaves the frame. The FFT size is rounded up to a
    fast length. Interiors are composed back into the frame; where two overlap, each pixel
    goes to the window whose trail segment is closest (no seams inside a trail). Outside all
    windows the frame is left as it was.
    """
    import pandas as pd

    img = check_image(image).astype(np.float32, copy=False)
    h, w = img.shape
    sigma = diff_noise_sigma(img) if noise_sigma is None else float(noise_sigma)
    RESTORERS.lookup(method)
    if positions_px is None:
        msg = ("positions_px is required: restoration runs no detection of its own; pass the "
               "trails' light centres, e.g. starbench.processing.find_candidates(image)")
        raise ValueError(msg)
    pos = np.asarray(positions_px, float).reshape(-1, 2) if np.size(positions_px) else \
        np.zeros((0, 2))
    if pos.size and (pos.ndim != 2 or pos.shape[1] != 2 or not np.all(np.isfinite(pos))):
        msg = f"positions_px must be a finite (n, 2) array of (x, y) px, got shape {pos.shape}"
        raise ValueError(msg)
    out = img.copy()
    rms = np.full((h, w), np.float32(sigma))
    srms = np.full((h, w), np.nan, dtype=np.float32)
    best = np.full((h, w), np.inf, dtype=np.float32)
    rows_out = []
    t_mid = 0.5 * blur.exposure_s
    t_anchor = {"start": 0.0, "mid": t_mid, "end": blur.exposure_s}[blur.anchor]
    vel = _image_velocity_px_s(blur, pos[:, 0], pos[:, 1]) if len(pos) else np.zeros((0, 2))
    # rolling read-out: each star's own window lasts T / (1 - (d t_row/dy) v_y) (the row
    # under a star moving with the read-out closes later), so its anchor is that far along
    rate = blur.row_rate_s_px
    dur = blur.exposure_s / (1.0 - rate * vel[:, 1]) if rate else None
    for k in range(len(pos)):
        if dur is None:
            px, py = pos[k] + vel[k] * (t_anchor - t_mid)
        else:
            px, py = pos[k] + vel[k] * ((t_anchor - t_mid) / blur.exposure_s * dur[k])
        try:
            psf = blur.psf_at(float(px), float(py))
        except ValueError:
            continue  # the track leaves the visible hemisphere: nothing to restore
        kern = as_kernel(psf)
        kh, kw = kern.kernel.shape
        ar, ac = int(round(py)), int(round(px))
        oy, ox = kern.origin_rc
        y0, y1 = ar - oy - halo_px, ar - oy + kh + halo_px
        x0, x1 = ac - ox - halo_px, ac - ox + kw + halo_px
        iy0, iy1, ix0, ix1 = max(y0, 0), min(y1, h), max(x0, 0), min(x1, w)
        if iy0 >= iy1 or ix0 >= ix1:
            continue
        pad = max(kh, kw) + 2
        ny = sfft.next_fast_len(y1 - y0 + 2 * pad, real=True)
        nx = sfft.next_fast_len(x1 - x0 + 2 * pad, real=True)
        wy0, wx0 = y0 - pad, x0 - pad
        sub = img[np.ix_(_reflect_index(np.arange(wy0, wy0 + ny), h),
                         _reflect_index(np.arange(wx0, wx0 + nx), w))]
        if method == "wiener":
            rest, wf = wiener_frame(sub, kern, balance=balance, sigma=sigma, apodize="tukey",
                                     taper_px=pad, workers=workers)
            a, filt = wf.balance, wf.filter
            p2 = filt.real.astype(float) ** 2 + filt.imag.astype(float) ** 2
            gain = np.sqrt(_rfft_mean(p2, nx))
            sgain = (np.sqrt(_rfft_mean(p2 * gauss_power(float(filter_sigma_px), (ny, nx)), nx))
                     if filter_sigma_px > 0 else gain)
            r_pix, r_s = sigma * gain, sigma * sgain
        else:
            rest, _ = rl_frame(sub, kern, sigma=sigma, apodize="tukey", taper_px=pad,
                                workers=workers, max_iter=max_iter, tol=tol)
            a = float("nan")
            core = rest[iy0 - wy0:iy1 - wy0, ix0 - wx0:ix1 - wx0]
            r_pix = 1.4826 * float(np.median(np.abs(core - np.median(core))))
            if filter_sigma_px > 0:
                sm = smooth_sep(np.ascontiguousarray(rest, np.float32),
                                 gauss_taps(filter_sigma_px))[iy0 - wy0:iy1 - wy0,
                                                                ix0 - wx0:ix1 - wx0]
                r_s = 1.4826 * float(np.median(np.abs(sm - np.median(sm))))
            else:
                r_s = r_pix
            if not (r_pix > 0 and r_s > 0):
                # a flat estimate (the discrepancy rule stopped at once): no structure to detect
                r_pix = r_s = float("inf")
            gain = r_pix / sigma if sigma > 0 else float("nan")
        # assign interior pixels to the closest trail segment (start -> end of this star)
        sx, sy = px + psf.start_offset_px[0], py + psf.start_offset_px[1]
        ex, ey = px + psf.end_offset_px[0], py + psf.end_offset_px[1]
        yy = np.arange(iy0, iy1, dtype=np.float32)[:, None]
        xx = np.arange(ix0, ix1, dtype=np.float32)[None, :]
        dx, dy = ex - sx, ey - sy
        seg2 = dx * dx + dy * dy
        tpar = np.clip(((xx - sx) * dx + (yy - sy) * dy) / seg2, 0, 1) if seg2 > 0 else 0.0
        dist = np.hypot(xx - (sx + tpar * dx), yy - (sy + tpar * dy)).astype(np.float32)
        sl = (slice(iy0, iy1), slice(ix0, ix1))
        take = dist < best[sl]
        core = rest[iy0 - wy0:iy1 - wy0, ix0 - wx0:ix1 - wx0]
        out[sl][take] = core[take]
        rms[sl][take] = r_pix
        srms[sl][take] = r_s
        best[sl][take] = dist[take]
        rows_out.append({"x_anchor_px": px, "y_anchor_px": py, "x0": ix0, "x1": ix1, "y0": iy0,
                         "y1": iy1, "length_px": psf.length_px, "balance": a,
                         "noise_gain": gain})
    cols = ["x_anchor_px", "y_anchor_px", "x0", "x1", "y0", "y1", "length_px", "balance",
            "noise_gain"]
    windows = pd.DataFrame(rows_out, columns=cols)
    return WindowRestore(image=out, rms=rms, smoothed_rms=srms, mask=np.isfinite(best),
                         windows=windows)

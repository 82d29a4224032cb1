"""Star detection on real or simulated frames: local background mesh, threshold, components.

The pipeline follows SExtractor/sep in outline (Bertin & Arnouts 1996), written for
star-tracker frames with no scene attached:

1. background mesh: the frame is cut into ``mesh_px`` boxes; in each, the level and rms are
   the sigma-clipped median and standard deviation (saturated pixels and their surroundings
   masked); boxes with too few valid pixels take their nearest valid neighbour; the mesh is
   median-filtered (``filter_size`` boxes) against stars and blobs, and interpolated to every
   pixel with a bicubic spline (extended over the outer half boxes).
2. the background-subtracted frame is smoothed with a Gaussian of ``filter_sigma_px`` (a
   matched filter for the defocused star) and thresholded at ``threshold_sigma`` times the
   local rms of the smoothed noise.
3. 8-connected components (``scipy.ndimage.label``); the area limits default to
   ``min_area_px`` and no upper limit, so long trails pass (tetra3's fixed ``max_area`` rejected
   them: esa/tetra3 issues 11 and 13).
4. rejection: hot pixels (a single-pixel spike: the mean of its 8 neighbours below
   ``hot_pixel_ratio`` times its peak; a PSF of sigma >= 0.5 px has >= 0.14), saturated or
   not: a stuck pixel at the ADC's top is as sharp as any other, while a saturated star's
   neighbours are bright too; and large saturated blobs (the paper's Fig. 6 "singularity
   spot", discarded as in its Fig. 7).

An integer frame's saturation level is read from its histogram
(:func:`saturation_from_histogram`: a pile-up at the top value), never assumed from the dtype:
an 8-bit or a full-range 16-bit copy of a 10-bit frame has its ~25 stuck hot pixels at 255 or
65535, and a frame that does not reach the dtype's top is not saturated.
"""

from __future__ import annotations

import warnings
from functools import lru_cache

import numba
import numpy as np
import pandas as pd
from scipy import ndimage
from scipy.interpolate import make_interp_spline

from .._filters import check_image, fixed_order_matmul, gauss_taps, smooth_sep
from ._quickdetect import (  # the numpy-only pieces, shared with solve_image's detector
    BLOB_AREA_PX,
    HOT_PIXEL_RATIO,
    Background,
    mesh_buffer,
    mesh_centres,
    mesh_good,
    saturation_from_histogram,
    smoothed_noise_gain,
    upper_rms,
)

__all__ = ["BLOB_AREA_PX", "HOT_PIXEL_RATIO", "Background", "NoStarsFoundWarning",
           "background_mesh", "detect", "saturation_from_histogram", "smoothed_noise_gain",
           "upper_rms"]

DETECTION_COLUMNS = [
    "x", "y", "x_peak", "y_peak", "peak", "flux", "area_px", "x_min", "x_max", "y_min",
    "y_max", "background", "rms", "snr", "sharpness", "saturated",
]


class NoStarsFoundWarning(UserWarning):
    """No source passed the detection threshold and the rejection rules."""


def as_float(image) -> tuple[np.ndarray, float | None]:
    """float32 copy-free view where possible, and an integer image's saturation level from its
    histogram (:func:`saturation_from_histogram`; None for float images)."""
    arr = check_image(image)
    if arr.dtype == np.bool_:
        msg = "image must be a numeric array, got dtype bool"
        raise ValueError(msg)
    sat = saturation_from_histogram(arr) if np.issubdtype(arr.dtype, np.integer) else None
    return arr.astype(np.float32, copy=False), sat


def background_mesh(
    image,
    *,
    mesh_px: int = 64,
    filter_size: int = 3,
    clip_sigma: float = 3.0,
    n_iter: int = 3,
    mask=None,
) -> Background:
    """Local background level and rms from a sigma-clipped mesh (see the module notes).

    Parameters
    ----------
    image : array_like, shape (H, W)
    mesh_px : int
        Box size in pixels (>= 8); larger than a trail, smaller than the background's scale.
    filter_size : int
        Median filter over the mesh, in boxes (1 = none).
    clip_sigma, n_iter : float, int
        Sigma clipping of each box.
    mask : array_like of bool, optional
        Pixels to ignore (True = masked).

    Returns
    -------
    Background
    """
    img, _ = as_float(image)
    h, w = img.shape
    buf, m, step = mesh_buffer(img, mesh_px, mask)
    level, rms, valid_frac = _box_stats(buf, m, step, float(clip_sigma), int(n_iter), h, w)
    level, rms, good = mesh_good(level, rms, valid_frac, buf.shape[0] // m, buf.shape[1] // m)
    if not good.all():
        idx = ndimage.distance_transform_edt(~good, return_distances=False, return_indices=True)
        level = level[tuple(idx)]
        rms = rms[tuple(idx)]
    if filter_size > 1:
        level = _median_filter_odd(level, int(filter_size))
        rms = _median_filter_odd(rms, int(filter_size))
    yc, xc = mesh_centres(m, h, w)
    level_map = _interp(level, yc, xc, h, w)
    rms_map = _interp(rms, yc, xc, h, w)
    np.maximum(rms_map, np.float32(max(float(np.median(rms)) * 1e-3, 1e-12)), out=rms_map)
    return Background(level=level_map, rms=rms_map, global_rms=float(np.median(rms)))


@numba.njit(cache=True, nogil=True)
def _box_stats(buf, m, step, clip_sigma, n_iter, h, w):  # pragma: no cover - compiled
    """Sigma-clipped median and std of each m x m box; valid fraction of its in-frame pixels."""
    ny, nx = buf.shape[0] // m, buf.shape[1] // m
    level = np.full(ny * nx, np.nan)
    rms = np.full(ny * nx, np.nan)
    frac = np.zeros(ny * nx)
    tmp = np.empty(((m + step - 1) // step) ** 2)
    for by in range(ny):
        for bx in range(nx):
            k = 0
            total = 0
            for i in range(by * m, min((by + 1) * m, h), step):
                for j in range(bx * m, min((bx + 1) * m, w), step):
                    v = buf[i, j]
                    total += 1
                    if np.isfinite(v):
                        tmp[k] = v
                        k += 1
            b = by * nx + bx
            frac[b] = k / max(total, 1)
            if k < 3:
                continue
            vals = np.sort(tmp[:k])
            csum = np.zeros(k + 1)
            csq = np.zeros(k + 1)
            for q in range(k):
                csum[q + 1] = csum[q] + vals[q]
                csq[q + 1] = csq[q] + vals[q] * vals[q]
            lo, hi = 0, k  # the clipped sample is vals[lo:hi] (sorted)
            for _ in range(n_iter + 1):
                cnt = hi - lo
                half = cnt // 2
                med = vals[lo + half] if cnt % 2 else 0.5 * (vals[lo + half - 1] + vals[lo + half])
                mean = (csum[hi] - csum[lo]) / cnt
                var = max((csq[hi] - csq[lo]) / cnt - mean * mean, 0.0)
                level[b] = med
                rms[b] = np.sqrt(var)
                if _ == n_iter:
                    break
                cut = clip_sigma * np.sqrt(var)
                nlo = np.searchsorted(vals, med - cut, side="left")
                nhi = np.searchsorted(vals, med + cut, side="right")
                if nhi - nlo < 3 or (nlo == lo and nhi == hi):
                    break
                lo, hi = nlo, nhi
    return level, rms, frac


@numba.njit(cache=True, nogil=True)
def _component_stats(labels, data, n):  # pragma: no cover - compiled
    """One pass: area, flux, positive-weight sums, peak and bounding box per label."""
    area = np.zeros(n + 1, np.int64)
    flux = np.zeros(n + 1)
    wsum = np.zeros(n + 1)
    wx = np.zeros(n + 1)
    wy = np.zeros(n + 1)
    peak = np.full(n + 1, -np.inf)
    py = np.zeros(n + 1, np.int64)
    px = np.zeros(n + 1, np.int64)
    y0 = np.full(n + 1, labels.shape[0], np.int64)
    y1 = np.full(n + 1, -1, np.int64)
    x0 = np.full(n + 1, labels.shape[1], np.int64)
    x1 = np.full(n + 1, -1, np.int64)
    for i in range(labels.shape[0]):
        for j in range(labels.shape[1]):
            lab = labels[i, j]
            if lab == 0:
                continue
            v = data[i, j]
            area[lab] += 1
            flux[lab] += v
            if v > 0:
                wsum[lab] += v
                wx[lab] += v * j
                wy[lab] += v * i
            if v > peak[lab]:
                peak[lab] = v
                py[lab] = i
                px[lab] = j
            y0[lab] = min(y0[lab], i)
            y1[lab] = max(y1[lab], i)
            x0[lab] = min(x0[lab], j)
            x1[lab] = max(x1[lab], j)
    return area, flux, wsum, wx, wy, peak, py, px, y0, y1, x0, x1


def _median_filter_odd(values: np.ndarray, size: int) -> np.ndarray:
    """Median filter with point-symmetric (odd) edge extension: a linear ramp stays exact.

    Nearest-value padding would bias the edge boxes of a 2-D gradient by a box step.
    """
    r = size // 2
    py, px = min(r, values.shape[0] - 1), min(r, values.shape[1] - 1)
    padded = np.pad(values, ((py, py), (px, px)), mode="reflect", reflect_type="odd")
    out = ndimage.median_filter(padded, size=(min(size, 2 * py + 1), min(size, 2 * px + 1)))
    return out[py:py + values.shape[0], px:px + values.shape[1]]


def _interp_matrix(centres: np.ndarray, n: int) -> np.ndarray:
    """(n, len(centres)) matrix of an interpolating cubic spline.

    Beyond the outer box centres (half a box) the end polynomials are extended, so a
    gradient continues to the frame edge instead of flattening.
    """
    k = min(3, len(centres) - 1)
    if k == 0:
        return np.ones((n, 1))
    basis = make_interp_spline(centres, np.eye(len(centres)), k=k)
    return basis(np.arange(n, dtype=float), extrapolate=True)


def _interp(values: np.ndarray, yc, xc, h, w) -> np.ndarray:
    """Separable bicubic spline interpolation of the mesh to every pixel: By @ V @ Bx^T
    (fixed-order sums: the same bits for any BLAS thread count)."""
    by = _interp_matrix32(tuple(np.asarray(yc, float).tolist()), int(h))
    bx = _interp_matrix32(tuple(np.asarray(xc, float).tolist()), int(w))
    return fixed_order_matmul(fixed_order_matmul(by, values.astype(np.float32)), bx.T)


@lru_cache(maxsize=8)
def _interp_matrix32(centres: tuple, n: int) -> np.ndarray:
    """:func:`_interp_matrix` as float32, kept for the next frame of the same mesh (read
    only)."""
    out = _interp_matrix(np.array(centres, float), n).astype(np.float32)
    out.flags.writeable = False
    return out


#: the 8 neighbours (row, column offsets) of a peak, in the order their values are summed
_RING_DY = np.array([-1, -1, -1, 0, 0, 1, 1, 1])
_RING_DX = np.array([-1, 0, 1, -1, 1, -1, 0, 1])


def empty_detections() -> pd.DataFrame:
    return pd.DataFrame({c: pd.Series(dtype=float) for c in DETECTION_COLUMNS}).astype(
        {"x_peak": int, "y_peak": int, "area_px": int, "x_min": int, "x_max": int,
         "y_min": int, "y_max": int, "saturated": bool})


def detect(
    image,
    *,
    threshold_sigma: float = 5.0,
    filter_sigma_px: float = 1.0,
    min_area_px: int = 5,
    max_area_px: int | None = None,
    mesh_px: int = 64,
    background: Background | None = None,
    saturation_level: float | None = None,
    hot_pixel_ratio: float = HOT_PIXEL_RATIO,
    blob_area_px: int | None = BLOB_AREA_PX,
    mask=None,
) -> pd.DataFrame:
    """Detect stars (and trails) in a frame.

    Parameters
    ----------
    image : array_like, shape (H, W)
        Frame in DN or electrons; float or integer (uint8, uint16, ...). Must be finite.
    threshold_sigma : float
        Detection threshold in units of the local rms of the *smoothed* noise (> 0).
    filter_sigma_px : float
        Sigma of the Gaussian detection filter (0 = none).
    min_area_px, max_area_px : int
        Accepted component areas (pixels above threshold); ``max_area_px=None`` keeps trails of
        any length.
    mesh_px : int
        Background box size (:func:`background_mesh`); ignored when ``background`` is given.
    background : Background, optional
        A precomputed background.
    saturation_level : float, optional
        Pixel value at or above which a pixel is saturated. Default: for integer frames the
        top value when the histogram piles up there (:func:`saturation_from_histogram`);
        none for float frames.
    hot_pixel_ratio : float
        A component whose peak pixel's 8-neighbour mean is below ``hot_pixel_ratio * peak`` is a
        hot pixel and dropped, saturated or not (0 = keep all).
    blob_area_px : int, optional
        Saturated components larger than this are dropped as blobs (None = keep).
    mask : array_like of bool, optional
        Pixels to ignore.

    Returns
    -------
    pandas.DataFrame
        One row per detection: ``x, y`` (isophotal barycentre, px), ``x_peak, y_peak`` (int),
        ``peak, flux`` (background-subtracted, image units), ``area_px``, bounding box
        ``x_min .. y_max`` (inclusive), local ``background`` and ``rms`` at the peak, ``snr``
        (flux / (rms sqrt(area))), ``sharpness`` (8-neighbour mean / peak), ``saturated``.
        Empty, with a :class:`NoStarsFoundWarning`, when nothing is found.
    """
    img, sat_default = as_float(image)
    for name, val in (("threshold_sigma", threshold_sigma),):
        if not (np.isfinite(val) and val > 0):
            msg = f"{name} must be > 0, got {val!r}"
            raise ValueError(msg)
    if not (np.isfinite(filter_sigma_px) and filter_sigma_px >= 0):
        msg = f"filter_sigma_px must be >= 0 px, got {filter_sigma_px!r}"
        raise ValueError(msg)
    if not (int(min_area_px) == min_area_px and min_area_px >= 1):
        msg = f"min_area_px must be an integer >= 1, got {min_area_px!r}"
        raise ValueError(msg)
    if max_area_px is not None and not max_area_px >= min_area_px:
        msg = f"max_area_px must be >= min_area_px ({min_area_px}), got {max_area_px!r}"
        raise ValueError(msg)
    if not (0 <= hot_pixel_ratio < 1):
        msg = f"hot_pixel_ratio must be within 0 <= ratio < 1, got {hot_pixel_ratio!r}"
        raise ValueError(msg)
    sat = sat_default if saturation_level is None else float(saturation_level)
    h, w = img.shape
    user_mask = None if mask is None else np.asarray(mask, dtype=bool)
    if user_mask is not None and user_mask.shape != img.shape:
        msg = f"mask must have the image's shape {img.shape}, got {user_mask.shape}"
        raise ValueError(msg)
    satmask = None
    if sat is not None:
        satmask = img >= sat
        if not satmask.any():
            satmask = None
    if background is None:
        bmask = user_mask
        if satmask is not None:
            grown = ndimage.binary_dilation(satmask, iterations=8)
            bmask = grown if bmask is None else (bmask | grown)
        background = background_mesh(img, mesh_px=min(mesh_px, max(8, min(h, w))), mask=bmask)
    elif background.level.shape != img.shape:
        msg = (f"background maps must have the image's shape {img.shape}, "
               f"got {background.level.shape}")
        raise ValueError(msg)
    if background.smoothed_rms is not None and background.smoothed_rms.shape != img.shape:
        msg = (f"background.smoothed_rms must have the image's shape {img.shape}, "
               f"got {background.smoothed_rms.shape}")
        raise ValueError(msg)

    cols = detect_core(img, background, threshold_sigma=threshold_sigma,
                        filter_sigma_px=filter_sigma_px, min_area_px=min_area_px,
                        max_area_px=max_area_px, satmask=satmask, user_mask=user_mask,
                        hot_pixel_ratio=hot_pixel_ratio, blob_area_px=blob_area_px)
    if cols is None:
        return _no_stars(threshold_sigma)
    return pd.DataFrame(cols).sort_values("flux", ascending=False, ignore_index=True)


def detect_core(img, background: Background, *, threshold_sigma, filter_sigma_px, min_area_px,
                 max_area_px, satmask, user_mask, hot_pixel_ratio, blob_area_px):
    """:func:`detect` after its checks: the detection columns as arrays (unsorted), or None
    when nothing is found."""
    h, w = img.shape
    data = img - background.level
    if filter_sigma_px > 0:
        taps = gauss_taps(float(filter_sigma_px))
        smooth = smooth_sep(np.ascontiguousarray(data, dtype=np.float32), taps)
    else:
        smooth = data
    if background.smoothed_rms is not None:
        above = smooth > threshold_sigma * background.smoothed_rms
    else:
        white = float(np.sum(taps**2)) if filter_sigma_px > 0 else 1.0
        gain = smoothed_noise_gain(smooth, background.rms, white)
        above = smooth > (threshold_sigma * gain) * background.rms
    if user_mask is not None:
        above &= ~user_mask
    labels, n = ndimage.label(above, structure=np.ones((3, 3), bool))
    if n == 0:
        return None
    area, flux, wsum, wx, wy, peak, py, px, y_min, y_max, x_min, x_max = (
        a[1:] for a in _component_stats(labels, data, n))
    keep = area >= min_area_px
    if max_area_px is not None:
        keep &= area <= max_area_px
    # 8-neighbour mean around the peak (edge pixels replicate: clamped indices)
    ring = data[np.clip(py[:, None] + _RING_DY, 0, h - 1),
                np.clip(px[:, None] + _RING_DX, 0, w - 1)]
    neigh = np.zeros(n, np.float64)
    for q in range(_RING_DY.size):
        neigh += ring[:, q]
    sharp = (neigh / 8.0) / np.where(peak > 0, peak, np.inf)
    is_sat = np.zeros(n, bool)
    if satmask is not None:
        is_sat = np.bincount(labels[satmask], minlength=n + 1)[1:] > 0
    if hot_pixel_ratio > 0:
        keep &= ~(sharp < hot_pixel_ratio)
    if blob_area_px is not None:
        keep &= ~(is_sat & (area > blob_area_px))
    if not keep.any():
        return None
    good = wsum > 0
    cx = np.where(good, wx / np.where(good, wsum, 1.0), px)
    cy = np.where(good, wy / np.where(good, wsum, 1.0), py)
    k = keep
    pyk, pxk = py[k], px[k]
    rms = background.rms[pyk, pxk].astype(float)
    return {
        "x": cx[k], "y": cy[k], "x_peak": pxk, "y_peak": pyk, "peak": peak[k],
        "flux": flux[k], "area_px": area[k], "x_min": x_min[k], "x_max": x_max[k],
        "y_min": y_min[k], "y_max": y_max[k],
        "background": background.level[pyk, pxk].astype(float), "rms": rms,
        "snr": flux[k] / (rms * np.sqrt(area[k])), "sharpness": sharp[k],
        "saturated": is_sat[k],
    }


def _no_stars(threshold_sigma: float) -> pd.DataFrame:
    msg = f"no stars found above threshold_sigma={threshold_sigma}; returning an empty table"
    warnings.warn(msg, NoStarsFoundWarning, stacklevel=3)
    return empty_detections()

"""Matched-filter detection of motion-blurred stars: :func:`detect_trails`.

A star trailed over the focal plane by a known angular rate has a known shape: the motion PSF
of Sec. 4 (Eq. 12, :func:`~starbench.processing.motion_psf`) convolved with the optical PSF.
For white noise of rms sigma, the optimal linear detector of a signal of known shape K (sum 1)
and unknown amplitude Phi is the matched filter (North 1943; e.g. Kay, *Fundamentals of
Statistical Signal Processing* vol. II, Sec. 4.3): correlate the background-subtracted frame
with K and divide by the noise of that sum,

    z(p) = sum_k K[k] r(p + k) / (sigma sqrt(sum_k K[k]^2)),

which is N(0, 1) on pure noise and has mean SNR = Phi sqrt(sum K^2) / sigma on a star at p.
For a trail of N pixels of equal weight, sum K^2 = 1/N: SNR = Phi / (sigma sqrt(N)); with the
star's own shot noise, Phi / sqrt(N sigma^2 + Phi) (the brief's figure). A peak-pixel detector
sees Phi / N per pixel instead, so the matched filter gains sqrt(N): ~20x for the 127 px
trails of the star1000 at 10 deg/s.

Threshold at a stated false-alarm rate. z is a smooth Gaussian random field, so the expected
number of its connected excursions above u over an area A is its Euler characteristic
(Adler 1981; Worsley 1996, Human Brain Mapping 4:58, Eq. 2 for 2-D):

    E[N(u)] ~= A sqrt(det Lambda) / (2 pi)^(3/2) u exp(-u^2 / 2),

with Lambda the covariance of the gradient of z, ``Lambda = sum(grad K grad K^T) / sum(K^2)``
for a white-noise input. :func:`threshold_for_false_alarms` solves this for u given the
false detections per frame (:data:`FALSE_ALARMS_PER_FRAME`).

The rate-dependent template varies over the field (roll, and the projection off axis), so the
frame is correlated in tiles, each with the template at its centre, the tile size chosen so
that from a tile's centre to the middle of its edge each coordinate of the template's end
points moves by at most :data:`TILE_MISMATCH_PX` (:func:`tile_size_px`; 256 px for a rate
about x, 128 px for 10 deg/s roll on the star1000). Correlation is by FFT
(scipy.signal.fftconvolve). Only positions whose whole template, with its background margin,
lies in the frame are tested (a cut trail's light
centre is not its template's): a border of half the trail plus the PSF and
:data:`BACKGROUND_MARGIN_PX` is not searched (~20 px for a static star), and trails that leave
the frame are not detected.

The rate is the :class:`~starbench.scenes.Rate` :func:`~starbench.processing.process` is given
(the truth, or the gyro's reading in sweeps with ``gyro_*`` parameters, as for restoration);
a wrong rate mismatches the
template: at 10 deg/s about x a 0.5 deg/s gyro bias left 1 of 2 frames identified and a
2 deg/s bias none (``eval run --sweep gyro_bias_deg_s=0,0.5,2``, 2 runs only).

Each excursion is one detection at its maximum (dropped when that maximum touches the edge of
the tested area: the star then lies beyond it, its trail cut by the frame), refined to
sub-pixel by a quadratic fit to the 3x3 z values around it. Two trails whose correlations
overlap (closer than about a trail length along the trail, a few px across) form one
excursion and give one detection. The template's origin is the star at mid-exposure
(``anchor="mid"``), so the refined maximum estimates the mid-exposure position; the reported
``x_px, y_px`` is the trail's light centre (origin plus the template's first moment,
``centroid_offset_px``), the position a blurred pipeline's centroid estimates
(``truth_anchor = "mid"``). The flux is the least-squares amplitude ``sum K r / sum K^2`` (DN).

Along the trail the correlation peak is a rounded triangle (the autocorrelation of a
segment), flat near its top at low SNR: the maximum moves along the trail by ~2 L / SNR^2
(px) with a heavy tail (a change-point estimate), while across it is ~1 / SNR px.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from .._filters import check_image
from ..restoration._motion_psf import MotionBlur, motion_psf
from ._detect import DETECTION_COLUMNS, Background, background_mesh, empty_detections

__all__ = ["FALSE_ALARMS_PER_FRAME", "TrailTemplate", "detect_trails", "expected_false_alarms",
           "matched_filter", "position_sigma_px", "threshold_for_false_alarms", "tile_size_px",
           "trail_template"]

#: stated false detections per frame of the matched-filter threshold (the Euler-characteristic
#: count of noise excursions over the tested area; see the module notes)
FALSE_ALARMS_PER_FRAME = 0.1
#: largest move of a template end point's coordinate from a tile's centre to its edge (px)
TILE_MISMATCH_PX = 1.0
MIN_TILE_PX = 32
#: the template is made zero-mean over its box grown by this (px): the matched filter is then
#: blind to a local constant background, whose mesh estimate (~500 pixels a 64 px box) is
#: too noisy for a sum over a long trail (a level error d moves z by d sqrt(N) / sigma)
BACKGROUND_MARGIN_PX = 16
MAX_TILE_PX = 256


class TrailTemplate:
    """A trail template: ``kernel`` (sum 1, float64), ``origin_rc`` (row, col of the star's
    mid-exposure position) and ``centroid_offset_px`` (dx, dy of the light centre from it)."""

    __slots__ = ("kernel", "origin_rc", "centroid_offset_px", "length_px")

    def __init__(self, kernel, origin_rc, centroid_offset_px, length_px):
        self.kernel = np.asarray(kernel, dtype=np.float64)
        self.origin_rc = (int(origin_rc[0]), int(origin_rc[1]))
        self.centroid_offset_px = (float(centroid_offset_px[0]), float(centroid_offset_px[1]))
        self.length_px = float(length_px)


def trail_template(blur: MotionBlur, x_px: float, y_px: float, *, psf_sigma_px: float,
                   background_margin_px: int = 0) -> TrailTemplate:
    """The trail of a star at (x_px, y_px) at mid-exposure: the motion PSF of ``blur`` (its
    anchor is ignored; rolling read-out: the star's own rows' window, as
    :meth:`MotionBlur.psf_at`) convolved with a Gaussian optical PSF of ``psf_sigma_px``,
    pixel-integrated (:func:`motion_psf`'s ``psf_sigma_px``), normalised to sum 1. With
    ``background_margin_px`` = m > 0 the kernel is padded by m and its mean over the padded
    box is subtracted (sum 0: the least-squares fit of a template plus a local constant)."""
    if not (math.isfinite(psf_sigma_px) and psf_sigma_px >= 0):
        msg = f"psf_sigma_px must be >= 0 px, got {psf_sigma_px!r}"
        raise ValueError(msg)
    exposure = blur.exposure_s
    if blur.line_time_s > 0:
        import dataclasses

        _, exposure = dataclasses.replace(blur, anchor="mid").window_at(float(x_px),
                                                                        float(y_px))
    psf = motion_psf(omega_rad_s=blur.omega_rad_s, exposure_s=exposure,
                     focal_length_px=blur.focal_length_px, position_px=(x_px, y_px),
                     principal_point_px=blur.principal_point_px, anchor="mid",
                     track=blur.track, oversample=blur.oversample,
                     psf_sigma_px=float(psf_sigma_px), distortion=blur.distortion)
    k = psf.kernel / psf.kernel.sum()
    m = int(background_margin_px)
    if m > 0:  # zero-mean over the box grown by m: a local constant background drops out
        k = np.pad(k, m)
        k -= 1.0 / k.size
    oy, ox = psf.origin_rc
    return TrailTemplate(k, (oy + m, ox + m), psf.centroid_offset_px, psf.length_px)


#: floor of :func:`position_sigma_px` (px): the along-trail rms of the brightest detections
#: (SNR > 20) measured 0.33 px at 5 deg/s and 0.52 px at 10 deg/s (star1000, 8 frames each),
#: 2x the change-point scale, so no detection is weighted as if better than this
POSITION_SIGMA_FLOOR_PX = 0.5


def position_sigma_px(snr, length_px, psf_sigma_px: float) -> np.ndarray:
    """Scale of a trail detection's position error (px), for relative weights.

    Across the trail the Gaussian profile's ``sqrt(2) sigma_psf / SNR`` (Fisher information of a
    shift, sum(h'^2) / sum(h^2) = 1 / (2 sigma^2)), along it the change-point scale
    ``2 L / SNR^2`` of the triangle's maximum (module notes), summed in quadrature with
    :data:`POSITION_SIGMA_FLOOR_PX`.

    Parameters
    ----------
    snr : array_like
        The detections' matched-filter SNR.
    length_px : array_like
        Trail length L (px).
    psf_sigma_px : float
        Optical PSF sigma (px).

    Returns
    -------
    ndarray
    """
    s = np.maximum(np.asarray(snr, dtype=float), 1e-3)
    length = np.asarray(length_px, dtype=float)
    return np.sqrt((math.sqrt(2.0) * float(psf_sigma_px) / s) ** 2
                   + (2.0 * length / s**2) ** 2 + POSITION_SIGMA_FLOOR_PX**2)


def gradient_covariance(kernel) -> np.ndarray:
    """Lambda (2x2, per px^2; order y, x) of the matched-filter output of white noise: the
    covariance of its gradient, ``sum(grad K grad K^T) / sum(K^2)`` (central differences)."""
    k = np.pad(np.asarray(kernel, dtype=float), 1)
    gy, gx = np.gradient(k)
    s = float(np.sum(k * k))
    return np.array([[np.sum(gy * gy), np.sum(gy * gx)],
                     [np.sum(gy * gx), np.sum(gx * gx)]]) / s


def expected_false_alarms(threshold: float, area_px: float, kernel) -> float:
    """Expected number of noise excursions of the normalised matched filter above
    ``threshold`` over ``area_px`` (the 2-D Euler-characteristic density, module notes)."""
    lam = gradient_covariance(kernel)
    u = float(threshold)
    return float(area_px * math.sqrt(max(np.linalg.det(lam), 0.0)) / (2 * math.pi) ** 1.5
                 * u * math.exp(-0.5 * u * u))


def threshold_for_false_alarms(false_alarms: float, area_px: float, kernel) -> float:
    """The threshold u (in sigma of z) at which the expected number of false excursions is
    ``false_alarms`` (Euler characteristic, module notes), on the decreasing branch u > 1.

    Parameters
    ----------
    false_alarms : float
        Expected false detections over ``area_px``.
    area_px : float
        Searched area (px^2).
    kernel : ndarray
        The matched-filter template.

    Returns
    -------
    float
    """
    from scipy.optimize import brentq

    if not (math.isfinite(false_alarms) and false_alarms > 0):
        msg = f"false_alarms must be > 0 (detections per frame), got {false_alarms!r}"
        raise ValueError(msg)
    if expected_false_alarms(1.0, area_px, kernel) <= false_alarms:
        return 1.0
    return float(brentq(lambda u: expected_false_alarms(u, area_px, kernel) - false_alarms,
                        1.0, 40.0, xtol=1e-6))


def _end_points(blur: MotionBlur, x: float, y: float) -> np.ndarray:
    p = motion_psf(omega_rad_s=blur.omega_rad_s, exposure_s=blur.exposure_s,
                   focal_length_px=blur.focal_length_px, position_px=(x, y),
                   principal_point_px=blur.principal_point_px, anchor="mid",
                   track=blur.track, oversample=1, distortion=blur.distortion)
    return np.array([p.start_offset_px, p.end_offset_px])


def tile_size_px(blur: MotionBlur, shape) -> int:
    """Tile side (px, a power of 2 within MIN_TILE_PX..MAX_TILE_PX) such that half a tile
    away from its centre each coordinate of the template's end points moves by at most
    :data:`TILE_MISMATCH_PX`, the rate of change taken between the frame centre and its
    corners (the largest for roll and for the projection off axis) as if linear."""
    h, w = shape
    cx, cy = blur.principal_point_px
    e0 = _end_points(blur, cx, cy)
    grad = 0.0
    for x, y in ((0.0, 0.0), (w - 1.0, 0.0), (0.0, h - 1.0), (w - 1.0, h - 1.0)):
        d = float(np.max(np.abs(_end_points(blur, x, y) - e0)))
        grad = max(grad, d / max(math.hypot(x - cx, y - cy), 1.0))
    # half a tile away from its centre the end points move by grad * tile / 2
    tile = MAX_TILE_PX if grad == 0 else 2.0 * TILE_MISMATCH_PX / grad
    tile = int(2 ** math.floor(math.log2(min(max(tile, MIN_TILE_PX), MAX_TILE_PX))))
    return max(MIN_TILE_PX, tile)


def matched_filter(residual, template: TrailTemplate, *, workers=None) -> np.ndarray:
    """``C(p) = sum_k K[k] r(p - origin + k)`` over the whole frame (zero outside it): the
    correlation of ``residual`` with the template placed with its origin at p (float64)."""
    from scipy.signal import fftconvolve

    r = np.asarray(residual, dtype=np.float64)
    k = template.kernel
    kh, kw = k.shape
    oy, ox = template.origin_rc
    pad = ((oy, kh - 1 - oy), (ox, kw - 1 - ox))
    return fftconvolve(np.pad(r, pad), k[::-1, ::-1], mode="valid")


def _valid_mask(shape, kshape, origin) -> tuple[slice, slice]:
    """Positions p whose template (origin at p) lies wholly inside the frame."""
    h, w = shape
    kh, kw = kshape
    oy, ox = origin
    return slice(oy, h - (kh - 1 - oy)), slice(ox, w - (kw - 1 - ox))


def _quad_peak(z, y, x) -> tuple[float, float]:
    """Sub-pixel maximum of z around the integer maximum (y, x): least-squares quadratic on
    the 3x3 neighbourhood (z = a + b x + c y + d x^2 + e xy + f y^2), clamped to +-1 px."""
    h, w = z.shape
    if not (1 <= y < h - 1 and 1 <= x < w - 1):
        return float(y), float(x)
    patch = z[y - 1:y + 2, x - 1:x + 2]
    if not np.all(np.isfinite(patch)):
        return float(y), float(x)
    yy, xx = np.mgrid[-1:2, -1:2]
    a = np.column_stack([np.ones(9), xx.ravel(), yy.ravel(), xx.ravel() ** 2,
                         (xx * yy).ravel(), yy.ravel() ** 2])
    c = np.linalg.lstsq(a, patch.ravel(), rcond=None)[0]
    hess = np.array([[2 * c[5], c[4]], [c[4], 2 * c[3]]])  # (y, x)
    if np.linalg.det(hess) <= 0 or hess[0, 0] >= 0:
        return float(y), float(x)
    dy, dx = np.linalg.solve(hess, -np.array([c[2], c[1]]))
    return float(y + np.clip(dy, -1, 1)), float(x + np.clip(dx, -1, 1))


def detect_trails(image, blur: MotionBlur, *, psf_sigma_px: float,
                  false_alarms_per_frame: float = FALSE_ALARMS_PER_FRAME,
                  threshold_sigma: float | None = None, background: Background | None = None,
                  tile_px: int | None = None,
                  background_margin_px: int = BACKGROUND_MARGIN_PX,
                  return_map: bool = False):
    """Detect motion-blurred stars with a matched filter (module notes).

    Parameters
    ----------
    image : array_like (H, W)
        The (calibrated) frame, DN.
    blur : MotionBlur
        The sensor motion over the exposure (:func:`~starbench.processing.motion_blur_for`);
        its ``anchor`` is ignored (templates are anchored at mid-exposure).
    psf_sigma_px : float
        The optical PSF's Gaussian sigma (px).
    false_alarms_per_frame : float
        Expected noise detections per frame that set the threshold (module notes).
    threshold_sigma : float, optional
        A fixed threshold in sigma of z instead.
    background : Background, optional
        Default :func:`~starbench.processing.background_mesh` of the frame.
    tile_px : int, optional
        Tile side; default :func:`tile_size_px`.
    background_margin_px : int
        Zero-mean template box margin (:func:`trail_template`; 0: rely on ``background``).
    return_map : bool
        Also return the z map (NaN where untested) and the threshold used.

    Returns
    -------
    pandas.DataFrame
        One row per detection, brightest first: ``x_px, y_px`` (light centre), ``flux`` (DN),
        the :func:`~starbench.processing.detect` columns (``x, y`` = ``x_px, y_px``;
        ``x_peak, y_peak`` the integer z maximum; ``peak`` and ``snr`` the z maximum; ``area_px``
        the excursion's area; ``sharpness`` NaN), and ``x_mid_px, y_mid_px`` (the refined
        mid-exposure position), ``trail_length_px``. With ``return_map``: (table, z, u).
    """
    img = check_image(image, "image").astype(np.float32, copy=False)
    if threshold_sigma is not None and not (math.isfinite(threshold_sigma)
                                            and threshold_sigma > 0):
        msg = f"threshold_sigma must be > 0 (sigma of the matched filter), got {threshold_sigma!r}"
        raise ValueError(msg)
    if not (math.isfinite(false_alarms_per_frame) and false_alarms_per_frame > 0):
        msg = (f"false_alarms_per_frame must be > 0 (detections per frame), got "
               f"{false_alarms_per_frame!r}")
        raise ValueError(msg)
    h, w = img.shape
    bkg = background if background is not None else background_mesh(img)
    resid = (img - bkg.level).astype(np.float64)
    tile = int(tile_px) if tile_px is not None else tile_size_px(blur, img.shape)
    if tile < 8:
        msg = f"tile_px must be >= 8 px, got {tile_px!r}"
        raise ValueError(msg)
    z = np.full((h, w), np.nan)
    flux_map = np.full((h, w), np.nan)
    offset = np.zeros((h, w, 2), np.float32)
    length = np.zeros((h, w), np.float32)
    tested = 0
    centre_template = None
    cx, cy = blur.principal_point_px
    for y0 in range(0, h, tile):
        for x0 in range(0, w, tile):
            y1, x1 = min(y0 + tile, h), min(x0 + tile, w)
            tpl = trail_template(blur, (x0 + x1 - 1) / 2.0, (y0 + y1 - 1) / 2.0,
                                 psf_sigma_px=psf_sigma_px,
                                 background_margin_px=background_margin_px)
            if centre_template is None or (abs((x0 + x1 - 1) / 2.0 - cx) <= tile / 2
                                           and abs((y0 + y1 - 1) / 2.0 - cy) <= tile / 2):
                centre_template = tpl
            k = tpl.kernel
            kh, kw = k.shape
            oy, ox = tpl.origin_rc
            vy, vx = _valid_mask((h, w), (kh, kw), (oy, ox))
            ty0, ty1 = max(y0, vy.start), min(y1, vy.stop)
            tx0, tx1 = max(x0, vx.start), min(x1, vx.stop)
            if ty1 <= ty0 or tx1 <= tx0:
                continue
            from scipy.signal import fftconvolve

            sub = resid[ty0 - oy: ty1 - oy + kh - 1, tx0 - ox: tx1 - ox + kw - 1]
            c = fftconvolve(sub, k[::-1, ::-1], mode="valid")
            k2 = float(np.sum(k * k))
            # noise of the sum at the light centre's rms (the rms map is smooth: 64 px mesh)
            ly = np.clip(np.arange(ty0, ty1) + round(tpl.centroid_offset_px[1]), 0, h - 1)
            lx = np.clip(np.arange(tx0, tx1) + round(tpl.centroid_offset_px[0]), 0, w - 1)
            sig = bkg.rms[np.ix_(ly, lx)].astype(np.float64)
            z[ty0:ty1, tx0:tx1] = c / (sig * math.sqrt(k2))
            flux_map[ty0:ty1, tx0:tx1] = c / k2
            offset[ty0:ty1, tx0:tx1] = tpl.centroid_offset_px
            length[ty0:ty1, tx0:tx1] = tpl.length_px
            tested += (ty1 - ty0) * (tx1 - tx0)
    if centre_template is None:
        centre_template = trail_template(blur, cx, cy, psf_sigma_px=psf_sigma_px,
                                         background_margin_px=background_margin_px)
    u = (float(threshold_sigma) if threshold_sigma is not None else
         threshold_for_false_alarms(false_alarms_per_frame, max(tested, 1),
                                    centre_template.kernel))
    table = _excursions(z, flux_map, offset, length, bkg, u)
    return (table, z, u) if return_map else table


def _excursions(z, flux_map, offset, length, bkg: Background, u: float) -> pd.DataFrame:
    from scipy import ndimage

    above = np.nan_to_num(z, nan=-np.inf) > u
    labels, n = ndimage.label(above, structure=np.ones((3, 3), bool))
    if n == 0:
        return empty_detections().assign(x_px=pd.Series(dtype=float),
                                         y_px=pd.Series(dtype=float))
    idx = np.arange(1, n + 1)
    zf = np.nan_to_num(z, nan=-np.inf)
    peaks = ndimage.maximum_position(zf, labels, idx)
    area = ndimage.sum_labels(np.ones_like(zf), labels, idx).astype(int)
    objs = ndimage.find_objects(labels)
    rows = []
    h, w = z.shape
    for (py, px), a, sl in zip(peaks, area, objs, strict=True):
        py, px = int(py), int(px)
        nb = z[max(py - 1, 0):py + 2, max(px - 1, 0):px + 2]
        if nb.size < 9 or not np.all(np.isfinite(nb)):
            continue  # the maximum is on the tested area's edge: the star's is beyond it
        fy, fx = _quad_peak(zf, py, px)
        oxy = offset[py, px]
        rows.append({
            "x_px": fx + float(oxy[0]), "y_px": fy + float(oxy[1]),
            "flux": float(flux_map[py, px]), "x_peak": px, "y_peak": py,
            "peak": float(z[py, px]), "area_px": int(a), "x_min": sl[1].start,
            "x_max": sl[1].stop - 1, "y_min": sl[0].start, "y_max": sl[0].stop - 1,
            "background": float(bkg.level[py, px]), "rms": float(bkg.rms[py, px]),
            "snr": float(z[py, px]), "sharpness": float("nan"), "saturated": False,
            "x_mid_px": fx, "y_mid_px": fy, "trail_length_px": float(length[py, px])})
    if not rows:
        return _excursions(np.full_like(z, np.nan), flux_map, offset, length, bkg, u)
    det = pd.DataFrame(rows)
    det["x"], det["y"] = det["x_px"], det["y_px"]
    cols = ["x_px", "y_px", "flux"] + [c for c in DETECTION_COLUMNS if c != "flux"] + [
        "x_mid_px", "y_mid_px", "trail_length_px"]
    return det[cols].sort_values("flux", ascending=False, ignore_index=True)

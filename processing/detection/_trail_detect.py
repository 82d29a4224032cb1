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

Whitening and the local background. The frame is divided by its per-pixel noise variance
(``variance``, default the background mesh's rms squared) before the correlation, and the
amplitude is the weighted least-squares fit of ``Phi K + b`` (b a constant over the
template's box, :data:`BACKGROUND_MARGIN_PX` beyond the trail, the variance taken constant
over the box in the normaliser): with the zero-mean template of :func:`trail_template`
that is the correlation itself. Near the frame's edge the box is cut; there the fit is made
on the part inside (the in-frame sums of K, K^2 and of the box from summed-area tables), so
every star whose trail holds :data:`MIN_IN_FRAME_FRACTION` of its light in the frame is
tested; beyond that the trail is not detected.

Tiles and speed. The rate-dependent template varies over the field (roll, and the projection
off axis), so the frame is correlated in tiles, each with the template at its centre, the
tile size chosen so that from a tile's centre to the middle of its edge each coordinate of
the template's end points moves by at most :data:`TILE_MISMATCH_PX` (:func:`tile_size_px`;
256 px for a rate about x, 128 px for 10 deg/s roll on the star1000). Each tile is one
overlap-save FFT correlation (scipy.fft rfft2 / irfft2, float32, one worker) of the tile
grown by the template, with the template's spectrum, its autocorrelation and the edge sums
kept per rate and frame shape (:data:`PLAN_CACHE`; a new rate, as a gyro gives each frame,
rebuilds them). Each tile's z is computed on the tile grown by one pixel, so that its maxima
are found in its own field (a star on a tile seam has two slightly different z fields,
stitched they would show two maxima).

The rate is the :class:`~starbench.scenes.Rate` :func:`~starbench.processing.process` is given
(the truth, or the gyro's reading in sweeps with ``gyro_*`` parameters, as for restoration);
a wrong rate mismatches the
template: at 10 deg/s about x a 0.5 deg/s gyro bias left 1 of 2 frames identified and a
2 deg/s bias none (``eval run --sweep gyro_bias_deg_s=0,0.5,2``, 2 runs only).

Rate grid. The plan is built for the rate rounded to a grid (:func:`grid_rate`) on which
each end point of a template moves by at most :data:`RATE_GRID_END_PX` = 0.1 px (0.031 deg/s
across the boresight, 0.11 deg/s in roll for the star1000's 1024 px frame, f = 3643 px and
0.2 s), a tenth of the mismatch a tile already allows at its edge. The matched filter's SNR
falls by the template's normalised correlation with the exact one: at most 0.43 % at half a
step off in every component (5 and 10 deg/s about x, 7 deg/s about x and y, 10 deg/s roll,
3 + 5 deg/s; frame centre and corner), < 1 % tested (tests/test_trail_detect.py); at 0.25 px
it reached 2.6 % at a corner.

One detection per source. Every 3x3 local maximum of z above :data:`PEAK_SEARCH_FRACTION` u
(its neighbourhood all tested) is refined to sub-pixel by the least-squares quadratic on its
3x3 values, and its value there is the one compared with u (whole-pixel samples of z miss up
to ~12 % of a compact star's peak). Going from the highest, a maximum is a source of its own
when its z, less the z the sources kept so far predict there (their z times the template's
autocorrelation at the lag, trusted to :data:`NMS_MODEL_TOLERANCE` of itself, and within a
trail's footprint of a brighter source to ``tau`` of that source's z, tau =
:data:`SHAPE_MISMATCH_GAIN` TILE_MISMATCH_PX / L: the template turned against the trail, as
for roll, flattens z's top and puts maxima at its corners), still reaches u; a second look
does the same on z less the kept sources' prediction, for a fainter star on a brighter one's
flank that has no maximum of its own in z. A trail thus gives one detection, not fragments;
two trails a few px apart across give two.

Positions. The template's origin is the star at mid-exposure (``anchor="mid"``, a rolling
shutter's star: the middle of its own rows' window), so the refined maximum estimates the
mid-exposure position: ``x_px, y_px`` (= ``x_mid_px, y_mid_px``), the instant
``truth_anchor = "mid"`` names. The trail's light centre (origin plus the template's first
moment, ``centroid_offset_px``) is ``x_light_px, y_light_px``; on a curved (roll) or rolling
trail it is not the mid-exposure point. The flux is the least-squares amplitude (DN).

Along the trail the correlation peak is a rounded triangle (the autocorrelation of a
segment), flat near its top at low SNR: the maximum moves along the trail by ~2 L / SNR^2
(px) with a heavy tail (a change-point estimate), while across it is ~1 / SNR px.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

from .._caches import BoundedCache
from .._filters import check_image
from ..restoration._motion_psf import MotionBlur, motion_psf
from ._detect import DETECTION_COLUMNS, Background, background_mesh, empty_detections
from ._trail_kernels import (
    maxima_3x3,
    refit_cut,
    select_sources,
    subtract_sources,
    summed_area,
    tile_z,
    whiten,
)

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
    """A trail template (:func:`trail_template`).

    Attributes
    ----------
    kernel : ndarray, float64
        The pixel-integrated trail, sum 1 (sum 0 with a background margin).
    origin_rc : (int, int)
        Row, col in ``kernel`` of the star's mid-exposure position.
    centroid_offset_px : (float, float)
        dx, dy of the light centre from the mid-exposure position, px.
    length_px : float
        The trail's length, px.
    """

    __slots__ = ("kernel", "origin_rc", "centroid_offset_px", "length_px")

    def __init__(self, kernel, origin_rc, centroid_offset_px, length_px):
        self.kernel = np.asarray(kernel, dtype=np.float64)
        self.origin_rc = (int(origin_rc[0]), int(origin_rc[1]))
        self.centroid_offset_px = (float(centroid_offset_px[0]), float(centroid_offset_px[1]))
        self.length_px = float(length_px)


def _template_oversample(blur: MotionBlur, psf_sigma_px: float) -> int:
    """Track samples per px of trail for a template: steps of at most half the PSF sigma
    (the footprint sum's ripple is then ~exp(-2 pi^2 sigma^2 / step^2) = exp(-79)), the
    blur's own for a PSF under 1/4 px."""
    if psf_sigma_px < 0.25:
        return int(blur.oversample)
    return int(min(blur.oversample, max(2, math.ceil(2.0 / psf_sigma_px))))


def trail_template(blur: MotionBlur, x_px: float, y_px: float, *, psf_sigma_px: float,
                   background_margin_px: int = 0) -> TrailTemplate:
    """The trail of a star at (x_px, y_px) at mid-exposure: the motion PSF of ``blur`` (its
    anchor is ignored; rolling read-out: the star's own rows' window, as
    :meth:`MotionBlur.psf_at`) convolved with a Gaussian optical PSF of ``psf_sigma_px``,
    pixel-integrated (:func:`motion_psf`'s ``psf_sigma_px``), normalised to sum 1; where
    ``blur`` carries the camera's local PSF (``blur.psf``, a PSFGrid) that PSF instead
    (:func:`motion_psf`'s ``psf``; ``psf_sigma_px`` then unused). With
    ``background_margin_px`` = m > 0 the kernel is padded by m and its mean over the padded
    box is subtracted (sum 0: the least-squares fit of a template plus a local constant).

    Parameters
    ----------
    blur : MotionBlur
        The sensor motion over the exposure.
    x_px, y_px : float
        The star's mid-exposure position, px.
    psf_sigma_px : float
        Gaussian optical PSF sigma, px (>= 0).
    background_margin_px : int
        Padding m of the zero-sum kernel, px (0: no background term).

    Returns
    -------
    TrailTemplate
        The kernel, its origin and the light centre's offset.

    Raises
    ------
    ValueError
        ``psf_sigma_px`` negative or not finite.
    """
    if not (math.isfinite(psf_sigma_px) and psf_sigma_px >= 0):
        msg = f"psf_sigma_px must be >= 0 px, got {psf_sigma_px!r}"
        raise ValueError(msg)
    exposure = blur.exposure_s
    if blur.line_time_s > 0:
        import dataclasses

        _, exposure = dataclasses.replace(blur, anchor="mid").window_at(float(x_px),
                                                                        float(y_px))
    local = getattr(blur, "psf", None)
    psf = motion_psf(omega_rad_s=blur.omega_rad_s, exposure_s=exposure,
                     focal_length_px=blur.focal_length_px, position_px=(x_px, y_px),
                     principal_point_px=blur.principal_point_px, anchor="mid",
                     track=blur.track, oversample=_template_oversample(blur, psf_sigma_px),
                     psf_sigma_px=0.0 if local is not None else float(psf_sigma_px),
                     distortion=blur.distortion, psf=local)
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
    """Lambda, the gradient covariance of the normalised matched filter's output on white noise.

    ``sum(grad K grad K^T) / sum(K^2)`` (central differences): with the area it sets the
    Euler-characteristic count of noise excursions (:func:`expected_false_alarms`).

    Parameters
    ----------
    kernel : ndarray, 2-D
        The template kernel K.

    Returns
    -------
    ndarray, shape (2, 2)
        Lambda, per px^2, order (y, x).
    """
    k = np.pad(np.asarray(kernel, dtype=float), 1)
    gy, gx = np.gradient(k)
    s = float(np.sum(k * k))
    return np.array([[np.sum(gy * gy), np.sum(gy * gx)],
                     [np.sum(gy * gx), np.sum(gx * gx)]]) / s


def expected_false_alarms(threshold: float, area_px: float, kernel) -> float:
    """Expected number of noise excursions of the normalised matched filter above a threshold.

    The 2-D Euler-characteristic density of a Gaussian field (module notes) over the tested
    area.

    Parameters
    ----------
    threshold : float
        Threshold on the normalised filter output (sigma units).
    area_px : float
        Tested area, px^2.
    kernel : ndarray, 2-D
        The template kernel (its :func:`gradient_covariance`).

    Returns
    -------
    float
        The expected count per frame.
    """
    return _excursions(float(threshold), area_px, _lambda_root(kernel))


def _lambda_root(kernel) -> float:
    """sqrt(det Lambda) of :func:`gradient_covariance`."""
    return math.sqrt(max(np.linalg.det(gradient_covariance(kernel)), 0.0))


def _excursions(u: float, area_px: float, lam_root: float) -> float:
    """:func:`expected_false_alarms` with sqrt(det Lambda) given."""
    return float(area_px * lam_root / (2 * math.pi) ** 1.5 * u * math.exp(-0.5 * u * u))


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
    root = _lambda_root(kernel)
    if _excursions(1.0, area_px, root) <= false_alarms:
        return 1.0
    return float(brentq(lambda u: _excursions(u, area_px, root) - false_alarms, 1.0, 40.0,
                        xtol=1e-6))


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
    corners (the largest for roll and for the projection off axis) as if linear.

    Parameters
    ----------
    blur : MotionBlur
        The sensor motion.
    shape : (int, int)
        Frame (H, W).

    Returns
    -------
    int
        The tile side, px.
    """
    h, w = shape
    cx, cy = blur.principal_point_px
    e0 = _end_points(blur, cx, cy)
    grad = 0.0
    for x, y in ((0.0, 0.0), (w - 1.0, 0.0), (0.0, h - 1.0), (w - 1.0, h - 1.0)):
        # a corner whose track leaves the distortion's range (a lens table ends past the
        # corner by less than a long trail): probed closer to the centre instead
        for _ in range(8):
            try:
                d = float(np.max(np.abs(_end_points(blur, x, y) - e0)))
                break
            except ValueError:
                x, y = cx + 0.8 * (x - cx), cy + 0.8 * (y - cy)
        else:
            continue
        grad = max(grad, d / max(math.hypot(x - cx, y - cy), 1.0))
    # half a tile away from its centre the end points move by grad * tile / 2
    tile = MAX_TILE_PX if grad == 0 else 2.0 * TILE_MISMATCH_PX / grad
    tile = int(2 ** math.floor(math.log2(min(max(tile, MIN_TILE_PX), MAX_TILE_PX))))
    return max(MIN_TILE_PX, tile)


def matched_filter(residual, template: TrailTemplate, *, workers=None) -> np.ndarray:
    """The correlation of ``residual`` with the template placed with its origin at each pixel.

    ``C(p) = sum_k K[k] r(p - origin + k)`` over the whole frame (zero outside it), by FFT.

    Parameters
    ----------
    residual : ndarray, 2-D
        The background-subtracted frame.
    template : TrailTemplate
        The template.
    workers : int, optional
        FFT worker threads (``scipy.fft``).

    Returns
    -------
    ndarray, float64
        C, the frame's shape.
    """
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


def _sat(a) -> np.ndarray:
    """Summed-area table of ``a`` with a leading row and column of zeros (float64)."""
    return summed_area(np.ascontiguousarray(a))


def _rect_sums(sat, r0, r1, c0, c1):
    """Sums of the array behind ``sat`` over rows r0..r1-1 x cols c0..c1-1 (broadcast)."""
    return sat[r1, c1] - sat[r0, c1] - sat[r1, c0] + sat[r0, c0]


def _residual_tolerance(length_px: float) -> float:
    """The share of a source's predicted z the residual pass trusts it to be wrong by:
    RESIDUAL_MODEL_TOLERANCE + RESIDUAL_MISMATCH_GAIN TILE_MISMATCH_PX / L (the tile's
    template is not the star's, a larger fraction of a shorter trail)."""
    return RESIDUAL_MODEL_TOLERANCE + RESIDUAL_MISMATCH_GAIN * TILE_MISMATCH_PX / max(
        float(length_px), 1.0)


class _Tile:
    """One tile of the correlation plan: its frame slice, template, the kernel's spectrum at
    the tile's FFT shape, and the summed-area tables of K and K^2 for cut templates."""

    __slots__ = ("y0", "y1", "x0", "x1", "tpl", "spec", "fft_shape", "den_k", "cut",
                 "direction", "skip", "rho", "core", "seam", "residual_ok", "sat_box")

    def __init__(self, shape, y0, y1, x0, x1, tpl: TrailTemplate, margin, direction, core):
        from scipy import fft as sfft

        # y0..y1, x0..x1: the tile grown by a pixel (within the frame), so that its own z is
        # known around every maximum of its core (core: the tile's own y0, y1, x0, x1)
        self.y0, self.y1, self.x0, self.x1 = y0, y1, x0, x1
        self.core = core
        # the core's pixels next to another tile (in the grown field's coordinates): there
        # the stitched z mixes two fields, so maxima are looked for in the tile's own
        h_, w_ = shape
        seam = np.zeros((y1 - y0, x1 - x0), bool)
        c0y, c1y, c0x, c1x = (core[0] - y0, core[1] - y0, core[2] - x0, core[3] - x0)
        if core[0] > 0:
            seam[c0y, c0x:c1x] = True
        if core[1] < h_:
            seam[c1y - 1, c0x:c1x] = True
        if core[2] > 0:
            seam[c0y:c1y, c0x] = True
        if core[3] < w_:
            seam[c0y:c1y, c1x - 1] = True
        self.seam = seam
        # the residual pass (module notes) is made where the prediction can be trusted
        self.residual_ok = _residual_tolerance(tpl.length_px) < 1.0
        self.tpl = tpl
        k = tpl.kernel
        kh, kw = k.shape
        self.fft_shape = (sfft.next_fast_len(y1 - y0 + kh - 1, real=True),
                          sfft.next_fast_len(x1 - x0 + kw - 1, real=True))
        # correlation = convolution with the flipped kernel; float32 like the frame
        self.spec = sfft.rfft2(k[::-1, ::-1].astype(np.float32), s=self.fft_shape, workers=1)
        from scipy.signal import fftconvolve

        # rho[d]: the correlation of z at a lag d (rows, cols; centre kh - 1, kw - 1) on white
        # noise, and the shape of z around a star: K's normalised autocorrelation
        self.rho = (fftconvolve(k, k[::-1, ::-1]) / float(np.sum(k * k))).astype(np.float32)
        sat_k, sat_k2 = _sat(k), _sat(k * k)
        k_sum, k2_sum = float(k.sum()), float(np.sum(k * k))
        self.den_k = k2_sum - (k_sum ** 2 / k.size if margin else 0.0)
        # positions whose template the frame's edge cuts: the rows (all columns) and the
        # columns (of the other rows) within a template of the edge, with what a cut template
        # needs there (data-independent): where it is tested (its light in the frame), the
        # in-frame sums of K and K^2 and the box's pixel count
        h, w = shape
        oy, ox = tpl.origin_rc
        py, px = np.arange(y0, y1), np.arange(x0, x1)
        kr0, kr1 = np.clip(oy - py, 0, kh), np.clip(h - py + oy, 0, kh)
        kc0, kc1 = np.clip(ox - px, 0, kw), np.clip(w - px + ox, 0, kw)
        row_cut = (kr0 > 0) | (kr1 < kh)
        col_cut = (kc0 > 0) | (kc1 < kw)
        sat_light = _sat(k + (1.0 / k.size if margin > 0 else 0.0))
        self.cut = []
        for ri, ci in ((np.flatnonzero(row_cut), np.arange(x1 - x0)),
                       (np.flatnonzero(~row_cut), np.flatnonzero(col_cut))):
            if ri.size == 0 or ci.size == 0:
                continue
            r0, r1 = kr0[ri][:, None], kr1[ri][:, None]
            c0, c1 = kc0[ci][None, :], kc1[ci][None, :]
            ok = _rect_sums(sat_light, r0, r1, c0, c1) >= MIN_IN_FRAME_FRACTION
            self.cut.append((ri, ci, ok, _rect_sums(sat_k, r0, r1, c0, c1),
                             _rect_sums(sat_k2, r0, r1, c0, c1),
                             ((r1 - r0) * (c1 - c0)).astype(np.float64)))
        # a tile whose every position is cut too much is not correlated
        self.skip = (row_cut.all() or col_cut.all()) and not any(c[2].any() for c in self.cut)
        # the part of the tile's data window whose box sums the cut positions need (rows
        # r0..r1-1, cols c0..c1-1): a side tile's cut columns are a template's width, so its
        # summed-area table need not span the whole window
        if self.cut:
            self.sat_box = (min(int(c[0].min()) for c in self.cut),
                            max(int(c[0].max()) for c in self.cut) + kh,
                            min(int(c[1].min()) for c in self.cut),
                            max(int(c[1].max()) for c in self.cut) + kw)
        else:
            self.sat_box = None
        self.direction = direction


#: a position is tested when at least this fraction of its trail template's light (the part
#: without the background margin) lies in the frame; the scorer's stars hold 0.999 of theirs
MIN_IN_FRAME_FRACTION = 0.99
#: one detection per trail: a local maximum of z whose value, less the z that the brighter
#: detections predict there (their z times the template autocorrelation), stays below the
#: threshold is theirs; the prediction is trusted to this fraction of itself (template
#: mismatch over a tile, pixel phase)
NMS_MODEL_TOLERANCE = 0.1
#: in the residual (z less the kept sources' predicted z) the prediction is trusted to
#: RESIDUAL_MODEL_TOLERANCE + RESIDUAL_MISMATCH_GAIN TILE_MISMATCH_PX / L of itself (at most
#: 1): the tile's template is not the star's own (at 10 deg/s roll, L = 8 px, a bright star's
#: residual peaked at ~0.3 of its z a few px off; 0.06 of it off a 127 px trail)
RESIDUAL_MODEL_TOLERANCE = 0.1
RESIDUAL_MISMATCH_GAIN = 30.0
#: within a trail's length of a brighter source i, a maximum j is its own only when z_j also
#: exceeds tau z_i, tau = SHAPE_MISMATCH_GAIN TILE_MISMATCH_PX / L (at most 1): 0.05 for the
#: 127 px trails of 10 deg/s about x, 0.3-0.5 for the 8-14 px ones of 10 deg/s roll, whose
#: z, with a template turned by up to ~1 / (L / 2) rad, had secondary maxima at 0.3 of the peak
#: 4-9 px off
SHAPE_MISMATCH_GAIN = 4.0
#: ... within a trail's length along it and this many PSF sigma + 1 px across it
SHAPE_ACROSS_SIGMA = 3.0
#: local maxima of z above this fraction of the threshold are refined to sub-pixel, and the
#: refined peak value is compared with the threshold (sampling z at whole pixels loses up to
#: ~12 % of a compact star's peak at a half-pixel phase)
PEAK_SEARCH_FRACTION = 0.8
PLAN_CACHE = BoundedCache(16)
TEMPLATE_CACHE = BoundedCache(1024)
#: the plan's rate is rounded to a grid on which each end point of a template moves by at
#: most this (px; module notes, "Rate grid"): a gyro's reading differs a little every frame,
#: and templates, spectra and edge sums built anew for each would cost more than the
#: correlation itself
RATE_GRID_END_PX = 0.1


def rate_grid_rad_s(blur: MotionBlur, shape) -> np.ndarray:
    """The rate grid's step per sensor axis (rad/s) for a frame shape: a rounding error of
    half a step turns the rotation ``omega T`` by ``step T / 2``, which moves a trail's end
    points (``+-`` half the rotation from the mid-exposure point) by ``f step T / 4``
    across the boresight (x, y) and ``r_max step T / 4`` in roll (z; r_max the farthest
    pixel from the principal point); both are held to :data:`RATE_GRID_END_PX`.

    Parameters
    ----------
    blur : MotionBlur
        The sensor motion.
    shape : (int, int)
        Frame (H, W).

    Returns
    -------
    ndarray (3,)
    """
    h, w = shape
    cx, cy = blur.principal_point_px
    r_max = max(math.hypot(max(cx, w - 1 - cx), max(cy, h - 1 - cy)), 1.0)
    t = float(blur.exposure_s)
    f = float(blur.focal_length_px)
    step_xy = 4.0 * RATE_GRID_END_PX / (f * t)
    return np.array([step_xy, step_xy, 4.0 * RATE_GRID_END_PX / (r_max * t)])


def grid_rate(blur: MotionBlur, shape) -> MotionBlur:
    """``blur`` with its rate rounded to :func:`rate_grid_rad_s` (the plan's key).

    Parameters
    ----------
    blur : MotionBlur
        The sensor motion.
    shape : (int, int)
        Frame (H, W).

    Returns
    -------
    MotionBlur
    """
    import dataclasses

    step = rate_grid_rad_s(blur, shape)
    om = np.round(np.asarray(blur.omega_rad_s, float) / step) * step
    return dataclasses.replace(blur, omega_rad_s=tuple(float(v) + 0.0 for v in om))


def _cached_template(blur, x, y, sigma, margin):
    return TEMPLATE_CACHE.get((blur, float(x), float(y), float(sigma), int(margin)),
                              lambda: trail_template(blur, x, y, psf_sigma_px=sigma,
                                                     background_margin_px=margin))


def _plan(blur: MotionBlur, shape, sigma, margin, tile) -> tuple[list, TrailTemplate, _Pack]:
    """The tiles (with their templates and spectra) for a frame shape, rate and PSF, the
    centre tile's template and the tiles' :class:`_Pack`: a pure function of its arguments,
    kept in :data:`PLAN_CACHE`."""
    def build():
        h, w = shape
        tiles = []
        cx, cy = blur.principal_point_px
        centre = None
        for y0 in range(0, h, tile):
            for x0 in range(0, w, tile):
                y1, x1 = min(y0 + tile, h), min(x0 + tile, w)
                xc, yc = (x0 + x1 - 1) / 2.0, (y0 + y1 - 1) / 2.0
                tpl = _cached_template(blur, xc, yc, sigma, margin)
                e = _end_points(blur, xc, yc)
                d = e[1] - e[0]
                nd = float(np.hypot(d[0], d[1]))
                direction = (d / nd) if nd > 1e-9 else np.array([1.0, 0.0])
                tiles.append(_Tile(shape, max(y0 - 1, 0), min(y1 + 1, h), max(x0 - 1, 0),
                                   min(x1 + 1, w), tpl, margin, direction, (y0, y1, x0, x1)))
                if centre is None or (abs(xc - cx) <= tile / 2 and abs(yc - cy) <= tile / 2):
                    centre = tpl
        return tiles, centre, _Pack(tiles)

    key = (blur, tuple(int(v) for v in shape), float(sigma), int(margin), int(tile))
    return PLAN_CACHE.get(key, build)


def detect_trails(image, blur: MotionBlur, *, psf_sigma_px: float,
                  false_alarms_per_frame: float = FALSE_ALARMS_PER_FRAME,
                  threshold_sigma: float | None = None, background: Background | None = None,
                  tile_px: int | None = None,
                  background_margin_px: int = BACKGROUND_MARGIN_PX,
                  return_map: bool = False, variance=None, psf=None):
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
    variance : array_like (H, W), optional
        The per-pixel noise variance of the frame (DN^2) that whitens it; default the
        background's ``rms`` squared.
    psf : starbench.scenes.PSFGrid, optional
        The camera's local optical PSF (``Camera.psf``): the templates are then the tracks
        convolved with it (:func:`trail_template`, each tile's at its centre) instead of the
        Gaussian of ``psf_sigma_px`` (which still sizes the peak search and the position
        sigma).

    Returns
    -------
    pandas.DataFrame
        One row per detection (one per trail), brightest first: ``x_px, y_px`` (the
        mid-exposure position, the instant ``truth_anchor = "mid"`` names), ``flux`` (DN), the
        :func:`~starbench.processing.detect` columns (``x, y`` = ``x_px, y_px``; ``x_peak,
        y_peak`` the integer z maximum; ``peak`` and ``snr`` the z maximum; ``area_px`` the
        pixels above the threshold within the trail's suppression box; ``sharpness`` NaN),
        ``x_mid_px, y_mid_px`` (= ``x_px, y_px``), ``trail_length_px``, ``x_light_px,
        y_light_px`` (the trail's light centre: the template's first moment) and
        ``trail_dx, trail_dy`` (the unit vector from the trail's start to its end). With
        ``return_map``: (table, z, u).
    """
    from scipy import fft as sfft

    img = check_image(image, "image").astype(np.float32, copy=False)
    if threshold_sigma is not None and not (math.isfinite(threshold_sigma)
                                            and threshold_sigma > 0):
        msg = f"threshold_sigma must be > 0 (sigma of the matched filter), got {threshold_sigma!r}"
        raise ValueError(msg)
    if not (math.isfinite(false_alarms_per_frame) and false_alarms_per_frame > 0):
        msg = (f"false_alarms_per_frame must be > 0 (detections per frame), got "
               f"{false_alarms_per_frame!r}")
        raise ValueError(msg)
    if not (math.isfinite(psf_sigma_px) and psf_sigma_px >= 0):
        msg = f"psf_sigma_px must be >= 0 px, got {psf_sigma_px!r}"
        raise ValueError(msg)
    h, w = img.shape
    bkg = background if background is not None else background_mesh(img)
    blur = grid_rate(blur, (h, w))
    if psf is not None:  # the templates' PSF (and the plan's key, through the blur)
        import dataclasses

        blur = dataclasses.replace(blur, psf=psf)
    tile = int(tile_px) if tile_px is not None else tile_size_px(blur, img.shape)
    if tile < 8:
        msg = f"tile_px must be >= 8 px, got {tile_px!r}"
        raise ValueError(msg)
    if variance is None:
        var = _NO_VAR
    else:
        var = np.asarray(variance, dtype=np.float32)
        if var.shape != img.shape or not np.all(np.isfinite(var) & (var > 0)):
            msg = (f"variance must be a finite map > 0 (DN^2) of the image's shape {img.shape}, "
                   f"got shape {var.shape}")
            raise ValueError(msg)
    margin = int(background_margin_px)
    tiles, centre_template, pack = _plan(blur, (h, w), float(psf_sigma_px), margin, tile)
    # whitened residual r / var (weighted least squares; module notes), zero outside the
    # frame, var the rms^2 by default; and 1 / var
    pad_y = max(max(t.tpl.kernel.shape[0] for t in tiles), 1)
    pad_x = max(max(t.tpl.kernel.shape[1] for t in tiles), 1)
    wr_pad = np.zeros((h + 2 * pad_y, w + 2 * pad_x), np.float32)
    level = np.broadcast_to(np.asarray(bkg.level), (h, w))
    rms = np.broadcast_to(np.asarray(bkg.rms), (h, w)) if variance is None else _NO_VAR
    wvar = whiten(img, level, rms, var, variance is not None, wr_pad, pad_y, pad_x)
    z = np.full((h, w), np.nan, np.float32)
    flux_map = np.full((h, w), np.nan, np.float32)
    tile_of = np.full((h, w), -1, np.int32)
    fields = []  # per correlated tile: (index, z, Phi, z as float32) over its grown area
    tested = 0
    for it, t in enumerate(tiles):
        if t.skip:
            continue
        k = t.tpl.kernel
        kh, kw = k.shape
        oy, ox = t.tpl.origin_rc
        ny, nx = t.y1 - t.y0, t.x1 - t.x0
        # p's template covers rows p_y - oy .. p_y - oy + kh - 1 (frame coordinates)
        ry0, rx0 = t.y0 - oy + pad_y, t.x0 - ox + pad_x
        sub = wr_pad[ry0:ry0 + ny + kh - 1, rx0:rx0 + nx + kw - 1]
        c = sfft.irfft2(sfft.rfft2(sub, s=t.fft_shape, workers=1) * t.spec, s=t.fft_shape,
                        workers=1)[kh - 1:kh - 1 + ny, kw - 1:kw - 1 + nx]
        num = c
        den_k = ok = _NO_MAP
        if t.cut:  # templates cut by the frame's edge: their part inside, refitted
            den_k = np.full((ny, nx), t.den_k)
            ok = np.ones((ny, nx), bool)
            if margin:
                b0, b1, d0, d1 = t.sat_box
                ss = _sat(sub[b0:b1, d0:d1])
            else:
                ss, b0, d0 = _NO_MAP, 0, 0
            for ri, ci, cut_ok, sk, sk2, n in t.cut:
                # least squares of r = Phi K + b over the box inside the frame, the weight
                # 1 / var taken constant over it for the normaliser:
                # Phi = (C - S_K B / n) / (w_p (S_K2 - S_K^2 / n)) (B the box's data sum)
                refit_cut(num, den_k, ok, ss, ri, ci, cut_ok, sk, sk2, n, b0, d0, kh, kw,
                          bool(margin))
        py = np.arange(t.y0, t.y1)
        px = np.arange(t.x0, t.x1)
        # the weight at the light centre (the variance map is smooth on the mesh scale)
        ly = np.clip(py + round(t.tpl.centroid_offset_px[1]), 0, h - 1)
        lx = np.clip(px + round(t.tpl.centroid_offset_px[0]), 0, w - 1)
        # den = wvar[ly, lx] den_k; z = num / sqrt(den), Phi = num / den where ok, den > 0
        zt, ft, z32, f32 = tile_z(np.ascontiguousarray(num), float(t.den_k), den_k,
                                  bool(t.cut), ok, bool(t.cut), wvar, ly.astype(np.int64),
                                  lx.astype(np.int64))
        fields.append((it, zt, ft, z32))
        c0y, c1y, c0x, c1x = t.core
        core = (slice(c0y - t.y0, c1y - t.y0), slice(c0x - t.x0, c1x - t.x0))
        z[c0y:c1y, c0x:c1x] = z32[core]
        flux_map[c0y:c1y, c0x:c1x] = f32[core]
        tile_of[c0y:c1y, c0x:c1x] = it
        tested += int(np.count_nonzero(np.isfinite(zt[core])))
    u = (float(threshold_sigma) if threshold_sigma is not None else
         threshold_for_false_alarms(false_alarms_per_frame, max(tested, 1),
                                    centre_template.kernel))
    table = _peaks(z, fields, tiles, pack, bkg, u, float(psf_sigma_px), flux_map, tile_of)
    return (table, z, u) if return_map else table


def _empty_table() -> pd.DataFrame:
    extra = ["x_px", "y_px", "x_mid_px", "y_mid_px", "trail_length_px", "x_light_px",
             "y_light_px", "trail_dx", "trail_dy"]
    return empty_detections().assign(**{c: pd.Series(dtype=float) for c in extra})


#: least-squares quadratic z = a + b x + c y + d x^2 + e xy + f y^2 on the 3x3 neighbourhood
_YY, _XX = (g.ravel() for g in np.mgrid[-1:2, -1:2])
_QUAD_PINV = np.linalg.pinv(np.column_stack([np.ones(9), _XX, _YY, _XX**2, _XX * _YY, _YY**2]))


_NO_MASK = np.zeros((1, 1), bool)
_NO_MAP = np.zeros((1, 1))
_NO_VAR = np.zeros((1, 1), np.float32)


def _local_maxima(zmap, lo: float, mask=None):
    """3x3 local maxima of ``zmap`` above ``lo`` whose neighbourhood is all tested, refined
    by the least-squares quadratic: (row, col, y, x, peak value), the value never below the
    pixel's own (between pixel centres, where the continuous field's maximum lies)."""
    # (n, 9) neighbourhoods, row-major as _YY, _XX; ties on a plateau: the first pixel
    zf = np.ascontiguousarray(zmap, dtype=np.float32)
    use = mask is not None
    cy, cx, nb = maxima_3x3(zf, np.float32(lo), np.ascontiguousarray(mask, dtype=bool)
                            if use else _NO_MASK, use)
    coef = nb @ _QUAD_PINV.T  # (n, 6): a, b(x), c(y), d(x^2), e(xy), f(y^2)
    hyy, hxy, hxx = 2 * coef[:, 5], coef[:, 4], 2 * coef[:, 3]
    det = hyy * hxx - hxy * hxy
    good = (det > 0) & (hyy < 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        dy = np.where(good, (-coef[:, 2] * hxx + coef[:, 1] * hxy) / det, 0.0)
        dx = np.where(good, (-coef[:, 1] * hyy + coef[:, 2] * hxy) / det, 0.0)
    dy, dx = np.clip(dy, -1.0, 1.0), np.clip(dx, -1.0, 1.0)
    zq = (coef[:, 0] + coef[:, 1] * dx + coef[:, 2] * dy + coef[:, 3] * dx * dx
          + coef[:, 4] * dx * dy + coef[:, 5] * dy * dy)
    zpk = np.maximum(np.where(good, zq, -np.inf), nb[:, 4])
    return cy, cx, cy + dy, cx + dx, zpk


def _select(cy, cx, zpk, it, pack, u, tol, psf_sigma):
    """One source per maximum, highest first: a maximum is its own source when its z, less
    what the sources kept so far put there (their z times the template's autocorrelation at
    the lag, rho) and the tolerances (``tol`` + NMS_MODEL_TOLERANCE of that prediction),
    still reaches u; the others count in the nearest kept source's ``area``. Within a
    trail's length of a brighter source, its z's shape is the template's only to the
    tile's mismatch (a flat top with maxima at its corners when the template is turned
    against the trail, as for roll): trusted to tau z_i (:data:`SHAPE_MISMATCH_GAIN`;
    the loop compiled, :func:`select_sources`)."""
    order = np.argsort(-zpk, kind="stable").astype(np.int64)
    return select_sources(order, np.asarray(cy, np.int64), np.asarray(cx, np.int64),
                          np.asarray(zpk, np.float64), np.asarray(it, np.int64),
                          np.asarray(tol, np.float64), float(u), *pack.rho_arrays,
                          pack.length, pack.tau, pack.direction, float(psf_sigma),
                          NMS_MODEL_TOLERANCE, SHAPE_ACROSS_SIGMA * psf_sigma + 1.0)


def _subtract(zres, pred, org, cy, cx, zpk, it, pack, psf_sigma):
    """The z that kept sources put around them, ``zpk rho(. - p)``, taken from ``zres`` (a
    field whose pixel (0, 0) is the frame's ``org``) and its magnitude added to ``pred``:
    the prediction's own error (the tile's template is not the star's, its end points off
    by up to TILE_MISMATCH_PX, a larger fraction of a shorter trail), and within its
    trail's length tau z_i (:func:`_select`; the loop compiled,
    :func:`subtract_sources`)."""
    subtract_sources(zres, pred, int(org[0]), int(org[1]), np.asarray(cy, np.int64),
                     np.asarray(cx, np.int64), np.asarray(zpk, np.float64),
                     np.asarray(it, np.int64), *pack.rho_arrays, pack.residual_tol,
                     pack.tau, pack.length + 3.0 * psf_sigma, pack.direction,
                     SHAPE_ACROSS_SIGMA * psf_sigma + 1.0)


class _Pack:
    """The tiles' figures the compiled source loops read (:func:`select_sources`,
    :func:`subtract_sources`): their autocorrelations flattened into one array with
    offsets and shapes, and per tile the trail's length, direction, shape trust tau and
    residual tolerance."""

    def __init__(self, tiles):
        rhos = [t.rho for t in tiles]
        sizes = np.array([r.size for r in rhos], np.int64)
        self.rho_arrays = (
            np.ascontiguousarray(np.concatenate([r.ravel() for r in rhos]), np.float32)
            if rhos else np.zeros(0, np.float32),
            np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int64),
            np.array([r.shape[0] for r in rhos], np.int64),
            np.array([r.shape[1] for r in rhos], np.int64))
        self.length = np.array([t.tpl.length_px for t in tiles], np.float64)
        self.direction = np.ascontiguousarray(
            np.array([t.direction for t in tiles], np.float64).reshape(-1, 2))
        self.tau = np.array([min(SHAPE_MISMATCH_GAIN * TILE_MISMATCH_PX
                                 / max(t.tpl.length_px, 1.0), 1.0) for t in tiles])
        self.residual_tol = np.array([min(_residual_tolerance(t.tpl.length_px), 1.0)
                                      for t in tiles])


def _tile_maxima(fields, tiles, pack, lo, residual=None, psf_sigma=1.0, stitched=None):
    """Local maxima above ``lo`` in each tile's own field (its core only; neighbours from its
    grown area), as arrays (row, col, y, x, z, Phi / z, tile, tolerance). Without
    ``residual``, ``stitched`` = (z, Phi, tile index) of the frame gives the maxima off the
    tiles' seams at once and each tile's own field those on its seam. With ``residual`` =
    (rows, cols, z, tiles) of kept sources: in the field less their predicted z (tiles whose
    prediction is trusted, ``residual_ok``), the tolerance from :func:`_subtract`."""
    out = [[] for _ in range(8)]

    def add(*vals):
        for lst, v in zip(out, vals, strict=True):
            lst.append(v)

    if residual is None and stitched is not None:
        zs, fs, tile_of = stitched
        ry, rx, fy, fx, zp = _local_maxima(zs, lo)
        it = tile_of[ry, rx]
        off_seam = np.array([not tiles[i].seam[y - tiles[i].y0, x - tiles[i].x0]
                             for y, x, i in zip(ry, rx, it, strict=True)], bool)
        ry, rx, fy, fx, zp, it = (a[off_seam] for a in (ry, rx, fy, fx, zp, it))
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = fs[ry, rx] / zs[ry, rx]
        add(ry, rx, fy, fx, zp, ratio, it, np.zeros(ry.size))
    if residual is not None:  # the kept sources' reach: their autocorrelations' half sizes
        ki = np.asarray(residual[3], np.int64)
        reach_y = int(pack.rho_arrays[2][ki].max()) // 2 if ki.size else 0
        reach_x = int(pack.rho_arrays[3][ki].max()) // 2 if ki.size else 0
    for it, z0, ft, z0_32 in fields:
        t = tiles[it]
        org = (t.y0, t.x0)
        zt = z0_32  # the maxima are looked for in float32 (:func:`_local_maxima`)
        tol_map = None
        mask = None
        if residual is not None:
            if not t.residual_ok:
                continue
            ky, kx, kz, ki = residual
            near = ((ky >= t.y0 - reach_y) & (ky < t.y1 + reach_y) & (kx >= t.x0 - reach_x)
                    & (kx < t.x1 + reach_x))
            if not near.any():
                continue
            zt = zt.copy()
            tol_map = np.zeros_like(zt)
            _subtract(zt, tol_map, org, ky[near], kx[near], kz[near], ki[near], pack,
                      psf_sigma)
        elif stitched is not None:
            mask = t.seam
            if not np.any(np.nan_to_num(z0[mask], nan=-np.inf) > lo):
                continue
        ry, rx, fy, fx, zp = _local_maxima(zt, lo, mask)
        c0y, c1y, c0x, c1x = t.core
        ry, rx = ry + org[0], rx + org[1]
        inc = (ry >= c0y) & (ry < c1y) & (rx >= c0x) & (rx < c1x)
        ry, rx, fy, fx, zp = ry[inc], rx[inc], fy[inc] + org[0], fx[inc] + org[1], zp[inc]
        with np.errstate(divide="ignore", invalid="ignore"):  # Phi / z: the normaliser's
            ratio = ft[ry - org[0], rx - org[1]] / z0[ry - org[0], rx - org[1]]
        tol = (tol_map[ry - org[0], rx - org[1]]
               if tol_map is not None else np.zeros(ry.size))
        add(ry, rx, fy, fx, zp, ratio, np.full(ry.size, it), tol)
    return tuple(np.concatenate(v) if v else np.zeros(0) for v in out)


def _peaks(z, fields, tiles, pack, bkg: Background, u: float, psf_sigma: float, flux_map,
           tile_of):
    """Local maxima of z above u, refined to sub-pixel, one per source (module notes): the
    maxima of each tile's z, then those of z less the kept sources' predicted z (a fainter
    star on a brighter one's flank, no maximum of its own in z)."""
    h, w = z.shape
    cy, cx, fy, fx, zpk, ratio, it, tol = _tile_maxima(fields, tiles, pack,
                                                       PEAK_SEARCH_FRACTION * u,
                                                       stitched=(z, flux_map, tile_of))
    up = zpk >= u
    if not up.any():
        return _empty_table()
    cy, cx, fy, fx, zpk, ratio = (a[up] for a in (cy, cx, fy, fx, zpk, ratio))
    cy, cx, it = cy.astype(int), cx.astype(int), it[up].astype(int)
    keep, area = _select(cy, cx, zpk, it, pack, u, np.zeros(cy.size), psf_sigma)
    k1 = np.flatnonzero(keep)
    parts = [(cy[k1], cx[k1], fy[k1], fx[k1], zpk[k1], ratio[k1], it[k1], area[k1])]
    # a second look: each tile's z less what the kept sources predict there
    r = _tile_maxima(fields, tiles, pack, PEAK_SEARCH_FRACTION * u,
                     residual=(cy[k1], cx[k1], zpk[k1], it[k1]), psf_sigma=psf_sigma)
    ry, rx, rfy, rfx, rz, rratio, rit, rtol = r
    up = rz - rtol >= u
    if up.any():
        ry, rx, rfy, rfx, rz, rratio, rtol = (a[up] for a in (ry, rx, rfy, rfx, rz, rratio,
                                                               rtol))
        ry, rx, rit = ry.astype(int), rx.astype(int), rit[up].astype(int)
        keep2, area2 = _select(ry, rx, rz, rit, pack, u, rtol, psf_sigma)
        parts.append((ry[keep2], rx[keep2], rfy[keep2], rfx[keep2], rz[keep2], rratio[keep2],
                      rit[keep2], area2[keep2]))
    cy, cx, fy, fx, zpk, ratio, it, area = (np.concatenate(v) for v in zip(*parts, strict=True))
    cy, cx, it = cy.astype(int), cx.astype(int), it.astype(int)
    flux = ratio * zpk  # the least-squares amplitude (z and Phi share the normaliser)
    length = np.array([tiles[i].tpl.length_px for i in it])
    dirs = np.array([tiles[i].direction for i in it]).reshape(-1, 2)
    k = np.arange(cy.size)
    rows = {
        "x_px": fx[k], "y_px": fy[k], "flux": flux[k],
        "x_peak": cx[k], "y_peak": cy[k], "peak": zpk[k], "area_px": area[k],
        "background": bkg.level[cy[k], cx[k]].astype(np.float64),
        "rms": bkg.rms[cy[k], cx[k]].astype(np.float64), "snr": zpk[k],
        "sharpness": np.full(k.size, np.nan), "saturated": np.zeros(k.size, bool),
        "x_mid_px": fx[k], "y_mid_px": fy[k], "trail_length_px": length[k],
        "x_light_px": fx[k] + np.array([tiles[i].tpl.centroid_offset_px[0] for i in it[k]]),
        "y_light_px": fy[k] + np.array([tiles[i].tpl.centroid_offset_px[1] for i in it[k]]),
        "trail_dx": dirs[k, 0], "trail_dy": dirs[k, 1],
    }
    half = np.ceil(length[k] / 2.0 + 3.0 * psf_sigma).astype(int)
    rows.update(x_min=np.maximum(cx[k] - half, 0), x_max=np.minimum(cx[k] + half, w - 1),
                y_min=np.maximum(cy[k] - half, 0), y_max=np.minimum(cy[k] + half, h - 1))
    rows["x"], rows["y"] = rows["x_px"], rows["y_px"]
    cols = ["x_px", "y_px", "flux"] + [c for c in DETECTION_COLUMNS if c != "flux"] + [
        "x_mid_px", "y_mid_px", "trail_length_px", "x_light_px", "y_light_px", "trail_dx",
        "trail_dy"]
    order = _descending(rows["flux"])
    return pd.DataFrame({c: np.asarray(rows[c])[order] for c in cols})


def _descending(v):
    """The order of ``DataFrame.sort_values(ascending=False)`` on the values ``v`` (pandas'
    ``nargsort``: the non-NaN values reversed, argsorted (quicksort), the order reversed
    back; the NaNs last in their order), without building the table twice."""
    v = np.asarray(v, float)
    nan = np.isnan(v)
    idx = np.arange(v.size)
    vals, at = v[~nan][::-1], idx[~nan][::-1]
    return np.concatenate([at[vals.argsort(kind="quicksort")][::-1], idx[nan]])

"""Motion-blur point-spread functions from the angular rate (paper Sec. 4.1, Eqs. 8-12).

A star that moves over the focal plane during the exposure leaves the trail
``g = f * h`` (Eq. 8) where ``h`` is the time-averaged track of the star, a line density of
total weight 1 (Eq. 12: ``1/l`` along a segment of length ``l``). This module samples ``h`` on
the pixel grid as a small normalised kernel.

Kernel origin (which truth position a restored star corresponds to)
-------------------------------------------------------------------
Eq. 12 runs from 0 to ``l``: the segment starts at the kernel origin. Deconvolving with such a
kernel puts each star back at its position at the *start* of the exposure. Here the origin is
explicit: :class:`MotionPSF` carries ``origin_rc``, the (row, column) index of the kernel pixel
whose centre is the star's position at ``anchor_time_s``. ``anchor="start"`` (the default, the
paper's convention) gives ``anchor_time_s = 0``; ``"mid"`` the mid-exposure position;
``"end"`` the end. A star restored with the kernel appears at its focal-plane position at
``anchor_time_s``; the *blurred* star's centroid sits at ``anchor + centroid_offset_px``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numba
import numpy as np
from scipy.special import erf

from .._filters import fixed_order_matmul

__all__ = ["MotionBlur", "MotionPSF", "local_psf_trail", "motion_psf", "track_pixels"]

_ANCHORS = {"start": 0.0, "mid": 0.5, "end": 1.0}
_TRACKS = ("exact", "linear")


@dataclass(frozen=True, eq=False)
class MotionPSF:
    """A sampled motion PSF with an explicit origin.

    Attributes
    ----------
    kernel : ndarray, shape (kh, kw), float64
        Pixel-area-integrated line PSF, non-negative, summing to 1.
    origin_rc : tuple of int
        (row, column) index in ``kernel`` of the pixel whose centre is the star's position at
        ``anchor_time_s``. Convolving a point at pixel p with the kernel spreads it over
        ``p - origin_rc + (row, col)``.
    anchor_time_s : float
        Time within the exposure (0 = start) that the origin represents.
    start_offset_px, end_offset_px : tuple of float
        (dx, dy) of the star at exposure start / end relative to the anchor position.
    centroid_offset_px : tuple of float
        (dx, dy) of the kernel's first moment relative to the anchor: where a blurred trail's
        centroid sits relative to the anchor position.
    length_px : float
        Path length of the track during the exposure (Eq. 10's ``l``).
    """

    kernel: np.ndarray
    origin_rc: tuple[int, int]
    anchor_time_s: float
    start_offset_px: tuple[float, float]
    end_offset_px: tuple[float, float]
    centroid_offset_px: tuple[float, float]
    length_px: float
    _key: bytes = field(default=b"", repr=False)

    @property
    def shape(self) -> tuple[int, int]:
        return self.kernel.shape

    def cache_key(self) -> bytes:
        """A hashable digest of kernel and origin (used to cache filters built from it)."""
        return self._key


def as_omega_rad_s(omega_rad_s) -> np.ndarray:
    """The angular-velocity vector (3,) in rad/s, checked finite."""
    omega = np.asarray(omega_rad_s, dtype=float)
    if omega.shape != (3,):
        msg = f"omega_rad_s must be a 3-vector (rad/s, sensor frame), got shape {omega.shape}"
        raise ValueError(msg)
    if not np.all(np.isfinite(omega)):
        msg = f"omega_rad_s must be finite (rad/s), got {omega_rad_s!r}"
        raise ValueError(msg)
    return omega


def _footprint_weights(coord: np.ndarray, lo: int, n: int, sigma_px: float) -> np.ndarray:
    """Weights (m, n) of 1-D footprints centred at ``coord`` over pixels lo..lo+n-1.

    sigma_px == 0: a one-pixel box (overlap = the linear-interpolation "tent" weights);
    sigma_px > 0: a Gaussian integrated over each pixel (erf differences).
    """
    centres = lo + np.arange(n)
    d = centres[None, :] - coord[:, None]
    if sigma_px == 0:
        return np.clip(1.0 - np.abs(d), 0.0, None)
    s = np.sqrt(2.0) * sigma_px
    return 0.5 * (erf((d + 0.5) / s) - erf((d - 0.5) / s))


def _sample_kernel(dx: np.ndarray, dy: np.ndarray, sigma_px: float):
    """Average footprints over track samples (dx, dy relative to the anchor)."""
    pad = 1 if sigma_px == 0 else int(np.ceil(4.0 * sigma_px)) + 1
    x0 = int(np.floor(dx.min())) - pad
    x1 = int(np.ceil(dx.max())) + pad
    y0 = int(np.floor(dy.min())) - pad
    y1 = int(np.ceil(dy.max())) + pad
    wx = _footprint_weights(dx, x0, x1 - x0 + 1, sigma_px)
    wy = _footprint_weights(dy, y0, y1 - y0 + 1, sigma_px)
    kernel = fixed_order_matmul(wy.T, wx)  # (kh, kw): sum over samples of outer products
    # trim all-zero borders left by the generous padding
    rows = np.flatnonzero(kernel.sum(axis=1) > 0)
    cols = np.flatnonzero(kernel.sum(axis=0) > 0)
    r0, r1, c0, c1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
    # keep the origin inside the kernel even for zero-length blur
    r0, r1 = min(r0, -y0), max(r1, -y0 + 1)
    c0, c1 = min(c0, -x0), max(c1, -x0 + 1)
    kernel = kernel[r0:r1, c0:c1]
    kernel /= kernel.sum()
    return kernel, (-y0 - r0, -x0 - c0)


#: share of the local PSF's light the kernel keeps about its centroid (its radius,
#: ``PSFGrid.encircled_radius_px``; a lens's coma flare holds the last per cent out to ~18 px
#: and would widen every kernel and template by that much for 1 % of the light)
LOCAL_PSF_ENERGY = 0.99
#: the track is cut into pieces of at most this length (px), each with the local PSF at its
#: middle (the PSF changes with the radius and turns with the azimuth along a long trail):
#: against the lens renderer's 127 px trails (tools/local_psf_kernel_numbers.py, 10 deg/s
#: about x) the residual is 0.0885 median with one piece, 0.0658 with 64 px, 0.0638 with
#: 32 px, 0.0632 with 16 px; each piece's stamp costs ~8 ms (64 px pieces halve a
#: restoration window's kernel time, but on 10 frames of eval limit at 10 deg/s about x
#: trail_matched then misidentified one frame that 32 px pieces identify)
LOCAL_PSF_SEGMENT_PX = 32.0
#: the coarsest lattice (px) the pixel-integrated local PSF is interpolated on (linearly:
#: the pixel's box has smoothed it over 1 px): a Gaussian grid's kernel is then within
#: 0.2-1.5 % (L2) of the erf-integrated Gaussian kernel for sigma 1.5-0.7 px (0.125 px:
#: 0.05-0.5 %, at 1.7x the time)
LOCAL_PSF_LATTICE_PX = 0.25


def _local_psf_kernel(dx: np.ndarray, dy: np.ndarray, psf, x_a: float, y_a: float):
    """The time-averaged track (dx, dy relative to the anchor at (x_a, y_a)) convolved with
    the camera's local PSF (a ``PSFGrid``), pixel-integrated, normalised.

    Kernel value of the pixel at integer offset X: the mean over the track samples of
    Q(X - d_t), Q the local PSF integrated over a 1 px square (``pixel_psf`` on the grid's
    lattice, then every few lattice points: a lattice of :data:`LOCAL_PSF_LATTICE_PX`). The
    samples are laid on that lattice by cloud in cell (Q linearly interpolated between
    lattice points) and convolved with Q piece by piece of the track
    (:data:`LOCAL_PSF_SEGMENT_PX`), each piece's PSF the grid's at its middle
    (``PSFGrid.stamp_at``: the radial stamp blended at its radius, turned to its azimuth),
    cut to the radius holding :data:`LOCAL_PSF_ENERGY` of its light."""
    from scipy.signal import fftconvolve

    from ..centroids._psf_grid_fit import pixel_psf

    s = float(psf.sample_px)
    k_fine = int(round(1.0 / s))
    if abs(k_fine * s - 1.0) > 1e-9:
        msg = f"psf.sample_px must be 1 / a whole number of px for a kernel, got {s!r}"
        raise ValueError(msg)
    # lattice points per px: the grid's, thinned by a whole factor to no finer than
    # LOCAL_PSF_LATTICE_PX
    step = max(1, int(LOCAL_PSF_LATTICE_PX * k_fine))
    while k_fine % step:
        step -= 1
    k = k_fine // step
    n = dx.size
    cx, cy = psf.principal_point_px
    arc = np.r_[0.0, np.cumsum(np.hypot(np.diff(dx), np.diff(dy)))]
    n_seg = max(1, int(math.ceil(arc[-1] / LOCAL_PSF_SEGMENT_PX)))
    bounds = np.linspace(0, n, n_seg + 1).round().astype(int)
    pieces = []
    for a, b in zip(bounds[:-1], bounds[1:], strict=True):
        if b <= a:
            continue
        mid = (a + b - 1) // 2
        xm, ym = x_a + float(dx[mid]), y_a + float(dy[mid])
        hw = psf.encircled_radius_px(math.hypot(xm - cx, ym - cy), LOCAL_PSF_ENERGY)
        q, lo = pixel_psf(psf.stamp_at(xm, ym, half_px=hw + 1.0), s)
        # every step-th lattice point: offsets (i step + lo) s = (i + lo / step) / k px
        q, lo = q[::step, ::step], lo / step
        pieces.append((a, b, q, lo, int(math.ceil(-lo / k)) + 1))
    reach = max(p[4] for p in pieces)
    x0 = int(math.floor(dx.min())) - reach
    x1 = int(math.ceil(dx.max())) + reach
    y0 = int(math.floor(dy.min())) - reach
    y1 = int(math.ceil(dy.max())) + reach
    kernel = np.zeros((y1 - y0 + 1, x1 - x0 + 1))
    for a, b, q, lo, r in pieces:
        # this piece's box of pixels (its own reach), its lattice index m of sample t:
        # (d_t - bx0) k + c, c = lo - floor(lo); the full convolution's index
        # j = (X - bx0) k - floor(lo) then holds K(X) (Q's lattice point (i + lo) / k,
        # linearly interpolated)
        sx, sy = dx[a:b], dy[a:b]
        bx0, by0 = int(math.floor(sx.min())) - r, int(math.floor(sy.min())) - r
        bx1, by1 = int(math.ceil(sx.max())) + r, int(math.ceil(sy.max())) + r
        c = lo - math.floor(lo)
        px = (sx - bx0) * k + c
        py = (sy - by0) * k + c
        jx, jy = np.floor(px).astype(int), np.floor(py).astype(int)
        fx, fy = px - jx, py - jy
        ny, nx = int(jy.max()) + 2, int(jx.max()) + 2
        dens = np.zeros(ny * nx)
        for oy, ox, wgt in ((0, 0, (1 - fy) * (1 - fx)), (0, 1, (1 - fy) * fx),
                            (1, 0, fy * (1 - fx)), (1, 1, fy * fx)):
            dens += np.bincount((jy + oy) * nx + jx + ox, weights=wgt, minlength=ny * nx)
        full = fftconvolve(dens.reshape(ny, nx), q, mode="full")
        sh = -int(math.floor(lo))
        jr = np.arange(by1 - by0 + 1) * k + sh
        jc = np.arange(bx1 - bx0 + 1) * k + sh
        okr, okc = jr < full.shape[0], jc < full.shape[1]
        kernel[by0 - y0:by1 - y0 + 1, bx0 - x0:bx1 - x0 + 1][np.ix_(okr, okc)] += \
            full[np.ix_(jr[okr], jc[okc])]
    kernel = np.maximum(kernel, 0.0)  # the FFT's round-off about zero
    tot = kernel.sum()
    rows = np.flatnonzero(kernel.sum(axis=1) > 1e-12 * tot)
    cols = np.flatnonzero(kernel.sum(axis=0) > 1e-12 * tot)
    r0, r1 = min(rows[0], -y0), max(rows[-1] + 1, -y0 + 1)
    c0, c1 = min(cols[0], -x0), max(cols[-1] + 1, -x0 + 1)
    kernel = kernel[r0:r1, c0:c1]
    kernel /= kernel.sum()
    return kernel, (-y0 - r0, -x0 - c0)


def local_psf_trail(x_px, y_px, psf) -> tuple[np.ndarray, int, int]:
    """The time-averaged track samples (x, y) convolved with a local PSF grid, on the frame's
    own pixels: the kernel :func:`motion_psf` builds with ``psf`` (its pieces, lattice and
    energy cut), anchored at a whole pixel so that its values are those of whole pixels
    (a trail model's, e.g. the Cramér-Rao bound's, where the star sits at a sub-pixel phase).

    Parameters
    ----------
    x_px, y_px : array_like (n,)
        The star's positions (px) at n equally weighted time samples.
    psf : starbench.scenes.PSFGrid
        The camera's local optical PSF.

    Returns
    -------
    kernel : ndarray (kh, kw)
        Sums to 1.
    row0, col0 : int
        The frame pixel (row, column) of ``kernel[0, 0]``.
    """
    x = np.asarray(x_px, float).ravel()
    y = np.asarray(y_px, float).ravel()
    if x.size == 0 or y.size != x.size or not np.all(np.isfinite(np.r_[x, y])):
        msg = f"x_px and y_px must be finite, non-empty and of one length, got {x.size}, {y.size}"
        raise ValueError(msg)
    xa, ya = round(float(x.mean())), round(float(y.mean()))
    kernel, (orow, ocol) = _local_psf_kernel(x - xa, y - ya, psf, float(xa), float(ya))
    return kernel, int(ya - orow), int(xa - ocol)


def _general_kernel(omega, v, vel, est_len, n, exposure_s, t_a, track, cx, cy, f, x_a, y_a,
                    sigma_px, distortion=None, local_psf=None):
    """Track samples, kernel, end offsets, path length and first moment (any track, any
    footprint; :func:`_exact_tent_kernel` is the compiled exact-track, box-footprint case)."""
    t = (np.arange(n) + 0.5) / n * exposure_s - t_a  # midpoint rule, relative to the anchor
    t_ends = np.array([-t_a, exposure_s - t_a])
    if track == "linear":
        dx, dy = vel[0] * t, vel[1] * t
        ends = np.outer(t_ends, vel)
    else:
        # the exact track (as ``starbench.sim.track_px``): v(t) = R(-omega t) v0 by
        # Rodrigues, then the pinhole
        v0 = v / math.sqrt(v @ v)
        wmag = math.sqrt(float(omega @ omega))
        k = omega / wmag if wmag > 0 else np.array([0.0, 0.0, 1.0])
        tt = np.concatenate([t, t_ends])
        ang = -wmag * tt
        c, sn = np.cos(ang)[:, None], np.sin(ang)[:, None]
        kxv = np.array([k[1] * v0[2] - k[2] * v0[1], k[2] * v0[0] - k[0] * v0[2],
                        k[0] * v0[1] - k[1] * v0[0]])
        vt = v0 * c + kxv * sn + k * float(k @ v0) * (1.0 - c)
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = np.where(vt[:, 2] > 0, 1.0 / vt[:, 2], np.nan)
        xs, ys = track_pixels(vt[:, 0] * inv, vt[:, 1] * inv, f, cx, cy, distortion)
        dx, dy = xs[:n] - x_a, ys[:n] - y_a
        ends = np.stack([xs[n:] - x_a, ys[n:] - y_a], axis=1)
        if not np.all(np.isfinite(np.r_[dx, dy, ends.ravel()])):
            msg = "the star leaves the visible hemisphere during the exposure (track not finite)"
            raise ValueError(msg)
    if local_psf is not None:
        kernel, origin = _local_psf_kernel(dx, dy, local_psf, x_a, y_a)
    else:
        kernel, origin = _sample_kernel(dx, dy, sigma_px)
    if track == "linear":
        length = est_len
    else:
        length = float(np.sum(np.hypot(np.diff(np.r_[ends[0, 0], dx, ends[1, 0]]),
                                       np.diff(np.r_[ends[0, 1], dy, ends[1, 1]]))))
    rr, cc = np.indices(kernel.shape)
    cen = (float(np.sum(kernel * (cc - origin[1]))), float(np.sum(kernel * (rr - origin[0]))))
    return kernel, origin, ends, length, cen


def track_pixels(xn, yn, f_px: float, cx: float, cy: float, distortion=None):
    """Pixel positions of pinhole-normalised track points (X/Z, Y/Z).

    Through the camera's lens distortion when one is given (the track a star's light follows on
    the detector), else the pinhole; the kernels and the trail templates take their tracks from
    here.

    Parameters
    ----------
    xn, yn : array_like
        Pinhole-normalised coordinates X/Z, Y/Z.
    f_px : float
        Focal length, px.
    cx, cy : float
        Principal point, px.
    distortion : starbench.scenes.BrownConrady or starbench.scenes.RadialDistortion, optional
        The lens distortion; None (or an identity distortion): the pinhole.

    Returns
    -------
    x_px : numpy.ndarray
        Columns, px.
    y_px : numpy.ndarray
        Rows, px.
    """
    if distortion is not None and not distortion.is_identity:
        xn, yn = distortion.distort(xn, yn)
    return cx + f_px * np.asarray(xn, dtype=float), cy + f_px * np.asarray(yn, dtype=float)


def _pinhole_position(distortion, x_px, y_px, f_px, cx, cy):
    """The pinhole-normalised (X/Z, Y/Z) of pixel (x, y) (the distortion inverted)."""
    xn, yn = (x_px - cx) / f_px, (y_px - cy) / f_px
    if distortion is not None and not distortion.is_identity:
        xn, yn = (float(v) for v in distortion.undistort(xn, yn))
        if not (math.isfinite(xn) and math.isfinite(yn)):
            msg = (f"position_px = ({x_px}, {y_px}) px lies beyond the lens distortion's "
                   "range (its inverse does not converge there)")
            raise ValueError(msg)
    return xn, yn


@numba.njit(cache=True, nogil=True)
def _exact_tent_kernel(v0, k, wmag, exposure_s, t_a, n, cx, cy, f, x_a, y_a):  # pragma: no cover
    """The exact track's kernel with one-pixel box footprints, compiled.

    The same model as :func:`_general_kernel` with ``track="exact"`` and ``sigma_px=0``:
    n midpoint-rule samples of v(t) = R(-omega t) v0 (Rodrigues), projected by the pinhole;
    each sample's unit box overlaps two pixels per axis with the linear-interpolation weights
    (1 - frac, frac); the kernel is their average, cropped to its non-zero rows and columns
    (keeping the origin) and normalised. Returns (kernel, origin_rc, ends (2, 2), path
    length, first moment (dx, dy)); ends are NaN if the track leaves the hemisphere.
    """
    kdv = k[0] * v0[0] + k[1] * v0[1] + k[2] * v0[2]
    kx0 = k[1] * v0[2] - k[2] * v0[1]
    kx1 = k[2] * v0[0] - k[0] * v0[2]
    kx2 = k[0] * v0[1] - k[1] * v0[0]
    m = n + 2
    dx = np.empty(m)
    dy = np.empty(m)
    finite = True
    for i in range(m):
        if i < n:
            t = (i + 0.5) / n * exposure_s - t_a
        elif i == n:
            t = -t_a
        else:
            t = exposure_s - t_a
        ang = -wmag * t
        c = math.cos(ang)
        sn = math.sin(ang)
        vx = v0[0] * c + kx0 * sn + k[0] * kdv * (1.0 - c)
        vy = v0[1] * c + kx1 * sn + k[1] * kdv * (1.0 - c)
        vz = v0[2] * c + kx2 * sn + k[2] * kdv * (1.0 - c)
        if vz > 0:
            dx[i] = cx + f * vx / vz - x_a
            dy[i] = cy + f * vy / vz - y_a
        else:
            dx[i] = np.nan
            dy[i] = np.nan
            finite = False
    ends = np.empty((2, 2))
    ends[0, 0], ends[0, 1], ends[1, 0], ends[1, 1] = dx[n], dy[n], dx[n + 1], dy[n + 1]
    if not finite:
        ends[:] = np.nan
        return np.zeros((1, 1)), np.zeros(2, np.int64), ends, np.nan, np.zeros(2)
    xmin, xmax, ymin, ymax = dx[0], dx[0], dy[0], dy[0]
    for i in range(1, n):
        xmin, xmax = min(xmin, dx[i]), max(xmax, dx[i])
        ymin, ymax = min(ymin, dy[i]), max(ymax, dy[i])
    # pixel centres x0 .. x1 hold the kernel's columns (one pixel of padding, as the general
    # path's box footprint); the origin pixel (0, 0) offset is always inside
    x0 = min(int(math.floor(xmin)) - 1, 0)
    x1 = max(int(math.ceil(xmax)) + 1, 0)
    y0 = min(int(math.floor(ymin)) - 1, 0)
    y1 = max(int(math.ceil(ymax)) + 1, 0)
    acc = np.zeros((y1 - y0 + 1, x1 - x0 + 1))
    for i in range(n):
        fx = dx[i] - x0
        fy = dy[i] - y0
        jx = int(math.floor(fx))
        jy = int(math.floor(fy))
        ax = fx - jx
        ay = fy - jy
        acc[jy, jx] += (1.0 - ay) * (1.0 - ax)
        acc[jy, jx + 1] += (1.0 - ay) * ax
        acc[jy + 1, jx] += ay * (1.0 - ax)
        acc[jy + 1, jx + 1] += ay * ax
    # crop to the non-zero rows/columns, keeping the origin (-y0, -x0)
    hh, ww = acc.shape
    r0, r1, c0, c1 = -y0, -y0 + 1, -x0, -x0 + 1
    for r in range(hh):
        for c in range(ww):
            if acc[r, c] > 0:
                r0, r1 = min(r0, r), max(r1, r + 1)
                c0, c1 = min(c0, c), max(c1, c + 1)
    kernel = acc[r0:r1, c0:c1].copy()
    total = kernel.sum()
    kernel /= total
    origin = np.array([-y0 - r0, -x0 - c0], np.int64)
    mx = 0.0
    my = 0.0
    for r in range(kernel.shape[0]):
        for c in range(kernel.shape[1]):
            mx += kernel[r, c] * (c - origin[1])
            my += kernel[r, c] * (r - origin[0])
    length = math.hypot(dx[0] - ends[0, 0], dy[0] - ends[0, 1])
    for i in range(1, n):
        length += math.hypot(dx[i] - dx[i - 1], dy[i] - dy[i - 1])
    length += math.hypot(ends[1, 0] - dx[n - 1], ends[1, 1] - dy[n - 1])
    cen = np.empty(2)
    cen[0], cen[1] = mx, my
    return kernel, origin, ends, length, cen


def motion_psf(
    *,
    omega_rad_s,
    exposure_s: float,
    focal_length_px: float,
    position_px=None,
    principal_point_px=None,
    anchor: str = "start",
    track: str = "exact",
    oversample: int = 16,
    psf_sigma_px: float = 0.0,
    distortion=None,
    psf=None,
) -> MotionPSF:
    """Motion PSF of a star at ``position_px`` for a sensor turning at ``omega_rad_s``.

    Parameters
    ----------
    omega_rad_s : array_like of 3 floats
        Angular velocity of the sensor, rad/s, sensor frame (``Rate.omega_rad_s``;
        ``Rate.from_deg_s(10, "z")`` is a 10 deg/s roll).
    exposure_s : float
        Exposure time T in s (> 0).
    focal_length_px : float
        Focal length over pixel pitch (> 0).
    position_px : (float, float), optional
        (x, y) pixel position of the star at the anchor time. Default: the principal point.
    principal_point_px : (float, float), optional
        (cx, cy) in pixels; required when ``position_px`` is given. For a W x H frame it is
        ((W - 1)/2, (H - 1)/2).
    anchor : {'start', 'mid', 'end'}
        Which instant of the exposure the kernel origin represents (see the module notes).
    track : {'exact', 'linear'}
        'exact': the track from the pinhole projection of the rotating direction
        (``starbench.sim.track_px``): an arc for roll, with the projection's scale change off
        axis. 'linear': the paper's straight segment (Eqs. 10 and 12) along the local image
        velocity at the anchor, of length ``|v| T`` -- ``f |omega| T`` at the boresight for a
        cross-boresight rate and ``r omega_z T`` at radius r for roll.
    oversample : int
        Track samples per pixel of trail length (midpoint rule in time; at least 16 in all).
    psf_sigma_px : float
        0 (default): the pure motion kernel for restoration. > 0: also convolve with a Gaussian
        optical PSF of this sigma (useful to render trails).
    distortion : BrownConrady or RadialDistortion, optional
        The camera's lens distortion (``Camera.distortion``): ``position_px`` is then a
        distorted (observed) pixel, and the track is the pinhole track of its direction
        mapped through the distortion (:func:`track_pixels`), the track the star's light
        follows; its length and the kernel's moments are the distorted track's. With
        ``track='linear'`` the segment follows the distorted image velocity (the
        distortion's Jacobian times the pinhole's).
    psf : starbench.scenes.PSFGrid, optional
        The camera's local optical PSF (``Camera.psf``): the kernel is then the track
        convolved with the grid's PSF along it (its stamp at the track's position, turned to
        the radial direction there, pixel-integrated; one PSF per
        :data:`LOCAL_PSF_SEGMENT_PX` of track), cut to the radius holding
        :data:`LOCAL_PSF_ENERGY` of its light and normalised. Not with ``psf_sigma_px > 0``.

    Returns
    -------
    MotionPSF

    Notes
    -----
    Eq. 12 gives h as a line density 1/l on a segment. A line has no pixel values; here each
    track sample carries a one-pixel square footprint and the kernel value of pixel k is the
    time-averaged overlap area of that square with pixel k (for ``psf_sigma_px > 0`` the
    footprint is the Gaussian, integrated over the pixel with erf differences). The overlap
    of a unit square with the pixel grid is the linear-interpolation weight, so the kernel's
    first moment equals the track's time-averaged displacement exactly and ``f (*) h``
    reproduces sub-pixel shifts; nearest-pixel drawing would not.

    Departure from the paper: Eq. 11 as printed adds the x and y sinc factors, which is not the
    Fourier transform of Eq. 12 (that is a single sinc along the trail direction); the kernel
    here is built in the pixel domain and transformed numerically by ``restore``.
    """
    if not (np.isfinite(exposure_s) and exposure_s > 0):
        msg = f"exposure_s must be > 0 s, got {exposure_s!r}"
        raise ValueError(msg)
    if not (np.isfinite(focal_length_px) and focal_length_px > 0):
        msg = f"focal_length_px must be > 0 px, got {focal_length_px!r}"
        raise ValueError(msg)
    if anchor not in _ANCHORS:
        msg = f"anchor only takes values from: {sorted(_ANCHORS)}, got {anchor!r}"
        raise ValueError(msg)
    if track not in _TRACKS:
        msg = f"track only takes values from: {sorted(_TRACKS)}, got {track!r}"
        raise ValueError(msg)
    if not (int(oversample) == oversample and oversample >= 1):
        msg = f"oversample must be an integer >= 1, got {oversample!r}"
        raise ValueError(msg)
    if not (np.isfinite(psf_sigma_px) and psf_sigma_px >= 0):
        msg = f"psf_sigma_px must be >= 0 px, got {psf_sigma_px!r}"
        raise ValueError(msg)
    if psf is not None and psf_sigma_px > 0:
        msg = ("psf (a local PSF grid) and psf_sigma_px > 0 (a Gaussian PSF) exclude each "
               f"other, got psf_sigma_px = {psf_sigma_px!r} px")
        raise ValueError(msg)
    omega = as_omega_rad_s(omega_rad_s)

    if position_px is None:
        pp = (0.0, 0.0) if principal_point_px is None else principal_point_px
        cx, cy = (float(v) for v in pp)
        x_a, y_a = cx, cy
    else:
        if principal_point_px is None:
            msg = ("principal_point_px is required when position_px is given "
                   "(((W - 1)/2, (H - 1)/2) for a W x H frame)")
            raise ValueError(msg)
        cx, cy = (float(v) for v in principal_point_px)
        x_a, y_a = (float(v) for v in position_px)
    f = float(focal_length_px)
    t_a = _ANCHORS[anchor] * exposure_s

    dist = None if distortion is None or distortion.is_identity else distortion
    # local image velocity at the anchor (px/s): d/dt of the projection of v' = -omega x v
    v = np.array([*_pinhole_position(dist, x_a, y_a, f, cx, cy), 1.0])
    wx, wy, wz = (float(w) for w in omega)
    dv = (-(wy * v[2] - wz * v[1]), -(wz * v[0] - wx * v[2]), -(wx * v[1] - wy * v[0]))
    # derivative of f * (X/Z, Y/Z) at Z = 1, with v' = -omega x v
    vel = np.array([f * (dv[0] - v[0] * dv[2]), f * (dv[1] - v[1] * dv[2])])
    if dist is not None:  # through the distortion: its Jacobian at the anchor
        a, b, c_, d = (float(j) for j in dist.jacobian(v[0], v[1]))
        vel = np.array([a * vel[0] + b * vel[1], c_ * vel[0] + d * vel[1]])
    speed = float(np.hypot(*vel))

    est_len = speed * exposure_s
    n = max(16, int(np.ceil(oversample * max(est_len, 1.0))))
    if psf is not None:  # samples at most one lattice cell of the local PSF apart
        n = max(n, int(np.ceil(est_len / float(psf.sample_px))) + 1)
    if track == "exact" and psf_sigma_px == 0 and dist is None and psf is None:
        # the common case (one call per restored window): track, kernel, length and first
        # moment in one compiled pass (the same sums as the general path below)
        v0 = v / math.sqrt(v @ v)
        wmag = math.sqrt(float(omega @ omega))
        k = omega / wmag if wmag > 0 else np.array([0.0, 0.0, 1.0])
        kernel, origin, ends, length, cen = _exact_tent_kernel(
            v0, k, wmag, float(exposure_s), float(t_a), n, cx, cy, f, x_a, y_a)
        if not np.all(np.isfinite(ends)):
            msg = "the star leaves the visible hemisphere during the exposure (track not finite)"
            raise ValueError(msg)
        origin = (int(origin[0]), int(origin[1]))
        cen = (float(cen[0]), float(cen[1]))
    else:
        kernel, origin, ends, length, cen = _general_kernel(
            omega, v, vel, est_len, n, float(exposure_s), float(t_a), track, cx, cy, f, x_a,
            y_a, float(psf_sigma_px), dist, psf)
    key = (np.float64(kernel).tobytes() + np.asarray(origin + kernel.shape).tobytes())
    return MotionPSF(
        kernel=kernel,
        origin_rc=(int(origin[0]), int(origin[1])),
        anchor_time_s=float(t_a),
        start_offset_px=(float(ends[0, 0]), float(ends[0, 1])),
        end_offset_px=(float(ends[1, 0]), float(ends[1, 1])),
        centroid_offset_px=cen,
        length_px=length,
        _key=key,
    )


def _track_point(omega_rad_s, f_px: float, cx: float, cy: float, x_px: float, y_px: float,
                 dt_s: float, distortion=None) -> tuple[float, float]:
    """(x, y) px, ``dt_s`` after (or before, dt < 0) a star is at (x_px, y_px): its direction
    turned by R(-omega dt) (Rodrigues) and projected by the pinhole, through the lens
    ``distortion`` when given (NaN behind the camera)."""
    v = np.array([*_pinhole_position(distortion, x_px, y_px, f_px, cx, cy), 1.0])
    v /= math.sqrt(float(v @ v))
    wmag = math.sqrt(float(omega_rad_s @ omega_rad_s))
    if wmag == 0:
        return x_px, y_px
    k = omega_rad_s / wmag
    ang = -wmag * dt_s
    c, sn = math.cos(ang), math.sin(ang)
    vt = v * c + np.cross(k, v) * sn + k * float(k @ v) * (1.0 - c)
    if vt[2] <= 0:
        return math.nan, math.nan
    x, y = track_pixels(vt[0] / vt[2], vt[1] / vt[2], f_px, cx, cy, distortion)
    return float(x), float(y)


#: fixed-point iterations of a star's rolling-shutter window (each multiplies the error by
#: the row speed x line time, 0.056 at 10 deg/s for star1000)
_WINDOW_ITERATIONS = 200
_READOUT_DIRECTIONS = ("down", "up")


@dataclass(frozen=True)
class MotionBlur:
    """The sensor's motion during one exposure: a field of local PSFs (for tiled restoration).

    Parameters are those of :func:`motion_psf`; ``principal_point_px`` is required because the
    blur varies over the field (for roll its length is ``r omega_z T``, Eq. 10).

    Rolling read-out (``line_time_s > 0``): row y integrates over [t_row(y), t_row(y) + T],
    t_row(y) = line_time_s (y - first row) reading ``"down"`` (first row 0), line_time_s
    (first row - y) reading ``"up"`` (first row ``height_px - 1``). Each star's PSF is then
    its track over its *own* window, from when the row under it opens to when it closes
    (the window lasts T / (1 - (d t_row/dy) v_y) for an image velocity v), with the origin at
    the anchor of that window; ``MotionPSF.anchor_time_s`` is that star's anchor instant.
    """

    omega_rad_s: tuple[float, float, float]
    exposure_s: float
    focal_length_px: float
    principal_point_px: tuple[float, float]
    anchor: str = "start"
    track: str = "exact"
    oversample: int = 16
    line_time_s: float = 0.0
    readout_direction: str = "down"
    height_px: int = 0
    #: the camera's lens distortion (``Camera.distortion``): every PSF follows the distorted
    #: track (:func:`motion_psf`'s ``distortion``)
    distortion: object = None
    #: the camera's local optical PSF (``Camera.psf``, a PSFGrid) or None: every PSF is then
    #: the track convolved with it (:func:`motion_psf`'s ``psf``)
    psf: object = None

    def __post_init__(self):
        object.__setattr__(self, "omega_rad_s",
                           tuple(float(c) for c in as_omega_rad_s(self.omega_rad_s)))
        if not (math.isfinite(self.line_time_s) and self.line_time_s >= 0):
            msg = f"line_time_s must be >= 0 s, got {self.line_time_s!r}"
            raise ValueError(msg)
        if self.readout_direction not in _READOUT_DIRECTIONS:
            msg = (f"readout_direction only takes values from: {sorted(_READOUT_DIRECTIONS)}, "
                   f"got {self.readout_direction!r}")
            raise ValueError(msg)
        if self.line_time_s > 0 and self.readout_direction == "up" and self.height_px < 1:
            msg = f"height_px must be >= 1 px to read 'up', got {self.height_px!r}"
            raise ValueError(msg)
        # validate once by building the PSF at the principal point (the track alone: a
        # local PSF's convolution would cost ~50 ms each time a blur is copied)
        if self.psf is None:
            self.psf_at(*self.principal_point_px)
        else:
            dataclasses.replace(self, psf=None)

    @property
    def row_rate_s_px(self) -> float:
        """d t_row / d y in s per px: +line time reading down, -line time up (0: global)."""
        return self.line_time_s if self.readout_direction == "down" else -self.line_time_s

    def row_start_s(self, y_px):
        """When the row at row coordinate ``y_px`` opens.

        Parameters
        ----------
        y_px : float or array_like
            Row coordinate, px.

        Returns
        -------
        numpy.ndarray
            Seconds after the first row opens (0 for a global shutter).
        """
        first = 0.0 if self.readout_direction == "down" else float(self.height_px - 1)
        return self.row_rate_s_px * (np.asarray(y_px, dtype=float) - first)

    def window_at(self, x_px: float, y_px: float) -> tuple[float, float]:
        """The integration window of a star at (x_px, y_px) at the anchor instant of its window.

        The row under it opens at t_first and closes ``duration`` later (T for a global shutter).
        Solved by fixed-point iteration: the start q = the track ``anchor x duration`` before
        (x, y); t_first = t_row(q_y); duration = T + t_row(y(t_first + duration)) - t_first.

        Parameters
        ----------
        x_px, y_px : float
            The star's position at its anchor instant, px.

        Returns
        -------
        t_first_s : float
            When its window opens, s.
        duration_s : float
            How long it integrates, s.
        """
        T = float(self.exposure_s)
        if self.line_time_s == 0:
            return 0.0, T
        omega = np.asarray(self.omega_rad_s)
        f = float(self.focal_length_px)
        cx, cy = (float(v) for v in self.principal_point_px)
        a = _ANCHORS[self.anchor]
        dur, t1 = T, 0.0
        for _ in range(_WINDOW_ITERATIONS):
            qx, qy = _track_point(omega, f, cx, cy, x_px, y_px, -a * dur, self.distortion)
            t1 = float(self.row_start_s(qy))
            _, ey = _track_point(omega, f, cx, cy, qx, qy, dur, self.distortion)
            new = T + float(self.row_start_s(ey)) - t1
            if not math.isfinite(new):
                msg = ("the star leaves the visible hemisphere during the exposure (track not "
                       "finite)")
                raise ValueError(msg)
            done = abs(new - dur) <= 1e-13
            dur = new
            if done:
                return t1, dur
        msg = (f"rolling read-out: the star at ({x_px}, {y_px}) px crosses the rows faster "
               f"than the read-out (|dy/dt| x line_time_s >= 1); no single window")
        raise ValueError(msg)

    def psf_at(self, x_px: float, y_px: float) -> MotionPSF:
        """The local motion PSF of a star at (x_px, y_px) at the anchor time.

        For a rolling read-out the anchor is that of the star's own window (:meth:`window_at`).

        Parameters
        ----------
        x_px, y_px : float
            The star's position, px.

        Returns
        -------
        MotionPSF
        """
        if self.line_time_s == 0:
            return motion_psf(
                omega_rad_s=self.omega_rad_s, exposure_s=self.exposure_s,
                focal_length_px=self.focal_length_px, position_px=(x_px, y_px),
                principal_point_px=self.principal_point_px, anchor=self.anchor,
                track=self.track, oversample=self.oversample, distortion=self.distortion,
                psf=self.psf,
            )
        t_first, dur = self.window_at(float(x_px), float(y_px))
        psf = motion_psf(
            omega_rad_s=self.omega_rad_s, exposure_s=dur,
            focal_length_px=self.focal_length_px, position_px=(x_px, y_px),
            principal_point_px=self.principal_point_px, anchor=self.anchor, track=self.track,
            oversample=self.oversample, distortion=self.distortion, psf=self.psf,
        )
        return dataclasses.replace(psf, anchor_time_s=t_first + _ANCHORS[self.anchor] * dur)

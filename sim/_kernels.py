"""Compiled splatting kernels: pixel-area-integrated PSFs deposited along star tracks.

Both kernels add, for every time sample k of every star, ``weight[k] * PSF`` integrated over
each pixel's area into ``image`` (pixel (i, j) spans [j - 0.5, j + 0.5) x [i - 0.5, i + 0.5)),
and record per star how much of that landed inside the frame.
"""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["ERF_TABLE", "ERF_DTABLE", "NO_DISTORTION", "cumulative_table",
           "splat_gaussian", "splat_table", "track_samples", "track_samples_span", "row_gate"]


#: no lens distortion: (k1, k2, p1, p2) = 0 (the kernels then use the pinhole's own
#: arithmetic); the fifth entry is the squared radius beyond which the distortion images
#: nothing (``starbench.scenes.BrownConrady.valid_radius``)
NO_DISTORTION = np.array([0.0, 0.0, 0.0, 0.0, np.inf])


@numba.njit(cache=True, nogil=True, inline="always")
def _rotated_px(vx, vy, vz, kxv_x, kxv_y, kxv_z, kdv, ax, ay, az, ang, f_px, cx,
                cy, dist):  # pragma: no cover
    """Pixel (x, y) of direction v turned by ``ang`` about the unit axis a (Rodrigues, with
    k x v and k . v precomputed), then the pinhole and, when ``dist`` = (k1, k2, p1, p2) is
    not all 0, the Brown-Conrady distortion of the normalised coordinates (as
    ``starbench.scenes.BrownConrady.distort``: x_d = x (1 + k1 r^2 + k2 r^4) + 2 p1 x y +
    p2 (r^2 + 2 x^2), y_d likewise; NaN beyond r^2 = dist[4]); NaN behind the camera."""
    c = math.cos(ang)
    s = math.sin(ang)
    px = vx * c + kxv_x * s + ax * kdv * (1.0 - c)
    py = vy * c + kxv_y * s + ay * kdv * (1.0 - c)
    pz = vz * c + kxv_z * s + az * kdv * (1.0 - c)
    if pz > 0.0:
        k1, k2, p1, p2 = dist[0], dist[1], dist[2], dist[3]
        if k1 == 0.0 and k2 == 0.0 and p1 == 0.0 and p2 == 0.0:
            return cx + f_px * px / pz, cy + f_px * py / pz
        x = px / pz
        y = py / pz
        r2 = x * x + y * y
        if r2 > dist[4]:
            return math.nan, math.nan
        radial = 1.0 + r2 * (k1 + k2 * r2)
        xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        return cx + f_px * xd, cy + f_px * yd
    return math.nan, math.nan


@numba.njit(cache=True, nogil=True)
def track_samples(v0, axis, wmag, exposure_s, nsamp, f_px, cx, cy, xs, ys,
                  dist):  # pragma: no cover
    """Focal-plane positions of each star at its midpoint times t_k = (k + 1/2) T / N_i.

    The direction is rotated exactly by -|omega| t about the unit axis (Rodrigues) and
    projected through the pinhole: x = cx + f X/Z, y = cy + f Y/Z, with the lens
    distortion ``dist`` = (k1, k2, p1, p2) (:data:`NO_DISTORTION`: none). Written into xs,
    ys (concatenated over stars, N_i entries each).

    Parameters
    ----------
    v0 : numpy.ndarray
        Shape (n, 3): each star's unit direction in the sensor frame at t = 0.
    axis : numpy.ndarray
        Shape (3,): the unit rotation axis (sensor frame).
    wmag : float
        The rotation rate |omega|, rad/s.
    exposure_s : float
        Exposure T, s.
    nsamp : numpy.ndarray
        Shape (n,), integer: the samples N_i of each star.
    f_px : float
        Focal length, px.
    cx, cy : float
        Principal point, px.
    xs, ys : numpy.ndarray
        Shape (sum N_i,), float64: filled with the positions, px.
    dist : numpy.ndarray
        Shape (5,): the distortion (k1, k2, p1, p2) and the squared normalised radius it
        holds to (:data:`NO_DISTORTION`: none).
    """
    ax, ay, az = axis[0], axis[1], axis[2]
    pos = 0
    for i in range(v0.shape[0]):
        vx, vy, vz = v0[i, 0], v0[i, 1], v0[i, 2]
        kxv_x = ay * vz - az * vy
        kxv_y = az * vx - ax * vz
        kxv_z = ax * vy - ay * vx
        kdv = ax * vx + ay * vy + az * vz
        n = nsamp[i]
        for k in range(n):
            ang = -wmag * (k + 0.5) / n * exposure_s
            xs[pos], ys[pos] = _rotated_px(vx, vy, vz, kxv_x, kxv_y, kxv_z, kdv, ax, ay, az,
                                           ang, f_px, cx, cy, dist)
            pos += 1


@numba.njit(cache=True, nogil=True)
def track_samples_span(v0, axis, wmag, t_lo, t_hi, nsamp, f_px, cx, cy, xs, ys,
                       ts, dist):  # pragma: no cover
    """As :func:`track_samples`, over each star's own span: t_k = t_lo + (k + 1/2) (t_hi -
    t_lo) / N_i (rolling read-out: the times when some row under the star is open). The
    sample times are written into ts.

    Parameters
    ----------
    v0 : numpy.ndarray
        Shape (n, 3): each star's unit direction in the sensor frame at t = 0.
    axis : numpy.ndarray
        Shape (3,): the unit rotation axis (sensor frame).
    wmag : float
        The rotation rate |omega|, rad/s.
    t_lo, t_hi : numpy.ndarray
        Shape (n,): each star's span, s.
    nsamp : numpy.ndarray
        Shape (n,), integer: the samples N_i of each star.
    f_px : float
        Focal length, px.
    cx, cy : float
        Principal point, px.
    xs, ys : numpy.ndarray
        Shape (sum N_i,), float64: filled with the positions, px.
    ts : numpy.ndarray
        Shape (sum N_i,), float64: filled with the sample times, s.
    dist : numpy.ndarray
        Shape (5,): the distortion (k1, k2, p1, p2) and the squared normalised radius it
        holds to (:data:`NO_DISTORTION`: none).
    """
    ax, ay, az = axis[0], axis[1], axis[2]
    pos = 0
    for i in range(v0.shape[0]):
        vx, vy, vz = v0[i, 0], v0[i, 1], v0[i, 2]
        kxv_x = ay * vz - az * vy
        kxv_y = az * vx - ax * vz
        kxv_z = ax * vy - ay * vx
        kdv = ax * vx + ay * vy + az * vz
        n = nsamp[i]
        for k in range(n):
            t = t_lo[i] + (k + 0.5) / n * (t_hi[i] - t_lo[i])
            ang = -wmag * t
            xs[pos], ys[pos] = _rotated_px(vx, vy, vz, kxv_x, kxv_y, kxv_z, kdv, ax, ay, az,
                                           ang, f_px, cx, cy, dist)
            ts[pos] = t
            pos += 1


@numba.njit(cache=True, nogil=True, inline="always")
def row_gate(row, t, half_dt, rate_s_px, first_row, exposure_s):  # pragma: no cover
    """Fraction of the sample interval [t - half_dt, t + half_dt] during which ``row`` is
    open: its window is [t_row, t_row + T], t_row = rate x (row - first row).

    Parameters
    ----------
    row : int
        The row.
    t : float
        The sample's time, s.
    half_dt : float
        Half the sample's interval, s (> 0).
    rate_s_px : float
        Line time, s per row.
    first_row : float
        The row whose window opens at t = 0.
    exposure_s : float
        Each row's exposure T, s.

    Returns
    -------
    float
        The open fraction, in [0, 1].
    """
    t0 = rate_s_px * (row - first_row)
    lo = max(t - half_dt, t0)
    hi = min(t + half_dt, t0 + exposure_s)
    if hi <= lo:
        return 0.0
    return (hi - lo) / (2.0 * half_dt)


# erf is the kernel's hot spot (~20 ns a call). It is evaluated by cubic Hermite
# interpolation of a table of erf and its derivative 2/sqrt(pi) exp(-z^2) at steps of 1/128:
# the interpolation error is <= h^4/384 max|d4 erf/dz4| < 1e-10 (tested against math.erf),
# exact to the float32 output, at ~3 ns a call. |z| >= 6: erf = +-1 (1 - erf(6) ~ 2e-17).
_ERF_Z_MAX = 6.0
_ERF_STEPS_PER_UNIT = 128
_ERF_Z = np.linspace(-_ERF_Z_MAX, _ERF_Z_MAX, int(2 * _ERF_Z_MAX * _ERF_STEPS_PER_UNIT) + 1)
ERF_TABLE = np.array([math.erf(z) for z in _ERF_Z])
ERF_DTABLE = 2.0 / math.sqrt(math.pi) * np.exp(-_ERF_Z ** 2)


@numba.njit(cache=True, nogil=True, inline="always")
def erf_lut(z, table, dtable):  # pragma: no cover
    if z <= -_ERF_Z_MAX:
        return -1.0
    if z >= _ERF_Z_MAX:
        return 1.0
    u = (z + _ERF_Z_MAX) * _ERF_STEPS_PER_UNIT
    i = int(u)
    t = u - i
    h = 1.0 / _ERF_STEPS_PER_UNIT
    t2 = t * t
    t3 = t2 * t
    return ((2 * t3 - 3 * t2 + 1) * table[i] + (t3 - 2 * t2 + t) * h * dtable[i]
            + (-2 * t3 + 3 * t2) * table[i + 1] + (t3 - t2) * h * dtable[i + 1])


@numba.njit(cache=True, nogil=True, inline="always")
def _stamp_origin(x, y, radius_px, n, h, w):  # pragma: no cover
    """(touches the frame, first column, first row) of the n x n stamp centred on the pixel
    nearest (x, y); a non-finite sample touches nothing."""
    if not (math.isfinite(x) and math.isfinite(y)):
        return False, 0, 0
    j0 = int(math.floor(x + 0.5)) - radius_px
    i0 = int(math.floor(y + 0.5)) - radius_px
    return not (j0 >= w or i0 >= h or j0 + n <= 0 or i0 + n <= 0), j0, i0


@numba.njit(cache=True, nogil=True)
def splat_gaussian(image, xs, ys, ws, star, sigma_px, radius_px, deposited,
                   table, dtable, ts, half_dt, rate_s_px, first_row,
                   exposure_s):  # pragma: no cover
    """Gaussian PSF: per axis the pixel integral is 0.5 [erf((e1 - x)/(sqrt2 s)) -
    erf((e0 - x)/(sqrt2 s))] with e0, e1 the pixel's edges; the 2-D Gaussian is separable so
    the pixel integral is the product of the two (exact, no sampling at pixel centres).

    Rolling read-out (``ts`` not empty: sample k stands for [ts[k] - half_dt[k], ts[k] +
    half_dt[k]]): row i's share is multiplied by the fraction of that interval during which
    row i is open (:func:`row_gate`). Empty ``ts``: a global shutter, every row open.

    Parameters
    ----------
    image : numpy.ndarray
        The frame (rows, columns), float; the PSF mass is added in place, e- or photons.
    xs, ys : numpy.ndarray
        Shape (m,): sample positions, px.
    ws : numpy.ndarray
        Shape (m,): each sample's weight (its share of the star's signal).
    star : numpy.ndarray
        Shape (m,), integer: the star each sample belongs to.
    sigma_px : float
        Gaussian PSF sigma, px.
    radius_px : int
        Half-width of the stamp, px.
    deposited : numpy.ndarray
        Per star, float64: the mass that landed inside the frame is added to it (in place).
    table, dtable : numpy.ndarray
        The erf table and its derivative (the interpolation of :func:`erf_lut`).
    ts, half_dt : numpy.ndarray
        Per sample: its time and half its interval, s; empty for a global shutter.
    rate_s_px : float
        Rolling read-out line time, s per row.
    first_row : float
        The row whose window opens at t = 0.
    exposure_s : float
        Each row's exposure T, s.
    """
    rolling = ts.shape[0] > 0
    h, w = image.shape
    inv = 1.0 / (math.sqrt(2.0) * sigma_px)
    n = 2 * radius_px + 1
    gx = np.empty(n)
    gy = np.empty(n)
    for k in range(xs.shape[0]):
        x = xs[k]
        y = ys[k]
        hit, j0, i0 = _stamp_origin(x, y, radius_px, n, h, w)
        if not hit:
            continue
        prev = erf_lut((j0 - 0.5 - x) * inv, table, dtable)
        for a in range(n):
            cur = erf_lut((j0 + a + 0.5 - x) * inv, table, dtable)
            gx[a] = 0.5 * (cur - prev)
            prev = cur
        prev = erf_lut((i0 - 0.5 - y) * inv, table, dtable)
        for b in range(n):
            cur = erf_lut((i0 + b + 0.5 - y) * inv, table, dtable)
            gy[b] = 0.5 * (cur - prev)
            prev = cur
        if rolling:
            for b in range(n):
                gy[b] *= row_gate(i0 + b, ts[k], half_dt[k], rate_s_px, first_row, exposure_s)
        wk = ws[k]
        acc = 0.0
        a_lo = max(0, -j0)
        a_hi = min(n, w - j0)
        b_lo = max(0, -i0)
        b_hi = min(n, h - i0)
        sx = 0.0
        for a in range(a_lo, a_hi):
            sx += gx[a]
        for b in range(b_lo, b_hi):
            wy = wk * gy[b]
            acc += wy
            row = image[i0 + b]
            for a in range(a_lo, a_hi):
                row[j0 + a] += wy * gx[a]
        acc *= sx
        deposited[star[k]] += acc


def cumulative_table(table: np.ndarray) -> np.ndarray:
    """Corner-grid cumulative sum of a PSF table (float64), with a zero first row/column.

    For a PSF that is constant within each table cell, the mass below and left of any point
    is the bilinear interpolation of this array, so pixel integrals are exact for that model.

    Parameters
    ----------
    table : array_like
        The PSF table, 2-D, mass per cell.

    Returns
    -------
    numpy.ndarray
        Shape (rows + 1, columns + 1), float64: mass below and left of each cell corner.
    """
    t = np.asarray(table, dtype=np.float64)
    c = np.zeros((t.shape[0] + 1, t.shape[1] + 1))
    c[1:, 1:] = t.cumsum(0).cumsum(1)
    return c


@numba.njit(cache=True, nogil=True)
def _cdf(c, u, v):  # pragma: no cover
    """Bilinear interpolation of the corner CDF c at continuous corner coords (u=col, v=row)."""
    nr = c.shape[0] - 1
    nc = c.shape[1] - 1
    if u <= 0.0 or v <= 0.0:
        return 0.0
    if u > nc:
        u = float(nc)
    if v > nr:
        v = float(nr)
    j = int(u)
    i = int(v)
    if j >= nc:
        j = nc - 1
    if i >= nr:
        i = nr - 1
    fu = u - j
    fv = v - i
    return ((1 - fv) * ((1 - fu) * c[i, j] + fu * c[i, j + 1])
            + fv * ((1 - fu) * c[i + 1, j] + fu * c[i + 1, j + 1]))


@numba.njit(cache=True, nogil=True)
def splat_table(image, xs, ys, ws, star, cdf, oversample, centre_px, radius_px,
                deposited, ts, half_dt, rate_s_px, first_row, exposure_s):  # pragma: no cover
    """Tabulated PSF (cells of 1/oversample px, PSF centre at table coordinate centre_px
    measured in px from the table's top-left corner): pixel integral = CDF differences.
    Rolling read-out (``ts`` not empty) as in :func:`splat_gaussian`.

    Parameters
    ----------
    image : numpy.ndarray
        The frame (rows, columns), float; the PSF mass is added in place, e- or photons.
    xs, ys : numpy.ndarray
        Shape (m,): sample positions, px.
    ws : numpy.ndarray
        Shape (m,): each sample's weight (its share of the star's signal).
    star : numpy.ndarray
        Shape (m,), integer: the star each sample belongs to.
    cdf : numpy.ndarray
        The table's corner cumulative sum (:func:`cumulative_table`).
    oversample : int
        Table cells per px.
    centre_px : float
        The PSF centre in the table, px from its top-left corner.
    radius_px : int
        Half-width of the stamp, px.
    deposited : numpy.ndarray
        Per star, float64: the mass that landed inside the frame is added to it (in place).
    ts, half_dt : numpy.ndarray
        Per sample: its time and half its interval, s; empty for a global shutter.
    rate_s_px : float
        Rolling read-out line time, s per row.
    first_row : float
        The row whose window opens at t = 0.
    exposure_s : float
        Each row's exposure T, s.
    """
    rolling = ts.shape[0] > 0
    h, w = image.shape
    n = 2 * radius_px + 1
    corner = np.empty((n + 1, n + 1))
    for k in range(xs.shape[0]):
        x = xs[k]
        y = ys[k]
        hit, j0, i0 = _stamp_origin(x, y, radius_px, n, h, w)
        if not hit:
            continue
        for b in range(n + 1):
            v = (i0 + b - 0.5 - y + centre_px) * oversample
            for a in range(n + 1):
                u = (j0 + a - 0.5 - x + centre_px) * oversample
                corner[b, a] = _cdf(cdf, u, v)
        wk = ws[k]
        acc = 0.0
        for b in range(n):
            i = i0 + b
            if i < 0 or i >= h:
                continue
            wr = wk
            if rolling:
                wr = wk * row_gate(i, ts[k], half_dt[k], rate_s_px, first_row, exposure_s)
            for a in range(n):
                j = j0 + a
                if j < 0 or j >= w:
                    continue
                m = corner[b + 1, a + 1] - corner[b, a + 1] - corner[b + 1, a] + corner[b, a]
                # The bilinear-CDF model's mass of a rectangle is a non-negative mix of cell
                # values, so m < 0 is round-off: the CDF (values in [0, 1]) is a float64
                # cumsum over rows and columns, so |m| <= 4 (rows + cols) 2^-53 of the star's
                # flux (< 2e-13 for a 200-cell table; a pillbox's empty corners gave -3e-14 e-
                # pixels, which the noise model refuses). Clip it to 0.
                if m < 0.0:
                    m = 0.0
                v = wr * m
                image[i, j] += v
                acc += v
        deposited[star[k]] += acc

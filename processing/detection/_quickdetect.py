"""Static star detection in numpy alone: the steps and rules of :func:`~starbench.processing.detect`
for :func:`~starbench.processing.solve_image`, where a whole ``starbench solve`` process has a
few hundred milliseconds.

Why a second implementation: importing scipy (ndimage, interpolate, special), pandas and numba,
and numba's first dispatch of its cached kernels, cost a solve process 0.5-0.8 s before any
pixel is read (``python -X importtime``), where the process's target is three times a bare
``python -c "import numpy"``. The steps are :func:`~starbench.processing.detect`'s (module notes
of ``_detect``):

1. background mesh: sigma-clipped median and standard deviation of each ``mesh_px`` box (the
   same subsampling, sorted values and clipping as ``_detect``'s compiled kernel, here batched
   over the boxes), boxes with too few valid pixels filled from the nearest valid one, a 3 x 3
   median filter with odd edge extension, and the same bicubic spline (not-a-knot,
   ``scipy.interpolate.make_interp_spline``'s interpolant, tested against it) evaluated here
   piece by piece: each pixel row is a cubic polynomial in its row offset of four mesh rows;
2. the separable Gaussian matched filter (pixel-integrated taps, edges replicated), the
   measured noise gain of the filter (:func:`smoothed_noise_gain`) and the threshold;
3. 8-connected components of the pixels above it, found on those pixels alone (a star frame
   has a few thousand: union by neighbour links and pointer jumping, no full-frame label
   image);
4. the hot-pixel and saturated-blob rules, then the thresholded centre of gravity
   (``cog_threshold``: weights ``I - T`` above ``T = B + 3 rms`` in the box grown by 2 px).

Every sum is over the pixels in raster order, each step one rounded multiply and one rounded
add in numpy's elementwise loops (no BLAS, no reduction whose order depends on the CPU's
vector width): the results do not depend on the thread count or the CPU. They are not
bit-identical to ``detect``'s (its filter is compiled with fast-math and its spline comes from
scipy): positions agree to ~1e-5 px (tests/test_solve.py compares the two detectors).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

__all__ = ["Background", "HOT_PIXEL_RATIO", "BLOB_AREA_PX", "background_mesh_numpy",
           "detect_static", "saturation_from_histogram", "smoothed_noise_gain", "upper_rms",
           "spline_basis", "box_dilate"]

#: defaults of detection: hot-pixel sharpness cut and the largest saturated component
HOT_PIXEL_RATIO = 0.1
BLOB_AREA_PX = 400
#: a pile-up at the top value is saturation only when at least this many pixels hold it
MIN_SATURATED_PX = 3
#: ... and at least this many times as many as the next-lower value present: a clipped
#: distribution piles its whole tail onto the top value, an unclipped one thins out there
SATURATION_PILEUP = 2.0
#: ... and at most this fraction of the frame (a flat or empty frame is not saturated)
MAX_SATURATED_FRACTION = 0.25
#: the columns :func:`detect_static` returns, in order (``detect``'s, with the centroid first)
COLUMNS = ("x_px", "y_px", "flux", "x", "y", "x_peak", "y_peak", "peak", "area_px", "x_min",
           "x_max", "y_min", "y_max", "background", "rms", "snr", "sharpness", "saturated")
_INT_COLUMNS = ("x_peak", "y_peak", "area_px", "x_min", "x_max", "y_min", "y_max")


@dataclass(frozen=True, eq=False)
class Background:
    """Background level and noise maps (image units, float32, the frame's shape).

    ``smoothed_rms`` (optional) is the rms of the noise *after* the detection filter, for frames
    whose noise is not white (restored or denoised frames, where the filter's white-noise gain
    does not apply); :func:`~starbench.processing.detect` uses it, when given, in place of its
    own estimate. It must have been computed for the ``filter_sigma_px`` that ``detect`` is
    called with.

    Attributes
    ----------
    level : ndarray, float32
        Background level per pixel.
    rms : ndarray, float32
        Noise rms per pixel.
    global_rms : float
        One noise rms for the frame.
    smoothed_rms : ndarray, float32, optional
        The noise rms after the detection filter.
    """

    level: np.ndarray
    rms: np.ndarray
    global_rms: float
    smoothed_rms: np.ndarray | None = None


def saturation_from_histogram(image) -> float | None:
    """The saturation level of a frame read from its own histogram, or None.

    A sensor's ADC (or a conversion to 8 or 16 bits) clips every value above its top to that
    top, so a saturated frame has a pile-up at its largest value: at least
    :data:`MIN_SATURATED_PX` pixels at exactly the maximum, at least
    :data:`SATURATION_PILEUP` times as many as at the next-lower value present, and no more
    than :data:`MAX_SATURATED_FRACTION` of the frame. The dtype's range is not used: a 10-bit
    frame stored as uint16 saturates at 1023, a frame scaled to 16 bits at 65535, and a frame
    whose brightest pixel is below the range's top is not saturated at all.

    Parameters
    ----------
    image : array_like (H, W)
        Any real dtype; non-finite pixels are ignored.

    Returns
    -------
    float or None
        The top value when it is a pile-up, else None.
    """
    a = np.asarray(image)
    if a.size == 0:
        return None
    if a.dtype.kind == "f":
        finite = np.isfinite(a)
        if not finite.all():
            a = a[finite]
            if a.size == 0:
                return None
    top = a.max()
    is_top = a == top
    n_top = int(np.count_nonzero(is_top))
    if n_top == a.size:
        return None
    # the next-lower value present: the largest below the top (two passes over the frame,
    # where a histogram of every 16-bit value costs ten)
    below = a.max(where=~is_top, initial=a.min())
    n_next = int(np.count_nonzero(a == below))
    if n_top < MIN_SATURATED_PX or n_top > MAX_SATURATED_FRACTION * a.size:
        return None
    if n_next and n_top < SATURATION_PILEUP * n_next:
        return None
    return float(top)


def upper_rms(values, *, max_samples: int = 65536) -> float:
    """Robust rms of the upper side of a distribution: 84.13th percentile minus the median.

    For Gaussian noise this is sigma. Unlike a symmetric (clipped) std it measures the side
    that a detection threshold cuts: a background clipped at 0 DN (the physical noise mode of
    ``star1000`` clips ~30 % of dark pixels) or a right-skewed dark signal has a heavier upper
    tail than its std suggests. A few stars (well under 16 % of the samples) barely move it.

    Parameters
    ----------
    values : array_like
        The samples (flattened).
    max_samples : int
        At most about this many, taken at an even stride.

    Returns
    -------
    float
        The upper rms, in the values' units.
    """
    v = np.asarray(values, dtype=np.float32).ravel()
    step = max(1, v.size // max_samples)
    v = v[::step]
    med, hi = percentile(v, (50.0, 84.134))
    return float(hi - med)


def percentile(v: np.ndarray, qs) -> list:
    """``np.percentile(v, qs)`` (its default 'linear' method, the same arithmetic) of a
    1-D array of finite values by one partition (np.percentile imports numpy.ma).

    Parameters
    ----------
    v : ndarray, 1-D
        Finite values.
    qs : sequence of float
        Percentiles, 0 .. 100.

    Returns
    -------
    list of float
        One value per percentile.
    """
    n = v.size
    pos = [q / 100.0 * (n - 1) for q in qs]
    lo = [int(math.floor(p)) for p in pos]
    ks = sorted({k for i in lo for k in (i, min(i + 1, n - 1))})
    part = np.partition(v, ks)
    out = []
    for p, i in zip(pos, lo, strict=True):
        a, b = part[i], part[min(i + 1, n - 1)]
        t = p - i
        d = float(b - a)  # in the array's dtype, as numpy's _lerp; the rest in float64
        # numpy's _lerp: a + d t, or b - d (1 - t) from the upper end when t >= 0.5
        out.append(float(b) - d * (1 - t) if t >= 0.5 else float(a) + d * t)
    return out


def smoothed_noise_gain(smooth: np.ndarray, rms: np.ndarray, white_gain: float) -> float:
    """Measured noise gain of the detection filter: ``upper_rms(smooth) / median(rms)``.

    For white Gaussian noise it equals the filter's white-noise gain ``sum(taps^2)``; it also
    covers pixel-to-pixel correlation and non-Gaussian (clipped, skewed) backgrounds, where the
    white-noise gain under-estimates the smoothed noise and a 5-sigma threshold lets hundreds
    of noise peaks through on a 1024^2 frame. Never below 90 % of ``white_gain`` (a frame
    with little noise, where the percentile sees only zeros).

    Parameters
    ----------
    smooth : ndarray
        The filtered, background-subtracted frame.
    rms : ndarray
        The background rms map (before the filter).
    white_gain : float
        The filter's white-noise gain (returned when the rms is 0).

    Returns
    -------
    float
        The gain (filtered rms per unfiltered rms).
    """
    ref = float(median(rms[:: max(1, rms.shape[0] // 64), :: max(1, rms.shape[1] // 64)]))
    if not ref > 0:
        return white_gain
    return max(upper_rms(smooth) / ref, 0.9 * white_gain)


def median(a, axis=None):
    """``np.median`` of finite values by a sort (np.median's NaN check imports numpy.ma,
    15 ms of a solve process; the values and the mean of the middle two are the same).

    Parameters
    ----------
    a : array_like
        Finite values.
    axis : int, optional
        The axis; None: of all values.

    Returns
    -------
    float or ndarray
        The median (NaN when empty), an array with ``axis`` removed when given.
    """
    v = np.sort(np.asarray(a).ravel() if axis is None else np.asarray(a), axis=-1 if axis
                is not None else 0)
    if axis is not None and axis not in (-1, v.ndim - 1):
        v = np.moveaxis(np.sort(np.asarray(a), axis=axis), axis, -1)
    n = v.shape[-1]
    if n == 0:
        return np.nan if axis is None else np.full(v.shape[:-1], np.nan)
    mid = v[..., n // 2]
    return mid if n % 2 else (v[..., n // 2 - 1] + mid) / 2


def nanmedian(a) -> float:
    """The median of the finite values of ``a``.

    Parameters
    ----------
    a : array_like
        Values, NaN and inf ignored.

    Returns
    -------
    float
        The median, NaN when no value is finite.
    """
    a = np.asarray(a, float).ravel()
    return float(median(a[np.isfinite(a)]))


def gauss_taps(sigma_px: float) -> np.ndarray:
    """Pixel-integrated Gaussian taps out to 3 sigma (at least +-1), summing to 1.

    Parameters
    ----------
    sigma_px : float
        Gaussian sigma, px (> 0).

    Returns
    -------
    ndarray, shape (2 r + 1,)
        The taps, r = max(1, ceil(3 sigma)).
    """
    r = max(1, int(math.ceil(3.0 * sigma_px)))
    s = math.sqrt(2.0) * sigma_px
    taps = np.array([0.5 * (math.erf((x + 0.5) / s) - math.erf((x - 0.5) / s))
                     for x in range(-r, r + 1)])
    return taps / taps.sum()


# --- background mesh ----------------------------------------------------------------------

def _box_stats(buf, m, step, clip_sigma, n_iter, h, w):
    """Sigma-clipped median and std of each m x m box (subsampled every ``step`` px) and the
    valid fraction of its in-frame samples: ``_detect``'s kernel, batched over the boxes."""
    ny, nx = buf.shape[0] // m, buf.shape[1] // m
    off = np.arange(0, m, step)
    rows = (np.arange(ny)[:, None] * m + off[None, :]).ravel()
    cols = (np.arange(nx)[:, None] * m + off[None, :]).ravel()
    k_off = off.size
    s = buf[rows][:, cols]
    s = s.reshape(ny, k_off, nx, k_off).transpose(0, 2, 1, 3).reshape(ny * nx, k_off * k_off)
    # in-frame samples of each box (the padding beyond the frame is not counted)
    n_r = (rows < h).reshape(ny, k_off).sum(axis=1)
    n_c = (cols < w).reshape(nx, k_off).sum(axis=1)
    total = (n_r[:, None] * n_c[None, :]).ravel()
    vals = np.sort(s, axis=1).astype(np.float64)  # NaN (masked, padding) last
    k = np.count_nonzero(np.isfinite(vals), axis=1)
    frac = k / np.maximum(total, 1)
    nb = ny * nx
    level = np.full(nb, np.nan)
    rms = np.full(nb, np.nan)
    fin = np.where(np.isfinite(vals), vals, 0.0)
    zeros = np.zeros((nb, 1))
    csum = np.concatenate([zeros, np.cumsum(fin, axis=1)], axis=1)  # sequential sums
    csq = np.concatenate([zeros, np.cumsum(fin * fin, axis=1)], axis=1)
    lo = np.zeros(nb, np.int64)
    hi = k.astype(np.int64)
    active = k >= 3
    b_all = np.arange(nb)
    for it in range(n_iter + 1):
        b = b_all[active]
        if b.size == 0:
            break
        lo_b, hi_b = lo[b], hi[b]
        cnt = hi_b - lo_b
        half = cnt // 2
        upper = vals[b, lo_b + half]
        lower = vals[b, np.maximum(lo_b + half - 1, 0)]
        med = np.where(cnt % 2 == 1, upper, 0.5 * (lower + upper))
        mean = (csum[b, hi_b] - csum[b, lo_b]) / cnt
        var = np.maximum((csq[b, hi_b] - csq[b, lo_b]) / cnt - mean * mean, 0.0)
        level[b] = med
        rms[b] = np.sqrt(var)
        if it == n_iter:
            break
        cut = clip_sigma * np.sqrt(var)
        # searchsorted in each sorted row: the count of values below / up to the cut
        lo_cut = np.full(nb, -np.inf)
        hi_cut = np.full(nb, -np.inf)
        lo_cut[b], hi_cut[b] = med - cut, med + cut
        nlo = np.count_nonzero(vals < lo_cut[:, None], axis=1)[b]
        nhi = np.count_nonzero(vals <= hi_cut[:, None], axis=1)[b]
        done = (nhi - nlo < 3) | ((nlo == lo_b) & (nhi == hi_b))
        go = ~done
        lo[b[go]], hi[b[go]] = nlo[go], nhi[go]
        active[b[done]] = False
    return level, rms, frac


def _nearest_fill(values: np.ndarray, good: np.ndarray) -> np.ndarray:
    """Each invalid mesh box takes the value of the nearest valid one (Euclidean, in boxes;
    ties: the first in raster order)."""
    gy, gx = np.nonzero(good)
    by, bx = np.nonzero(~good)
    d2 = (by[:, None] - gy[None, :]) ** 2 + (bx[:, None] - gx[None, :]) ** 2
    j = np.argmin(d2, axis=1)
    out = values.copy()
    out[by, bx] = values[gy[j], gx[j]]
    return out


def _median_filter_odd(values: np.ndarray, size: int) -> np.ndarray:
    """Median filter with point-symmetric (odd) edge extension: a linear ramp stays exact."""
    r = size // 2
    py, px = min(r, values.shape[0] - 1), min(r, values.shape[1] - 1)
    padded = np.pad(values, ((py, py), (px, px)), mode="reflect", reflect_type="odd")
    win = np.lib.stride_tricks.sliding_window_view(padded, (2 * py + 1, 2 * px + 1))
    return median(win.reshape(*win.shape[:2], -1), axis=-1)


def _solve_dense(a: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Gaussian elimination with partial pivoting, row operations in numpy's elementwise
    loops (a small well-conditioned system; no LAPACK kernel chosen by the CPU)."""
    a = a.astype(float).copy()
    rhs = rhs.astype(float).copy()
    n = a.shape[0]
    for i in range(n):
        p = i + int(np.argmax(np.abs(a[i:, i])))
        if p != i:
            a[[i, p]] = a[[p, i]]
            rhs[[i, p]] = rhs[[p, i]]
        for r in range(i + 1, n):
            if a[r, i] != 0.0:
                f = a[r, i] / a[i, i]
                a[r, i:] -= f * a[i, i:]
                rhs[r] -= f * rhs[i]
    x = np.zeros_like(rhs)
    for i in range(n - 1, -1, -1):
        acc = rhs[i].copy()
        for j in range(i + 1, n):
            acc -= a[i, j] * x[j]
        x[i] = acc / a[i, i]
    return x


def spline_pieces(centres) -> tuple[np.ndarray, np.ndarray]:
    """The interpolating spline through ``len(centres)`` values as polynomial pieces.

    Returns (starts, coef): piece j is used from ``starts[j]`` on (the first piece also before
    it, the last beyond the last centre: the end polynomials extended) and its value at ``t``
    px past ``starts[j]`` is ``sum_p (coef[j, p] @ values) t^p`` (coef: (pieces, 4, K)). K >= 4:
    the not-a-knot cubic spline (``scipy.interpolate.make_interp_spline(k=3)``'s); K < 4 the
    polynomial of degree K - 1 through the values (its ``k = K - 1``).

    Parameters
    ----------
    centres : array_like, shape (K,)
        The increasing knots (px) the values sit at.

    Returns
    -------
    starts : ndarray
        Each piece's start, px.
    coef : ndarray, shape (pieces, 4, K)
        The pieces' polynomial coefficients per value.
    """
    c = np.asarray(centres, float)
    n = c.size
    eye = np.eye(n)
    if n < 4:
        t = c - c[0]
        vander = t[:, None] ** np.arange(n)[None, :]
        inv = _solve_dense(vander, eye)  # (degree, K): coefficients of each unit vector
        coef = np.zeros((1, 4, n))
        coef[0, :n] = inv
        return c[:1], coef
    hh = np.diff(c)
    a = np.zeros((n, n))
    r = np.zeros((n, n))
    # second derivatives M: continuity of the first derivative at the inner centres ...
    for i in range(1, n - 1):
        a[i, i - 1], a[i, i], a[i, i + 1] = hh[i - 1], 2.0 * (hh[i - 1] + hh[i]), hh[i]
        r[i] = 6.0 * ((eye[i + 1] - eye[i]) / hh[i] - (eye[i] - eye[i - 1]) / hh[i - 1])
    # ... and not-a-knot: the third derivative continuous at the second and last-but-one
    a[0, :3] = hh[1], -(hh[0] + hh[1]), hh[0]
    a[n - 1, n - 3:] = hh[n - 2], -(hh[n - 3] + hh[n - 2]), hh[n - 3]
    mm = _solve_dense(a, r)  # (K, K): M of each unit vector
    coef = np.zeros((n - 1, 4, n))
    for j in range(n - 1):
        hj = hh[j]
        coef[j, 0] = eye[j]
        coef[j, 1] = (eye[j + 1] - eye[j]) / hj - hj * (2.0 * mm[j] + mm[j + 1]) / 6.0
        coef[j, 2] = mm[j] / 2.0
        coef[j, 3] = (mm[j + 1] - mm[j]) / (6.0 * hj)
    return c[:-1], coef


def spline_basis(centres, n: int) -> np.ndarray:
    """The interpolating spline of :func:`spline_pieces` at 0 .. n-1, as a matrix.

    Parameters
    ----------
    centres : array_like, shape (K,)
        The knots, px.
    n : int
        Sample points 0 .. n-1.

    Returns
    -------
    ndarray, shape (n, K)
        ``basis @ values`` is the spline through ``values`` at each point.
    """
    starts, coef = spline_pieces(centres)
    x = np.arange(n, dtype=float)
    j = np.clip(np.searchsorted(starts, x, side="right") - 1, 0, len(starts) - 1)
    t = x - starts[j]
    cj = coef[j]  # (n, 4, K)
    return ((cj[:, 3] * t[:, None] + cj[:, 2]) * t[:, None] + cj[:, 1]) * t[:, None] + cj[:, 0]


def _fixed_matmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``a @ b`` summed over the inner index in order (elementwise numpy steps)."""
    out = np.zeros((a.shape[0], b.shape[1]), dtype=np.result_type(a, b))
    for k in range(a.shape[1]):
        out += a[:, k:k + 1] * b[k:k + 1, :]
    return out


@lru_cache(maxsize=8)
def _interp_plan(yc: tuple, xc: tuple, h: int, w: int):
    """What :func:`_interp` needs for a mesh geometry (cached: a camera's frames share it):
    the dense basis along x (float32, (W, K)), the pieces along y (first row, last row + 1)
    and their coefficients ((pieces * 4, Ky) float32, the powers of t in order)."""
    bx = spline_basis(np.array(xc), w).astype(np.float32)
    starts, coef = spline_pieces(np.array(yc))
    y = np.arange(h, dtype=float)
    j_of = np.clip(np.searchsorted(starts, y, side="right") - 1, 0, len(starts) - 1)
    bounds = np.searchsorted(j_of, np.arange(len(starts) + 1))
    rows = [(int(bounds[j]), int(bounds[j + 1])) for j in range(len(starts))]
    t = [(y[a:b] - starts[j]).astype(np.float32)[:, None] for j, (a, b) in enumerate(rows)]
    return bx, rows, t, coef.reshape(-1, coef.shape[-1]).astype(np.float32)


def _interp(values: np.ndarray, yc, xc, h, w) -> np.ndarray:
    """The mesh interpolated to every pixel (float32): along x with the dense basis (K x W),
    along y piece by piece, each pixel row a cubic in its offset (Horner: six elementwise
    float32 operations a pixel instead of 2 K)."""
    bx, rows, ts, coef = _interp_plan(tuple(map(float, yc)), tuple(map(float, xc)), h, w)
    t_rows = _fixed_matmul(values.astype(np.float32), bx.T)  # (Ky, W): mesh rows along x
    p_all = _fixed_matmul(coef, t_rows)  # (pieces * 4, W): each piece's polynomial rows
    out = np.empty((h, w), np.float32)
    for j, (a, b) in enumerate(rows):
        if b <= a:
            continue
        p0, p1, p2, p3 = p_all[4 * j:4 * j + 4]
        t = ts[j]
        blk = out[a:b]
        np.multiply(p3[None, :], t, out=blk)
        blk += p2
        blk *= t
        blk += p1
        blk *= t
        blk += p0
    return out


def mesh_buffer(img: np.ndarray, mesh_px, mask) -> tuple[np.ndarray, int, int]:
    """The frame padded with NaN to whole ``m`` x ``m`` boxes, masked pixels NaN (read in
    place when neither is needed); the box size ``m`` (px) and the subsampling step (px)."""
    if not (int(mesh_px) == mesh_px and mesh_px >= 8):
        msg = f"mesh_px must be an integer >= 8 px, got {mesh_px!r}"
        raise ValueError(msg)
    h, w = img.shape
    m = int(min(mesh_px, max(h, w)))
    ny, nx = -(-h // m), -(-w // m)
    # subsample each box to ~500 pixels: enough for a 3 % rms, and m^2 / 8 times cheaper
    step = max(1, int(round(m / 22)))
    if mask is None and ny * m == h and nx * m == w:
        buf = img  # no padding needed: read the frame in place
    else:
        buf = np.full((ny * m, nx * m), np.nan, dtype=np.float32)
        buf[:h, :w] = img
    if mask is not None:
        mk = np.asarray(mask, dtype=bool)
        if mk.shape != img.shape:
            msg = f"mask must have the image's shape {img.shape}, got {mk.shape}"
            raise ValueError(msg)
        buf[:h, :w][mk] = np.nan
    return buf, m, step


def mesh_good(level, rms, valid_frac, ny: int, nx: int):
    """The boxes' (level, rms) as (ny, nx) maps and which are usable (at least half their
    pixels valid, finite statistics); ValueError when none is."""
    good = (valid_frac >= 0.5) & np.isfinite(level) & np.isfinite(rms)
    if not good.any():
        msg = ("image has no usable background: every mesh box is more than half masked or "
               "saturated")
        raise ValueError(msg)
    return level.reshape(ny, nx), rms.reshape(ny, nx), good.reshape(ny, nx)


def mesh_centres(m: int, h: int, w: int) -> tuple[np.ndarray, np.ndarray]:
    """Centres (px) of the boxes' real pixels along y and x (the last box may be partial)."""
    ny, nx = -(-h // m), -(-w // m)
    yc = (np.arange(ny) * m + np.minimum((np.arange(ny) + 1) * m, h) - 1) / 2.0
    xc = (np.arange(nx) * m + np.minimum((np.arange(nx) + 1) * m, w) - 1) / 2.0
    return yc, xc


def background_mesh_numpy(img, *, mesh_px: int = 64, filter_size: int = 3,
                          clip_sigma: float = 3.0, n_iter: int = 3, mask=None) -> Background:
    """:func:`~starbench.processing.background_mesh` in numpy alone (module notes).

    Parameters
    ----------
    img : ndarray (H, W)
        The frame (float32 preferred; finite).
    mesh_px, filter_size, clip_sigma, n_iter, mask
        As in :func:`~starbench.processing.background_mesh`.

    Returns
    -------
    Background
    """
    img = np.asarray(img, dtype=np.float32)
    h, w = img.shape
    buf, m, step = mesh_buffer(img, mesh_px, mask)
    level, rms, valid_frac = _box_stats(buf, m, step, float(clip_sigma), int(n_iter), h, w)
    level, rms, good = mesh_good(level, rms, valid_frac, buf.shape[0] // m, buf.shape[1] // m)
    if not good.all():
        level, rms = _nearest_fill(level, good), _nearest_fill(rms, good)
    if filter_size > 1:
        level = _median_filter_odd(level, int(filter_size))
        rms = _median_filter_odd(rms, int(filter_size))
    yc, xc = mesh_centres(m, h, w)
    level_map = _interp(level, yc, xc, h, w)
    rms_map = _interp(rms, yc, xc, h, w)
    np.maximum(rms_map, np.float32(max(float(median(rms)) * 1e-3, 1e-12)), out=rms_map)
    return Background(level=level_map, rms=rms_map, global_rms=float(median(rms)))


def box_dilate(mask: np.ndarray, radius_px: int) -> np.ndarray:
    """Pixels within ``radius_px`` (a square) of a True pixel: a separable maximum filter of
    bool shifts (``scipy.ndimage.maximum_filter(size=2 r + 1)`` of a mask).

    Parameters
    ----------
    mask : ndarray of bool, 2-D
        The marked pixels.
    radius_px : int
        Half side r of the square, px.

    Returns
    -------
    ndarray of bool
        The grown mask.
    """
    out = np.asarray(mask, bool)
    r = int(radius_px)
    for axis in (0, 1):
        src = out
        out = src.copy()
        n = src.shape[axis]
        for s in range(1, min(r, n - 1) + 1):
            if axis == 0:
                out[s:] |= src[:-s]
                out[:-s] |= src[s:]
            else:
                out[:, s:] |= src[:, :-s]
                out[:, :-s] |= src[:, s:]
    return out


# --- detection ----------------------------------------------------------------------------

#: a spike (hot pixel) must stand this many local rms above the background
SPIKE_MIN_SIGMA = 5.0


def despike(image, background: Background, *, min_sigma: float = SPIKE_MIN_SIGMA,
            ratio: float | None = None, in_place: bool = False):
    """The frame with single-pixel spikes replaced by the mean of their 8 neighbours, and
    that frame minus the background level (float32 both).

    A spike is a pixel more than ``min_sigma`` local rms above the background whose 8
    neighbours' mean excess is below ``ratio`` of its own (default :data:`HOT_PIXEL_RATIO`,
    the hot-pixel rule of detection: a PSF of sigma >= 0.5 px keeps >= 0.14 of its peak in
    that mean, a trail more); its new value is the background level plus that mean.
    ``in_place``: write the replacements into ``image`` (a float32 copy the caller owns)
    instead of a copy.

    Parameters
    ----------
    image : ndarray, 2-D
        The frame.
    background : Background
        Its background level and rms.
    min_sigma : float
        A spike stands this many local rms above the background.
    ratio : float, optional
        Largest neighbours' mean excess over the pixel's own.
    in_place : bool
        Write into ``image``.

    Returns
    -------
    clean : ndarray, float32
        The frame, spikes replaced.
    residual : ndarray, float32
        ``clean`` minus the background level.
    """
    r = HOT_PIXEL_RATIO if ratio is None else float(ratio)
    img = np.asarray(image, np.float32)
    d = img - background.level
    # the few candidates only (flat indices: np.nonzero of a 2-D mask costs ten times more)
    thr = np.multiply(background.rms, np.float32(min_sigma))
    cy, cx = np.divmod(np.flatnonzero(np.greater(d, thr)), d.shape[1])
    if cy.size == 0:
        return img, d
    h, w = d.shape
    neigh = np.zeros(cy.size, np.float32)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            if dy or dx:  # edge pixels replicate (clamped indices)
                neigh += d[np.clip(cy + dy, 0, h - 1), np.clip(cx + dx, 0, w - 1)]
    neigh /= 8.0
    spike = neigh < r * d[cy, cx]
    if not spike.any():
        return img, d
    out = img if in_place else img.copy()
    sy, sx = cy[spike], cx[spike]
    lv = background.level[sy, sx]
    out[sy, sx] = lv + neigh[spike]
    d[sy, sx] = out[sy, sx] - lv
    return out, d


def _smooth(data: np.ndarray, taps: np.ndarray, scratch: list | None = None) -> np.ndarray:
    """Separable correlation with the symmetric taps, edges replicated (float32).

    The column pass reads rows shifted up and down (contiguous blocks); the row pass reads the
    result as one flat line shifted left and right, which is right except within ``r`` px of
    each row's ends (the line wraps there into the next row): those columns are redone from
    edge-replicated copies. Few full-frame temporaries: each fresh one costs a page-faulting
    millisecond on a 1024^2 frame."""
    h, w = data.shape
    r = taps.size // 2
    t = taps.astype(np.float32)
    if h <= 2 * r or w <= 4 * r:
        return _smooth_padded(data, t)
    col = np.multiply(data, t[r])
    tmp = np.empty_like(col)
    if scratch is not None:  # the caller reuses the scratch frame (one page-faulting 4 MB less)
        scratch.append(tmp)
    for q in range(1, r + 1):  # rows r .. h - r - 1 (interior): no padding needed
        np.add(data[r - q:h - r - q], data[r + q:h - r + q], out=tmp[r:h - r])
        np.multiply(tmp[r:h - r], t[r - q], out=tmp[r:h - r])
        np.add(col[r:h - r], tmp[r:h - r], out=col[r:h - r])
    for rows in (slice(0, r), slice(h - r, h)):  # the edge rows, replicated
        col[rows] = _smooth_padded(data[max(rows.start - r, 0):min(rows.stop + r, h)], t,
                                   axis=0)[rows.start - max(rows.start - r, 0):][:r]
    flat = col.ravel()
    n = flat.size
    out = np.multiply(flat, t[r])
    tf = tmp.ravel()
    for q in range(1, r + 1):
        np.add(flat[r - q:n - r - q], flat[r + q:n - r + q], out=tf[r:n - r])
        np.multiply(tf[r:n - r], t[r - q], out=tf[r:n - r])
        np.add(out[r:n - r], tf[r:n - r], out=out[r:n - r])
    out = out.reshape(h, w)
    ends = np.concatenate([col[:, :3 * r], col[:, w - 3 * r:]], axis=1)
    e = _smooth_padded_pair(ends, t, r)
    out[:, :r] = e[:, :r]
    out[:, w - r:] = e[:, 2 * r:]
    return out


def _smooth_padded(data, t, axis=None):
    """The same correlation on an explicitly padded copy (small arrays and edges): both
    axes, or one (``axis``)."""
    r = t.size // 2
    out = np.asarray(data, np.float32)
    for ax in ((0, 1) if axis is None else (axis,)):
        n = out.shape[ax]
        pad = np.concatenate([np.repeat(out.take([0], axis=ax), r, axis=ax), out,
                              np.repeat(out.take([n - 1], axis=ax), r, axis=ax)], axis=ax)
        sl = [slice(None)] * 2
        sl[ax] = slice(r, r + n)
        acc = t[r] * pad[tuple(sl)]
        for q in range(1, r + 1):
            a, b = list(sl), list(sl)
            a[ax], b[ax] = slice(r - q, r - q + n), slice(r + q, r + q + n)
            acc += t[r - q] * (pad[tuple(a)] + pad[tuple(b)])
        out = acc
    return out


def _smooth_padded_pair(ends, t, r):
    """Row pass over the two (h, 3r) end strips side by side: the first strip's left edge
    and the second's right edge replicated; returns (h, 4r) with the first r and the last
    2r..4r columns meaningful (the strips' outer r columns smoothed)."""
    left = _smooth_padded(ends[:, :3 * r], t, axis=1)
    right = _smooth_padded(ends[:, 3 * r:], t, axis=1)
    return np.concatenate([left[:, :r], np.zeros_like(left[:, :r]), right[:, 2 * r:]], axis=1)


def _components(idx: np.ndarray, w: int) -> np.ndarray:
    """8-connected component labels (0 ..) of the pixels at sorted flat indices ``idx``."""
    n = idx.size
    lab = np.arange(n)
    col = idx % w
    src, dst = [], []
    for off, dcol in ((1, 1), (w - 1, -1), (w, 0), (w + 1, 1)):
        j = np.searchsorted(idx, idx + off)
        j = np.minimum(j, n - 1)
        ok = (idx[j] == idx + off) & (col + dcol >= 0) & (col + dcol < w)
        src.append(np.flatnonzero(ok))
        dst.append(j[ok])
    a = np.concatenate(src)
    b = np.concatenate(dst)
    if a.size == 0:
        return lab
    while True:  # hook every link to the smaller root, then jump pointers to the roots
        la, lb = lab[a], lab[b]
        lo = np.minimum(la, lb)
        new = lab.copy()
        np.minimum.at(new, la, lo)
        np.minimum.at(new, lb, lo)
        while True:
            nxt = new[new]
            if np.array_equal(nxt, new):
                break
            new = nxt
        if np.array_equal(new, lab):
            break
        lab = new
    return lab


def _empty() -> dict:
    out = {c: np.zeros(0) for c in COLUMNS}
    for c in _INT_COLUMNS:
        out[c] = np.zeros(0, np.int64)
    out["saturated"] = np.zeros(0, bool)
    return out


def detect_static(img, background: Background, *, threshold_sigma: float = 5.0,
                  filter_sigma_px: float = 1.0, min_area_px: int = 5,
                  saturation_level: float | None = None,
                  hot_pixel_ratio: float = HOT_PIXEL_RATIO,
                  blob_area_px: int | None = BLOB_AREA_PX, cog_threshold_sigma: float = 3.0,
                  cog_margin_px: int = 2, data: np.ndarray | None = None) -> dict:
    """Detections and their thresholded centre-of-gravity centroids (module notes).

    Parameters
    ----------
    img : ndarray (H, W)
        The frame (float32; finite).
    background : Background
        Its background (:func:`background_mesh_numpy`).
    threshold_sigma, filter_sigma_px, min_area_px, saturation_level, hot_pixel_ratio, \
blob_area_px
        As in :func:`~starbench.processing.detect`.
    cog_threshold_sigma, cog_margin_px
        The centroid's threshold above the background (rms) and box margin (px), as in
        :func:`~starbench.processing.centroid` ``method='cog_threshold'``.
    data : ndarray (H, W), optional
        ``img - background.level`` when the caller has it (:func:`despike` returns it).

    Returns
    -------
    dict of ndarrays
        The columns :data:`COLUMNS` (``detect``'s, with the centroid ``x_px, y_px`` first),
        brightest ``flux`` first; rows whose centroid is not finite are left out.
    """
    img = np.asarray(img, dtype=np.float32)
    h, w = img.shape
    level, rms_map = background.level, background.rms
    if data is None:
        data = img - level
    taps = gauss_taps(float(filter_sigma_px)) if filter_sigma_px > 0 else None
    scratch: list = []
    smooth = _smooth(data, taps, scratch) if taps is not None else data
    if background.smoothed_rms is not None:
        above = smooth > threshold_sigma * background.smoothed_rms
    else:
        white = float(np.sum(taps**2)) if taps is not None else 1.0
        gain = smoothed_noise_gain(smooth, rms_map, white)
        thr = np.multiply(rms_map, np.float32(threshold_sigma * gain),
                          out=scratch[0] if scratch else None)
        above = smooth > thr
    idx = np.flatnonzero(above)
    if idx.size == 0:
        return _empty()
    lab = _components(idx, w)
    is_root = lab == np.arange(lab.size)  # each component's label is its first pixel
    inv = (np.cumsum(is_root) - 1)[lab]
    n = int(is_root.sum())
    iy, ix = np.divmod(idx, w)
    v = data.ravel()[idx].astype(np.float64)
    area = np.bincount(inv, minlength=n)
    flux = np.bincount(inv, weights=v, minlength=n)
    vp = np.where(v > 0, v, 0.0)
    wsum = np.bincount(inv, weights=vp, minlength=n)
    wx = np.bincount(inv, weights=vp * ix, minlength=n)
    wy = np.bincount(inv, weights=vp * iy, minlength=n)
    # the peak: the largest value of each component, the first in raster order on a tie
    order = np.lexsort((idx, -v, inv))
    first = np.ones(order.size, bool)
    first[1:] = inv[order][1:] != inv[order][:-1]
    pk = order[first]  # one per component, in label order
    peak, py, px = v[pk], iy[pk], ix[pk]
    x_min = np.full(n, w, np.int64)
    x_max = np.full(n, -1, np.int64)
    y_min = np.full(n, h, np.int64)
    y_max = np.full(n, -1, np.int64)
    np.minimum.at(x_min, inv, ix)
    np.maximum.at(x_max, inv, ix)
    np.minimum.at(y_min, inv, iy)
    np.maximum.at(y_max, inv, iy)
    keep = area >= min_area_px
    neigh = np.zeros(n, np.float64)
    for dy in (-1, 0, 1):  # the 8 neighbours in _detect's order, edges replicated
        for dx in (-1, 0, 1):
            if dy or dx:
                neigh += data[np.clip(py + dy, 0, h - 1), np.clip(px + dx, 0, w - 1)]
    sharp = (neigh / 8.0) / np.where(peak > 0, peak, np.inf)
    is_sat = np.zeros(n, bool)
    if saturation_level is not None:
        is_sat = np.bincount(inv, weights=img.ravel()[idx] >= saturation_level,
                             minlength=n) > 0
    if hot_pixel_ratio > 0:
        keep &= ~(sharp < hot_pixel_ratio)
    if blob_area_px is not None:
        keep &= ~(is_sat & (area > blob_area_px))
    if not keep.any():
        return _empty()
    good = wsum > 0
    cx = np.where(good, wx / np.where(good, wsum, 1.0), px)
    cy = np.where(good, wy / np.where(good, wsum, 1.0), py)
    k = np.flatnonzero(keep)
    k = k[np.argsort(-flux[k], kind="stable")]
    pyk, pxk = py[k], px[k]
    bkg = level[pyk, pxk].astype(float)
    rms = rms_map[pyk, pxk].astype(float)
    cols = {"x": cx[k], "y": cy[k], "x_peak": pxk, "y_peak": pyk, "peak": peak[k],
            "flux": flux[k], "area_px": area[k], "x_min": x_min[k], "x_max": x_max[k],
            "y_min": y_min[k], "y_max": y_max[k], "background": bkg, "rms": rms,
            "snr": flux[k] / (rms * np.sqrt(area[k])), "sharpness": sharp[k],
            "saturated": is_sat[k]}
    xs, ys = cog_threshold(img, cols, threshold_sigma=cog_threshold_sigma,
                           margin_px=cog_margin_px)
    ok = np.isfinite(xs) & np.isfinite(ys)
    out = {"x_px": xs[ok], "y_px": ys[ok]}
    out.update({c: cols[c][ok] for c in COLUMNS if c not in out})
    return out


def cog_threshold(img, det: dict, *, threshold_sigma: float = 3.0, margin_px: int = 2):
    """Thresholded centre of gravity ([2] of the paper) of each detection: weights ``I - T``
    over the pixels with ``I > T``, ``T = background + threshold_sigma rms``, in its bounding
    box grown by ``margin_px``; sums in raster order as ``_centroid``'s kernel.

    Parameters
    ----------
    img : ndarray, 2-D
        The frame.
    det : dict of arrays
        Detections with ``x_min, x_max, y_min, y_max`` (px), ``background`` and ``rms``.
    threshold_sigma : float
        T in background rms above the background.
    margin_px : int
        The bounding box's growth, px.

    Returns
    -------
    x, y : ndarray
        The centroids, px; NaN where no pixel is above T.
    """
    h, w = img.shape
    y0 = np.clip(det["y_min"] - margin_px, 0, h - 1)
    y1 = np.clip(det["y_max"] + margin_px, 0, h - 1) + 1
    x0 = np.clip(det["x_min"] - margin_px, 0, w - 1)
    x1 = np.clip(det["x_max"] + margin_px, 0, w - 1) + 1
    nd = y0.size
    wr, wc = y1 - y0, x1 - x0
    npx = wr * wc
    owner = np.repeat(np.arange(nd), npx)
    start = np.repeat(np.cumsum(npx) - npx, npx)
    pos = np.arange(owner.size) - start  # raster position inside each window
    dy, dx = np.divmod(pos, wc[owner])
    vals = img[y0[owner] + dy, x0[owner] + dx].astype(np.float64)
    cut = det["background"] + threshold_sigma * det["rms"]
    wgt = np.maximum(vals - cut[owner], 0.0)
    tot = np.bincount(owner, weights=wgt, minlength=nd)
    sx = np.bincount(owner, weights=wgt * dx, minlength=nd)
    sy = np.bincount(owner, weights=wgt * dy, minlength=nd)
    with np.errstate(invalid="ignore", divide="ignore"):
        xs = np.where(tot > 0, x0 + sx / tot, np.nan)
        ys = np.where(tot > 0, y0 + sy / tot, np.nan)
    return xs, ys


def as_table(det: dict):
    """The detections as a pandas DataFrame.

    Parameters
    ----------
    det : dict of arrays
        The detections (the columns of :data:`COLUMNS`).

    Returns
    -------
    DataFrame
        One row per detection.
    """
    import pandas as pd

    return pd.DataFrame({c: det[c] for c in det})

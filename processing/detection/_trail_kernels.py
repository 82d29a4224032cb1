"""Compiled loops of the trail detector (:mod:`~starbench.processing.detection._trail_detect`):
the summed-area table and the 3x3 local-maximum scan, each the numpy expression it
replaces to the bit (the same additions in the same order, the same comparisons), in one
pass instead of several whole-array temporaries."""

from __future__ import annotations

import math

import numba
import numpy as np

__all__ = ["maxima_3x3", "refit_cut", "select_sources", "sharp_pixel_flags", "subtract_sources",
           "summed_area", "tile_z", "whiten"]


@numba.njit(cache=True, nogil=True)
def summed_area(a):  # pragma: no cover
    """``out[1:, 1:] = cumsum(cumsum(a, axis=0, dtype=float64), axis=1)`` with a leading row
    and column of zeros (the running sums in numpy's order: down the columns, then along
    the rows).

    Parameters
    ----------
    a : ndarray (h, w)
        The array to sum (any real dtype; summed in float64).

    Returns
    -------
    ndarray (h + 1, w + 1)
        The summed-area table.
    """
    h, w = a.shape
    out = np.zeros((h + 1, w + 1))
    for c in range(w):
        s = 0.0
        for r in range(h):
            s += np.float64(a[r, c])
            out[r + 1, c + 1] = s
    for r in range(1, h + 1):
        s = 0.0
        for c in range(1, w + 1):
            s += out[r, c]
            out[r, c] = s
    return out


@numba.njit(cache=True, nogil=True)
def maxima_3x3(z, lo, mask, use_mask):  # pragma: no cover
    """The pixels of ``z`` above ``lo`` (and in ``mask`` with ``use_mask``) that are >= their
    8 neighbours, all of which are finite and inside the map, and equal to none of those
    before them in row-major order (a plateau keeps its first pixel); non-finite values
    count as -inf.

    Parameters
    ----------
    z : ndarray (h, w), float32
        The map (the detector's z).
    lo : float32
        Only pixels above it.
    mask : ndarray (h, w) of bool
        Only pixels where True (with ``use_mask``; any array otherwise).
    use_mask : bool
        Apply ``mask``.

    Returns
    -------
    rows, cols : ndarray of int64
        The maxima, row-major order.
    nbs : ndarray (n, 9), float64
        Their 3x3 neighbourhoods, row-major.
    """
    h, w = z.shape
    n = 0
    cap = 64
    rows = np.empty(cap, np.int64)
    cols = np.empty(cap, np.int64)
    nbs = np.empty((cap, 9))
    vals = np.empty(9, z.dtype)
    for r in range(h):
        for c in range(w):
            zc = z[r, c]
            if not (zc > lo) or not math.isfinite(zc):
                continue
            if use_mask and not mask[r, c]:
                continue
            if r == 0 or c == 0 or r == h - 1 or c == w - 1:
                continue  # a neighbour outside the map (-inf)
            ok = True
            k = 0
            for dy in range(-1, 2):
                for dx in range(-1, 2):
                    v = z[r + dy, c + dx]
                    if not math.isfinite(v) or v > zc or (k < 4 and v == zc):
                        ok = False
                    vals[k] = v
                    k += 1
            if not ok:
                continue
            if n == cap:
                cap *= 2
                rows2 = np.empty(cap, np.int64)
                cols2 = np.empty(cap, np.int64)
                nbs2 = np.empty((cap, 9))
                rows2[:n] = rows[:n]
                cols2[:n] = cols[:n]
                nbs2[:n] = nbs[:n]
                rows, cols, nbs = rows2, cols2, nbs2
            rows[n] = r
            cols[n] = c
            for k in range(9):
                nbs[n, k] = np.float64(vals[k])
            n += 1
    return rows[:n], cols[:n], nbs[:n]


@numba.njit(cache=True, nogil=True)
def tile_z(num, den_k, den_k_map, use_map, ok, use_ok, wvar, ly, lx):  # pragma: no cover
    """A tile's z and amplitude: ``den = wvar[ly, lx] den_k``, ``z = num / sqrt(den)`` and
    ``Phi = num / den`` where ``ok`` and ``den > 0``, NaN elsewhere; float64 as numpy's
    ``float32 * float64`` promotion gives.

    Parameters
    ----------
    num : ndarray (ny, nx)
        The tile's correlation (the normal equation's right-hand side).
    den_k : float
        The template's normaliser where the tile's templates are whole.
    den_k_map : ndarray (ny, nx)
        Per-position normalisers (templates cut by the frame's edge), with ``use_map``.
    use_map : bool
        Take ``den_k_map`` instead of ``den_k``.
    ok : ndarray (ny, nx) of bool
        Tested positions, with ``use_ok``.
    use_ok : bool
        Apply ``ok``.
    wvar : ndarray (H, W)
        The frame's inverse variance.
    ly, lx : ndarray of int64
        The rows and columns of ``wvar`` at each position's light centre.

    Returns
    -------
    z, phi : ndarray (ny, nx), float64
        The matched-filter SNR and the least-squares amplitude.
    z32, phi32 : ndarray (ny, nx), float32
        The same rounded to float32 (numpy's cast), for the frame's stitched maps and the
        maxima search.
    """
    ny, nx = num.shape
    z = np.empty((ny, nx))
    f = np.empty((ny, nx))
    z32 = np.empty((ny, nx), np.float32)
    f32 = np.empty((ny, nx), np.float32)
    for r in range(ny):
        for c in range(nx):
            dk = den_k_map[r, c] if use_map else den_k
            den = np.float64(wvar[ly[r], lx[c]]) * dk
            if (use_ok and not ok[r, c]) or not den > 0:
                z[r, c] = np.nan
                f[r, c] = np.nan
            else:
                v = np.float64(num[r, c])
                z[r, c] = v / math.sqrt(den)
                f[r, c] = v / den
            z32[r, c] = np.float32(z[r, c])
            f32[r, c] = np.float32(f[r, c])
    return z, f, z32, f32


@numba.njit(cache=True, nogil=True)
def subtract_sources(zres, pred, org_y, org_x, cy, cx, zpk, it, rho, rho_off, rho_h, rho_w,
                     tol, tau, reach, direction, across_max):  # pragma: no cover
    """The z that kept sources put around them, taken from ``zres``, and its uncertainty
    added to ``pred`` (both float32, their pixel (0, 0) the frame's (``org_y``, ``org_x``)):
    per source j in order, of tile ``i = it[j]``, over its autocorrelation's window (rows
    ``cy[j] - org_y +- rho_h[i] // 2``, columns likewise), ``p = zpk[j] rho_i``, ``zres -=
    p``, ``pred += tol[i] |p|``, then ``pred += tau[i] zpk[j]`` where the lag lies within
    ``reach[i]`` px along ``direction[i]`` and ``across_max`` px across it; each update in
    float64 and stored as float32, as numpy's in-place ``float32 op= float64``.

    Parameters
    ----------
    zres, pred : ndarray (h, w), float32
        The field and its tolerance map, updated in place.
    org_y, org_x : int
        The frame coordinates of their pixel (0, 0).
    cy, cx : ndarray of int64
        The sources' integer peaks (frame rows and columns).
    zpk : ndarray of float64
        Their peak z.
    it : ndarray of int64
        Their tiles.
    rho : ndarray of float32
        The tiles' autocorrelations, flattened and concatenated: tile i's at
        ``rho_off[i]``, ``rho_h[i] x rho_w[i]`` (odd sizes, the zero lag at the centre).
    rho_off, rho_h, rho_w : ndarray of int64
    tol, tau, reach : ndarray of float64
        Per tile: the prediction's relative tolerance, the trail-shape trust and the reach
        along the trail (px).
    direction : ndarray (n_tiles, 2) of float64
        Per tile: the trail's unit direction (x, y).
    across_max : float
        The shape window's half-width across the trail (px).
    """
    h, w = zres.shape
    for j in range(cy.size):
        i = it[j]
        hh = rho_h[i] // 2
        hw = rho_w[i] // 2
        rw = rho_w[i]
        base = rho_off[i]
        y = cy[j] - org_y
        x = cx[j] - org_x
        y0 = max(y - hh, 0)
        y1 = min(y + hh + 1, h)
        x0 = max(x - hw, 0)
        x1 = min(x + hw + 1, w)
        if y1 <= y0 or x1 <= x0:
            continue
        zk = zpk[j]
        tl = tol[i]
        tz = tau[i] * zk
        rch = reach[i]
        d0 = direction[i, 0]
        d1 = direction[i, 1]
        for r in range(y0, y1):
            yy = r - y
            for c in range(x0, x1):
                xx = c - x
                p = zk * np.float64(rho[base + (yy + hh) * rw + (xx + hw)])
                zres[r, c] = np.float32(np.float64(zres[r, c]) - p)
                v = np.float32(np.float64(pred[r, c]) + tl * abs(p))
                along = abs(xx * d0 + yy * d1)
                across = abs(-xx * d1 + yy * d0)
                if along <= rch and across <= across_max:
                    v = np.float32(np.float64(v) + tz)
                pred[r, c] = v


@numba.njit(cache=True, nogil=True)
def select_sources(order, cy, cx, zpk, it, tol, u, rho, rho_off, rho_h, rho_w, length, tau,
                   direction, psf_sigma, nms_tolerance, across_max):  # pragma: no cover
    """One source per maximum (the detector's non-maximum suppression), highest z first
    (``order``): maximum j is kept when ``zpk[j] - pred - nms_tolerance |pred| - pred_tol -
    tol[j] >= u``, ``pred`` the sum over the kept sources i whose autocorrelation window
    holds the lag (in kept order) of ``rho_i(lag) zpk[i]``, ``pred_tol`` the largest
    ``tau[i] zpk[i]`` of the kept sources within ``length[i] + 3 psf_sigma`` px of it along
    their tile's trail direction and ``across_max`` px across; a maximum not kept adds one
    to the ``area`` of the nearest kept source (the first of equals).

    Parameters
    ----------
    order : ndarray of int64
        The maxima, highest z first (a stable sort).
    cy, cx : ndarray of int64
        Their integer pixels.
    zpk : ndarray of float64
        Their z.
    it : ndarray of int64
        Their tiles.
    tol : ndarray of float64
        Their own tolerances (z).
    u : float
        The threshold.
    rho, rho_off, rho_h, rho_w : ndarray
        The tiles' autocorrelations (:func:`subtract_sources`).
    length, tau : ndarray of float64
        Per tile: the trail's length (px) and the shape trust.
    direction : ndarray (n_tiles, 2)
        Per tile: the trail's unit direction (x, y).
    psf_sigma : float
        The PSF's sigma (px).
    nms_tolerance : float
        The prediction's own relative tolerance.
    across_max : float
        The shape window's half-width across the trail (px).

    Returns
    -------
    keep : ndarray of bool
    area : ndarray of int64
    """
    n = cy.size
    keep = np.zeros(n, np.bool_)
    area = np.zeros(n, np.int64)
    kept = np.empty(n, np.int64)
    nk = 0
    for q in range(n):
        j = order[q]
        pred = 0.0
        pred_tol = 0.0
        for s in range(nk):
            i = kept[s]
            ti = it[i]
            ry = cy[j] - cy[i]
            rx = cx[j] - cx[i]
            hh = rho_h[ti] // 2
            hw = rho_w[ti] // 2
            if abs(ry) <= hh and abs(rx) <= hw:
                pred += np.float64(rho[rho_off[ti] + (hh + ry) * rho_w[ti] + (hw + rx)]) * zpk[i]
            d0 = direction[ti, 0]
            d1 = direction[ti, 1]
            if (abs(rx * d0 + ry * d1) <= length[ti] + 3.0 * psf_sigma
                    and abs(-rx * d1 + ry * d0) <= across_max):
                pred_tol = max(pred_tol, tau[ti] * zpk[i])
        if zpk[j] - pred - nms_tolerance * abs(pred) - pred_tol - tol[j] >= u:
            keep[j] = True
            kept[nk] = j
            nk += 1
        elif nk:
            best = kept[0]
            bd = (cy[j] - cy[best]) ** 2 + (cx[j] - cx[best]) ** 2
            for s in range(1, nk):
                i = kept[s]
                d = (cy[j] - cy[i]) ** 2 + (cx[j] - cx[i]) ** 2
                if d < bd:
                    bd = d
                    best = i
            area[best] += 1
    return keep, area


@numba.njit(cache=True, nogil=True)
def refit_cut(num, den_k, ok, ss, ri, ci, cut_ok, sk, sk2, n, b0, d0, kh, kw,
              margin):  # pragma: no cover
    """The positions (``ri`` x ``ci``) of a tile whose templates the frame's edge cuts:
    ``ok = cut_ok``; with a background ``margin``, the least-squares amplitude's numerator
    less the box's mean, ``num -= sk * box / n`` (``box`` the data's sum over the template's
    in-frame box from the summed-area table ``ss`` of the tile's window from row ``b0``,
    column ``d0``), and ``den_k = sk2 - sk^2 / n``; without, ``den_k = sk2``. In float64,
    ``num`` stored in its own dtype: numpy's ``num[ix] = num[ix] - sk * box / n``.

    Parameters
    ----------
    num : ndarray (ny, nx)
        The tile's correlation, updated in place.
    den_k : ndarray (ny, nx) of float64
        The normalisers, updated in place.
    ok : ndarray (ny, nx) of bool
        Tested positions, updated in place.
    ss : ndarray of float64
        The summed-area table (:func:`summed_area`) of the window's data.
    ri, ci : ndarray of int64
        The cut rows and columns (tile coordinates).
    cut_ok, sk, sk2, n : ndarray (len(ri), len(ci))
        Per position: tested, the in-frame sums of K and K^2 and the box's pixel count.
    b0, d0 : int
        The table's window origin (tile coordinates).
    kh, kw : int
        The template's shape.
    margin : bool
        The template has a background margin.
    """
    for a in range(ri.size):
        r = ri[a]
        rr = r - b0
        for b in range(ci.size):
            c = ci[b]
            ok[r, c] = cut_ok[a, b]
            if margin:
                cc = c - d0
                box = ss[rr + kh, cc + kw] - ss[rr, cc + kw] - ss[rr + kh, cc] + ss[rr, cc]
                s = sk[a, b]
                num[r, c] = np.float64(num[r, c]) - s * box / n[a, b]
                den_k[r, c] = sk2[a, b] - s * s / n[a, b]
            else:
                den_k[r, c] = sk2[a, b]


@numba.njit(cache=True, nogil=True)
def sharp_pixel_flags(frame, level, rms, gain, use_gain, k, sigmas):  # pragma: no cover
    """The cosmic-ray test of ``processing._process.sharp_pixel_mask`` in one pass, float32
    as its numpy expressions: ``r = frame - level``, ``var = rms^2 (+ max(r, 0) / gain)``,
    a pixel with ``r > 2 sqrt(var)`` flagged when ``r - k m > sigmas sqrt(var (1 + k^2 /
    2))`` (``m`` the mean of its 4 neighbours' r less their largest and smallest, edges
    clamped), and the flags grown by one pixel.

    Parameters
    ----------
    frame, level, rms : ndarray (H, W) of float32
        The calibrated frame, its background level and rms (DN).
    gain : float32
        The conversion gain (e-/DN), with ``use_gain``.
    use_gain : bool
        Add the star's shot noise to the variance.
    k : float32
        The PSF's largest peak-to-neighbours ratio.
    sigmas : float32
        The threshold (sigma).

    Returns
    -------
    ndarray (H, W) of bool
    """
    h, w = frame.shape
    mask = np.zeros((h, w), np.bool_)
    two = np.float32(2.0)
    half = np.float32(0.5)
    zero = np.float32(0.0)
    one = np.float32(1.0)
    kk = np.float32(np.float32(k * k) / two)
    rr = np.empty(w, np.float32)
    vv = np.empty(w, np.float32)
    cand = np.empty(w, np.bool_)
    for y in range(h):
        # the row's test, branch-free (vector code); float32 throughout, sqrt rounded once
        for x in range(w):
            r = frame[y, x] - level[y, x]
            v = rms[y, x] * rms[y, x]
            if use_gain:
                v = v + max(r, zero) / gain
            rr[x] = r
            vv[x] = v
            cand[x] = r > two * np.sqrt(v)
        for x in range(w):
            if not cand[x]:
                continue
            r = rr[x]
            v = vv[x]
            ym, yp = max(y - 1, 0), min(y + 1, h - 1)
            xm, xp = max(x - 1, 0), min(x + 1, w - 1)
            a0 = frame[ym, x] - level[ym, x]
            a1 = frame[yp, x] - level[yp, x]
            a2 = frame[y, xm] - level[y, xm]
            a3 = frame[y, xp] - level[y, xp]
            s = ((a0 + a1) + a2) + a3
            hi = max(max(a0, a1), max(a2, a3))
            lo = min(min(a0, a1), min(a2, a3))
            med = half * ((s - hi) - lo)
            if r - k * med > sigmas * np.sqrt(v * (one + kk)):
                for yy in range(max(y - 1, 0), min(y + 2, h)):
                    for xx in range(max(x - 1, 0), min(x + 2, w)):
                        mask[yy, xx] = True
    return mask


@numba.njit(cache=True, nogil=True)
def whiten(img, level, rms, var, use_var, out, pad_y, pad_x):  # pragma: no cover
    """The detector's whitened residual into ``out[pad_y:pad_y + h, pad_x:pad_x + w]``:
    ``(img - level) / var`` (the difference in its own dtype, stored as float32, then a
    float32 division), ``var = float32(rms)^2`` (or ``var`` with ``use_var``), and the
    inverse variance ``1 / var`` returned: numpy's ``np.subtract(img, level, out=inner)``,
    ``np.divide(inner, var, out=inner)``, ``np.square(rms, dtype=float32)`` and
    ``1.0 / var``, in one pass.

    Parameters
    ----------
    img : ndarray (h, w) of float32
    level : ndarray (h, w)
        The background level.
    rms : ndarray (h, w)
        The background rms (without ``use_var``).
    var : ndarray (h, w) of float32
        The pixel variances (with ``use_var``).
    use_var : bool
    out : ndarray of float32
        The padded buffer (zeros outside the frame), written in place.
    pad_y, pad_x : int

    Returns
    -------
    ndarray (h, w) of float32
        ``1 / var``.
    """
    h, w = img.shape
    wvar = np.empty((h, w), np.float32)
    one = np.float32(1.0)
    for y in range(h):
        for x in range(w):
            if use_var:
                v = var[y, x]
            else:
                r0 = np.float32(rms[y, x])
                v = r0 * r0
            d = np.float32(img[y, x] - level[y, x])
            out[y + pad_y, x + pad_x] = d / v
            wvar[y, x] = one / v
    return wvar

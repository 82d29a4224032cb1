"""The truth table of a frame: one row per star (``LABEL_COLUMNS``) with its catalogue entry,
signal, start / mid / end and pixel-sampled centroid positions, trail length, in-frame
fraction and peak; for a rolling read-out the positions over each star's own window.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from ..radiometry._noise_sigma import peak_snr
from ..tracks._exact_tracks import track_xy

__all__ = ["LABEL_COLUMNS", "label_table", "peak_pixels", "pixel_sampled_centroid",
           "rolling_labels"]


LABEL_COLUMNS = [
    "tyc_id", "ra_deg", "dec_deg", "v_mag", "electrons",
    "x_start_px", "y_start_px", "x_mid_px", "y_mid_px", "x_end_px", "y_end_px",
    "x_centroid_px", "y_centroid_px", "trail_length_px", "in_frame_fraction", "peak_e",
    "peak_snr", "t_first_s", "t_last_s",
]
"""The label table's columns: catalogue entry (Tycho id, RA/Dec in deg, V), signal (e-), the
star's pixel position at exposure start, mid and end and its pixel-sampled centroid, trail
length and in-frame fraction, clean peak (e-) and peak SNR, and the first and last instants
the star's rows integrate (s).
"""


def pixel_sampled_centroid(coord, marginal_cdf, oversample: float, centre_px: float,
                           radius_px: int) -> np.ndarray:
    """Centroid (px) along one axis of a tabulated PSF centred at each ``coord`` (px), as its
    pixel image shows it: sum over pixels j of j times the PSF's mass in [j - 1/2, j + 1/2]
    (``marginal_cdf``: the table's corner CDF along this axis, integrated over the other; the
    same bilinear-CDF pixel integrals as ``splat_table``). It differs from ``coord`` by the
    sub-pixel-phase bias of a PSF with sharp edges.

    Parameters
    ----------
    coord : array_like
        Shape (n,): PSF centres along the axis, px.
    marginal_cdf : numpy.ndarray
        The table's marginal corner CDF along the axis (mass below each cell edge).
    oversample : float
        Table cells per px.
    centre_px : float
        The PSF centre in the table, px from its first edge.
    radius_px : int
        Half-width of the PSF's stamp, px.

    Returns
    -------
    numpy.ndarray
        Shape (n,): the pixel-sampled centroids, px.
    """
    coord = np.asarray(coord, dtype=float)
    if coord.size == 0:
        return coord.copy()
    a = np.arange(-(int(radius_px) + 1), int(radius_px) + 2, dtype=float)
    j = np.floor(coord + 0.5)[:, None] + a[None, :]
    grid = np.arange(marginal_cdf.size, dtype=float)
    rel = (j - coord[:, None] + float(centre_px)) * float(oversample)
    m = (np.interp(rel + 0.5 * oversample, grid, marginal_cdf)
         - np.interp(rel - 0.5 * oversample, grid, marginal_cdf))
    return (j * m).sum(axis=1) / m.sum(axis=1)


def rolling_labels(scene, cam, stars, v0, axis, wmag, electrons_t, win, nsamp, star_idx,
                    xk, yk, tk, half_dt, deposited, clean) -> pd.DataFrame:
    """Labels of a rolling-shutter frame: each star's own window [t_first, t_last] (the row
    under it opens / closes), its start / mid / end positions at t_first, the middle and
    t_last, the electrons it delivers in that window (Phi (t_last - t_first), Phi = e- per
    exposure T / T), and the light centre of the gated track.

    Parameters
    ----------
    scene : starbench.scenes.Scene
        The scene (row timing, exposure).
    cam : Camera
        The scene's camera.
    stars : pandas.DataFrame
        The rendered stars, n rows.
    v0 : numpy.ndarray
        Shape (n, 3): the stars' unit directions in the sensor frame at t = 0.
    axis : numpy.ndarray
        Shape (3,): the unit rotation axis.
    wmag : float
        The rotation rate |omega|, rad/s.
    electrons_t : numpy.ndarray
        Per star: the electrons of a full exposure T, e-.
    win : numpy.ndarray
        Shape (n, >= 2): each star's [t_first, t_last], s (:func:`rolling_spans`).
    nsamp : numpy.ndarray
        Per star: its track samples.
    star_idx : numpy.ndarray
        Integer: the star of each sample.
    xk, yk, tk : numpy.ndarray
        Each sample's position, px, and time, s.
    half_dt : numpy.ndarray
        Per star: half a sample's interval, s.
    deposited : numpy.ndarray
        Per star: the signal that landed in the frame, e-.
    clean : numpy.ndarray
        The clean frame, e-.

    Returns
    -------
    pandas.DataFrame
        The labels (:func:`label_table`), one row per star.
    """
    s = scene.sensor
    T = s.exposure_s
    n = len(stars)
    t_first, t_last = win[:, 0], win[:, 1]
    times = np.stack([t_first, 0.5 * (t_first + t_last), t_last], axis=1)
    xe, ye = track_xy(cam, v0, axis, wmag, np.nan_to_num(times))
    electrons = electrons_t / T * np.nan_to_num(t_last - t_first)
    # the light centre: track samples weighted by how long the row under each one was open
    # during its interval (the PSF rows around it are open within +-radius x line time)
    t_row = s.row_start_s(yk)
    lo = np.maximum(tk - half_dt[star_idx], t_row)
    hi = np.minimum(tk + half_dt[star_idx], t_row + T)
    g = np.where(np.isfinite(yk), np.clip(hi - lo, 0.0, None), 0.0)
    sw = np.bincount(star_idx, weights=g, minlength=n)
    with np.errstate(invalid="ignore", divide="ignore"):
        xcen = np.where(sw > 0, np.bincount(star_idx, weights=g * np.nan_to_num(xk),
                                             minlength=n) / sw, np.nan)
        ycen = np.where(sw > 0, np.bincount(star_idx, weights=g * np.nan_to_num(yk),
                                             minlength=n) / sw, np.nan)
        frac = np.where(electrons > 0, deposited / electrons, 0.0)
    # trail length: the exact track over [t_first, t_last], 64 chords
    u = np.linspace(0.0, 1.0, 65)[None, :]
    xt, yt = track_xy(cam, v0, axis, wmag,
                      np.nan_to_num(t_first[:, None] + (t_last - t_first)[:, None] * u))
    tl = np.nansum(np.hypot(np.diff(xt, axis=1), np.diff(yt, axis=1)), axis=1)
    peak = peak_pixels(clean, xk, yk, star_idx, n)
    frac = np.where(nsamp > 0, frac, 0.0)
    return label_table(scene, stars, electrons, xe, ye, xcen, ycen, tl, frac, peak, t_first,
                        t_last)


def label_table(scene, stars, electrons, xe, ye, xcen, ycen, tl, frac, peak, t_first,
                 t_last) -> pd.DataFrame:
    """One row per star in :data:`LABEL_COLUMNS` order: catalogue entry, signal, start / mid /
    end positions (``xe``, ``ye``: (n, 3)), light centre, trail, exposure window.

    Parameters
    ----------
    scene : starbench.scenes.Scene
        The scene (its noise model gives the peak SNR).
    stars : pandas.DataFrame
        The catalogue entries (``tyc_id``, ``ra_deg``, ``dec_deg``, ``v_mag``), n rows.
    electrons : numpy.ndarray
        Per star: the signal delivered in its exposure window, e-.
    xe, ye : numpy.ndarray
        Shape (n, 3): start, mid and end positions, px.
    xcen, ycen : numpy.ndarray
        Per star: the light centre, px.
    tl : numpy.ndarray
        Per star: trail length, px.
    frac : numpy.ndarray
        Per star: the fraction of its signal that lands in the frame.
    peak : numpy.ndarray
        Per star: the clean-signal peak pixel, e-.
    t_first, t_last : numpy.ndarray or float
        The exposure window, s (per star for a rolling shutter).

    Returns
    -------
    pandas.DataFrame
        The labels, one row per star.
    """
    return pd.DataFrame({
        "tyc_id": stars["tyc_id"].to_numpy(),
        "ra_deg": stars["ra_deg"].to_numpy(),
        "dec_deg": stars["dec_deg"].to_numpy(),
        "v_mag": stars["v_mag"].to_numpy(),
        "electrons": electrons,
        "x_start_px": xe[:, 0], "y_start_px": ye[:, 0],
        "x_mid_px": xe[:, 1], "y_mid_px": ye[:, 1],
        "x_end_px": xe[:, 2], "y_end_px": ye[:, 2],
        "x_centroid_px": xcen, "y_centroid_px": ycen,
        "trail_length_px": tl,
        "in_frame_fraction": frac,
        "peak_e": peak,
        "peak_snr": peak_snr(scene, peak),
        "t_first_s": t_first,
        "t_last_s": t_last,
    })


#: the label table of a frame, for the lens renderer (sim/renderers/_lens_atlas.py)
label_table = label_table


def peak_pixels(clean, xk, yk, star_idx, n) -> np.ndarray:
    """Clean-signal peak (e-) of each star: the largest pixel under its track samples.

    Parameters
    ----------
    clean : numpy.ndarray
        The clean frame (rows, columns), e-.
    xk, yk : numpy.ndarray
        The track samples' positions, px (NaN: images nothing).
    star_idx : numpy.ndarray
        Integer: the star of each sample.
    n : int
        The number of stars.

    Returns
    -------
    numpy.ndarray
        Shape (n,), float64, e-; 0 for a star with no sample on the frame.
    """
    h, w = clean.shape
    fin = np.isfinite(xk) & np.isfinite(yk)  # NaN: behind the camera or beyond the lens' range
    j = np.rint(np.where(fin, xk, -1.0)).astype(np.int64)
    i = np.rint(np.where(fin, yk, -1.0)).astype(np.int64)
    ok = fin & (i >= 0) & (i < h) & (j >= 0) & (j < w)
    peak = np.zeros(n)
    if ok.any():
        np.maximum.at(peak, star_idx[ok], clean[i[ok], j[ok]].astype(np.float64))
    return peak

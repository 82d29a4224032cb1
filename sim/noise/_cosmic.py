"""Cosmic rays: the tracks of one exposure's particle hits and the charge they leave.

Count ~ Poisson(rate x array area x T), isotropic incidence through the array plane, track
length from the sensitive depth, charge per um of silicon path with a Landau-like (Moyal)
fluctuation. The noise model adds the charge to the frame (``_noise``).
"""

from __future__ import annotations

import math

import numpy as np

from starbench.scenes import Scene

__all__ = ["cosmic_charge", "cosmic_hits"]


def cosmic_hits(scene: Scene, shape=None, rng=None):
    """Cosmic-ray tracks of one exposure, one row per particle.

    Count ~ Poisson(rate x array area x T); entry point uniform on the array; azimuth
    uniform; zenith angle of an isotropic flux through a plane, p(theta) ~ cos theta
    sin theta (cos theta = sqrt(u)); the track crosses the sensitive depth d, so its length
    on the array is d tan theta and its path in silicon d / cos theta; charge = path x
    ``cosmic_e_per_um`` x a Landau-like (Moyal, scale 0.2) fluctuation.

    Parameters
    ----------
    scene : starbench.scenes.Scene
        Sensor (``cosmic_rate_cm2_s``, pixel pitch, depth, ``cosmic_e_per_um``, exposure).
    shape : tuple of int, optional
        (height, width) in pixels; None: the sensor's.
    rng : numpy.random.Generator or int, optional
        Randomness (anything ``numpy.random.default_rng`` takes).

    Returns
    -------
    pandas.DataFrame
        Columns x0_px, y0_px, x1_px, y1_px (track ends), theta_deg (zenith angle), charge_e.
    """
    import pandas as pd

    s = scene.sensor
    shape = (s.height_px, s.width_px) if shape is None else tuple(shape)
    rng = np.random.default_rng(rng)
    area_cm2 = shape[0] * shape[1] * (s.pixel_pitch_um * 1e-4) ** 2
    n = int(rng.poisson(s.cosmic_rate_cm2_s * area_cm2 * s.exposure_s))
    x0 = rng.uniform(-0.5, shape[1] - 0.5, n)
    y0 = rng.uniform(-0.5, shape[0] - 0.5, n)
    phi = rng.uniform(0.0, 2.0 * math.pi, n)
    cos_t = np.sqrt(rng.uniform(0.0, 1.0, n))
    cos_t = np.maximum(cos_t, 1e-3)  # grazing tracks capped at ~1000 depths
    tan_t = np.sqrt(1.0 - cos_t ** 2) / cos_t
    length_px = s.cosmic_depth_um * tan_t / s.pixel_pitch_um
    path_um = s.cosmic_depth_um / cos_t
    # Moyal(loc 1, scale 0.2) as scipy.stats.moyal draws it (-log of a Gamma(1/2, scale 2)
    # variate; the same draws bit for bit) without importing scipy.stats (0.3 s).
    moyal = -np.log(rng.standard_gamma(0.5, n) * 2.0) * 0.2 + 1.0
    fluct = np.maximum(moyal, 0.05)
    return pd.DataFrame({
        "x0_px": x0, "y0_px": y0,
        "x1_px": x0 + length_px * np.cos(phi), "y1_px": y0 + length_px * np.sin(phi),
        "theta_deg": np.degrees(np.arccos(cos_t)),
        "charge_e": path_um * s.cosmic_e_per_um * fluct,
    })


def cosmic_charge(hits, shape) -> tuple[np.ndarray, np.ndarray]:
    """The charge cosmic-ray tracks leave on the pixels.

    Each track is sampled every 0.25 px, its charge shared equally between the samples and split
    bilinearly between the four nearest pixel centres; charge falling off the array is lost.

    Parameters
    ----------
    hits : pandas.DataFrame
        Tracks as :func:`cosmic_hits` returns them.
    shape : tuple of int
        (height, width) of the frame, pixels.

    Returns
    -------
    index : numpy.ndarray of int64
        Flat pixel indices.
    charge_e : numpy.ndarray of float
        Charge deposited at each index, e- (indices may repeat: add with ``numpy.add.at``).
    """
    h, w = shape
    idx_all, val_all = [], []
    for x0, y0, x1, y1, q in hits[["x0_px", "y0_px", "x1_px", "y1_px", "charge_e"]].itertuples(
            index=False):
        n = max(1, int(math.ceil(math.hypot(x1 - x0, y1 - y0) / 0.25)))
        t = (np.arange(n) + 0.5) / n
        x = x0 + t * (x1 - x0)
        y = y0 + t * (y1 - y0)
        ix, iy = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
        fx, fy = x - ix, y - iy
        for dx, dy, wgt in ((0, 0, (1 - fx) * (1 - fy)), (1, 0, fx * (1 - fy)),
                            (0, 1, (1 - fx) * fy), (1, 1, fx * fy)):
            jj, ii = ix + dx, iy + dy
            ok = (jj >= 0) & (jj < w) & (ii >= 0) & (ii < h)
            idx_all.append(ii[ok] * w + jj[ok])
            val_all.append(wgt[ok] * (q / n))
    if not idx_all:
        return np.zeros(0, np.int64), np.zeros(0)
    idx = np.concatenate(idx_all)
    val = np.concatenate(val_all)
    uniq, inv = np.unique(idx, return_inverse=True)
    return uniq, np.bincount(inv, weights=val)

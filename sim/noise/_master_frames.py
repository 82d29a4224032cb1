"""A simulated sensor's calibration frames: master dark and flat, as star trackers take them.

A frame in DN carries, besides the stars, the sensor's fixed patterns: the bias, each pixel's
mean dark signal (its DSNU share and the hot pixels) and, under illumination, the PRNU. A
*master dark*, the mean of N dark exposures of the same sensor at the same exposure time,
holds the fixed part of the dark signal; subtracting it leaves the temporal noise (shot,
read, quantisation) plus the master dark's own, 1/N of a frame's variance. A *master flat*
(N uniformly lit frames, dark subtracted, normalised to mean 1) divides out the PRNU.

:func:`master_dark` and :func:`master_flat` build them from simulated exposures of a scene's
sensor (the fixed patterns come from ``noise.sensor_seed``, the temporal noise is drawn per
frame); :func:`calibration_for` hands them to processing as a
:class:`starbench.scenes.Calibration`. Cosmic rays hit dark frames too: a pixel's value in one
dark frame more than ``clip_sigma`` temporal rms above its median over the frames is left out
of its mean.
"""

from __future__ import annotations

import dataclasses
from functools import lru_cache

import numpy as np

from starbench.scenes import Calibration, Scene

from ..radiometry._noise_sigma import MASTER_DARK_FRAMES
from ._noise import apply_noise

__all__ = ["CALIBRATIONS", "calibration_for", "dark_scale", "master_dark", "master_dark_cached",
           "master_flat"]

CALIBRATIONS = ("none", "dark", "dark+flat")
"""Calibrations a simulated frame can get: none, a master dark, a master dark and flat."""


def _check_n(n_frames) -> int:
    if isinstance(n_frames, bool) or int(n_frames) != n_frames or n_frames < 2:
        msg = f"n_frames must be a whole number >= 2 (dark/flat exposures), got {n_frames!r}"
        raise ValueError(msg)
    return int(n_frames)


def _stack_mean(frames: np.ndarray, clip_sigma: float) -> np.ndarray:
    """Mean over axis 0, leaving out values more than clip_sigma temporal rms above the
    pixel's mean (cosmic-ray hits: a hit of charge q raises the mean by q/N and sits
    (N - 1) q / N above it); the temporal rms is that of two frames' difference / sqrt 2."""
    mean = frames.mean(axis=0)
    rms = float(np.std(frames[0] - frames[1]) / np.sqrt(2.0))
    high = frames > mean + clip_sigma * max(rms, 0.5)
    if not high.any():
        return mean
    n = frames.shape[0] - high.sum(axis=0)
    total = np.where(high, np.float32(0.0), frames).sum(axis=0, dtype=np.float64)
    return np.where(n > 0, total / np.maximum(n, 1), mean)


@lru_cache(maxsize=4)
def master_dark_cached(sensor, noise, n_frames: int, seed: int, clip_sigma: float):
    """The master dark of one sensor and noise setting, cached (the 4 most recent).

    The work behind :func:`master_dark`, keyed by hashable frozen configs so that a sweep over
    frames of one sensor averages its dark exposures once. The array is read-only.

    Parameters
    ----------
    sensor : starbench.scenes.Sensor
        The sensor as the dark exposures see it (no sky; temperature and exposure already
        applied to its dark current).
    noise : starbench.scenes.Noise
        The noise model (its ``sensor_seed`` fixes the patterns).
    n_frames : int
        Dark exposures averaged.
    seed : int
        Seed of the exposures' temporal noise.
    clip_sigma : float
        Values more than this many temporal rms above a pixel's median are left out (cosmic
        rays).

    Returns
    -------
    numpy.ndarray of float32
        The master dark, DN, shape (height_px, width_px).
    """
    scene = Scene(sensor=sensor, noise=noise)
    shape = (sensor.height_px, sensor.width_px)
    zeros = np.zeros(shape, np.float32)
    ss = np.random.SeedSequence([seed, noise.sensor_seed, 0x4441524B])  # "DARK"
    frames = np.stack([apply_noise(zeros, scene, np.random.default_rng(c))
                       for c in ss.spawn(n_frames)])
    out = _stack_mean(frames.astype(np.float32), clip_sigma).astype(np.float32)
    out.setflags(write=False)
    return out


def dark_scale(delta_c: float, exposure_s: float, frame_exposure_s: float,
               doubling_c: float) -> float:
    """Dark signal of a dark exposure over that of the frame it calibrates.

    ``2^(delta_c / doubling_c) * exposure_s / frame_exposure_s``: dark current doubles every
    ``doubling_c`` degrees C and grows linearly with exposure.

    Parameters
    ----------
    delta_c : float
        How much warmer the dark exposure is than the frame, degrees C.
    exposure_s : float
        Exposure of the dark frame, seconds (> 0).
    frame_exposure_s : float
        Exposure of the frame, seconds (> 0).
    doubling_c : float
        Temperature step that doubles the dark current, degrees C (> 0).

    Returns
    -------
    float
        The ratio.

    Raises
    ------
    ValueError
        A time or the doubling step is not finite and positive.
    """
    for name, v in (("exposure_s", exposure_s), ("frame_exposure_s", frame_exposure_s),
                    ("doubling_c", doubling_c)):
        if not (np.isfinite(v) and v > 0):
            msg = f"{name} must be > 0, got {v!r}"
            raise ValueError(msg)
    return float(2.0 ** (delta_c / doubling_c) * exposure_s / frame_exposure_s)


def master_dark(scene, n_frames: int | None = None, *, seed: int = 0,
                clip_sigma: float = 6.0) -> np.ndarray:
    """Master dark of the scene's sensor: the mean of ``n_frames`` dark exposures.

    No sky or stray light reaches the dark exposures, and cosmic-ray values are left out of the
    mean (module notes). Cached per sensor, noise settings, N and seed.

    The dark exposures are taken ``noise.dark_cal_delta_c`` degrees C warmer than the frame
    and ``noise.dark_cal_exposure_s`` long (0: the frame's exposure): their dark current and
    its non-uniformity scale by :func:`dark_scale` (the sensor's ``dark_doubling_c``). With
    ``noise.dark_cal_scaled`` the master's dark signal above the bias is then divided by
    that ratio, as an on-board calibration scales its dark to the frame's temperature and
    exposure (its temporal noise is scaled with it; hot pixels capped at the full well do not
    scale); otherwise it is subtracted as it is (the frame keeps 1 - ratio of its pattern).

    Parameters
    ----------
    scene : starbench.scenes.Scene
        Its sensor and noise model are used.
    n_frames : int, optional
        Dark exposures averaged; None: :data:`~starbench.sim.MASTER_DARK_FRAMES`.
    seed : int
        Seed of the exposures' temporal noise.
    clip_sigma : float
        Cosmic-ray rejection threshold, temporal rms above the pixel's median.

    Returns
    -------
    numpy.ndarray of float32
        The master dark, DN, read-only, shape (height_px, width_px).

    Raises
    ------
    ValueError
        ``n_frames`` is not a positive integer.
    """
    n = _check_n(MASTER_DARK_FRAMES if n_frames is None else n_frames)
    s, nz = scene.sensor, scene.noise
    t = nz.dark_cal_exposure_s or s.exposure_s
    r = dark_scale(nz.dark_cal_delta_c, t, s.exposure_s, s.dark_doubling_c)
    k = 2.0 ** (nz.dark_cal_delta_c / s.dark_doubling_c)
    # dark exposures see no sky: the shutter (or the covered optics) keeps stray light out
    sensor = dataclasses.replace(s, sky_background_e_s=0.0,
                                 sky_gradient_x_e_s_px=0.0, sky_gradient_y_e_s_px=0.0,
                                 dark_current_e_s=s.dark_current_e_s * k,
                                 dsnu_e_s=s.dsnu_e_s * k, exposure_s=t)
    out = master_dark_cached(sensor, scene.noise, n, int(seed), float(clip_sigma))
    if r == 1.0 or not nz.dark_cal_scaled:
        return out
    bias = np.float32(s.bias_dn if nz.mode == "physical" else 0.0)
    scaled = ((out - bias) / np.float32(r) + bias).astype(np.float32)
    scaled.setflags(write=False)
    return scaled


def master_flat(scene, level_e: float = 20000.0, n_frames: int = 16, *, seed: int = 0,
                dark=None) -> np.ndarray:
    """Master flat of the scene's sensor: ``n_frames`` exposures of a uniform ``level_e``,
    each minus the master dark, averaged and normalised.

    Parameters
    ----------
    scene : starbench.scenes.Scene
    level_e : float
        Uniform illumination (e- per pixel).
    n_frames : int
        Exposures averaged.
    seed : int
        Noise seed.
    dark : ndarray, optional
        The master dark to subtract (default :func:`master_dark`).

    Returns
    -------
    ndarray (H, W), float32
        Relative response, mean 1.
    """
    n = _check_n(n_frames)
    if not (np.isfinite(level_e) and level_e > 0):
        msg = f"level_e must be > 0 e- (flat-field illumination), got {level_e!r}"
        raise ValueError(msg)
    s = scene.sensor
    sc = Scene(sensor=s, noise=scene.noise)
    d = master_dark(sc) if dark is None else dark
    lit = np.full((s.height_px, s.width_px), level_e, np.float32)
    ss = np.random.SeedSequence([seed, scene.noise.sensor_seed, 0x464C4154])  # "FLAT"
    frames = np.stack([apply_noise(lit, sc, np.random.default_rng(c)) - d
                       for c in ss.spawn(n)])
    mean = _stack_mean(frames.astype(np.float32), 6.0)
    return (mean / mean.mean()).astype(np.float32)


def calibration_for(scene, kind: str | None = None) -> Calibration:
    """The scene's sensor calibration for processing.

    Parameters
    ----------
    scene : starbench.scenes.Scene
    kind : {'none', 'dark', 'dark+flat'}, optional
        'dark': the master dark, the bias added back so the frame keeps its DN scale;
        'dark+flat': and the master flat. Default 'dark' in physical noise mode, 'none'
        otherwise (the paper's frames have no fixed patterns).

    Returns
    -------
    starbench.scenes.Calibration
        What :func:`starbench.processing.process` takes as ``noise``.
    """
    if kind is None:
        kind = "dark" if scene.noise.mode == "physical" else "none"
    if kind not in CALIBRATIONS:
        msg = f"calibration must be one of {list(CALIBRATIONS)}, got {kind!r}"
        raise ValueError(msg)
    if kind == "none":
        return Calibration()
    flat = master_flat(scene) if kind == "dark+flat" else None
    return Calibration(dark_dn=master_dark(scene), flat=flat, pedestal_dn=scene.sensor.bias_dn)

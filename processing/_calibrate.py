"""On-board frame calibration: master dark (and flat) subtraction, as star trackers do.

A frame in DN carries, besides the stars, the sensor's fixed patterns: the bias, each pixel's
mean dark signal (its DSNU share and the hot pixels) and, under illumination, the PRNU. A
*master dark*, the mean of N dark exposures of the same sensor at the same exposure time,
holds the fixed part of the dark signal; subtracting it leaves the temporal noise (shot,
read, quantisation) plus the master dark's own, 1/N of a frame's variance. A *master flat*
(N uniformly lit frames, dark subtracted, normalised to mean 1) divides out the PRNU.

``calibrate(frame, dark=..., flat=...)`` applies them; :func:`master_dark` and
:func:`master_flat` build them from simulated exposures of a scene's sensor (the fixed
patterns come from ``noise.sensor_seed``, the temporal noise is drawn per frame). Cosmic
rays hit dark frames too: a pixel's value in one dark frame more than ``clip_sigma``
temporal rms above its median over the frames is left out of its mean.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

__all__ = ["calibrate", "dark_scale", "master_dark", "master_flat", "CALIBRATIONS"]

#: process(..., calibration=...) choices: none, a master dark, a master dark and flat
CALIBRATIONS = ("none", "dark", "dark+flat")


def _as_frame(a, name: str, shape=None) -> np.ndarray:
    arr = np.asarray(a)
    if arr.ndim != 2 or arr.size == 0:
        msg = f"{name} must be a non-empty 2-D array, got shape {arr.shape}"
        raise ValueError(msg)
    if not np.issubdtype(arr.dtype, np.number) or np.iscomplexobj(arr):
        msg = f"{name} must be a real numeric array, got dtype {arr.dtype}"
        raise ValueError(msg)
    if shape is not None and arr.shape != shape:
        msg = f"{name} must have the frame's shape {shape}, got {arr.shape}"
        raise ValueError(msg)
    if not np.all(np.isfinite(arr)):
        msg = f"{name} must be finite everywhere, got {int((~np.isfinite(arr)).sum())} NaN/inf"
        raise ValueError(msg)
    return arr


def calibrate(frame, dark=None, flat=None, *, pedestal_dn: float = 0.0) -> np.ndarray:
    """Dark- (and flat-) corrected frame: (frame - dark) / flat + pedestal_dn, float32 DN.

    Parameters
    ----------
    frame : array_like (H, W)
        Raw frame in DN.
    dark : array_like (H, W) or None
        Master dark in DN (bias included), e.g. :func:`master_dark`; None subtracts nothing.
    flat : array_like (H, W) or None
        Master flat, relative response with mean ~1 (> 0 everywhere), e.g. :func:`master_flat`.
    pedestal_dn : float
        Added back after the subtraction (e.g. the bias, to keep the frame's DN scale).
    """
    raw = _as_frame(frame, "frame")
    if dark is not None:
        img = np.subtract(raw, _as_frame(dark, "dark", raw.shape), dtype=np.float32)
    else:
        img = raw.astype(np.float32)  # a copy: the caller's frame is never changed
    if flat is not None:
        f = _as_frame(flat, "flat", img.shape)
        if not np.all(f > 0):
            msg = f"flat must be > 0 everywhere (relative response), got minimum {f.min()}"
            raise ValueError(msg)
        np.divide(img, f, out=img, casting="unsafe")
    if pedestal_dn:
        img += np.float32(pedestal_dn)
    return img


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
    from starbench.scenes import Scene
    from starbench.sim import apply_noise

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
    """Dark signal of a dark exposure taken ``delta_c`` degrees C warmer and ``exposure_s``
    long over that of a frame of ``frame_exposure_s``: ``2^(delta_c / doubling_c)
    exposure_s / frame_exposure_s`` (dark current doubling every ``doubling_c`` degrees C)."""
    for name, v in (("exposure_s", exposure_s), ("frame_exposure_s", frame_exposure_s),
                    ("doubling_c", doubling_c)):
        if not (np.isfinite(v) and v > 0):
            msg = f"{name} must be > 0, got {v!r}"
            raise ValueError(msg)
    return float(2.0 ** (delta_c / doubling_c) * exposure_s / frame_exposure_s)


def master_dark(scene, n_frames: int | None = None, *, seed: int = 0,
                clip_sigma: float = 6.0) -> np.ndarray:
    """Master dark (DN, float32, read-only) of the scene's sensor: the mean of ``n_frames``
    dark exposures (default ``starbench.sim.MASTER_DARK_FRAMES``; no sky or stray light)
    with cosmic-ray values left out (module notes). Cached per sensor, noise settings, N
    and seed.

    The dark exposures are taken ``noise.dark_cal_delta_c`` degrees C warmer than the frame
    and ``noise.dark_cal_exposure_s`` long (0: the frame's exposure): their dark current and
    its non-uniformity scale by :func:`dark_scale` (the sensor's ``dark_doubling_c``). With
    ``noise.dark_cal_scaled`` the master's dark signal above the bias is then divided by
    that ratio, as an on-board calibration scales its dark to the frame's temperature and
    exposure (its temporal noise is scaled with it; hot pixels capped at the full well do not
    scale); otherwise it is subtracted as it is (the frame keeps 1 - ratio of its pattern).
    """
    import dataclasses

    from starbench.sim._render import MASTER_DARK_FRAMES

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
    """Master flat (relative response, mean 1, float32) from ``n_frames`` exposures of a
    uniform ``level_e`` (e- per pixel), each minus the master dark, averaged and normalised.
    """
    from starbench.scenes import Scene
    from starbench.sim import apply_noise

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

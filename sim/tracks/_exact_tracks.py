"""Exact star tracks of a scene: each star's direction over the exposure (rotation about the
rate's axis), its pixel track through the camera, the coarse extents the renderers plan
their windows with, and, for a rolling read-out, each star's own exposure window.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from starbench.catalog import radec_to_unit
from starbench.scenes import (
    BrownConrady,
    Camera,
    Scene,
    sensor_from_icrs,
)

from .._kernels import (
    NO_DISTORTION,
    track_samples,
    track_samples_span,
)

__all__ = ["NO_GATE", "distortion_array", "coarse_extent", "coarse_tracks", "rolling_spans",
           "rolling_windows", "rotate_about", "sample_tracks", "star_directions", "track_xy"]


NO_GATE = np.zeros(0)


def distortion_array(cam: Camera) -> np.ndarray:
    """(k1, k2, p1, p2, valid radius^2) of the camera's lens distortion for the kernels
    (:data:`NO_DISTORTION`: none).

    Parameters
    ----------
    cam : Camera
        The camera.

    Returns
    -------
    numpy.ndarray
        Shape (5,), float64.

    Raises
    ------
    TypeError
        If the distortion is not Brown-Conrady (a traced lens renders through its atlas).
    """
    d = cam.distortion
    if d is None or d.is_identity:
        return NO_DISTORTION
    if not isinstance(d, BrownConrady):  # a traced lens's table: its own renderer (lens atlas)
        msg = (f"the analytic kernels take a Brown-Conrady distortion, got "
               f"{type(d).__name__} (a traced lens renders through its PSF atlas)")
        raise TypeError(msg)
    return np.array([d.k1, d.k2, d.p1, d.p2, d.valid_radius ** 2], dtype=float)


def rotate_about(v: np.ndarray, axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotate vectors about a unit axis by an angle (Rodrigues' formula).

    Parameters
    ----------
    v : numpy.ndarray, shape (..., 3)
        Vectors to rotate.
    axis : numpy.ndarray, shape (3,)
        Unit rotation axis.
    angle : numpy.ndarray, shape (...)
        Rotation angles, radians (right-handed about ``axis``).

    Returns
    -------
    numpy.ndarray, shape (..., 3)
    """
    c = np.cos(angle)[..., None]
    s = np.sin(angle)[..., None]
    kxv = np.cross(axis, v)
    kdv = (v @ axis)[..., None]
    return v * c + kxv * s + axis * kdv * (1.0 - c)


def star_directions(scene: Scene, stars: pd.DataFrame) -> tuple[np.ndarray, np.ndarray, float]:
    """(v0, axis, |omega|): the stars' unit directions in the sensor frame at exposure start
    (n, 3), the unit rotation axis (z when the sensor does not turn) and the rate in rad/s.

    Parameters
    ----------
    scene : starbench.scenes.Scene
        The scene (pointing, motion).
    stars : pandas.DataFrame
        The stars (``ra_deg``, ``dec_deg``).

    Returns
    -------
    v0 : numpy.ndarray
        Shape (n, 3).
    axis : numpy.ndarray
        Shape (3,).
    wmag : float
        rad/s.
    """
    m0 = sensor_from_icrs(scene.pointing)
    u = radec_to_unit(np.asarray(stars["ra_deg"], dtype=float),
                      np.asarray(stars["dec_deg"], dtype=float))
    v0 = np.atleast_2d(u @ m0.T)
    omega = scene.motion.omega_rad_s
    wmag = float(np.linalg.norm(omega))
    axis = omega / wmag if wmag > 0 else np.array([0.0, 0.0, 1.0])
    return v0, axis, wmag


def coarse_tracks(cam: Camera, v0, axis, wmag: float, exposure_s: float,
                  reach_px: float) -> tuple[np.ndarray, np.ndarray]:
    """(length px, visible): each star's track length over the exposure from 9 points (0 for
    a star that leaves the visible hemisphere), and whether it comes within ``reach_px`` of
    the frame (stars whose whole coarse track is farther out need no samples).

    Parameters
    ----------
    cam : Camera
        The scene's camera (projection, distortion, frame size).
    v0 : numpy.ndarray
        Shape (n, 3): the stars' unit directions in the sensor frame at t = 0.
    axis : numpy.ndarray
        Shape (3,): the unit rotation axis.
    wmag : float
        The rotation rate |omega|, rad/s.
    exposure_s : float
        Exposure, s.
    reach_px : float
        How far outside the frame a star still matters, px.

    Returns
    -------
    length : numpy.ndarray
        Shape (n,): track length, px.
    visible : numpy.ndarray
        Shape (n,), bool.
    """
    t_coarse = np.linspace(0.0, exposure_s, 9)
    vc = rotate_about(v0[:, None, :], axis, -wmag * t_coarse[None, :])
    return coarse_extent(cam, vc, reach_px)


def coarse_extent(cam: Camera, vc: np.ndarray, reach_px: float):
    """(length px, visible) of coarse track directions vc (n, m, 3): see coarse_tracks.

    Parameters
    ----------
    cam : Camera
        The scene's camera.
    vc : numpy.ndarray
        Shape (n, m, 3): m directions along each star's track, sensor frame.
    reach_px : float
        How far outside the frame a star still matters, px (the PSF's reach).

    Returns
    -------
    length : numpy.ndarray
        Shape (n,): the polyline length, px (0 for a track leaving the visible hemisphere).
    visible : numpy.ndarray
        Shape (n,), bool: the track stays ahead of the camera and comes within ``reach_px``.
    """
    xc, yc = cam.project(vc)
    ahead = np.all(vc[..., 2] > 0, axis=1)
    seg = np.hypot(np.diff(xc, axis=1), np.diff(yc, axis=1))
    length = np.where(ahead, np.nansum(seg, axis=1), 0.0)
    # NaN points (behind the camera, or beyond the lens distortion's range) image nothing;
    # a track with none left is off the frame
    ok = np.isfinite(xc) & np.isfinite(yc)
    off = ((np.where(ok, xc, -np.inf).max(axis=1) < -reach_px)
           | (np.where(ok, xc, np.inf).min(axis=1) > cam.width_px + reach_px)
           | (np.where(ok, yc, -np.inf).max(axis=1) < -reach_px)
           | (np.where(ok, yc, np.inf).min(axis=1) > cam.height_px + reach_px))
    return length, ahead & ~off


def track_xy(cam: Camera, v0, axis, wmag: float, t_s) -> tuple[np.ndarray, np.ndarray]:
    """Exact focal-plane positions (x, y) px of the stars v0 (n, 3) at times ``t_s`` (n, m)
    in s: v(t) = R(-|omega| t) v0 by Rodrigues, then the pinhole (NaN behind the camera).

    Parameters
    ----------
    cam : Camera
        The scene's camera (projection, distortion, frame size).
    v0 : numpy.ndarray
        Shape (n, 3): the stars' unit directions in the sensor frame at t = 0.
    axis : numpy.ndarray
        Shape (3,): the unit rotation axis.
    wmag : float
        The rotation rate |omega|, rad/s.
    t_s : array_like
        Shape (n, m): times, s.

    Returns
    -------
    x, y : numpy.ndarray
        Shape (n, m): positions, px.
    """
    t_s = np.asarray(t_s, dtype=float)
    return cam.project(rotate_about(v0[:, None, :], axis, -wmag * t_s))


#: fixed-point iterations for a star's rolling-shutter window (each multiplies the error by
#: the row speed x line time, 0.056 at 10 deg/s for star1000)
_WINDOW_ITERATIONS = 200


def rolling_windows(scene: Scene, cam: Camera, v0, axis, wmag: float,
                    levels_s) -> np.ndarray:
    """Times t (n, len(levels)) at which each star's centre crosses ``t - t_row(y(t)) = c``
    for each level c: c = 0 is when the row under the star opens (t_first), c = T when it
    closes (t_last).

    The row under the star at time t is its continuous row coordinate y(t) on the exact track
    (rows are opened at ``sensor.row_start_s(y)``). Solved by the fixed-point iteration t <-
    c + t_row(y(t)), a contraction while the star crosses rows slower than the read-out
    (|dy/dt| x line time < 1; 179 deg/s across the rows for star1000).

    Parameters
    ----------
    scene : starbench.scenes.Scene
        The scene (row timing, motion).
    cam : Camera
        The scene's camera (projection, distortion, frame size).
    v0 : numpy.ndarray
        Shape (n, 3): the stars' unit directions in the sensor frame at t = 0.
    axis : numpy.ndarray
        Shape (3,): the unit rotation axis.
    wmag : float
        The rotation rate |omega|, rad/s.
    levels_s : array_like
        The levels c, s.

    Returns
    -------
    numpy.ndarray
        Shape (n, len(levels_s)): the crossing times, s.

    Raises
    ------
    ValueError
        If the iteration does not converge (a star crosses the rows faster than the
        read-out, so its exposure window is not one interval).
    """
    s = scene.sensor
    levels = np.asarray(levels_s, dtype=float)[None, :]
    t = np.broadcast_to(levels, (len(v0), levels.shape[1])).copy()
    for _ in range(_WINDOW_ITERATIONS):
        _, y = track_xy(cam, v0, axis, wmag, t)
        t_new = levels + s.row_start_s(y)
        with np.errstate(invalid="ignore"):
            step = np.nanmax(np.abs(t_new - t)) if np.isfinite(t_new).any() else 0.0
        t = t_new
        if step <= 1e-13:
            return t
    msg = (f"readout='rolling': a star crosses the rows faster than the read-out (|dy/dt| x "
           f"line_time_us >= 1 at omega = {scene.motion.omega_deg_s} deg/s, line_time_us = "
           f"{s.line_time_us} us); its exposure window is not one interval")
    raise ValueError(msg)


def rolling_spans(scene, cam, v0, axis, wmag, reach_px: float):
    """Each star's rolling-shutter window and span: ``win`` (n, 4: the row under the star
    opens / closes, and with a margin of the PSF's reach), the span [t_lo, t_hi] during which
    any row its PSF reaches (+-``reach_px``) is open, within the frame's read-out, and 9
    coarse times ``tc`` (n, 9) over that span.

    Parameters
    ----------
    scene : starbench.scenes.Scene
        The scene (row timing, exposure).
    cam : Camera
        The scene's camera (projection, distortion, frame size).
    v0 : numpy.ndarray
        Shape (n, 3): the stars' unit directions in the sensor frame at t = 0.
    axis : numpy.ndarray
        Shape (3,): the unit rotation axis.
    wmag : float
        The rotation rate |omega|, rad/s.
    reach_px : float
        The PSF's reach, px.

    Returns
    -------
    win : numpy.ndarray
        Shape (n, 4), s (NaN where a crossing is not found).
    t_lo, t_hi : numpy.ndarray
        Shape (n,): the span, s, within [0, the read-out span].
    tc : numpy.ndarray
        Shape (n, 9): coarse times over the span, s.

    Raises
    ------
    ValueError
        As :func:`rolling_windows`.
    """
    s = scene.sensor
    T = s.exposure_s
    margin = abs(s.row_time_rate_s_px) * (reach_px + 1.0)
    win = rolling_windows(scene, cam, v0, axis, wmag, [0.0, T, -margin, T + margin])
    t_lo = np.clip(np.nan_to_num(win[:, 2], nan=0.0), 0.0, s.readout_span_s)
    t_hi = np.clip(np.nan_to_num(win[:, 3], nan=0.0), t_lo, s.readout_span_s)
    tc = t_lo[:, None] + (t_hi - t_lo)[:, None] * np.linspace(0.0, 1.0, 9)[None, :]
    return win, t_lo, t_hi, tc


def sample_tracks(v0, axis, wmag, nsamp, electrons, cam, sensor, t_lo=None, t_hi=None,
                  dist=None):
    """Every star's track samples for the splat kernels: (x, y, electrons per sample, gate).

    Global shutter (``t_lo`` None): ``nsamp[i]`` midpoint samples of star i over the exposure,
    each carrying electrons / n. Rolling: samples of the star's span [t_lo, t_hi]; sample k
    stands for [t_k - dt/2, t_k + dt/2] and the kernels keep the part of it during which each
    row is open (Phi dt x the open fraction), through ``gate``.

    Parameters
    ----------
    v0 : numpy.ndarray
        Shape (n, 3): unit directions, sensor frame, at t = 0.
    axis : numpy.ndarray
        Shape (3,): unit rotation axis.
    wmag : float
        Rotation rate, rad/s.
    nsamp : numpy.ndarray
        Per star, integer: its samples.
    electrons : numpy.ndarray
        Per star: signal of a full exposure, e-.
    cam : Camera
        The camera (focal length, principal point, distortion).
    sensor : Sensor
        The sensor (exposure, row timing).
    t_lo, t_hi : numpy.ndarray, optional
        Per star: the rolling-shutter span, s; None for a global shutter.
    dist : numpy.ndarray, optional
        The distortion (:func:`distortion_array`); default the camera's.

    Returns
    -------
    xk, yk : numpy.ndarray
        The sample positions, px, concatenated over stars.
    wk : numpy.ndarray
        Electrons per sample.
    gate : tuple
        (times s, half-intervals s, line time s per row, first row, exposure s) for the
        kernels' row gate; empty arrays for a global shutter.
    """
    n_total = int(np.sum(nsamp))
    dist = distortion_array(cam) if dist is None else dist
    T = sensor.exposure_s
    xk = np.empty(n_total)
    yk = np.empty(n_total)
    v0, axis = np.ascontiguousarray(v0), np.ascontiguousarray(axis)
    if t_lo is not None:
        tk = np.empty(n_total)
        track_samples_span(v0, axis, wmag, t_lo, t_hi, nsamp, cam.focal_length_px, cam.cx,
                           cam.cy, xk, yk, tk, dist)
        dt = (t_hi - t_lo) / np.maximum(nsamp, 1)
        wk = np.repeat(electrons / T * dt, nsamp)
        gate = (tk, np.repeat(0.5 * dt, nsamp), float(sensor.row_time_rate_s_px),
                float(sensor.first_row), float(T))
    else:
        track_samples(v0, axis, wmag, T, nsamp, cam.focal_length_px, cam.cx, cam.cy, xk, yk,
                      dist)
        wk = np.repeat(electrons / np.maximum(nsamp, 1), nsamp)
        gate = (NO_GATE, NO_GATE, 0.0, 0.0, float(T))
    return xk, yk, wk, gate

"""Rolling-shutter timing of detections, for an attitude at one stated instant.

A rolling-shutter frame (``camera.readout == 'rolling'``) is not a snapshot: row y
integrates over [t_row(y), t_row(y) + T] (``Camera.row_start_s``), so each star is seen at
its own instant. A detection estimates

- its exposure-*start* position (restored, Eq. 12 kernel): the star was there when the row
  under it opened, at t = t_row(y);
- its light centre (blurred or denoised frames): the middle of its own window. For a
  constant image velocity v the window starts at the row of the start point, y_c - v_y D / 2,
  and lasts D = T / (1 - (d t_row/dy) v_y), so its middle is t_row(y_c) + T / 2 exactly.

Before solving Wahba's problem each detection's direction is carried to the frame's
reference instant t_ref (``Camera.reference_time_s``, mid-frame) with the known angular rate:
the sensor turns with omega, so a star's direction obeys v(t) = R(-omega t) v(0) and
v(t_ref) = R(-omega (t_ref - t)) v(t). The solved attitude is then the attitude at t_ref.

The rate is the one the processing was given (``ProcessResult.info['omega_rad_s']``: the
truth, or a gyro's reading with ``omega_source = 'gyro'``). For lost-in-space identification
the detections' pixel positions are carried the same way before the pattern match
(:func:`xy_at_reference`: the frame as a snapshot at t_ref, so the pattern's distances are not
stretched by the read-out), and a refit's directions with :func:`body_at_reference`.

Lens distortion (``Camera.distortion``): pixels become directions through the camera
(``Camera.unproject``: the Brown-Conrady map inverted), and
:func:`xy_at_reference` returns where the *ideal* pinhole would image them, the model
``identify`` matches the catalogue with.
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["body_at_reference", "detection_times_s", "directions_at", "reference_time_s",
           "undistorted_xy", "xy_at_reference"]

_ANCHORS = ("start", "mid")


def reference_time_s(camera, *, readout: str | None = None, anchor: str = "start") -> float:
    """The instant an attitude solved from ``camera``'s frame refers to.

    Parameters
    ----------
    camera : starbench.scenes.Camera
        Read-out and exposure.
    readout : {'global', 'rolling'}, optional
        Override of the camera's read-out.
    anchor : {'start', 'mid'}
        For a global read-out, the exposure start or its middle.

    Returns
    -------
    float
        Seconds from the exposure start: mid-frame for a rolling read-out.
    """
    readout = camera.readout if readout is None else readout
    if readout == "rolling":
        return float(camera.reference_time_s)
    return 0.0 if anchor == "start" else 0.5 * camera.exposure()


def detection_times_s(camera, y_px, anchor: str) -> np.ndarray:
    """The instant each detection estimates (module notes).

    Parameters
    ----------
    camera : starbench.scenes.Camera
        Read-out timing.
    y_px : array_like (n,)
        Row coordinates of the detections (px).
    anchor : {'start', 'mid'}
        The instant of its row's exposure window a detection estimates.

    Returns
    -------
    ndarray (n,)
        Times (s) on the camera's row clock (``Camera.row_start_s``).
    """
    if anchor not in _ANCHORS:
        msg = f"anchor only takes values from: {sorted(_ANCHORS)}, got {anchor!r}"
        raise ValueError(msg)
    t = camera.row_start_s(np.asarray(y_px, dtype=float))
    return t if anchor == "start" else t + 0.5 * camera.exposure()


def directions_at(body, omega_rad_s, times_s, t_ref_s: float) -> np.ndarray:
    """Unit directions seen at ``times_s``, carried to ``t_ref_s``:
    v(t_ref) = R(-omega (t_ref - t)) v(t) (Rodrigues).

    Parameters
    ----------
    body : ndarray (n, 3)
        Unit sensor-frame directions.
    omega_rad_s : array_like (3,)
        Angular rate (rad/s, sensor frame).
    times_s : array_like (n,)
        When each was seen (s).
    t_ref_s : float
        The reference instant (s).

    Returns
    -------
    ndarray (n, 3)
    """
    body = np.atleast_2d(np.asarray(body, dtype=float))
    omega = np.asarray(omega_rad_s, dtype=float)
    wmag = float(np.linalg.norm(omega))
    if wmag == 0:
        return body.copy()
    k = omega / wmag
    ang = -wmag * (float(t_ref_s) - np.asarray(times_s, dtype=float))
    c, sn = np.cos(ang)[:, None], np.sin(ang)[:, None]
    return body * c + np.cross(k, body) * sn + k * (body @ k)[:, None] * (1.0 - c)


def _with_focal_length(camera, focal_length_px):
    if focal_length_px is None:
        return camera
    return dataclasses.replace(camera, focal_length_px=float(focal_length_px))


def body_at_reference(camera, x_px, y_px, *, anchor: str, omega_rad_s,
                      focal_length_px: float | None = None) -> np.ndarray:
    """Unit sensor-frame directions of a rolling-shutter frame's detections at the frame's
    reference instant: each timed by its row (:func:`detection_times_s`), the camera's
    pinhole and distortion inverted, and carried to :func:`reference_time_s` with the rate.

    Parameters
    ----------
    camera : starbench.scenes.Camera
        Intrinsics, distortion and read-out timing.
    x_px, y_px : array_like (n,)
        Detection positions (px).
    anchor : {'start', 'mid'}
        Which instant of its exposure window a detection estimates.
    omega_rad_s : array_like (3,)
        Angular rate (rad/s, sensor frame).
    focal_length_px : float, optional
        Default the camera's.

    Returns
    -------
    ndarray (n, 3)
    """
    cam = _with_focal_length(camera, focal_length_px)
    f, cx, cy = cam.focal_length_px, cam.cx, cam.cy
    x = np.asarray(x_px, dtype=float)
    y = np.asarray(y_px, dtype=float)
    if cam.is_distorted:
        v = cam.unproject(x, y)
    else:
        v = np.stack([x - cx, y - cy, np.full(x.shape, f)], axis=-1)
        v /= np.linalg.norm(v, axis=-1, keepdims=True)
    t_ref = reference_time_s(cam)
    return directions_at(v, omega_rad_s, detection_times_s(cam, y, anchor), t_ref)


def xy_at_reference(camera, xy_px, *, anchor: str, omega_rad_s,
                    focal_length_px: float | None = None) -> np.ndarray:
    """The positions the detections would have in a snapshot at the frame's reference
    instant: :func:`body_at_reference` projected back through the ideal pinhole (no
    distortion).

    Parameters
    ----------
    camera : starbench.scenes.Camera
        Intrinsics, distortion and read-out timing.
    xy_px : ndarray (n, 2)
        Detection positions (px).
    anchor : {'start', 'mid'}
        As in :func:`detection_times_s`.
    omega_rad_s : array_like (3,)
        Angular rate (rad/s, sensor frame).
    focal_length_px : float, optional
        Default the camera's.

    Returns
    -------
    ndarray (n, 2)
        Positions (px); a global-shutter camera's detections unchanged (distortion
        included: :func:`undistorted_xy` removes it).
    """
    xy = np.asarray(xy_px, dtype=float).reshape(-1, 2)
    if camera.readout != "rolling" or len(xy) == 0:
        return xy.copy()
    cam = _with_focal_length(camera, focal_length_px)
    f, cx, cy = cam.focal_length_px, cam.cx, cam.cy
    v = body_at_reference(cam, xy[:, 0], xy[:, 1], anchor=anchor, omega_rad_s=omega_rad_s)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(v[:, 2] > 0, 1.0 / v[:, 2], np.nan)
    return np.column_stack([cx + f * v[:, 0] * inv, cy + f * v[:, 1] * inv])


def undistorted_xy(camera, xy_px, *, focal_length_px: float | None = None) -> np.ndarray:
    """Where the ideal pinhole would image the detections seen through the camera's lens
    distortion.

    Parameters
    ----------
    camera : starbench.scenes.Camera
        Intrinsics and distortion.
    xy_px : ndarray (n, 2)
        Detection positions (px).
    focal_length_px : float, optional
        The pinhole's focal length; default the camera's.

    Returns
    -------
    ndarray (n, 2)
        Positions (px); unchanged without distortion.
    """
    xy = np.asarray(xy_px, dtype=float).reshape(-1, 2)
    if not camera.is_distorted or len(xy) == 0:
        return xy.copy()
    x, y = _with_focal_length(camera, focal_length_px).undistort_px(xy[:, 0], xy[:, 1])
    return np.column_stack([x, y])

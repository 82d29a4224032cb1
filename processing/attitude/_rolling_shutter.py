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
    """The instant an attitude solved from ``camera``'s frame refers to: mid-frame for a
    rolling read-out, else the exposure start ('start') or its middle ('mid')."""
    readout = camera.readout if readout is None else readout
    if readout == "rolling":
        return float(camera.reference_time_s)
    return 0.0 if anchor == "start" else 0.5 * camera.exposure()


def detection_times_s(camera, y_px, anchor: str) -> np.ndarray:
    """The instant (s) each detection at row coordinate ``y_px`` estimates (module notes)."""
    if anchor not in _ANCHORS:
        msg = f"anchor only takes values from: {sorted(_ANCHORS)}, got {anchor!r}"
        raise ValueError(msg)
    t = camera.row_start_s(np.asarray(y_px, dtype=float))
    return t if anchor == "start" else t + 0.5 * camera.exposure()


def directions_at(body, omega_rad_s, times_s, t_ref_s: float) -> np.ndarray:
    """Unit sensor-frame directions ``body`` (n, 3), each seen at ``times_s`` (n,), carried to
    ``t_ref_s``: v(t_ref) = R(-omega (t_ref - t)) v(t) (Rodrigues)."""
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
    """Unit sensor-frame directions (n, 3) of detections at pixel (``x_px``, ``y_px``) of a
    rolling-shutter frame, each timed by its row (:func:`detection_times_s`) and carried to
    the frame's reference instant (:func:`reference_time_s`) with ``omega_rad_s`` (rad/s,
    sensor frame). The camera's pinhole and lens distortion inverted; ``focal_length_px``
    defaults to the camera's."""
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
    """Pixel positions (n, 2) the detections ``xy_px`` (n, 2) would have in a snapshot at the
    frame's reference instant: :func:`body_at_reference` projected back through the ideal
    pinhole (no distortion). A global-shutter camera's detections are returned unchanged
    (distortion included: :func:`undistorted_xy` removes it)."""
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
    """Pixel positions (n, 2) where the ideal pinhole (the camera's focal length, or
    ``focal_length_px``) would image the directions of the detections ``xy_px`` (n, 2) seen
    through the camera's lens distortion; unchanged without one."""
    xy = np.asarray(xy_px, dtype=float).reshape(-1, 2)
    if not camera.is_distorted or len(xy) == 0:
        return xy.copy()
    x, y = _with_focal_length(camera, focal_length_px).undistort_px(xy[:, 0], xy[:, 1])
    return np.column_stack([x, y])

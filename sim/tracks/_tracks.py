"""Star tracks over the exposure: a fixed star seen from a turning sensor.

The camera itself (projection, Brown-Conrady distortion) is :class:`starbench.scenes.Camera`.
Motion: the sensor turns with a constant angular velocity omega (rad/s, sensor frame). A fixed
star's direction in the sensor frame then obeys dv/dt = -omega x v, so
v(t) = R(-omega t) v(0): stars move opposite to the sensor's turn (paper, Sec. 4.1).
"""

from __future__ import annotations

import numpy as np

from starbench.scenes import Camera

__all__ = ["star_rotation", "track_px"]

def star_rotation(omega_rad_s: np.ndarray, t_s):
    """The rotation taking a fixed star's sensor-frame direction at t = 0 to time t: R(-omega t).

    A sensor turning at omega sees the fixed sky turn the other way. scipy.spatial is imported
    here: rendering itself does not need it.

    Parameters
    ----------
    omega_rad_s : array_like, shape (3,)
        Angular velocity of the sensor in its own frame, rad/s.
    t_s : float or array_like
        Times since the start of the exposure, seconds.

    Returns
    -------
    scipy.spatial.transform.Rotation
        One rotation per time.
    """
    from scipy.spatial.transform import Rotation

    omega = np.asarray(omega_rad_s, dtype=float).reshape(3)
    t = np.atleast_1d(np.asarray(t_s, dtype=float))
    return Rotation.from_rotvec(-t[:, None] * omega[None, :])


def track_px(camera: Camera, v0: np.ndarray, omega_rad_s: np.ndarray, t_s) -> tuple[
        np.ndarray, np.ndarray]:
    """The exact focal-plane track of stars: each direction rotated, then projected by the camera.

    Parameters
    ----------
    camera : starbench.scenes.Camera
        The camera that projects (intrinsics and distortion).
    v0 : array_like, shape (n, 3)
        Sensor-frame unit vectors of the stars at t = 0.
    omega_rad_s : array_like, shape (3,)
        Angular velocity in the sensor frame, rad/s.
    t_s : array_like, shape (m,)
        Times, seconds.

    Returns
    -------
    x_px : numpy.ndarray, shape (n, m)
        Column of each star at each time, px.
    y_px : numpy.ndarray, shape (n, m)
        Row of each star at each time, px.
    """
    v0 = np.atleast_2d(np.asarray(v0, dtype=float))
    mats = star_rotation(omega_rad_s, t_s).as_matrix()  # (m, 3, 3)
    v = np.einsum("mij,nj->nmi", mats, v0)
    return camera.project(v)

"""Attitude of the sensor: ICRS <-> sensor frame rotations.

The two conversions a frame's metadata needs (a rotation vector to a matrix, a matrix to a
quaternion) are written out here with numpy, checked against scipy's ``Rotation`` in the
tests: importing ``scipy.spatial`` (with ``scipy.special``) costs ~0.45 s of every
``starbench render`` process, more than rendering the frame.
"""

from __future__ import annotations

import math

import numpy as np

from ._config import Motion, Pointing

__all__ = [
    "attitude_at", "matrix_quaternion", "pointing_from_rotation", "quaternion_icrs_from_sensor",
    "rotvec_matrix", "sensor_from_icrs",
]


def sensor_from_icrs(pointing: Pointing) -> np.ndarray:
    """The matrix taking ICRS unit vectors to the sensor frame at the exposure start.

    Rows are the sensor axes in ICRS. With e (east) and n (north) at the boresight b and roll
    phi: x = -e cos(phi) - n sin(phi), y = e sin(phi) - n cos(phi), z = b. So at roll 0 north
    is up (-y) and east left (-x) on the displayed image, the sky as seen; a positive roll
    turns north counter-clockwise on the display. Same convention as
    ``starbench.catalog.tangent_plane``.

    Parameters
    ----------
    pointing : Pointing
        Boresight (ra_deg, dec_deg) and roll_deg.

    Returns
    -------
    ndarray (3, 3)
    """
    a0, d0 = math.radians(pointing.ra_deg), math.radians(pointing.dec_deg)
    b = np.array([math.cos(d0) * math.cos(a0), math.cos(d0) * math.sin(a0), math.sin(d0)])
    e = np.array([-math.sin(a0), math.cos(a0), 0.0])
    n = np.cross(b, e)
    c, s = math.cos(math.radians(pointing.roll_deg)), math.sin(math.radians(pointing.roll_deg))
    return np.stack([-e * c - n * s, e * s - n * c, b])


def attitude_at(pointing: Pointing, motion: Motion, t_s: float) -> np.ndarray:
    """Sensor-from-ICRS matrix at time t: the sensor turns with omega (sensor frame), so a
    fixed direction's sensor coordinates evolve as v(t) = R(-omega t) v(0).

    Parameters
    ----------
    pointing : Pointing
        The attitude at the exposure start.
    motion : Motion
        The angular rate.
    t_s : float
        Time from the exposure start (s).

    Returns
    -------
    ndarray (3, 3)
    """
    r0 = sensor_from_icrs(pointing)
    rt = rotvec_matrix(-motion.omega_rad_s * t_s)
    return rt @ r0


def rotvec_matrix(rotvec) -> np.ndarray:
    """Matrix of the rotation by |v| rad about v / |v| (right-handed): Rodrigues' formula
    R = I + sin(t) K + (1 - cos(t)) K^2, K the cross-product matrix of the unit axis.

    Parameters
    ----------
    rotvec : array_like
        The rotation vector, 3 components, rad (its norm the angle, its direction the axis).

    Returns
    -------
    numpy.ndarray
        The rotation matrix, shape (3, 3); the identity for a zero vector.
    """
    v = np.asarray(rotvec, dtype=float).reshape(3)
    t = float(np.linalg.norm(v))
    if t == 0.0:
        return np.eye(3)
    x, y, z = v / t
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + math.sin(t) * k + (1.0 - math.cos(t)) * (k @ k)


def matrix_quaternion(m) -> np.ndarray:
    """Scalar-last unit quaternion (x, y, z, w) of a rotation matrix, by the largest of
    trace and diagonal (Shepperd 1978, J. Guidance Control 1, 223), with the sign scipy's
    ``Rotation.from_matrix(m).as_quat()`` gives.

    Parameters
    ----------
    m : array_like
        A rotation matrix, shape (3, 3).

    Returns
    -------
    numpy.ndarray
        The quaternion (x, y, z, w), shape (4,), unit norm.
    """
    m = np.asarray(m, dtype=float)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    decision = (m[0, 0], m[1, 1], m[2, 2], tr)
    c = int(np.argmax(decision))
    q = np.empty(4)
    if c == 3:
        q[:] = (m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1], 1.0 + tr)
    else:
        i, j, k = c, (c + 1) % 3, (c + 2) % 3
        q[i] = 1.0 - tr + 2.0 * m[i, i]
        q[j] = m[j, i] + m[i, j]
        q[k] = m[k, i] + m[i, k]
        q[3] = m[k, j] - m[j, k]
    return q / np.linalg.norm(q)


def quaternion_icrs_from_sensor(m_sensor_from_icrs: np.ndarray) -> list[float]:
    """The sensor-to-ICRS rotation as a quaternion.

    Parameters
    ----------
    m_sensor_from_icrs : ndarray (3, 3)
        A rotation matrix.

    Returns
    -------
    list of float
        Scalar-last (x, y, z, w), scipy's order.
    """
    return [float(q) for q in matrix_quaternion(np.asarray(m_sensor_from_icrs).T)]


def pointing_from_rotation(m_sensor_from_icrs: np.ndarray) -> tuple[float, float, float]:
    """The pointing of a sensor-from-ICRS matrix, in starbench's convention (rows:
    x = -e cos(roll) - n sin(roll), y = e sin(roll) - n cos(roll), z = boresight).

    Parameters
    ----------
    m_sensor_from_icrs : ndarray (3, 3)
        A rotation matrix.

    Returns
    -------
    tuple of float
        (ra_deg, dec_deg, roll_deg).
    """
    m = np.asarray(m_sensor_from_icrs, dtype=float)
    b = m[2]
    from starbench.catalog import unit_to_radec

    ra, dec = unit_to_radec(b)
    a0 = math.radians(float(ra))
    e = np.array([-math.sin(a0), math.cos(a0), 0.0])
    n = np.cross(b, e)
    roll = math.degrees(math.atan2(-(m[0] @ n), -(m[0] @ e)))
    return float(ra), float(dec), roll

"""A rate-gyro model: what the sensor's angular rate looks like to the restoration.

The paper's Wiener restoration (Sec. 4, Eqs. 8-14) is driven by the angular rate; on a star
tracker that rate comes from a gyro, not from the truth. The measured rate over one exposure
is (a common first-order rate-gyro error model, e.g. IEEE Std 952-1997's rate equation
reduced to bias, white rate noise and axis misalignment):

    omega_meas = M (omega_true + b) + n

- ``b``: a constant bias of magnitude ``bias_deg_s`` in a direction drawn once per frame
  (uniform on the sphere);
- ``n``: white rate noise averaged over the exposure, ``noise_deg_s`` rms per axis (the angle
  random walk ARW in deg/sqrt(s) gives ``ARW / sqrt(exposure_s)``);
- ``M``: a fixed small rotation of the gyro axes against the sensor's, ``misalignment_deg``
  about an axis drawn once per frame.

All three are zero by default (``omega_source = truth``). They are scene keys (``[gyro]``,
:class:`starbench.scenes.Gyro`); :func:`processing_rate` gives the rate the processing is
told about (a :class:`starbench.scenes.Rate`). Randomness comes from the ``rng`` argument.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from starbench.scenes import Rate

__all__ = ["gyro_rate", "GYRO_PARAMS", "processing_rate"]

GYRO_PARAMS = ("gyro_bias_deg_s", "gyro_noise_deg_s", "gyro_misalignment_deg")
"""Sweep and option names of the gyro model: bias (deg/s), white rate noise (deg/s rms per
axis) and axis misalignment (deg).
"""


def _unit(rng) -> np.ndarray:
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def gyro_rate(omega_rad_s, *, bias_deg_s: float = 0.0, noise_deg_s: float = 0.0,
              misalignment_deg: float = 0.0, rng=None) -> np.ndarray:
    """The gyro's reading of the true rate: ``omega_meas = M (omega + b) + n``.

    Parameters
    ----------
    omega_rad_s : array_like (3,)
        True rate (rad/s, sensor frame).
    bias_deg_s : float
        Size of the bias b (deg/s), its direction uniform on the sphere.
    noise_deg_s : float
        Per-component white noise n (deg/s, 1 sigma).
    misalignment_deg : float
        Angle of the small rotation M (deg), about an axis uniform on the sphere.
    rng : int or numpy.random.Generator, optional
        Its draws.

    Returns
    -------
    ndarray (3,)
        The reading (rad/s, sensor frame).
    """
    for name, v in (("bias_deg_s", bias_deg_s), ("noise_deg_s", noise_deg_s),
                    ("misalignment_deg", misalignment_deg)):
        if not (isinstance(v, int | float) and math.isfinite(v) and v >= 0):
            msg = f"{name} must be a finite number >= 0, got {v!r}"
            raise ValueError(msg)
    rng = np.random.default_rng(rng)
    w = np.asarray(omega_rad_s, dtype=float).reshape(3)
    b = math.radians(bias_deg_s) * _unit(rng)
    m = Rotation.from_rotvec(math.radians(misalignment_deg) * _unit(rng)).as_matrix()
    n = math.radians(noise_deg_s) * rng.normal(size=3)
    return m @ (w + b) + n


def processing_rate(scene, rng=None) -> tuple[Rate, dict]:
    """The rate the processing is given for a scene: ``scene.rate`` for
    ``omega_source = 'truth'``; for 'gyro' the gyro's reading of it, with the model's 1-sigma
    per component, sqrt(noise^2 + bias^2 / 3 + 2/9 (misalignment |omega|)^2) (a bias of fixed
    size and a misalignment about an axis uniform on the sphere).

    Parameters
    ----------
    scene : starbench.scenes.Scene
    rng : int or numpy.random.Generator, optional
        The gyro's draws.

    Returns
    -------
    starbench.scenes.Rate
    dict
        Row fields ``omega_source`` and ``gyro_rate_err_deg_s``.
    """
    gy = scene.gyro
    if gy.omega_source != "gyro":
        return scene.rate, {"omega_source": "truth", "gyro_rate_err_deg_s": 0.0}
    w_true = scene.motion.omega_rad_s
    w = gyro_rate(w_true, bias_deg_s=float(gy.gyro_bias_deg_s),
                  noise_deg_s=float(gy.gyro_noise_deg_s),
                  misalignment_deg=float(gy.gyro_misalignment_deg), rng=rng)
    mis = math.radians(float(gy.gyro_misalignment_deg)) * float(np.linalg.norm(w))
    sigma = math.sqrt(math.radians(float(gy.gyro_noise_deg_s)) ** 2
                      + math.radians(float(gy.gyro_bias_deg_s)) ** 2 / 3.0
                      + 2.0 / 9.0 * mis ** 2)
    return Rate(w, sigma), {"omega_source": "gyro",
                            "gyro_rate_err_deg_s": math.degrees(float(np.linalg.norm(w - w_true)))}

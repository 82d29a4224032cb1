"""A lens's Brown-Conrady distortion fitted from identified stars:
the attitude and k1, k2, p1, p2 together, by least squares on the pixel residuals.

Model (``starbench.scenes.BrownConrady``, the OpenCV convention): a catalogue star's ICRS
unit vector r is turned into the sensor frame by the attitude, b = R(delta) A r (A the first
identification's sensor-from-ICRS matrix, delta a small rotation vector), projected by the
pinhole of the given focal length about the image centre, (x, y) = (b_x / b_z, b_y / b_z),
distorted, and imaged at (cx + f x_d, cy + f y_d). The residuals are the measured pixel
positions minus that, both axes, equal weights. The 1-sigma uncertainties are the diagonal of
s^2 (J^T J)^-1 with J the residuals' Jacobian at the solution and s^2 the residuals' variance
(sum of squares over 2n - p degrees of freedom; Press et al., Numerical Recipes, 15.5).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["DistortionFit", "fit_distortion"]

#: the coefficients fitted, in this order
TERMS = ("k1", "k2", "p1", "p2")


@dataclass(frozen=True, eq=False)
class DistortionFit:
    """Result of :func:`fit_distortion`: ``distortion`` (a BrownConrady), ``sigma`` (1-sigma
    of each fitted coefficient, dimensionless), ``matrix`` (sensor from ICRS, refitted),
    ``rms_px`` (the residuals' rms, px, per axis), ``n_stars``."""

    distortion: object
    sigma: dict
    matrix: np.ndarray
    rms_px: float
    n_stars: int

    def to_dict(self) -> dict:
        """The fit as plain values (``--json``): model, k1, k2, p1, p2, their sigmas, rms, count.

        Returns
        -------
        dict
        """
        d = self.distortion
        return {"model": "brown_conrady", **{k: float(getattr(d, k)) for k in TERMS},
                "sigma": {k: float(v) for k, v in self.sigma.items()},
                "rms_px": self.rms_px, "n_stars": self.n_stars}


def _rotvec_matrix(w):
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(w).as_matrix()


def fit_distortion(xy_px, ref_icrs, matrix, *, focal_length_px: float, principal_point_px,
                   terms=TERMS) -> DistortionFit:
    """Fit the attitude and the Brown-Conrady ``terms`` (module notes) to identified stars.

    Parameters
    ----------
    xy_px : (n, 2) array
        Measured pixel positions of the identified stars (distorted, as in the image).
    ref_icrs : (n, 3) array
        Their catalogue unit vectors (ICRS).
    matrix : (3, 3) array
        The first identification's sensor-from-ICRS attitude (the starting point).
    focal_length_px : float
        Focal length over pixel pitch of the pinhole the distortion is defined on.
    principal_point_px : (float, float)
        (cx, cy), the image centre ((W - 1)/2, (H - 1)/2) for ``starbench solve``.
    terms : sequence of str
        Which of k1, k2, p1, p2 to fit (the others stay 0).

    Returns
    -------
    DistortionFit
    """
    from scipy.optimize import least_squares

    from starbench.scenes import BrownConrady

    xy = np.asarray(xy_px, dtype=float).reshape(-1, 2)
    r = np.asarray(ref_icrs, dtype=float).reshape(-1, 3)
    a0 = np.asarray(matrix, dtype=float).reshape(3, 3)
    terms = tuple(terms)
    if not set(terms) <= set(TERMS) or not terms:
        msg = f"terms must be a non-empty subset of {list(TERMS)}, got {list(terms)!r}"
        raise ValueError(msg)
    n_par = 3 + len(terms)
    if len(xy) != len(r) or 2 * len(xy) < n_par + 2:
        msg = (f"fit_distortion needs >= {(n_par + 3) // 2} identified stars with positions "
               f"and catalogue vectors, got {len(xy)} and {len(r)}")
        raise ValueError(msg)
    f = float(focal_length_px)
    cx, cy = (float(v) for v in principal_point_px)

    def coefs(p):
        c = dict.fromkeys(TERMS, 0.0)
        c.update(zip(terms, p[3:], strict=True))
        return c

    def model(p):
        b = r @ (_rotvec_matrix(p[:3]) @ a0).T
        c = coefs(p)
        x, y = b[:, 0] / b[:, 2], b[:, 1] / b[:, 2]
        r2 = x * x + y * y
        radial = 1.0 + r2 * (c["k1"] + c["k2"] * r2)
        xd = x * radial + 2.0 * c["p1"] * x * y + c["p2"] * (r2 + 2.0 * x * x)
        yd = y * radial + c["p1"] * (r2 + 2.0 * y * y) + 2.0 * c["p2"] * x * y
        return np.column_stack([cx + f * xd, cy + f * yd])

    def resid(p):
        return (model(p) - xy).ravel()

    sol = least_squares(resid, np.zeros(n_par), method="lm", xtol=1e-15, ftol=1e-15)
    res = sol.fun
    dof = max(res.size - n_par, 1)
    s2 = float(res @ res) / dof
    jtj = sol.jac.T @ sol.jac
    cov = s2 * np.linalg.pinv(jtj)
    c = coefs(sol.x)
    sigma = {k: float(np.sqrt(cov[3 + i, 3 + i])) for i, k in enumerate(terms)}
    return DistortionFit(distortion=BrownConrady(c["k1"], c["k2"], c["p1"], c["p2"]),
                         sigma=sigma, matrix=_rotvec_matrix(sol.x[:3]) @ a0,
                         rms_px=float(np.sqrt(s2)),
                         n_stars=len(xy))

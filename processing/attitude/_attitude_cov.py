"""The attitude weighted by each star's full position covariance: :func:`refine_attitude_cov`.

STATUS: usable

Wahba's problem (:func:`~starbench.processing.solve_attitude`) weights each star by one
number, right for round error circles. A trail's position error is an ellipse, long along the
trail (its ends alone fix it there) and narrow across it (the whole trail does), so the
maximum-likelihood attitude from such stars minimises

    sum_i r_i^T C_i^-1 r_i,    r_i = p_i - pi(A r_i),

``p_i`` the measured pixel position, ``C_i`` its covariance (px^2), ``pi`` the pinhole
projection and ``A`` the sensor-from-ICRS attitude: Gauss-Newton on the small rotation
``phi`` (``b -> b - phi x b``; ``d pi / d phi = d pi / d b [b]_x``) from a starting attitude
(Wahba's), the normal matrix ``H = sum J_i^T C_i^-1 J_i`` being the attitude's Fisher
information (:func:`~starbench.processing.attitude_crlb_px` of the same stars), so that the
refined attitude reaches that bound when the ``C_i`` are right.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["refine_attitude_cov"]

#: Gauss-Newton steps (the start is Wahba's solution, within the bound's few sigma)
STEPS = 3


def _skew(v):
    z = np.zeros(v.shape[:-1])
    return np.stack([np.stack([z, -v[..., 2], v[..., 1]], -1),
                     np.stack([v[..., 2], z, -v[..., 0]], -1),
                     np.stack([-v[..., 1], v[..., 0], z], -1)], -2)


def refine_attitude_cov(matrix, xy_px, cov_px2, ref_vectors, *, focal_length_px: float,
                        principal_point_px) -> tuple[np.ndarray, np.ndarray]:
    """Refine an attitude with per-star position covariances (module notes).

    Parameters
    ----------
    matrix : array_like (3, 3)
        Starting sensor-from-ICRS attitude (``b = A r``), e.g. Wahba's.
    xy_px : array_like (n, 2)
        The stars' positions on the ideal pinhole (distortion removed, a rolling shutter's
        read-out carried to one instant), px.
    cov_px2 : array_like (n, 2, 2)
        Their covariances (px^2).
    ref_vectors : array_like (n, 3)
        The catalogue's unit vectors (ICRS).
    focal_length_px : float
    principal_point_px : (float, float)

    Returns
    -------
    (matrix (3, 3), covariance (3, 3))
        The refined attitude and the covariance of its small rotation angles (rad^2,
        sensor frame): the inverse of ``H``.
    """
    a = np.asarray(matrix, float)
    xy = np.asarray(xy_px, float).reshape(-1, 2)
    cinv = np.linalg.inv(np.asarray(cov_px2, float).reshape(-1, 2, 2))
    ref = np.asarray(ref_vectors, float).reshape(-1, 3)
    if len(xy) < 2:
        msg = f"refine_attitude_cov needs >= 2 stars, got {len(xy)}"
        raise ValueError(msg)
    f = float(focal_length_px)
    cx, cy = (float(v) for v in principal_point_px)
    from scipy.spatial.transform import Rotation

    h = np.eye(3)
    for _ in range(STEPS):
        b = ref @ a.T
        bz = b[:, 2]
        p = np.column_stack([cx + f * b[:, 0] / bz, cy + f * b[:, 1] / bz])
        dpdb = np.zeros((len(b), 2, 3))
        dpdb[:, 0, 0] = f / bz
        dpdb[:, 1, 1] = f / bz
        dpdb[:, 0, 2] = -f * b[:, 0] / bz ** 2
        dpdb[:, 1, 2] = -f * b[:, 1] / bz ** 2
        j = dpdb @ _skew(b)                          # (n, 2, 3): d p / d phi
        r = xy - p
        jt_c = np.einsum("nai,nab->nib", j, cinv)    # J^T C^-1
        h = np.einsum("nib,nbj->ij", jt_c, j)
        g = np.einsum("nib,nb->i", jt_c, r)
        phi = np.linalg.solve(h, g)
        a = Rotation.from_rotvec(-phi).as_matrix() @ a
        if math.sqrt(float(phi @ phi)) < 1e-12:
            break
    return a, np.linalg.inv(h)

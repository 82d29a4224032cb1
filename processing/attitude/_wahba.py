"""Attitude from matched star vectors: Wahba's problem solved by SVD (Markley 1988).

The paper's Eq. 1, ``A = G^-1 S``, inverts a 3 x 3 matrix of three star vectors; it is exact
only for three noiseless stars and not orthogonal otherwise. Wahba's problem uses all matched
stars with weights and returns the closest proper rotation in the least-squares sense.

Convention: ``A`` maps reference (inertial) unit vectors to sensor-frame unit vectors,
``b_i ~= A r_i``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["AttitudeSolution", "attitude_error_arcsec", "solve_attitude"]

_ARCSEC_PER_RAD = 180.0 / np.pi * 3600.0


@dataclass(frozen=True, eq=False)
class AttitudeSolution:
    """Result of :func:`solve_attitude`.

    Attributes
    ----------
    matrix : ndarray (3, 3)
        Rotation A with ``b ~= A r``.
    rotation : scipy.spatial.transform.Rotation
        The same rotation (built on first access: scipy.spatial costs a solve 0.2 s of
        import).
    loss : float
        Wahba's loss ``1/2 sum w_i |b_i - A r_i|^2`` (weights normalised to sum 1).
    rms_residual_arcsec : float
        Weighted RMS angle between ``b_i`` and ``A r_i``.
    n_stars : int
    """

    matrix: np.ndarray
    loss: float
    rms_residual_arcsec: float
    n_stars: int

    @property
    def rotation(self):
        from scipy.spatial.transform import Rotation

        return Rotation.from_matrix(self.matrix)


def _unit_rows(v, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=float)
    if a.ndim != 2 or a.shape[1] != 3:
        msg = f"{name} must have shape (n, 3), got {a.shape}"
        raise ValueError(msg)
    if not np.all(np.isfinite(a)):
        msg = f"{name} must be finite, got NaN/inf entries"
        raise ValueError(msg)
    norm = np.linalg.norm(a, axis=1)
    if np.any(norm == 0):
        msg = f"{name} must not contain zero vectors (row {int(np.argmin(norm))})"
        raise ValueError(msg)
    return a / norm[:, None]


def solve_attitude(body_vectors, ref_vectors, weights=None) -> AttitudeSolution:
    """Solve Wahba's problem by SVD.

    Parameters
    ----------
    body_vectors : array_like, shape (n, 3)
        Measured directions in the sensor frame (normalised here), n >= 2.
    ref_vectors : array_like, shape (n, 3)
        The matched catalogue directions in the reference frame.
    weights : array_like, shape (n,), optional
        Non-negative weights (e.g. 1 / sigma_i^2); default equal.

    Returns
    -------
    AttitudeSolution

    Notes
    -----
    With ``B = sum w_i b_i r_i^T = U S V^T``, the optimal rotation is
    ``A = U diag(1, 1, det U det V) V^T`` (Markley 1988, J. Astronaut. Sci. 36:245).
    Two non-parallel stars determine it; the solution is ill-conditioned for (nearly)
    collinear vectors, which is reported as a ValueError.
    """
    b = _unit_rows(body_vectors, "body_vectors")
    r = _unit_rows(ref_vectors, "ref_vectors")
    if b.shape != r.shape:
        msg = f"body_vectors and ref_vectors must have the same shape, got {b.shape} and {r.shape}"
        raise ValueError(msg)
    n = b.shape[0]
    if n < 2:
        msg = f"solve_attitude needs >= 2 star pairs, got {n}"
        raise ValueError(msg)
    if weights is None:
        w = np.full(n, 1.0 / n)
    else:
        w = np.asarray(weights, dtype=float)
        if w.shape != (n,) or not np.all(np.isfinite(w)) or np.any(w < 0) or not w.sum() > 0:
            msg = f"weights must be {n} finite non-negative values with a positive sum"
            raise ValueError(msg)
        w = w / w.sum()
    bmat = np.einsum("ni,nj->ij", b * w[:, None], r)  # Wahba's B; einsum: no threaded BLAS
    u, s, vt = np.linalg.svd(bmat)
    d = np.linalg.det(u) * np.linalg.det(vt)
    if s[1] <= 1e-12 * max(s[0], 1e-300):
        msg = "the star vectors are (nearly) collinear: the attitude is not determined"
        raise ValueError(msg)
    a = u @ np.diag([1.0, 1.0, d]) @ vt
    pred = r @ a.T
    loss = 0.5 * float(np.sum(w * np.sum((b - pred) ** 2, axis=1)))
    cosang = np.clip(np.sum(b * pred, axis=1), -1.0, 1.0)
    sinang = np.linalg.norm(np.cross(b, pred), axis=1)
    ang = np.arctan2(sinang, cosang)
    rms = float(np.sqrt(np.sum(w * ang**2))) * _ARCSEC_PER_RAD
    return AttitudeSolution(matrix=a, loss=loss, rms_residual_arcsec=rms, n_stars=n)


def attitude_error_arcsec(estimated, truth) -> dict:
    """Attitude error split into cross-boresight and roll, in arcseconds.

    Parameters
    ----------
    estimated, truth : (3, 3) array_like, Rotation or AttitudeSolution
        Attitudes mapping reference vectors to sensor-frame vectors (``b = A r``).

    Returns
    -------
    dict
        ``cross_boresight_arcsec`` (tilt of the boresight, sqrt(phi_x^2 + phi_y^2)),
        ``roll_arcsec`` (|phi_z|, about the boresight) and ``total_arcsec`` (|phi|), where phi
        is the rotation vector of the error ``A_est A_true^T`` in the sensor frame.
    """

    from scipy.spatial.transform import Rotation

    def as_matrix(a):
        if isinstance(a, AttitudeSolution):
            return a.matrix
        if isinstance(a, Rotation):
            return a.as_matrix()
        m = np.asarray(a, dtype=float)
        if m.shape != (3, 3):
            msg = f"attitude must be a (3, 3) matrix or a Rotation, got shape {m.shape}"
            raise ValueError(msg)
        return m

    err = as_matrix(estimated) @ as_matrix(truth).T
    phi = Rotation.from_matrix(err).as_rotvec() * _ARCSEC_PER_RAD
    return {
        "cross_boresight_arcsec": float(np.hypot(phi[0], phi[1])),
        "roll_arcsec": float(abs(phi[2])),
        "total_arcsec": float(np.linalg.norm(phi)),
    }

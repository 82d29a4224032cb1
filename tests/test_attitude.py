"""Wahba's problem (SVD, Markley 1988) and the attitude error split."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from starbench.processing import attitude_error_arcsec, solve_attitude
from starbench.scenes import Camera

#: Must show: a known rotation recovered to 1e-9 rad from exact vectors
EXACT_ATOL_RAD = 1e-9
ARCSEC_PER_RAD = 180 / np.pi * 3600


def _field(rng, n=12, fov_deg=20.0):
    """Unit vectors spread over a 20 deg field about +z (Table 1's FOV)."""
    half = np.tan(np.deg2rad(fov_deg / 2))
    xy = rng.uniform(-half, half, (n, 2))
    v = np.column_stack([xy, np.ones(n)])
    return v / np.linalg.norm(v, axis=1, keepdims=True)


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n=st.integers(2, 40))
def test_recovers_known_rotation_from_exact_vectors(seed, n):
    rng = np.random.default_rng(seed)
    truth = Rotation.random(random_state=seed)
    body = _field(rng, n)
    ref = truth.inv().apply(body)  # b = A r
    sol = solve_attitude(body, ref)
    err = (sol.rotation * truth.inv()).magnitude()
    assert err < EXACT_ATOL_RAD
    assert np.linalg.det(sol.matrix) == pytest.approx(1.0, abs=1e-12)
    assert sol.rms_residual_arcsec < EXACT_ATOL_RAD * ARCSEC_PER_RAD


def test_noisy_centroids_give_small_error_and_weights_matter():
    rng = np.random.default_rng(4)
    cam = Camera(1024, 1024, 54.646e-3 / 15e-6)
    truth = Rotation.from_euler("zyx", [30, 10, -5], degrees=True)
    xy = rng.uniform(20, 1000, (30, 2))
    body_true = cam.unproject(xy[:, 0], xy[:, 1])
    ref = truth.inv().apply(body_true)
    sigma_px = np.where(np.arange(30) < 5, 5.0, 0.1)  # five bad centroids
    noisy = xy + rng.normal(0, 1, xy.shape) * sigma_px[:, None]
    body = cam.unproject(noisy[:, 0], noisy[:, 1])
    plain = attitude_error_arcsec(solve_attitude(body, ref), truth)
    weighted = attitude_error_arcsec(solve_attitude(body, ref, weights=1 / sigma_px**2), truth)
    assert weighted["total_arcsec"] < plain["total_arcsec"]
    # ~0.1 px / sqrt(25) at 3643 px focal length is ~1 arcsec across the boresight
    assert weighted["cross_boresight_arcsec"] < 3.0
    assert weighted["roll_arcsec"] > weighted["cross_boresight_arcsec"] / 10


def test_error_split_cross_boresight_and_roll():
    truth = Rotation.from_euler("xyz", [10, 20, 30], degrees=True)
    roll = Rotation.from_rotvec([0, 0, 5 / ARCSEC_PER_RAD])  # 5 arcsec about the boresight
    tilt = Rotation.from_rotvec([3 / ARCSEC_PER_RAD, 4 / ARCSEC_PER_RAD, 0])
    e = attitude_error_arcsec(roll * truth, truth)
    assert e["roll_arcsec"] == pytest.approx(5.0, rel=1e-6)
    assert e["cross_boresight_arcsec"] == pytest.approx(0.0, abs=1e-6)
    e = attitude_error_arcsec((tilt * truth).as_matrix(), truth)
    assert e["cross_boresight_arcsec"] == pytest.approx(5.0, rel=1e-6)
    assert e["roll_arcsec"] == pytest.approx(0.0, abs=1e-6)


def test_bad_inputs():
    v = np.eye(3)
    with pytest.raises(ValueError, match=r"body_vectors must have shape \(n, 3\)"):
        solve_attitude(np.zeros((3, 2)), v)
    with pytest.raises(ValueError, match="needs >= 2 star pairs, got 1"):
        solve_attitude(v[:1], v[:1])
    with pytest.raises(ValueError, match="collinear"):
        solve_attitude(np.array([[0, 0, 1.0], [0, 0, 2.0]]), np.array([[0, 0, 1.0], [0, 0, 1]]))
    with pytest.raises(ValueError, match="must have the same shape"):
        solve_attitude(v, v[:2])
    with pytest.raises(ValueError, match="must not contain zero vectors"):
        solve_attitude(np.zeros((3, 3)), v)
    with pytest.raises(ValueError, match="weights must be 3 finite non-negative"):
        solve_attitude(v, v, weights=[1, -1, 1])


def test_rotation_helpers_agree_with_scipy():
    """The numpy rotation-vector -> matrix and matrix -> quaternion of scenes._attitude against
    scipy's Rotation (an independent implementation), sign of the quaternion included."""
    from scipy.spatial.transform import Rotation

    from starbench.scenes._attitude import matrix_quaternion, rotvec_matrix

    rng = np.random.default_rng(11)
    vecs = [np.zeros(3), np.array([1e-12, 0, 0]), np.array([0, 0, np.pi]),
            np.array([np.pi, 0, 0]), *rng.normal(0, 1.5, (200, 3))]
    for v in vecs:
        np.testing.assert_allclose(rotvec_matrix(v), Rotation.from_rotvec(v).as_matrix(),
                                   rtol=0, atol=2e-15)
    for q in rng.normal(size=(300, 4)):
        m = Rotation.from_quat(q).as_matrix()
        np.testing.assert_allclose(matrix_quaternion(m), Rotation.from_matrix(m).as_quat(),
                                   rtol=0, atol=2e-15)

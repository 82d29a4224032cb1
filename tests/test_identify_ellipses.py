"""Identification of trailed stars with error ellipses (``identify(cov_px=...)``).

References independent of the code under test: the Poisson-binomial tail by enumerating every
outcome of a few trials and scipy's binomial for equal probabilities; the gate ellipse by
numpy's eigen-decomposition; synthetic detections from catalogue stars projected with
``starbench.scenes.Camera`` (not the identifier's own projection), displaced along one common
trail direction as a trail fit's positions are, scored with scipy's Rotation.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from starbench.catalog import load_pattern_db
from starbench.processing import attitude_error_arcsec, refine_attitude_cov
from starbench.processing.identification._star_id import (
    GATE_COV_SCALE,
    GATE_FLOOR_PX,
    GATE_SIGMAS,
    MATCH_RADIUS_PX,
    identify,
    match_gates,
    poisson_binomial_sf,
)

W_PX = H_PX = 1024
F_PX = 54.646e3 / 15.0
MAG_LIMIT = 6.95
#: along / across a trail: the trail fit's position sigmas at 20 deg/s about x on the
#: star1000 (eval limit's frames): ~0.55 px along at V = 3.6, growing ~2x per magnitude
#: (3 px at V = 6), and 14x smaller across
SIGMA_ALONG_V36_PX = 0.55
SIGMA_ALONG_PER_MAG = 10 ** 0.3
ACROSS_OVER_ALONG = 1 / 14
#: the no-sky frames' ellipses (a V ~ 5.5 star's)
SIGMA_ALONG_PX = 3.0
SIGMA_ACROSS_PX = 0.15
#: a correct attitude: within 5 sigma of what the stars' covariances allow (the attitude
#: Fisher information, computed here from the projection Jacobian) plus 10 arcsec
BOUND_SIGMAS = 5.0


@pytest.fixture(scope="module")
def db():
    return load_pattern_db(fov_min_deg=15.2, fov_max_deg=16.8, mag_limit=MAG_LIMIT)


def test_poisson_binomial_tail_matches_enumeration_and_scipy():
    from scipy.stats import binom

    rng = np.random.default_rng(0)
    for m in (1, 4, 9):
        p = rng.uniform(0, 0.3, m)
        probs = np.zeros(m + 1)
        for outcome in itertools.product((0, 1), repeat=m):
            o = np.array(outcome)
            probs[o.sum()] += float(np.prod(np.where(o == 1, p, 1 - p)))
        for k in range(m + 2):
            want = float(probs[k:].sum()) if k <= m else 0.0
            assert poisson_binomial_sf(k, p) == pytest.approx(want, rel=1e-12, abs=1e-300)
    for k, m, q in ((3, 10, 0.01), (10, 60, 0.002), (40, 56, 0.004), (1, 5, 0.3)):
        assert poisson_binomial_sf(k, np.full(m, q)) == pytest.approx(
            binom.sf(k - 1, m, q), rel=1e-9, abs=1e-300)
    assert poisson_binomial_sf(0, [0.1]) == 1.0


def test_match_gates_are_the_widened_error_ellipses():
    rng = np.random.default_rng(1)
    n = 20
    th = rng.uniform(0, math.pi, n)
    lam = np.column_stack([rng.uniform(1, 20, n), rng.uniform(0.001, 0.1, n)])
    rot = np.stack([np.stack([np.cos(th), -np.sin(th)], -1),
                    np.stack([np.sin(th), np.cos(th)], -1)], -2)
    cov = rot @ (lam[:, :, None] * np.eye(2)) @ np.swapaxes(rot, 1, 2)
    inv, area, semi = match_gates(cov)
    g = GATE_SIGMAS ** 2 * (GATE_COV_SCALE ** 2 * cov + GATE_FLOOR_PX ** 2 * np.eye(2))
    ev, vec = np.linalg.eigh(g)
    np.testing.assert_allclose(semi, np.sqrt(ev[:, 1]), rtol=1e-9)
    np.testing.assert_allclose(area, math.pi * np.sqrt(ev[:, 0] * ev[:, 1]), rtol=1e-9)
    for k in range(n):  # the ends of both axes lie on the gate's edge
        for a in range(2):
            e = vec[k, :, a] * math.sqrt(ev[k, a])
            assert e @ inv[k] @ e == pytest.approx(1.0, rel=1e-9)
    # an unusable covariance: the static circle of MATCH_RADIUS_PX
    inv, area, semi = match_gates(np.array([[[np.nan, 0], [0, 1.0]], [[1.0, 2.0], [2.0, 1.0]]]))
    np.testing.assert_allclose(semi, MATCH_RADIUS_PX, rtol=1e-9)
    np.testing.assert_allclose(area, math.pi * MATCH_RADIUS_PX ** 2, rtol=1e-9)


def _trail_detections(tycho2, matrix, rng, direction, *, n_false=10, tail_fraction=0.1):
    """Catalogue stars in the frame, each displaced by N(0, sigma_along(V)) along
    ``direction`` and N(0, sigma_across(V)) across it, a ``tail_fraction`` of them by 3
    sigma more along it (the fit's heavy tail); ``n_false`` false detections. Returns xy,
    flux, cov, truth xy."""
    from starbench.catalog import radec_to_unit
    from starbench.scenes import Camera

    t = tycho2[tycho2["v_mag"] < MAG_LIMIT]
    v = radec_to_unit(t["ra_deg"].to_numpy(), t["dec_deg"].to_numpy()) @ matrix.T
    front = v[:, 2] > 0.9
    x, y = Camera(W_PX, H_PX, F_PX).project(v[front])
    ok = (x >= 0) & (x <= W_PX - 1) & (y >= 0) & (y <= H_PX - 1)
    x, y, vmag = x[ok], y[ok], t["v_mag"].to_numpy()[front][ok]
    d = np.asarray(direction, float) / np.linalg.norm(direction)
    e = np.array([-d[1], d[0]])
    n = x.size
    s_al = SIGMA_ALONG_V36_PX * SIGMA_ALONG_PER_MAG ** (vmag - 3.6)
    s_ac = ACROSS_OVER_ALONG * s_al
    along = rng.normal(0, s_al)
    along += np.where(rng.random(n) < tail_fraction, 3 * s_al * np.sign(along), 0)
    across = rng.normal(0, s_ac)
    truth = np.column_stack([x, y])
    xy = truth + along[:, None] * d + across[:, None] * e
    dd, ee = np.outer(d, d), np.outer(e, e)
    cov = s_al[:, None, None] ** 2 * dd + s_ac[:, None, None] ** 2 * ee
    flux = 10 ** (-0.4 * vmag) * np.exp(rng.normal(0, 0.1, n))
    pick = rng.integers(0, n, n_false)  # false ones: a real star's flux and ellipse
    xy = np.vstack([xy, rng.uniform(0, W_PX - 1, (n_false, 2))])
    flux = np.concatenate([flux, flux[pick]])
    return xy, flux, np.concatenate([cov, cov[pick]]), truth


def _bound_arcsec(truth_xy, cov):
    """Total attitude sigma (arcsec) from the stars' pixel covariances: the Fisher
    information sum J^T C^-1 J of the small rotation (J by central differences of the
    pinhole, written here)."""
    u = np.column_stack([truth_xy[:, 0] - (W_PX - 1) / 2, truth_xy[:, 1] - (H_PX - 1) / 2,
                         np.full(len(truth_xy), F_PX)])
    v = u / np.linalg.norm(u, axis=1, keepdims=True)

    def proj(w):
        return np.column_stack([F_PX * w[:, 0] / w[:, 2], F_PX * w[:, 1] / w[:, 2]])

    h = 1e-6
    jac = np.empty((len(v), 2, 3))
    for a in range(3):
        ax = np.zeros(3)
        ax[a] = h
        jac[:, :, a] = (proj(v - np.cross(ax, v)) - proj(v + np.cross(ax, v))) / (2 * h)
    fisher = np.einsum("nai,nab,nbj->ij", jac, np.linalg.inv(cov), jac)
    return math.degrees(math.sqrt(np.trace(np.linalg.inv(fisher)))) * 3600


def test_trail_positions_identify_with_their_ellipses(tycho2, db):
    """Positions known to 0.04-0.2 px across and 0.5-3 px along a common trail direction
    (10 % of them 3 sigma further along, 10 false detections): with the ellipses every frame
    is solved near the truth; the 3 px circles that fit round stars lose frames (or match
    wrongly)."""
    rng = np.random.default_rng(7)
    n = 10
    ok_ell = ok_circ = 0
    for _ in range(n):
        m = Rotation.random(random_state=rng).as_matrix()
        direction = rng.normal(size=2)
        xy, flux, cov, truth = _trail_detections(tycho2, m, rng, direction)
        sig = np.sqrt(0.5 * (cov[:, 0, 0] + cov[:, 1, 1]))
        ell = identify(xy, flux, db, width_px=W_PX, height_px=H_PX, focal_length_px=F_PX,
                       sigma_px=sig, cov_px=cov, ratio_tol=0.01, pattern_tol_px=8.0)
        circ = identify(xy, flux, db, width_px=W_PX, height_px=H_PX, focal_length_px=F_PX,
                        sigma_px=sig, ratio_tol=0.01, pattern_tol_px=8.0)
        lim = BOUND_SIGMAS * _bound_arcsec(truth, cov[:len(truth)]) + 10.0
        assert ell.status == "solved", ell.info
        # the attitude as eval identify takes it: Wahba's over the stars used, refined with
        # their covariances (refine_attitude_cov), against the bound of all stars
        k = ell.detection_index[ell.used]
        a, _ = refine_attitude_cov(ell.matrix, xy[k], cov[k], db.star_xyz[ell.star_index[
            ell.used]], focal_length_px=F_PX, principal_point_px=((W_PX - 1) / 2,
                                                                   (H_PX - 1) / 2))
        e = attitude_error_arcsec(a, m)["total_arcsec"]
        assert e < lim, (e, lim)
        assert not np.any(ell.detection_index >= len(truth))  # no false one identified
        assert ell.false_match_probability < 1e-6
        ok_ell += 1
        if circ.status == "solved" and attitude_error_arcsec(circ.matrix, m)[
                "total_arcsec"] < lim:
            ok_circ += 1
    assert ok_ell == n
    assert ok_circ < n


def test_ellipses_on_detections_of_no_sky_find_no_match(db):
    """Random points with trail ellipses (no catalogue pattern): never a match, and the
    smallest false-match probability any candidate reached is calibrated: P(p_min <= p) <=
    p at p = 0.1 (the bound is Bonferroni, so conservative)."""
    rng = np.random.default_rng(3)
    n = 30
    low = 0
    for _ in range(n):
        k = int(rng.integers(25, 60))
        xy = rng.uniform(0, W_PX - 1, (k, 2))
        d = rng.normal(size=2)
        d /= np.linalg.norm(d)
        e = np.array([-d[1], d[0]])
        c1 = SIGMA_ALONG_PX ** 2 * np.outer(d, d) + SIGMA_ACROSS_PX ** 2 * np.outer(e, e)
        cov = np.repeat(c1[None], k, axis=0)
        idn = identify(xy, rng.uniform(1, 100, k), db, width_px=W_PX, height_px=H_PX,
                       focal_length_px=F_PX, cov_px=cov, ratio_tol=0.01, pattern_tol_px=8.0)
        assert idn.status == "no_match"
        low += idn.info.get("min_false_match_probability", 1.0) <= 0.1
    assert low <= 0.1 * n + 2 * math.sqrt(0.1 * 0.9 * n)


def test_cov_px_shape_is_checked(db):
    with pytest.raises(ValueError, match="cov_px must have one 2 x 2 covariance"):
        identify(np.zeros((3, 2)), np.ones(3), db, width_px=W_PX, height_px=H_PX,
                 focal_length_px=F_PX, cov_px=np.zeros((2, 2, 2)))


def test_neighbour_pull_matches_a_least_squares_fit():
    """The pull of an unmodelled neighbour on a one-Gaussian fit, against scipy's
    least_squares fitting that Gaussian (position, flux, background free) to the pair
    sampled finely (0.1 px: the continuous image the formula is for): r = 0.02 and 0.05,
    d = 1 .. 4 sigma."""
    from types import SimpleNamespace

    from scipy.optimize import least_squares

    from starbench.processing.identification._star_id import neighbour_pull_px

    s = 1.2  # PSF sigma, px
    f = 3000.0  # focal length, px
    g = np.arange(-8, 8, 0.1)
    xx, yy = np.meshgrid(g, g)

    def gauss(x0, y0):
        return np.exp(-((xx - x0) ** 2 + (yy - y0) ** 2) / (2 * s * s))

    for r in (0.02, 0.05):
        for d in (1.0, 2.0, 3.0, 4.0):
            img = gauss(0.0, 0.0) + r * gauss(d, 0.0)
            fit = least_squares(lambda p, img=img: (p[2] * gauss(p[0], p[1]) + p[3] - img)
                                .ravel(), [0.0, 0.0, 1.0, 0.0])
            # two catalogue stars d px apart at focal length f, r in flux (V magnitudes)
            ang = d / f
            xyz = np.array([[0.0, 0.0, 1.0], [math.sin(ang), 0.0, math.cos(ang)]])
            db = SimpleNamespace(star_xyz=xyz, star_v_mag=np.array([3.0, 3.0 - 2.5 *
                                                                    math.log10(r)]))
            pull = neighbour_pull_px(db, [0], f, s)[0]
            assert pull == pytest.approx(fit.x[0], rel=0.1, abs=2e-4), (r, d)
            assert abs(fit.x[1]) < 1e-6  # along the separation only
    # no neighbour within 6 sigma: no pull
    far = SimpleNamespace(star_xyz=np.array([[0.0, 0.0, 1.0], [math.sin(8 * s / f), 0.0,
                                                              math.cos(8 * s / f)]]),
                          star_v_mag=np.array([3.0, 3.0]))
    assert neighbour_pull_px(far, [0], f, s)[0] == 0.0

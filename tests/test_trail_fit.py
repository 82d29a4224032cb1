"""The maximum-likelihood trail fit (``process(..., method="trail_fit")``,
processing/centroids/_trail_fit.py) against references it does not share code with.

The synthetic trails are drawn with the bound's own model code (the numpy/erf
``trail_model`` of processing/centroids/_trail_crlb.py along eval/_trail_bound.py's ``star_track``,
which rotates with sim's Rodrigues), not with the fit's numba kernel and track, and with
Poisson star + background counts plus Gaussian read noise. The fit must reach the Fisher
bound of the same trails statistically, and the closed form ``sqrt(sigma^2 + 1/12) / sqrt(N)``
across a long trail with the star's shot noise alone.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from starbench.eval._trail_bound import star_track
from starbench.processing import (
    Background,
    fit_trails,
    marginal_covariance,
    motion_blur_for,
    pixel_fisher,
    process,
    refine_attitude_cov,
    trail_model,
    trail_track,
    trail_window,
)
from starbench.scenes import Camera, Rate

#: star1000 noise in electrons (gain 1 e-/DN): read noise and the dark signal of 0.2 s
READ_E = 47.0
BACKGROUND_E = 645.4
VAR0 = READ_E ** 2 + BACKGROUND_E
F_PX = 3643.0
T_S = 0.2
#: RMS(error / bound) of an efficient estimator is 1 with a standard error ~1 / sqrt(2 n):
#: 0.047 for the ~225 trails below; 3 standard errors
RATIO_TOL = 0.15
#: the closed form sqrt(sigma^2 + 1/12) / sqrt(N) is the pixel-integrated Gaussian's Fisher
#: to ~1 % at sigma = 1 px (checked against the exact sum in the test); the empirical RMS of
#: 100 trails has a 7 % standard error
CLOSED_FORM_RTOL = 0.25
#: noiseless trails: positions recovered to this (px) and flux to this (relative)
NOISELESS_PX = 2e-3
NOISELESS_FLUX_RTOL = 1e-3


def _camera(size=512):
    return Camera(size, size, F_PX, exposure_s=T_S, psf_sigma_px=1.0)


def _trail_image(cam, rate, stars, *, rng=None, background=BACKGROUND_E, gain=1.0,
                 read=READ_E, shape=None):
    """An image of trails at their mid-exposure positions ``stars`` (x, y, F), drawn with
    the bound's model (module notes); returns (image, per-star (model, jac) for the bound)."""
    shape = shape or (cam.height_px, cam.width_px)
    mu = np.full(shape, float(background))
    omega = np.asarray(rate, float)
    models = []
    for x, y, f in stars:
        n = 200
        times = (np.arange(n) + 0.5) / n * T_S
        xs, ys, jac = star_track(cam, x, y, 0.5 * T_S, omega, times)
        rows, cols = trail_window(xs, ys, psf_sigma_px=1.0, shape=shape)
        m = trail_model(xs, ys, psf_sigma_px=1.0, rows=rows, cols=cols,
                        weights=np.full(n, 1.0 / n), jac=jac[:, :, :2])
        mu[np.ix_(rows, cols)] += f * m.g
        models.append(m)
    if rng is None:
        return mu.astype(np.float32), models
    img = rng.poisson(mu * gain) / gain + rng.normal(0.0, read, shape)
    return img.astype(np.float32), models


def _background(shape, var):
    rms = np.full(shape, math.sqrt(var), np.float32)
    return Background(level=np.full(shape, BACKGROUND_E, np.float32), rms=rms,
                      global_rms=float(math.sqrt(var)), smoothed_rms=rms)


def _detections(xy_init, flux, length_px):
    xy = np.asarray(xy_init, float)
    return pd.DataFrame({"x_px": xy[:, 0], "y_px": xy[:, 1], "x_mid_px": xy[:, 0],
                         "y_mid_px": xy[:, 1], "flux": np.asarray(flux, float),
                         "snr": np.full(len(xy), 30.0),
                         "trail_length_px": np.full(len(xy), float(length_px))})


def _grid(size, dx, dy, margin):
    xs = np.arange(margin, size - margin + 1, dx, dtype=float)
    ys = np.arange(margin, size - margin + 1, dy, dtype=float)
    return [(x, y) for y in ys for x in xs]


def test_kernel_matches_trail_model():
    """The fit's numba kernel (tabulated profile, only the pixels near each sample) against
    the bound's numpy/erf trail_model: values and track derivatives, a rolling gate."""
    from starbench.processing import linear_track
    from starbench.processing.centroids._trail_fit import trail_model_fast

    x, y, w, jac = linear_track(30.3, 40.7, 20.0, 35.0, exposure_s=1.0, n=120)
    rows, cols = np.arange(10, 80), np.arange(5, 60)
    gate = np.random.default_rng(0).random((rows.size, x.size)) > 0.3
    ref = trail_model(x, y, psf_sigma_px=1.3, rows=rows, cols=cols, weights=w, jac=jac,
                      row_open=gate)
    g, dg = trail_model_fast(x, y, psf_sigma_px=1.3, rows=rows, cols=cols, weights=w,
                             jac=jac, row_open=gate)
    peak = ref.g.max()
    assert np.abs(g - ref.g).max() < 2e-6 * peak
    assert np.abs(dg - ref.dg).max() < 2e-5 * np.abs(ref.dg).max()


def test_track_matches_the_bounds_track():
    """The fit's track (its own Rodrigues through Camera.project) is eval's star_track."""
    cam = _camera(1024)
    w = np.array([0.05, -0.03, 0.1])
    t = np.linspace(0.0, T_S, 7)
    for x, y in ((100.0, 900.0), (511.5, 511.5), (1000.0, 30.0)):
        xs, ys = trail_track(cam, x, y, 0.1, w, t)
        xr, yr, _ = star_track(cam, x, y, 0.1, w, t)
        np.testing.assert_allclose(xs[0], xr, atol=1e-9)
        np.testing.assert_allclose(ys[0], yr, atol=1e-9)


def test_batched_tracks_match_the_bounds_track_with_and_without_distortion():
    """Many stars at once, each with its own rate (the fit's batched calls; the compiled
    pinhole path and, with a Brown-Conrady lens, the Camera methods) against eval's
    star_track one star at a time."""
    import dataclasses

    from starbench.scenes import BrownConrady

    rng = np.random.default_rng(3)
    xs, ys = rng.uniform(20.0, 1000.0, 6), rng.uniform(20.0, 1000.0, 6)
    ws = rng.normal(0.0, 0.1, (6, 3))
    t = np.linspace(0.0, T_S, 9)
    for cam in (_camera(1024), dataclasses.replace(
            _camera(1024), distortion=BrownConrady(k1=-0.08, k2=0.01, p1=1e-3, p2=-5e-4))):
        bx, by = trail_track(cam, xs, ys, 0.07, ws, t)
        for i in range(xs.size):
            xr, yr, _ = star_track(cam, xs[i], ys[i], 0.07, ws[i], t)
            np.testing.assert_allclose(bx[i], xr, atol=1e-9)
            np.testing.assert_allclose(by[i], yr, atol=1e-9)


def test_fit_reaches_the_bound_snr30_length30():
    """~225 trails of 30 px at matched-filter SNR 30: RMS(error / bound) along and across
    within RATIO_TOL of 1, the bound from pixel_fisher of the same trails; the fit's own
    covariance agrees with that bound."""
    cam = _camera()
    length = 30.0
    w = np.array([length / (F_PX * T_S), 0.0, 0.0])  # about x: trails along y
    rng = np.random.default_rng(7)
    z_al, z_ac, cov_ratio = [], [], []
    for _ in range(5):
        pos = [(x + rng.uniform(-0.5, 0.5), y + rng.uniform(-0.5, 0.5))
               for x, y in _grid(512, 50, 100, 56)]
        # flux for SNR 30 on the background noise: F sqrt(sum g^2 / var0)
        _, m0 = _trail_image(cam, w, [(pos[0][0], pos[0][1], 1.0)], shape=(512, 512))
        flux = 30.0 / math.sqrt(float(np.sum(m0[0].g ** 2)) / VAR0)
        img, models = _trail_image(cam, w, [(x, y, flux) for x, y in pos], rng=rng)
        init = np.array(pos) + rng.normal(0.0, 0.3, (len(pos), 2))
        blur = motion_blur_for(cam, Rate(tuple(w)), anchor="mid")
        tf = fit_trails(img, cam, blur, _detections(init, [flux * 0.9] * len(pos), length),
                        background=_background(img.shape, VAR0), gain_e_per_dn=1.0)
        d = tf.detections
        assert len(d) == len(pos) and d["fit_ok"].all()
        for k, (x, y) in enumerate(pos):
            fisher = pixel_fisher(models[k], flux, BACKGROUND_E, var0=VAR0, gain=1.0)
            cov = marginal_covariance(fisher, [0, 1])
            err = np.array([d["x_px"][k] - x, d["y_px"][k] - y])
            z_al.append(err[1] / math.sqrt(cov[1, 1]))
            z_ac.append(err[0] / math.sqrt(cov[0, 0]))
            cov_ratio.append(math.sqrt(d["cov_yy"][k] / cov[1, 1]))
    r_al = math.sqrt(np.mean(np.square(z_al)))
    r_ac = math.sqrt(np.mean(np.square(z_ac)))
    assert abs(r_al - 1.0) < RATIO_TOL, r_al
    assert abs(r_ac - 1.0) < RATIO_TOL, r_ac
    # the fit's covariance is the Fisher bound at its estimate (flux, background there)
    assert abs(np.median(cov_ratio) - 1.0) < 0.05


def test_closed_form_across_a_long_trail():
    """Shot noise alone, 1e5 e- over 30 px: across the trail the position's sigma is
    sqrt(sigma^2 + 1/12) / sqrt(N) (each photon's pixel-integrated Gaussian)."""
    from scipy.special import erf

    cam = _camera()
    n_e = 1e5
    length = 30.0
    w = np.array([length / (F_PX * T_S), 0.0, 0.0])
    closed = math.sqrt(1.0 + 1.0 / 12.0) / math.sqrt(n_e)
    # the closed form against the exact per-photon Fisher of the pixel-integrated Gaussian
    c = np.arange(-8, 9, dtype=float)
    for u in (0.0, 0.25, 0.5):
        a, b = (c + 0.5 - u) / math.sqrt(2), (c - 0.5 - u) / math.sqrt(2)
        g = 0.5 * (erf(a) - erf(b))
        dg = -(np.exp(-a * a) - np.exp(-b * b)) / math.sqrt(2 * math.pi)
        exact = 1.0 / math.sqrt(n_e * np.sum(dg ** 2 / g))
        assert abs(exact / closed - 1.0) < 0.015
    rng = np.random.default_rng(3)
    errs, sig = [], []
    for _ in range(3):
        pos = [(x + rng.uniform(-0.5, 0.5), y + rng.uniform(-0.5, 0.5))
               for x, y in _grid(512, 60, 120, 60)]
        img, _ = _trail_image(cam, w, [(x, y, n_e) for x, y in pos], rng=rng, background=0.0,
                              read=0.0)
        blur = motion_blur_for(cam, Rate(tuple(w)), anchor="mid")
        tf = fit_trails(img, cam, blur, _detections(pos, [n_e] * len(pos), length),
                        background=_background(img.shape, 1e-2), gain_e_per_dn=1.0)
        d = tf.detections
        errs += list(d["x_px"].to_numpy() - np.array(pos)[:, 0])
        sig += list(np.sqrt(d["cov_xx"].to_numpy()))
    rms = math.sqrt(np.mean(np.square(errs)))
    assert abs(rms / closed - 1.0) < CLOSED_FORM_RTOL, (rms, closed)
    assert abs(np.median(sig) / closed - 1.0) < 0.05


def test_shift_in_shift_out_and_flux():
    """A noiseless trail moved by (0.37, -0.61) px is fitted moved by that, its flux
    recovered, its start position on the track half an exposure earlier."""
    cam = _camera(256)
    w = np.array([0.02, 0.03, 0.05])
    bkg = _background((256, 256), VAR0)
    blur = motion_blur_for(cam, Rate(tuple(w)), anchor="mid")
    out = []
    for dx, dy in ((0.0, 0.0), (0.37, -0.61)):
        x, y, f = 120.2 + dx, 131.7 + dy, 5000.0
        img, _ = _trail_image(cam, w, [(x, y, f)], shape=(256, 256))
        tf = fit_trails(img, cam, blur, _detections([(x + 0.4, y - 0.3)], [4000.0], 30.0),
                        background=bkg)
        d = tf.detections.iloc[0]
        assert abs(d["x_px"] - x) < NOISELESS_PX and abs(d["y_px"] - y) < NOISELESS_PX
        assert abs(d["flux"] / f - 1.0) < NOISELESS_FLUX_RTOL
        xs, ys, _ = star_track(cam, x, y, 0.5 * T_S, w, np.array([0.0]))
        assert abs(d["x_start_px"] - xs[0]) < NOISELESS_PX
        assert abs(d["y_start_px"] - ys[0]) < NOISELESS_PX
        out.append((d["x_px"], d["y_px"]))
    np.testing.assert_allclose(np.subtract(out[1], out[0]), (0.37, -0.61), atol=NOISELESS_PX)


def test_joint_rate_from_a_biased_gyro():
    """The gyro's reading off by (2, -2, 1.5) sigma: the rate refined over ~40 trails lies
    within 4 of its own sigmas of the truth, and 3x closer than the gyro; the positions
    are fitted with the refined rate."""
    cam = _camera(512)
    w_true = np.array([0.03, -0.02, 0.2])
    sigma = math.radians(0.3)
    w_gyro = w_true + sigma * np.array([2.0, -2.0, 1.5])
    rng = np.random.default_rng(11)
    pos = [(x + rng.uniform(-0.5, 0.5), y + rng.uniform(-0.5, 0.5))
           for x, y in _grid(512, 80, 80, 56)]
    img, _ = _trail_image(cam, w_true, [(x, y, 20000.0) for x, y in pos], rng=rng)
    blur = motion_blur_for(cam, Rate(tuple(w_gyro), sigma), anchor="mid")
    tf = fit_trails(img, cam, blur, _detections(pos, [15000.0] * len(pos), 30.0),
                    background=_background(img.shape, VAR0), omega_sigma_rad_s=sigma,
                    gain_e_per_dn=1.0)
    assert tf.info["rate_refined"]
    err = tf.omega_rad_s - w_true
    sd = np.sqrt(np.diag(tf.omega_cov))
    assert np.all(np.abs(err) < 4.0 * sd), (err, sd)
    assert np.linalg.norm(err) < np.linalg.norm(w_gyro - w_true) / 3.0
    # positions with the refined rate: their errors are as large as their covariance says
    # (mean chi^2 of 2 dof is 2; ~36 stars: standard error 0.24 of it)
    d = tf.detections
    e = np.column_stack([d["x_px"] - np.array(pos)[:, 0], d["y_px"] - np.array(pos)[:, 1]])
    c = d[["cov_xx", "cov_xy", "cov_xy", "cov_yy"]].to_numpy().reshape(-1, 2, 2)
    chi2 = np.einsum("ni,nij,nj->n", e, np.linalg.inv(c), e)
    assert 0.5 < np.mean(chi2) / 2.0 < 1.7, np.mean(chi2)


def test_overlapping_trails_deblended():
    """Two parallel trails 3 px apart across and 8 px along: fitted together (one group)
    their positions are closer to the truth than each fitted alone (which takes the other's
    light for its own), and their errors match the joint covariance."""
    cam = _camera(256)
    length = 30.0
    w = np.array([length / (F_PX * T_S), 0.0, 0.0])
    bkg = _background((256, 256), VAR0)
    blur = motion_blur_for(cam, Rate(tuple(w)), anchor="mid")
    rng = np.random.default_rng(5)
    err_joint, err_alone, chi2 = [], [], []
    for _ in range(20):
        a = (100.3 + rng.uniform(-0.5, 0.5), 120.0 + rng.uniform(-0.5, 0.5))
        b = (a[0] + 3.0, a[1] + 8.0)
        stars = [(a[0], a[1], 12000.0), (b[0], b[1], 9000.0)]  # SNR 22 and 16
        img, _ = _trail_image(cam, w, stars, rng=rng, shape=(256, 256))
        init = np.array([a, b]) + rng.normal(0, 0.3, (2, 2))
        det = _detections(init, [10000.0, 10000.0], length)
        joint = fit_trails(img, cam, blur, det, background=bkg, gain_e_per_dn=1.0)
        assert joint.info["n_deblended"] == 2
        truth = np.array([a, b])
        jd = joint.detections[["x_px", "y_px"]].to_numpy()
        err_joint += list(np.hypot(*(jd - truth).T))
        e = jd - truth
        c = joint.detections[["cov_xx", "cov_xy", "cov_xy", "cov_yy"]].to_numpy().reshape(
            -1, 2, 2)
        chi2 += list(np.einsum("ni,nij,nj->n", e, np.linalg.inv(c), e))
        for k in range(2):
            one = fit_trails(img, cam, blur, det.iloc[[k]], background=bkg, gain_e_per_dn=1.0)
            xy = one.detections[["x_px", "y_px"]].to_numpy()[0]
            err_alone.append(float(np.hypot(*(xy - truth[k]))))
    rj = math.sqrt(np.mean(np.square(err_joint)))
    ra = math.sqrt(np.mean(np.square(err_alone)))
    assert rj < 0.5 * ra, (rj, ra)
    # and as large as the joint fit's covariance says (mean chi^2 of 2 dof: 2; 40 stars)
    assert 0.5 < np.mean(chi2) / 2.0 < 1.7, np.mean(chi2)


def test_attitude_from_covariances_reaches_its_bound():
    """Stars with elongated error ellipses: the covariance-weighted attitude's RMS error
    per axis is within 25 % of sqrt of its inverse Fisher, Wahba's with equal weights is
    worse."""
    from scipy.spatial.transform import Rotation

    from starbench.processing import attitude_error_arcsec, solve_attitude

    rng = np.random.default_rng(2)
    f, c = 3643.0, 511.5
    n = 30
    xy_true = rng.uniform(50, 970, (n, 2))
    v = np.column_stack([xy_true - c, np.full(n, f)])
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    a_true = Rotation.from_rotvec([0.3, -0.2, 1.0]).as_matrix()
    ref = v @ a_true  # b = A r  ->  r = A^T b
    ang = rng.uniform(0, math.pi, n)
    d = np.stack([np.cos(ang), np.sin(ang)], 1)
    e = np.stack([-d[:, 1], d[:, 0]], 1)
    cov = (np.einsum("ni,nj->nij", d, d) * 0.5 ** 2 + np.einsum("ni,nj->nij", e, e) * 0.02 ** 2)
    errs_cov, errs_w = [], []
    bound = None
    for _ in range(60):
        noise = np.einsum("nij,nj->ni", np.linalg.cholesky(cov), rng.normal(size=(n, 2)))
        xy = xy_true + noise
        b = np.column_stack([xy - c, np.full(n, f)])
        b /= np.linalg.norm(b, axis=1, keepdims=True)
        w0 = solve_attitude(b, ref).matrix
        a_fit, p = refine_attitude_cov(w0, xy, cov, ref, focal_length_px=f,
                                       principal_point_px=(c, c))
        bound = p
        rv = Rotation.from_matrix(a_fit @ a_true.T).as_rotvec()
        errs_cov.append(rv)
        errs_w.append(attitude_error_arcsec(w0, a_true)["total_arcsec"])
    rms = np.sqrt(np.mean(np.square(errs_cov), axis=0))
    np.testing.assert_allclose(rms, np.sqrt(np.diag(bound)), rtol=0.25)
    tot = math.degrees(math.sqrt(np.mean(np.sum(np.square(errs_cov), 1)))) * 3600
    assert tot < 0.8 * math.sqrt(np.mean(np.square(errs_w)))


def test_process_trail_fit_reports_rate_and_positions():
    """``process(method='trail_fit')`` on a frame of synthetic trails: mid-exposure anchor,
    start and mid columns with covariances, the rate and its sigma in info."""
    cam = _camera(256)
    w = np.array([0.02, 0.0, 0.0])
    pos = [(60.3, 70.6, 30000.0), (180.8, 150.2, 20000.0), (100.1, 200.4, 25000.0)]
    rng = np.random.default_rng(0)
    img, _ = _trail_image(cam, w, pos, rng=rng, shape=(256, 256))
    res = process(img, cam, Rate(tuple(w), math.radians(0.1)), method="trail_fit")
    assert res.method == "trail_fit" and res.truth_anchor == "mid"
    d = res.detections
    for col in ("x_start_px", "y_start_px", "x_mid_px", "y_mid_px", "cov_xx", "cov_xy",
                "cov_yy", "cov_start_xx", "cov_start_yy"):
        assert col in d and np.all(np.isfinite(d[col]))
    assert len(d) == 3
    truth = np.array(pos)[:, :2]
    for x, y in d[["x_px", "y_px"]].to_numpy():
        assert np.min(np.hypot(truth[:, 0] - x, truth[:, 1] - y)) < 0.5
    assert res.info["rate_refined"] and len(res.info["omega_fit_rad_s"]) == 3
    assert all(s > 0 for s in res.info["omega_fit_sigma_rad_s"])
    assert "fit" in res.timings_ms


@pytest.mark.parametrize("gain", [0.0, -1.0, float("nan")])
def test_gain_option_checked(gain):
    from starbench.processing import ProcessOptions

    with pytest.raises(ValueError, match="gain_e_per_dn"):
        ProcessOptions(gain_e_per_dn=gain)


@pytest.mark.parametrize("prnu", [-0.1, 1.0, float("nan")])
def test_prnu_option_checked(prnu):
    from starbench.processing import ProcessOptions

    with pytest.raises(ValueError, match="prnu_frac"):
        ProcessOptions(prnu_frac=prnu)


#: a noiseless isolated trail drawn by the simulator: the fit's error over the trailed-star
#: bound (eval/_trail_bound.py labels) stays below this; measured < 3e-4 on star1000 at
#: 10 deg/s about x (global and rolling), so any model mismatch larger than 2 % of the bound
#: (PSF, pixel integration, track, shutter gating, reference instant) fails
ISOLATED_BOUND_TOL = 0.02
#: ... and a rolling-shutter one to this: 0.094 x the bound along (0.003 px) remains on the
#: star1000_rolling frame with the fit's row gates as the renderer's (0.072 px, 1.4 x, with a
#: 0/1 gate); neither the fit's nor the renderer's time step changes it (unexplained)
ROLLING_BOUND_TOL = 0.15


@pytest.mark.parametrize(("scene_name", "axis"), [("star1000", "x"), ("star1000", "z"),
                                                   ("star1000_rolling", "x")])
def test_sim_rendered_isolated_trail_fitted_exactly(scene_name, axis):
    """The sim's analytic renderer (sim/renderers/_analytic.py, exact tracks) draws one
    star alone, noiselessly; the fit, started 1.5 px along and 0.6 px across off, finds the
    labels' mid-exposure position to ISOLATED_BOUND_TOL of the per-star bound, so the fit's
    model is the renderer's (the across-trail excess of crowded frames is neighbours' light,
    not model mismatch)."""
    from starbench.eval._trail_bound import labels_with_bounds, trail_directions
    from starbench.scenes import load_scene
    from starbench.sim import field_stars, render

    sc = load_scene(scene_name).replace(omega_deg_s=10.0, axis=axis)
    fs = field_stars(sc)
    frame = render(sc, fs, seed=0)
    lab = frame.labels
    labels_with_bounds(sc, lab)
    inside = lab[(lab["in_frame_fraction"] >= 0.999) & lab["in_database"]]
    j = int(inside["electrons"].idxmax())
    one = render(sc, fs[fs["tyc_id"] == lab.loc[j, "tyc_id"]], seed=0)
    gain = float(sc.gain_e_per_dn)
    img = (one.clean_e / gain).astype(np.float64) + 16.0
    var = (READ_E ** 2 + BACKGROUND_E) / gain ** 2
    bkg = Background(level=np.full(img.shape, 16.0, np.float32),
                     rms=np.full(img.shape, math.sqrt(var), np.float32),
                     global_rms=math.sqrt(var), smoothed_rms=None)
    d = trail_directions(sc, lab, instant="mid")[j]
    truth = lab.loc[j, ["x_mid_px", "y_mid_px"]].to_numpy(float)
    start = truth + 1.5 * d + 0.6 * np.array([-d[1], d[0]])
    det = _detections([start], [0.8 * lab.loc[j, "electrons"] / gain],
                      lab.loc[j, "trail_length_px"])
    blur = motion_blur_for(sc.camera, sc.rate, anchor="mid")
    fit = fit_trails(img, sc.camera, blur, det, background=bkg, gain_e_per_dn=gain)
    xy = fit.detections[["x_px", "y_px"]].to_numpy(float)[0]
    if blur.line_time_s > 0:
        # the fit's position is at the middle of its own row's window, the labels' at the
        # middle of the star's whole light window: the truth at the fit's instant, from the
        # labels' start position along the true track
        t0, dur = blur.window_at(*xy)
        tx, ty = trail_track(sc.camera, lab.loc[j, "x_start_px"], lab.loc[j, "y_start_px"],
                             lab.loc[j, "t_first_s"], blur.omega_rad_s,
                             np.array([t0 + 0.5 * dur]))
        truth = np.array([tx[0, 0], ty[0, 0]])
    e = xy - truth
    along = (e @ d) / lab.loc[j, "crlb_along_px"]
    across = (-e[0] * d[1] + e[1] * d[0]) / lab.loc[j, "crlb_across_px"]
    tol = ROLLING_BOUND_TOL if blur.line_time_s > 0 else ISOLATED_BOUND_TOL
    assert abs(along) < tol, along
    assert abs(across) < tol, across
    # F is the signal of a full exposure T (a rolling-shutter star chasing the read-out
    # collects it over its longer window t_last - t_first)
    f_e = lab.loc[j, "electrons"] * sc.sensor.exposure_s / (lab.loc[j, "t_last_s"]
                                                           - lab.loc[j, "t_first_s"])
    assert abs(fit.detections["flux"].iloc[0] * gain / f_e - 1) < 1e-2


def test_undetected_neighbour_added_from_the_residual():
    """Noiseless: a trail the detections leave out (flux 6000 e-, SNR ~10 on the star1000
    noise), 3 px across and 8 px along a detected one (12000 e-) biases the detected star's
    fit by 0.23 px; with ``residual_snr`` the fit finds it in the group's residual (matched
    filter at the rate), fits it jointly, reports it (``residual_trail``: its fitted SNR
    reaches the threshold) and the bias drops to below a fifth (measured 7e-5 px)."""
    cam = _camera(256)
    length = 30.0
    w = np.array([length / (F_PX * T_S), 0.0, 0.0])
    bkg = _background((256, 256), VAR0)
    blur = motion_blur_for(cam, Rate(tuple(w)), anchor="mid")
    bias_with, bias_without, added = [], [], []
    for k in range(4):
        a = np.array([100.3 + 0.25 * k, 120.1 + 0.2 * k])
        b = (a[0] + 3.0, a[1] + 8.0)
        img, _ = _trail_image(cam, w, [(a[0], a[1], 12000.0), (b[0], b[1], 6000.0)],
                              shape=(256, 256))
        det = _detections(np.array([a + [0.4, -0.3]]), [10000.0], length)
        with_res = fit_trails(img, cam, blur, det, background=bkg, gain_e_per_dn=1.0,
                              residual_snr=5.0)
        without = fit_trails(img, cam, blur, det, background=bkg, gain_e_per_dn=1.0)
        # the neighbour, at SNR ~10 above the threshold of 5, is reported as a detection
        d = with_res.detections
        assert len(d) == 2 and d["residual_trail"].tolist() == [False, True]
        assert abs(d["x_px"].iloc[1] - b[0]) < 1.0 and abs(d["y_px"].iloc[1] - b[1]) < 2.0
        added.append(with_res.info["n_residual_trails"])
        bias_with.append(np.hypot(*(d[["x_px", "y_px"]].to_numpy()[0] - a)))
        bias_without.append(np.hypot(*(without.detections[["x_px", "y_px"]].to_numpy()[0]
                                       - a)))
    assert min(added) >= 1, added
    assert max(bias_with) < 0.2 * min(bias_without), (bias_with, bias_without)


def test_lone_detection_without_a_trail_dropped():
    """A detection fitted alone is dropped when its fitted F / sigma is
    SINGLE_PRUNE_MARGIN_SIGMA below ``prune_snr``: on pure noise (a detection claimed where
    no star is) the fit's F / sigma is the largest noise excursion within its search window,
    below 3 sigma in most draws, and those are dropped; a real trail at SNR ~6 (near a
    threshold of 5) is kept, and without ``prune_snr`` nothing is dropped."""
    from starbench.processing.centroids._trail_fit import SINGLE_PRUNE_MARGIN_SIGMA

    cam = _camera(256)
    length = 30.0
    w = np.array([length / (F_PX * T_S), 0.0, 0.0])
    bkg = _background((256, 256), VAR0)
    blur = motion_blur_for(cam, Rate(tuple(w)), anchor="mid")
    # a trail of 30 px, F = 7 sqrt(VAR0 N_eff) (N_eff ~ 30 x 2 sqrt(pi) px): fitted SNR ~6
    f = 7.0 * math.sqrt(VAR0 * length * 2.0 * math.sqrt(math.pi))
    kept = dropped = 0
    for seed in range(16):
        rng = np.random.default_rng(seed)
        img, _ = _trail_image(cam, w, [(80.3, 90.2, f)], rng=rng, shape=(256, 256))
        det = _detections(np.array([[80.5, 90.0], [180.0, 170.0]]), [f, f], length)
        det["snr"] = [6.0, 6.0]
        fit = fit_trails(img, cam, blur, det, background=bkg, gain_e_per_dn=1.0,
                         prune_snr=5.0)
        xy = fit.detections[["x_px", "y_px"]].to_numpy()
        # along the trail (y: the rate is about x) the fit's error at SNR ~6 reaches ~7 px
        kept += int(np.any((np.abs(xy[:, 0] - 80.3) < 3.0) & (np.abs(xy[:, 1] - 90.2) < 15.0)))
        dropped += int(not np.any(np.hypot(xy[:, 0] - 180.0, xy[:, 1] - 170.0) < 20.0))
        snr = fit.detections["fit_snr"].to_numpy()
        assert np.all(snr >= 5.0 - SINGLE_PRUNE_MARGIN_SIGMA)
        assert len(fit_trails(img, cam, blur, det, background=bkg,
                              gain_e_per_dn=1.0).detections) == 2
    assert kept == 16 and dropped >= 8, (kept, dropped)


#: a saturated trail: the ADC's level (DN = e- at gain 1), its star's signal and the fixed
#: dark pattern's rms (e-) that the master dark removes (so that a clipped pixel's calibrated
#: value is the level less its own dark offset, as on a real sensor)
SAT_LEVEL = 20000.0
SAT_FLUX_E = 3.0e6
SAT_DARK_RMS_E = 80.0
#: the censored fit's error stays within this many of its bound per component; the old fit
#: (clipped pixels taken as measured, measured 26-27 bounds off) is beyond SAT_OLD_MIN
SAT_BOUND_TOL = 4.0
SAT_OLD_MIN = 10.0


def _saturated_frame(cam, w, xy, rng):
    """(raw, master dark, noiseless mu) of one trail at ``xy`` whose core clips at
    SAT_LEVEL: Poisson star + background, Gaussian read noise, a fixed dark pattern, then
    the clip (the ADC's), as sim/noise does."""
    mu, models = _trail_image(cam, w, [(xy[0], xy[1], SAT_FLUX_E)], shape=(256, 256))
    dark = 100.0 + rng.normal(0.0, SAT_DARK_RMS_E, mu.shape)
    raw = rng.poisson(mu).astype(float) + rng.normal(0.0, READ_E, mu.shape) + dark
    return np.minimum(raw, SAT_LEVEL), dark, models[0]


def test_saturated_trail_censored():
    """A trail whose core the ADC clips (~60 px): with the clipped pixels given no weight
    (``saturated``) the fit lands within SAT_BOUND_TOL of the bound that drops the same
    pixels (pixel_fisher's ``saturation``, not the fit's code), along and across; taking them
    as measured (the old fit) puts it > SAT_OLD_MIN bounds off, so this test fails on it."""
    cam = _camera(256)
    length = 20.0
    u = np.array([0.6, 0.8])  # the trail's direction in the image
    w = np.array([0.8, -0.6, 0.0]) * length / (F_PX * T_S)
    blur = motion_blur_for(cam, Rate(tuple(w)), anchor="mid")
    bkg = _background((256, 256), VAR0)
    rng = np.random.default_rng(11)
    z_new, z_old = [], []
    for _ in range(4):
        xy = np.array([128.0, 128.0]) + rng.uniform(-0.5, 0.5, 2)
        raw, dark, model = _saturated_frame(cam, w, xy, rng)
        sat = raw >= SAT_LEVEL
        assert 30 < sat.sum() < 150
        cal = (raw - dark).astype(np.float32)
        # the bound: the pixels whose mean reaches the level carry nothing
        fisher = pixel_fisher(model, SAT_FLUX_E, BACKGROUND_E + 100.0, var0=VAR0, gain=1.0,
                              saturation=SAT_LEVEL)
        cov = marginal_covariance(fisher, [0, 1])
        det = _detections([xy + [0.3, -0.2]], [0.5 * SAT_FLUX_E], length)
        rot = np.array([u, [-u[1], u[0]]])  # (along, across)
        sd = np.sqrt(np.diag(rot @ cov @ rot.T))
        for s, out in ((sat, z_new), (None, z_old)):
            d = fit_trails(cal, cam, blur, det, background=bkg, gain_e_per_dn=1.0,
                           saturated=s).detections
            err = d[["x_px", "y_px"]].to_numpy()[0] - xy
            out.append(rot @ err / sd)
    z_new, z_old = np.array(z_new), np.array(z_old)
    assert np.abs(z_new).max() < SAT_BOUND_TOL, z_new
    assert np.hypot(z_old[:, 0], z_old[:, 1]).min() > SAT_OLD_MIN, z_old


def test_process_reads_saturation_on_the_raw_frame():
    """``process(method='trail_fit')`` censors the raw frame's clipped pixels, whose
    calibrated values (level minus each pixel's dark) lie below the level: the pixels at
    ``ProcessOptions.saturation_dn``, and by default the histogram's pile-up, the same ones;
    the fitted position within 0.02 px (~10 bounds; measured 0.002 px, and 0.87 px with the
    clipped pixels taken as measured)."""
    from starbench.processing import ProcessOptions
    from starbench.scenes import Calibration

    cam = _camera(256)
    length = 20.0
    w = np.array([0.8, -0.6, 0.0]) * length / (F_PX * T_S)
    rng = np.random.default_rng(5)
    xy = np.array([128.2, 127.7])
    raw, dark, _ = _saturated_frame(cam, w, xy, rng)
    n_sat = int((raw >= SAT_LEVEL).sum())
    cal = Calibration(dark_dn=dark)
    # the calibrated frame hides most of them below the level
    assert np.mean((raw - dark)[raw >= SAT_LEVEL] < SAT_LEVEL) > 0.8
    for opts in (ProcessOptions(gain_e_per_dn=1.0, saturation_dn=SAT_LEVEL),
                 ProcessOptions(gain_e_per_dn=1.0)):
        res = process(raw, cam, Rate(tuple(w)), method="trail_fit", noise=cal, options=opts)
        assert res.info["n_saturated_px"] == n_sat
        d = res.detections
        k = int(np.argmax(d["flux"].to_numpy()))
        assert np.hypot(*(d[["x_px", "y_px"]].to_numpy()[k] - xy)) < 0.02


@pytest.mark.parametrize("level", [0.0, -5.0, float("nan"), float("inf"), True])
def test_saturation_option_checked(level):
    from starbench.processing import ProcessOptions

    with pytest.raises(ValueError, match="saturation_dn"):
        ProcessOptions(saturation_dn=level)


def test_cosmic_ray_spike_censored(monkeypatch):
    """A 2-px cosmic-ray track (600 and 1100 e-, as one measured on a star1000 frame) on the
    end of a 12 px trail of SNR ~50: the fit censors it (SPIKE_SIGMA, SPIKE_RATIO) and lands
    within 3 bounds along the trail; with the censoring off (SPIKE_SIGMA infinite) the same
    frames' fits are pulled 5.4-9.1 bounds along (> 4 asserted), so this test fails without it."""
    import starbench.processing.centroids._trail_fit as tfm

    cam = _camera(128)
    length = 12.0
    w = np.array([length / (F_PX * T_S), 0.0, 0.0])  # about x: the trail runs along y
    blur = motion_blur_for(cam, Rate(tuple(w)), anchor="mid")
    bkg = _background((128, 128), VAR0)
    rng = np.random.default_rng(3)
    z = {True: [], False: []}
    for _ in range(4):
        x, y = 64.0 + rng.uniform(-0.5, 0.5), 64.0 + rng.uniform(-0.5, 0.5)
        _, m0 = _trail_image(cam, w, [(x, y, 1.0)], shape=(128, 128))
        flux = 50.0 / math.sqrt(float(np.sum(m0[0].g ** 2)) / VAR0)
        img, models = _trail_image(cam, w, [(x, y, flux)], rng=rng, shape=(128, 128))
        # the track's end 0.5 px beyond the trail's last point, one column off
        r0, c0 = int(round(y + 0.5 * length + 0.5)), int(round(x)) + 1
        img[r0, c0] += 1100.0
        img[r0 - 1, c0] += 600.0
        fisher = pixel_fisher(models[0], flux, BACKGROUND_E, var0=VAR0, gain=1.0)
        sd_along = math.sqrt(marginal_covariance(fisher, [0, 1])[1, 1])
        det = _detections([(x + 0.2, y + 0.3)], [flux], length)
        for on in (True, False):
            monkeypatch.setattr(tfm, "SPIKE_SIGMA", 5.0 if on else math.inf)
            tf = fit_trails(img, cam, blur, det, background=bkg, gain_e_per_dn=1.0)
            z[on].append((tf.detections["y_px"][0] - y) / sd_along)
            if on:
                assert tf.info["n_spike_groups"] == 1
    assert np.abs(z[True]).max() < 3.0, z
    assert np.abs(z[False]).min() > 4.0, z


#: the PSF width score is N(0, 1) on stars: over n trails its mean within 4 / sqrt(n) of 0,
#: its sd within 4 / sqrt(2 n) of 1 (4 standard errors)
WIDTH_Z_SIGMAS = 4.0


def test_psf_width_score_standard_normal_on_stars():
    """~225 trails each at matched-filter SNR 8 and 40 (8 px, about x): ``psf_width_z`` is
    N(0, 1) (mean, sd, and scipy's Kolmogorov-Smirnov test against the normal), and the test
    drops at most the Poisson 99.9 % count of PSF_WIDTH_FALSE_REJECT of them."""
    from scipy import stats

    import starbench.processing.centroids._trail_fit as tfm

    cam = _camera()
    length = 8.0
    w = np.array([length / (F_PX * T_S), 0.0, 0.0])
    blur = motion_blur_for(cam, Rate(tuple(w)), anchor="mid")
    rng = np.random.default_rng(11)
    zs, kept, n_all = [], 0, 0
    for snr in (8.0, 40.0):
        pos = [(x + rng.uniform(-0.5, 0.5), y + rng.uniform(-0.5, 0.5))
               for x, y in _grid(512, 34, 34, 20)]
        _, m0 = _trail_image(cam, w, [(pos[0][0], pos[0][1], 1.0)], shape=(512, 512))
        flux = snr / math.sqrt(float(np.sum(m0[0].g ** 2)) / VAR0)
        img, _ = _trail_image(cam, w, [(x, y, flux) for x, y in pos], rng=rng)
        det = _detections(np.array(pos) + rng.normal(0.0, 0.2, (len(pos), 2)),
                          [flux] * len(pos), length)
        tf = fit_trails(img, cam, blur, det, background=_background(img.shape, VAR0),
                        gain_e_per_dn=1.0, width_test=False)
        zs.append(tf.detections["psf_width_z"].to_numpy(float))
        tf2 = fit_trails(img, cam, blur, det, background=_background(img.shape, VAR0),
                         gain_e_per_dn=1.0)
        kept += len(tf2.detections)
        n_all += len(pos)
    z = np.concatenate(zs)
    assert np.isfinite(z).all() and z.size == n_all
    assert abs(z.mean()) < WIDTH_Z_SIGMAS / math.sqrt(z.size), z.mean()
    assert abs(z.std() - 1.0) < WIDTH_Z_SIGMAS / math.sqrt(2 * z.size), z.std()
    assert stats.kstest(z, "norm").pvalue > 1e-3
    lost = n_all - kept
    assert lost <= stats.poisson.ppf(0.999, tfm.PSF_WIDTH_FALSE_REJECT * n_all), lost


def test_faint_cosmic_ray_track_dropped():
    """A faint 2.5 px cosmic-ray track (the simulator's own deposit, ``cosmic_charge``:
    bilinear over the pixel centres), reported by the detector at z ~ 8 on a 2 px trail's
    template, is sharper than the PSF: the width test drops most such tracks (random
    angles and positions), and with ``width_test=False`` every one is kept."""
    from starbench.sim import cosmic_charge

    cam = _camera(96)
    length = 2.0
    w = np.array([length / (F_PX * T_S), 0.0, 0.0])
    blur = motion_blur_for(cam, Rate(tuple(w)), anchor="mid")
    bkg = _background((96, 96), VAR0)
    _, m0 = _trail_image(cam, w, [(48.0, 48.0, 1.0)], shape=(96, 96))
    # the charge at which the star template's matched filter on the track reaches ~8
    q = 8.0 / math.sqrt(float(np.sum(m0[0].g ** 2)) / VAR0) * 0.7
    rng = np.random.default_rng(5)
    dropped, kept_off, n = 0, 0, 12
    for _ in range(n):
        x0, y0 = 48.0 + rng.uniform(-0.5, 0.5), 48.0 + rng.uniform(-0.5, 0.5)
        a = rng.uniform(0, math.pi)
        hits = pd.DataFrame({"x0_px": [x0 - 1.25 * math.cos(a)], "y0_px": [y0 - 1.25 * math.sin(a)],
                             "x1_px": [x0 + 1.25 * math.cos(a)], "y1_px": [y0 + 1.25 * math.sin(a)],
                             "charge_e": [q]})
        idx, val = cosmic_charge(hits, (96, 96))
        img = np.full(96 * 96, BACKGROUND_E)
        np.add.at(img, idx, val)
        img = img.reshape(96, 96)
        img = (rng.poisson(img) + rng.normal(0.0, READ_E, img.shape)).astype(np.float32)
        det = _detections([(x0, y0)], [q], length)
        tf = fit_trails(img, cam, blur, det, background=bkg, gain_e_per_dn=1.0)
        dropped += tf.info["n_width_rejected"] == 1 and len(tf.detections) == 0
        off = fit_trails(img, cam, blur, det, background=bkg, gain_e_per_dn=1.0,
                         width_test=False)
        kept_off += len(off.detections) == 1
    assert kept_off == n
    assert dropped >= 0.75 * n, dropped


#: a start this far off along a long trail (px): beyond the basin Levenberg-Marquardt can
#: leave at SNR 30 (the chi^2 along the trail is a random walk with drift there)
SCAN_START_OFF_PX = 20.0
#: the fit started that far off lands on the optimum of the fit started at the truth to
#: SCAN_SAME_TOL bounds along (the chi^2 has shallow local minima within a bound or so of
#: its optimum: 0.46 bounds apart for one of these trails), and within SCAN_BOUND_TOL
#: bounds of the truth (the optimum itself: 3.6 bounds for one of these 12 trails, the
#: along-trail error's heavy tail at SNR 30 on 250 px); without the scan one lands beyond
#: SCAN_OLD_MIN bounds of that optimum
SCAN_SAME_TOL = 1.0
SCAN_BOUND_TOL = 4.0
SCAN_OLD_MIN = 3.0


def test_long_trail_started_far_off_along_lands_at_its_optimum(monkeypatch):
    """Four lone 250 px trails at SNR 30 a draw, each fit started 20 px off along the
    trail (alternately ahead and behind): with the along-trail scan every one lands where
    the fit started at the truth lands, within SCAN_BOUND_TOL of its bound (pixel_fisher of
    the bound's own model); without it (the scan's gain threshold infinite) at least one
    stays SCAN_OLD_MIN bounds away (measured: 12.6 px = 18 bounds for the first draw)."""
    import starbench.processing.centroids._trail_fit as tf_mod

    cam = _camera(512)
    length = 250.0
    w = np.array([length / (F_PX * T_S), 0.0, 0.0])  # about x: trails along y
    blur = motion_blur_for(cam, Rate(tuple(w)), anchor="mid")
    bkg = _background((512, 512), VAR0)
    pos = np.array([(100.3, 255.6), (200.7, 250.2), (300.1, 260.9), (400.6, 248.4)])
    _, m0 = _trail_image(cam, w, [(pos[0][0], pos[0][1], 1.0)], shape=(512, 512))
    flux = 30.0 / math.sqrt(float(np.sum(m0[0].g ** 2)) / VAR0)
    far = pos + np.column_stack([np.full(4, 0.2),
                                 SCAN_START_OFF_PX * np.array([1.0, -1.0, 1.0, -1.0])])

    def errors(seed):
        """(truth start, far start) along-trail errors over the bound (4,) each."""
        img, models = _trail_image(cam, w, [(x, y, flux) for x, y in pos],
                                   rng=np.random.default_rng(seed))
        sd = np.array([math.sqrt(marginal_covariance(pixel_fisher(
            m, flux, BACKGROUND_E, var0=VAR0, gain=1.0), [0, 1])[1, 1]) for m in models])
        out = []
        for init in (pos, far):
            d = fit_trails(img, cam, blur, _detections(init, [flux] * 4, length),
                           background=bkg, gain_e_per_dn=1.0).detections
            out.append((d["y_px"].to_numpy() - pos[:, 1]) / sd)
        return out

    for seed in range(3):
        e0, e1 = errors(seed)
        assert np.max(np.abs(e1 - e0)) < SCAN_SAME_TOL, (seed, e0, e1)
        assert np.max(np.abs(e1)) < SCAN_BOUND_TOL, (seed, e1)
    monkeypatch.setattr(tf_mod, "SCAN_MIN_GAIN", math.inf)
    off = [np.max(np.abs(np.subtract(*errors(seed)))) for seed in range(3)]
    assert max(off) > SCAN_OLD_MIN, off


def test_compiled_median_is_numpys():
    """The group background's compiled median gives numpy's value to the bit (odd and even
    sizes, ties, the sizes of a fit box)."""
    from starbench.processing.centroids._trail_fit import _median

    rng = np.random.default_rng(5)
    for n in [*range(1, 40), 2856, 2857]:
        for a in (rng.normal(100.0, 5.0, n), np.round(rng.normal(100.0, 5.0, n), 1)):
            assert float(_median(a)) == float(np.median(a))


def test_fit_groups_are_scipy_connected_components():
    """The fit's groups (overlapping boxes, transitively) are scipy's connected components
    of the overlap graph, in its label order, each ascending."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    from starbench.processing.centroids._trail_fit import _groups

    rng = np.random.default_rng(2)
    assert _groups([]) == []
    for _ in range(200):
        n = int(rng.integers(1, 40))
        y0, x0 = rng.integers(0, 200, n), rng.integers(0, 200, n)
        b = np.column_stack([y0, y0 + rng.integers(0, 40, n), x0, x0 + rng.integers(0, 40, n)])
        ov = ((b[:, None, 0] <= b[None, :, 1]) & (b[None, :, 0] <= b[:, None, 1])
              & (b[:, None, 2] <= b[None, :, 3]) & (b[None, :, 2] <= b[:, None, 3]))
        m, lab = connected_components(csr_matrix(ov), directed=False)
        assert _groups(b) == [list(np.flatnonzero(lab == k)) for k in range(m)]


#: the compiled PSF-width score against its numpy expressions (summation order, LAPACK's
#: pseudo-inverse): |dz| in sigma, and relative in the width step
WIDTH_KERNEL_ATOL = 1e-10


def test_width_score_kernel_is_the_numpy_expressions():
    """``_width_scores`` (compiled) against the numpy expressions it stands for, on a group
    of two overlapping trails and on a lone one, with and without shot noise."""
    import starbench.processing.centroids._trail_fit as tfm

    cam = _camera()
    w = np.array([12.0 / (F_PX * T_S), 0.0, 0.0])
    blur = motion_blur_for(cam, Rate(tuple(w)), anchor="mid")
    psf = float(cam.psf_sigma_px)
    rng = np.random.default_rng(4)
    img, _ = _trail_image(cam, w, [(200.0, 210.0, 3e4), (204.0, 214.0, 1e4),
                                   (400.0, 100.0, 2e4)], rng=rng)
    var = np.full(img.shape, VAR0)

    def reference(grp, stars, gain):
        k, eps = len(grp.idx), tfm.PSF_WIDTH_STEP * psf
        base = tfm._models(grp, stars, blur, psf)
        hi = tfm._models(grp, stars, blur, psf + eps, with_d=False)
        fl = np.array([stars[i].flux for i in grp.idx])
        wt = 1.0 / tfm._sd(grp, base, fl, gain) ** 2
        r = grp.data - (grp.background + sum(f * g for (g, _), f in zip(base, fl, strict=True)))
        cols = [np.ones_like(r)]
        for (g, dg), f in zip(base, fl, strict=True):
            cols += [g, f * dg[0], f * dg[1]]
        a = np.stack(cols, axis=1)
        aw = a * wt[:, None]
        inv = np.linalg.pinv(a.T @ aw)
        z, ds = np.full(k, np.nan), np.full(k, np.nan)
        for j in range(k):
            h = fl[j] * (hi[j][0] - base[j][0]) / eps * psf
            h = h - a @ (inv @ (aw.T @ h))
            hwh = float(np.sum(h * h * wt))
            z[j] = float(np.sum(h * r * wt)) / math.sqrt(hwh)
            ds[j] = float(np.sum(h * r * wt)) / hwh
        return z, ds

    stars = []
    for x, y, f in ((200.3, 209.8, 2.9e4), (203.8, 214.1, 1.1e4), (400.2, 100.1, 2.1e4)):
        st = tfm._Star()
        st.x, st.y, st.flux, st.ok = x, y, f, True
        tfm._samples(cam, blur, st, w, psf)
        stars.append(st)
    for idx in ([0, 1], [2]):
        for gain in ((None, 0.0), (2.0, 0.01)):
            grp = tfm._Group(idx, stars, img, var, psf, 0.0, blur)
            z, ds = tfm._width_scores(grp, stars, blur, psf, gain)
            z0, ds0 = reference(grp, stars, gain)
            np.testing.assert_allclose(z, z0, rtol=0, atol=WIDTH_KERNEL_ATOL)
            np.testing.assert_allclose(ds, ds0, rtol=WIDTH_KERNEL_ATOL, atol=0)


def test_fit_takes_big_endian_and_integer_frames():
    """A FITS file's big-endian pixels and an integer frame fit as their native float values
    do (the compiled passes read the frame as given)."""
    cam = _camera()
    w = np.array([10.0 / (F_PX * T_S), 0.0, 0.0])
    blur = motion_blur_for(cam, Rate(tuple(w)), anchor="mid")
    rng = np.random.default_rng(8)
    img, _ = _trail_image(cam, w, [(150.0, 160.0, 2e4), (330.0, 300.0, 1e4)], rng=rng)
    img = np.round(img)
    det = _detections(np.array([[150.4, 159.7], [329.8, 300.3]]), [2e4, 1e4], 10.0)
    bkg = _background(img.shape, VAR0)
    want = fit_trails(img.astype(np.float64), cam, blur, det, background=bkg,
                      gain_e_per_dn=1.0).detections
    for frame in (img.astype(">f8"), img.astype(np.int32), img.astype(">i4")):
        got = fit_trails(frame, cam, blur, det, background=bkg, gain_e_per_dn=1.0).detections
        pd.testing.assert_frame_equal(got, want)

"""The trailed-star Cramér-Rao bound (processing/centroids/_trail_crlb.py, eval/_trail_bound.py):
closed forms, an independent numerical integration, the Schur complement, the attitude bound
against the static one, and a Monte Carlo of an efficient estimator (eval/_trail_mc.py; the
full table: tools/trail_crlb_mc.py)."""

import math

import numpy as np
import pytest
from scipy import integrate, stats

from starbench.processing import attitude_crlb
from starbench.processing.centroids._trail_crlb import (
    attitude_crlb_px,
    linear_track,
    marginal_covariance,
    pixel_fisher,
    trail_model,
    trail_window,
)

#: the pixel-integrated photon-limited bound against sigma / sqrt(N): pixelation adds
#: ~1 / (24 sigma^2) relative (Sheppard's correction), 0.26 % at sigma = 4 px
PHOTON_LIMIT_RTOL = 3e-3
#: against sqrt(sigma^2 + 1/12) / sqrt(N) (the pixel's width added in quadrature), seen at
#: 4e-6 for sigma = 1 px
SHEPPARD_RTOL = 1e-5
#: the bound from an independent quadrature + finite-difference Fisher (quad's 1e-10, FD's
#: step^2 ~ 1e-8)
INDEPENDENT_RTOL = 1e-5
#: the attitude bound from pixel covariances vs the static isotropic one for stars within 1 deg
#: of the axis (the pinhole's scale grows as 1 / cos^2: 3e-4 at 1 deg)
ATTITUDE_RTOL = 2e-3
#: bounds that are equal by symmetry, relative to the along-trail variance (the sampled
#: track's midpoints are symmetric to rounding)
SAME_BOUND_RTOL = 1e-6
#: a static star's trail bound vs the PSF fit's (their windows differ: 13 vs 9 px a side,
#: which moves the background's information slightly)
STATIC_VS_PSFFIT_RTOL = 2e-3
#: Monte Carlo: the two-sided probability of a false failure of each ratio
MC_FALSE_FAIL = 1e-3
MC_TRAILS = 300


def _static(x0, y0, sigma):
    x, y, w, jac = linear_track(x0, y0, 0.0, 0.0, exposure_s=1.0)
    rows, cols = trail_window(x, y, psf_sigma_px=sigma)
    return trail_model(x, y, psf_sigma_px=sigma, rows=rows, cols=cols, weights=w,
                       jac=jac[:, :, :2])


@pytest.mark.parametrize("sigma", [1.0, 2.0, 4.0])
def test_photon_limited_static_closed_form(sigma):
    """Background-free, photon-limited, flux known: sigma_x = sigma_psf / sqrt(N) (the
    unpixelated limit) and sqrt(sigma^2 + 1/12) / sqrt(N) for the pixel-integrated PSF."""
    n_ph = 1e4
    m = _static(20.3, 21.7, sigma)
    f = pixel_fisher(m, n_ph, 0.0, var0=1e-12, gain=1.0)[:2, :2]  # x, y: F, B known
    sx = math.sqrt(np.linalg.inv(f)[0, 0])
    assert sx == pytest.approx(math.sqrt(sigma**2 + 1 / 12) / math.sqrt(n_ph),
                               rel=SHEPPARD_RTOL)
    if sigma >= 4:
        assert sx == pytest.approx(sigma / math.sqrt(n_ph), rel=PHOTON_LIMIT_RTOL)


def _quad_fisher(flux, x0, y0, bg, sigma, var0, gain, half=7, h=1e-4):
    """Fisher of (x, y, F, B) from pixel integrals by quadrature and d/dx0 by central
    differences: nothing shared with trail_model."""
    cx, cy = round(x0), round(y0)

    def pix1(c, m):
        return integrate.quad(lambda u: stats.norm.pdf(u, m, sigma), c - 0.5, c + 0.5,
                              epsabs=1e-13, epsrel=1e-11)[0]

    cols = np.arange(cx - half, cx + half + 1)
    rows = np.arange(cy - half, cy + half + 1)
    gx = np.array([pix1(c, x0) for c in cols])
    gy = np.array([pix1(r, y0) for r in rows])
    dgx = (np.array([pix1(c, x0 + h) for c in cols])
           - np.array([pix1(c, x0 - h) for c in cols])) / (2 * h)
    dgy = (np.array([pix1(r, y0 + h) for r in rows])
           - np.array([pix1(r, y0 - h) for r in rows])) / (2 * h)
    g = np.outer(gy, gx)
    d = np.stack([flux * np.outer(gy, dgx), flux * np.outer(dgy, gx), g, np.ones_like(g)])
    var = var0 + flux * g / gain
    d = d.reshape(4, -1)
    return (d / var.ravel()) @ d.T, rows, cols


def test_static_with_background_against_quadrature_and_psffit():
    """With background and read noise: the bound of (x, y) with F and B unknown equals an
    independent quadrature Fisher and processing/centroids/_psffit.gaussian_fisher (not written
    here)."""
    from starbench.processing.centroids._psffit import gaussian_fisher

    flux, x0, y0, bg, sigma, var0, gain = 3000.0, 10.37, 12.81, 40.0, 1.3, 25.0, 2.0
    ref, rows, cols = _quad_fisher(flux, x0, y0, bg, sigma, var0, gain)
    x, y, w, jac = linear_track(x0, y0, 0.0, 0.0, exposure_s=1.0)
    m = trail_model(x, y, psf_sigma_px=sigma, rows=rows, cols=cols, weights=w,
                    jac=jac[:, :, :2])
    ours = pixel_fisher(m, flux, bg, var0=var0, gain=gain)
    c_ref = marginal_covariance(ref, [0, 1])
    c_ours = marginal_covariance(ours, [0, 1])
    np.testing.assert_allclose(c_ours, c_ref, rtol=INDEPENDENT_RTOL, atol=0)
    pf = gaussian_fisher(np.array([flux]), np.array([x0]), np.array([y0]), bg,
                         sigma_px=sigma, var0=var0, gain=gain, half_px=7)[0]
    np.testing.assert_allclose(c_ours, marginal_covariance(pf, [0, 1]),
                               rtol=INDEPENDENT_RTOL, atol=0)


def test_schur_complement_is_the_inverse_block():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(7, 7))
    f = a @ a.T + 7 * np.eye(7)
    np.testing.assert_allclose(marginal_covariance(f, [0, 1]), np.linalg.inv(f)[:2, :2],
                               rtol=1e-12)
    prior = np.diag([0, 0, 5.0, 5.0, 0, 0, 0])
    np.testing.assert_allclose(marginal_covariance(f, [0, 1], prior=prior),
                               np.linalg.inv(f + prior)[:2, :2], rtol=1e-12)


def test_trail_bounds_mid_start_and_rate():
    """A straight trail: with the rate known the start and mid bounds are the same; with it
    unknown the mid position is uncorrelated with the velocity (same bound) and the start
    one is worse; along the trail the bound is much looser than across it."""
    length, var0 = 30.0, 2800.0
    out = {}
    for anchor in (0.0, 0.5):
        x, y, w, jac = linear_track(40.2, 40.6, length, 0.0, exposure_s=1.0, anchor=anchor)
        rows, cols = trail_window(x, y, psf_sigma_px=1.0)
        m = trail_model(x, y, psf_sigma_px=1.0, rows=rows, cols=cols, weights=w, jac=jac)
        f = pixel_fisher(m, 2e4, 645.0, var0=var0, gain=1.0)
        known = marginal_covariance(f[np.ix_([0, 1, 4, 5], [0, 1, 4, 5])], [0, 1])
        out[anchor] = known, marginal_covariance(f, [0, 1])
    tol = SAME_BOUND_RTOL * out[0.5][0][0, 0]  # px^2 (the off-diagonal is ~0)
    np.testing.assert_allclose(out[0.0][0], out[0.5][0], rtol=0, atol=tol)
    np.testing.assert_allclose(out[0.5][1], out[0.5][0], rtol=0, atol=tol)
    assert out[0.0][1][0, 0] > 1.5 * out[0.5][1][0, 0]
    assert out[0.5][0][0, 0] > 5 * out[0.5][0][1, 1]


def test_attitude_bound_reduces_to_the_static_one():
    """Isotropic per-star covariances near the axis: the pixel-covariance attitude bound is
    the static isotropic one (processing.attitude_crlb)."""
    f_px = 3643.0
    rng = np.random.default_rng(1)
    ang = np.radians(rng.uniform(-1, 1, (20, 2)))
    v = np.column_stack([np.tan(ang[:, 0]), np.tan(ang[:, 1]), np.ones(20)])
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    sig = rng.uniform(0.05, 0.3, 20)
    jac = np.empty((20, 2, 3))
    for a in range(3):
        e = np.zeros(3)
        e[a] = 1e-7

        def proj(u):
            return f_px * u[:, :2] / u[:, 2:3]

        jac[:, :, a] = (proj(v - np.cross(e, v)) - proj(v + np.cross(e, v))) / 2e-7
    cov = sig[:, None, None] ** 2 * np.eye(2)[None]
    ours = attitude_crlb_px(jac, cov)
    ref = attitude_crlb(v, sig / f_px)
    for k in ("cross_boresight_arcsec", "roll_arcsec"):
        assert ours[k] == pytest.approx(ref[k], rel=ATTITUDE_RTOL)


def _chi_band(n):
    lo = math.sqrt(stats.chi2.ppf(0.5 * MC_FALSE_FAIL, n) / n)
    hi = math.sqrt(stats.chi2.ppf(1 - 0.5 * MC_FALSE_FAIL, n) / n)
    return lo, hi


@pytest.mark.parametrize(("snr", "length"), [(100.0, 5.0), (100.0, 30.0)])
def test_monte_carlo_efficient_estimator(snr, length):
    """ML fits started at the truth on MC_TRAILS synthetic star1000-noise trails: the RMS of
    error / bound along and across is 1 within the chi-square band of MC_TRAILS normalised
    errors (two-sided MC_FALSE_FAIL each; the estimator is efficient at these SNRs: the full
    table, tools/trail_crlb_mc.py, shows where it is not)."""
    from starbench.eval._trail_mc import mc_point

    r = mc_point(snr, length, MC_TRAILS, free=False, seed=7)
    lo, hi = _chi_band(MC_TRAILS)
    assert r["failed"] == 0
    for k in ("ratio_along", "ratio_across"):
        assert lo <= r[k] <= hi, (k, r[k], (lo, hi))


def test_frame_bounds_static_match_psf_fit_bound():
    """On a rendered static star1000 frame the trail bound of each bright star equals the
    Gaussian PSF fit's bound with the same calibrated noise (eval/_identify.bound_px), and
    the attitude bound is the order of the README's calibrated one."""
    from starbench.eval._identify import bound_px
    from starbench.eval._trail_bound import attitude_bound, star_bounds
    from starbench.scenes import load_scene
    from starbench.sim import field_stars, render

    sc = load_scene("star1000")
    fr = render(sc, field_stars(sc, depth_mag=0.0))
    lab = fr.labels[fr.labels["in_frame_fraction"] >= 0.999].reset_index(drop=True)
    lab = lab.nsmallest(12, "v_mag").reset_index(drop=True)
    b = star_bounds(sc, lab, all_bounds=True)
    ref = bound_px(lab["electrons"].to_numpy() / sc.gain_e_per_dn,
                   lab["x_mid_px"].to_numpy(), lab["y_mid_px"].to_numpy(), sc)
    ours = np.sqrt(0.5 * (b["crlb_mid_xx_px2"] + b["crlb_mid_yy_px2"]))
    np.testing.assert_allclose(ours, ref, rtol=STATIC_VS_PSFFIT_RTOL)
    assert b["oracle_detectable"].all()
    att = attitude_bound(sc, lab.join(b))
    assert 0.05 < att["cross_boresight_arcsec"] < 1.0


def test_table3_frame_all_database_stars_oracle_detectable():
    """Table 3's frame (10 deg/s roll): every database star in the frame is at or above the
    matched-filter threshold of the trail detector's false-alarm rate (the oracle)."""
    from starbench.eval._trail_bound import star_bounds
    from starbench.scenes import load_scene
    from starbench.sim import field_stars, render

    sc = load_scene("star1000", omega_deg_s=10.0, axis="z")
    fr = render(sc, field_stars(sc, depth_mag=0.0))
    lab = fr.labels[fr.labels["in_frame_fraction"] >= 0.999].reset_index(drop=True)
    b = star_bounds(sc, lab, oracle_only=True)
    assert len(lab) > 40
    assert b["oracle_detectable"].all(), b["oracle_snr"].min()


#: the measured rms of a dark-calibrated dark frame (128 x 128 px, no hot pixels or cosmic
#: rays) against the noise model's: 16,384 pixels give 0.6 % (1 sigma); seen within 1.5 %
CALIBRATED_RMS_RTOL = 0.03


@pytest.mark.parametrize(("delta_c", "exposure_s", "scaled"),
                         [(0.0, 0.0, True), (6.5, 0.0, True), (-13.0, 0.4, True),
                          (6.5, 0.0, False)])
def test_master_dark_at_another_temperature(delta_c, exposure_s, scaled):
    """A master dark taken warmer / cooler / longer, scaled to the frame by the doubling
    temperature or not: a dark frame calibrated with it has the rms that the bound's noise
    model (eval/_trail_bound.calibrated_noise_dn) predicts, the unscaled one keeping
    |1 - ratio| of the fixed dark pattern."""
    from starbench.eval._trail_bound import calibrated_noise_dn
    from starbench.processing import calibrate
    from starbench.scenes import load_scene
    from starbench.sim import apply_noise, dark_scale, master_dark

    sc = load_scene("star1000", width_px=128, height_px=128, hot_pixel_fraction=0.0,
                    cosmic_rate_cm2_s=0.0, dark_cal_delta_c=delta_c,
                    dark_cal_exposure_s=exposure_s, dark_cal_scaled=scaled)
    s = sc.sensor
    r = dark_scale(delta_c, exposure_s or s.exposure_s, s.exposure_s, s.dark_doubling_c)
    assert r == pytest.approx(2.0 ** (delta_c / 6.5) * (exposure_s or 0.2) / 0.2)
    frame = apply_noise(np.zeros((128, 128), np.float32), sc, np.random.default_rng(5))
    rms = float(np.std(calibrate(frame, dark=master_dark(sc))))
    nm = calibrated_noise_dn(sc)
    assert rms == pytest.approx(math.sqrt(nm["var0"]), rel=CALIBRATED_RMS_RTOL)
    if not scaled:
        assert nm["dsnu_residual_var"] > 0.5 * nm["var0"]

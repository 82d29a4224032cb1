"""A physically consistent sensor (issue 13): read-out chain, calibration, defects, colour.

Each check is against something computed here independently: closed forms of the noise
model, a photon-transfer fit, numerical integrals by scipy.integrate.quad, Poisson counts.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from scipy import integrate, stats

from starbench.processing import calibrate
from starbench.scenes import ConfigError, Sensor, load_scene
from starbench.sim import apply_noise, master_dark, render
from starbench.sim.noise._cosmic import cosmic_charge, cosmic_hits
from starbench.sim.noise._noise import apply_noise_direct, hot_pixel_mask
from starbench.sim.radiometry._noise_sigma import noise_sigma_e
from starbench.sim.radiometry._radiometry import (
    radiometry_summary,
    saturation_signal_e,
    saturation_v_mag,
)

SHAPE = (256, 256)
N = SHAPE[0] * SHAPE[1]
Z = 5.0


def _small(**kw):
    base = dict(width_px=SHAPE[1], height_px=SHAPE[0], hot_pixel_fraction=0.0,
                cosmic_rate_cm2_s=0.0)
    base.update(kw)
    return load_scene("star1000", **base)


# ----------------------------------------------------------------------- read-out chain
def test_default_gain_is_full_well_over_adc_range_and_analog_gain():
    s = load_scene("star1000").sensor
    assert s.conversion_gain_e_per_dn == pytest.approx(135000.0 / (3.0 * 1023.0), rel=1e-12)
    assert Sensor(gain_e_per_dn=2.5).conversion_gain_e_per_dn == 2.5  # stated wins
    # the ADC top comes first: (1023 - 1/2 - 16) DN x gain, below the full well
    assert saturation_signal_e(load_scene("star1000")) == pytest.approx(
        (1023 - 0.5 - 16) * s.conversion_gain_e_per_dn, rel=1e-12)


def test_default_scene_must_show_figures():
    d = radiometry_summary(load_scene("star1000"))
    assert d["saturation_v_mag"] <= 2.0
    assert d["dark_clip_fraction"] <= 1e-3
    assert d["bias_over_noise_rms"] >= 5.0
    # the DSNU is the largest dark-frame term; calibration takes it out
    assert d["peak_snr_v695"]["with_dsnu"] < d["peak_snr_v695"]["dark_calibrated"] \
        < d["peak_snr_v695"]["without_dsnu"]


def test_saturation_v_mag_against_a_rendered_static_star():
    """A pixel-centred static A0V star 0.05 mag brighter than saturation_v_mag reads the ADC
    top (temporal noise off, so the mean decides); 0.05 mag fainter does not."""
    sc = load_scene("star1000", shot=False, read=False, prnu=False, dsnu=False,
                    hot_pixel_fraction=0.0, cosmic_rate_cm2_s=0.0)
    v_sat = saturation_v_mag(load_scene("star1000"))
    for dv, sat in ((-0.05, True), (0.05, False)):
        f = render(sc, _centre_star(sc, v_sat + dv, 0.0))
        dn = apply_noise(f.clean_e, sc.replace(dark=False, dark_clamp=False), 0)
        assert (dn[512, 512] == sc.sensor.adc_max_dn) == sat
        assert dn.max() == dn[512, 512]


def _centre_star(sc, v_mag, bv_mag):
    """A catalogue row that images on the centre of pixel (512, 512)."""
    from starbench.scenes import sensor_from_icrs
    from starbench.sim import camera_for

    body = np.asarray(camera_for(sc).unproject(np.array([512.0]), np.array([512.0]))).reshape(3)
    u = sensor_from_icrs(sc.pointing).T @ (body / np.linalg.norm(body))
    ra = math.degrees(math.atan2(u[1], u[0])) % 360.0
    dec = math.degrees(math.asin(u[2]))
    return pd.DataFrame({"tyc_id": ["0-0-1"], "ra_deg": [ra], "dec_deg": [dec],
                         "v_mag": [v_mag], "bv_mag": [bv_mag]})


def test_dark_frame_mean_and_variance_match_the_closed_form():
    """DN = bias + (dark_i + shot - clamp)/g + read/g, rounded: mean bias (the clamp removes
    the mean dark), variance (dark + DSNU^2 + read^2)/g^2 + 1/12 (DSNU: the map's spread,
    gamma with rms dsnu; rounding the map to whole e- adds 1/12 e^2)."""
    sc = _small()
    s = sc.sensor
    g = s.conversion_gain_e_per_dn
    dark_e = s.dark_current_e_s * s.exposure_s
    dsnu_e = s.dsnu_e_s * s.exposure_s
    var = (dark_e + dsnu_e ** 2 + 1 / 12 + s.read_noise_e ** 2) / g ** 2 + 1 / 12
    dn = apply_noise(np.zeros(SHAPE, np.float32), sc, 5).astype(np.float64)
    # the map is one sample of the DSNU: its mean and variance scatter as well
    assert abs(dn.mean() - s.bias_dn) < Z * math.sqrt(2 * var / N)
    assert abs(dn.var() - var) < Z * var * math.sqrt(4.0 / N)
    # the radiometry's noise figure (e-, quantisation g^2/12 included) is the same sum
    assert float(noise_sigma_e(sc, 0.0)) == pytest.approx(math.sqrt(var) * g, rel=1e-4)


def test_hot_pixels_are_the_stated_fraction_above_ten_times_the_mean():
    sc = _small(hot_pixel_fraction=0.002)
    hot = hot_pixel_mask(sc)
    assert hot.sum() == round(0.002 * N)
    dn, defects = apply_noise(np.zeros(SHAPE, np.float32), sc, 1, defects=True)
    s = sc.sensor
    floor_dn = s.bias_dn + 8.0 * s.dark_current_e_s * s.exposure_s / s.conversion_gain_e_per_dn
    assert np.all(dn[hot] > floor_dn)  # >= 10x the mean less the clamp (1x) and noise (1x)
    assert set(defects["kind"]) == {"hot"} and len(defects) == hot.sum()
    assert np.array_equal(np.sort(defects["row"] * SHAPE[1] + defects["col"]),
                          np.flatnonzero(hot))


def test_photon_transfer_curve_recovers_the_conversion_gain():
    """Pairs of flat frames over a ramp: half the variance of their difference (fixed
    patterns cancel) against the mean level over the dark level has slope 1/gain."""
    sc = _small()
    g = sc.sensor.conversion_gain_e_per_dn
    zero = np.zeros(SHAPE, np.float32)
    d0 = (apply_noise(zero, sc, 100).astype(np.float64) + apply_noise(zero, sc, 101)) / 2
    means, varis = [], []
    for k, level in enumerate(np.linspace(1000.0, 38000.0, 10)):
        lit = np.full(SHAPE, level, np.float32)
        a = apply_noise(lit, sc, 2 * k).astype(np.float64)
        b = apply_noise(lit, sc, 2 * k + 1).astype(np.float64)
        means.append(((a + b) / 2 - d0).mean())
        varis.append(np.var(a - b) / 2)
    slope = np.polyfit(means, varis, 1)[0]
    assert 1.0 / slope == pytest.approx(g, rel=0.02)


def test_master_dark_lowers_the_background_rms_to_the_temporal_noise():
    sc = _small()
    s = sc.sensor
    g = s.conversion_gain_e_per_dn
    raw = apply_noise(np.zeros(SHAPE, np.float32), sc, 77)
    md = master_dark(sc, 16)
    cal = calibrate(raw, dark=md, pedestal_dn=s.bias_dn)
    temporal = float(noise_sigma_e(sc, 0.0, dsnu=False)) / g
    expect = temporal * math.sqrt(1 + 1 / 16)  # the master dark's own noise, 1/N
    assert raw.std() > 1.6 * cal.std()
    assert cal.std() == pytest.approx(expect, rel=0.03)
    assert cal.mean() == pytest.approx(s.bias_dn, abs=0.05)


def test_master_dark_removes_hot_pixels_and_ignores_cosmic_rays():
    sc = _small(hot_pixel_fraction=0.002, cosmic_rate_cm2_s=200.0)
    md = master_dark(sc, 16)
    raw = apply_noise(np.zeros(SHAPE, np.float32), sc.replace(cosmic_rate_cm2_s=0.0), 5)
    cal = calibrate(raw, dark=md, pedestal_dn=sc.sensor.bias_dn)
    hot = hot_pixel_mask(sc)
    assert np.abs(raw[hot] - sc.sensor.bias_dn).mean() > 50
    # hot-pixel residuals: their own shot noise only (sqrt(mean dark) / g, < 10 DN typically)
    assert np.median(np.abs(cal[hot] - sc.sensor.bias_dn)) < 10
    assert np.abs(cal[~hot] - sc.sensor.bias_dn).max() < 20  # no cosmic-ray holes


def test_calibrate_rejects_bad_input():
    with pytest.raises(ValueError, match=r"dark must have the frame's shape \(4, 4\)"):
        calibrate(np.zeros((4, 4)), dark=np.zeros((3, 4)))
    with pytest.raises(ValueError, match=r"flat must be > 0 everywhere"):
        calibrate(np.zeros((4, 4)), flat=np.zeros((4, 4)))
    with pytest.raises(ValueError, match=r"n_frames must be a whole number >= 2"):
        master_dark(_small(), 1)


def test_fast_path_matches_direct_with_defects_ramp_and_nonlinearity():
    sc = _small(hot_pixel_fraction=0.01, sky_gradient_x_e_s_px=20.0, sky_background_e_s=3000,
                nonlinearity_frac=0.05, analog_gain=1.0, rts_pixel_fraction=0.05,
                rts_amplitude_e_s=3000.0)
    clean = np.zeros(SHAPE, np.float32)
    clean[100:120, 50:200] = 60000.0  # near full well: the non-linearity matters
    fast = apply_noise(clean, sc, 11)
    direct = apply_noise_direct(clean, sc, 12)
    for sel in (np.s_[100:120, 50:200], np.s_[0:90, :]):
        a, b = fast[sel].ravel(), direct[sel].ravel()
        edges = np.arange(-0.5, 1024.5)
        h1, _ = np.histogram(a, edges)
        h2, _ = np.histogram(b, edges)
        keep = (h1 + h2) > 20
        _, p, _, _ = stats.chi2_contingency(np.vstack([h1[keep], h2[keep]]))
        assert p > 1e-4


def test_stray_light_ramp_is_linear():
    sc = _small(shot=True, dark=False, read=False, prnu=False, sky_background_e_s=5000.0,
                sky_gradient_x_e_s_px=10.0, quantize=False, saturate=False)
    dn = apply_noise(np.zeros(SHAPE, np.float32), sc, 3).astype(np.float64)
    col = dn.mean(axis=0) * sc.sensor.conversion_gain_e_per_dn
    x = np.arange(SHAPE[1]) - (SHAPE[1] - 1) / 2
    slope = np.polyfit(x, col, 1)[0]
    assert slope == pytest.approx(10.0 * sc.sensor.exposure_s, rel=0.05)


# ----------------------------------------------------------------------- cosmic rays
def test_cosmic_ray_counts_are_poisson_rate_area_time():
    sc = _small(cosmic_rate_cm2_s=5.0)
    s = sc.sensor
    lam = 5.0 * (SHAPE[0] * SHAPE[1] * (15e-4) ** 2) * s.exposure_s  # 0.0147 cm^2 -> 0.0147
    lam_many = lam * 200  # a higher rate so the histogram has several bins
    sc = sc.replace(cosmic_rate_cm2_s=5.0 * 200)
    rng = np.random.default_rng(3)
    counts = np.array([len(cosmic_hits(sc, SHAPE, rng)) for _ in range(3000)])
    assert abs(counts.mean() - lam_many) < Z * math.sqrt(lam_many / counts.size)
    ks = np.arange(counts.max() + 1)
    obs = np.bincount(counts, minlength=ks.size)
    exp = stats.poisson.pmf(ks, lam_many) * counts.size
    keep = exp > 5
    obs_k = np.append(obs[keep], counts.size - obs[keep].sum())
    exp_k = np.append(exp[keep], counts.size - exp[keep].sum())
    assert stats.chisquare(obs_k, exp_k, ddof=0).pvalue > 1e-4


def test_cosmic_ray_tracks_angles_and_charge():
    sc = _small(cosmic_rate_cm2_s=20000.0)
    hits = cosmic_hits(sc, SHAPE, np.random.default_rng(9))
    s = sc.sensor
    # isotropic flux through a plane: cos^2(theta) is uniform on [0, 1]
    c2 = np.cos(np.radians(hits["theta_deg"])) ** 2
    assert stats.kstest(c2, "uniform").pvalue > 1e-4
    length = np.hypot(hits.x1_px - hits.x0_px, hits.y1_px - hits.y0_px)
    assert np.allclose(length, s.cosmic_depth_um * np.tan(np.radians(hits.theta_deg))
                       / s.pixel_pitch_um, rtol=1e-6)
    inside = ((hits[["x0_px", "x1_px"]].min(axis=1) > 1) & (hits[["x0_px", "x1_px"]].max(axis=1)
              < SHAPE[1] - 2) & (hits[["y0_px", "y1_px"]].min(axis=1) > 1)
              & (hits[["y0_px", "y1_px"]].max(axis=1) < SHAPE[0] - 2))
    _, q = cosmic_charge(hits[inside], SHAPE)
    assert q.sum() == pytest.approx(hits.loc[inside, "charge_e"].sum(), rel=1e-9)


def test_cosmic_ray_pixels_are_labelled_and_bright():
    sc = _small(cosmic_rate_cm2_s=300.0)
    dn, defects = apply_noise(np.zeros(SHAPE, np.float32), sc, 4, defects=True)
    cos = defects[defects.kind == "cosmic"]
    assert len(cos) > 0
    big = cos[cos.charge_e > 2000]
    assert np.all(dn[big.row, big.col] > sc.sensor.bias_dn + 20)


# ----------------------------------------------------------------------- star colour
def _planck_photons(lam_nm, t_k):
    h, c, k = 6.62607015e-34, 2.99792458e8, 1.380649e-23
    lam = lam_nm * 1e-9
    return 1.0 / (lam ** 4 * (math.exp(h * c / (lam * k * t_k)) - 1.0))


def _ratio_by_quad(sensor, bv):
    from starbench.scenes._colour import V_BAND, V_BAND_NM

    t = 4600.0 * (1 / (0.92 * bv + 1.7) + 1 / (0.92 * bv + 0.62))  # Ballesteros 2012
    qe = lambda x: np.interp(x, sensor.qe_curve_nm, sensor.qe_curve, 0.0, 0.0)  # noqa: E731
    tr = lambda x: np.interp(x, sensor.transmission_curve_nm, sensor.transmission_curve,  # noqa: E731
                             0.0, 0.0)
    vb = lambda x: np.interp(x, V_BAND_NM, V_BAND, 0.0, 0.0)  # noqa: E731
    pts = sorted(set(sensor.qe_curve_nm) | set(sensor.transmission_curve_nm))
    num = integrate.quad(lambda x: _planck_photons(x, t) * qe(x) * tr(x), 300, 1100,
                         points=pts, limit=200)[0]
    den = integrate.quad(lambda x: _planck_photons(x, t) * vb(x), 460, 710,
                         points=list(V_BAND_NM), limit=200)[0]
    return num / den


@pytest.mark.parametrize("bv", [-0.3, 0.65, 1.5])
def test_colour_flux_ratio_matches_independent_integrals(bv):
    sc = load_scene("star1000", omega_deg_s=0.0)
    s = sc.sensor
    expect = _ratio_by_quad(s, bv) / _ratio_by_quad(s, 0.0)
    got = s.electrons_for_mag(5.0, np.asarray(bv)) / s.electrons_for_mag(5.0, np.asarray(0.0))
    assert float(got) == pytest.approx(expect, rel=2e-3)
    # and through the renderer: two stars of the same V, the frame's flux ratio
    fa = render(sc, _centre_star(sc, 5.0, bv)).clean_e.sum()
    fb = render(sc, _centre_star(sc, 5.0, 0.0)).clean_e.sum()
    assert fa / fb == pytest.approx(expect, rel=2e-3)


def test_a0v_star_keeps_the_zero_point_and_missing_colour_uses_the_default():
    s = load_scene("star1000").sensor
    old = s.zero_point_ph_s_cm2 * math.pi * 2.0 ** 2 * s.optics_transmission * s.qe * \
        s.exposure_s
    assert float(s.electrons_for_mag(0.0, np.asarray(0.0))) == pytest.approx(old, rel=1e-12)
    assert float(s.electrons_for_mag(3.0, np.asarray(np.nan))) == pytest.approx(
        float(s.electrons_for_mag(3.0, np.asarray(s.default_bv_mag))), rel=1e-12)
    # paper mode keeps the colour-blind stars it was measured with
    sc = load_scene("star1000", mode="paper")
    red = render(sc, _centre_star(sc, 5.0, 1.5)).clean_e.sum()
    assert red == pytest.approx(float(s.electrons_for_mag(5.0, colour=False)), rel=1e-3)


# ----------------------------------------------------------------------- bad input
@pytest.mark.parametrize(("kw", "pattern"), [
    ({"cosmic_rate_cm2_s": -1.0}, r"cosmic_rate_cm2_s must be >= 0 particles/cm\^2/s, got -1"),
    ({"qe_curve_nm": (400.0, 500.0), "qe_curve": (0.3, 1.2)},
     r"qe_curve \(quantum efficiency\) must be within \[0, 1\] \(dimensionless\), got 1.2 at "
     r"500.0 nm"),
    ({"bias_dn": 2000.0}, r"bias_dn must be < the ADC range's top, 2\^adc_bits - 1 = 1023 DN, "
     r"got 2000.0 DN"),
    ({"default_bv_mag": 2.5}, r"default_bv_mag must be within the colour table \[-0.4, 2.0\] "
     r"mag .*got 2.5 mag"),
    ({"hot_pixel_fraction": -0.1}, r"hot_pixel_fraction must be >= 0"),
])
def test_bad_sensor_values_name_key_rule_unit_value(kw, pattern):
    with pytest.raises(ConfigError, match=pattern):
        load_scene("star1000", **kw)


def test_bv_outside_the_table_is_rejected_by_the_radiometry():
    s = load_scene("star1000").sensor
    with pytest.raises(ConfigError, match=r"bv_mag must be within the colour table .*got 3.0"):
        s.electrons_for_mag(5.0, np.asarray(3.0))


def test_false_detections_on_defects_are_attributed():
    from types import SimpleNamespace

    from starbench.eval import score
    from starbench.scenes import load_scene

    defects = pd.DataFrame({"row": [10, 40], "col": [20, 50], "kind": ["hot", "cosmic"],
                            "charge_e": [1e4, 5e3]})
    sc = load_scene("star1000", mode="none")
    # one star at (20, 10): detection 0 is it; detection 1 (1.4 px from the hot pixel, 1.4 px
    # from the star too, but the star is taken) and 2 (the cosmic hit) are false on defects,
    # detection 3 is false elsewhere
    lab = pd.DataFrame({"tyc_id": ["s"], "v_mag": [5.0], "ra_deg": [0.0], "dec_deg": [0.0],
                        "in_frame_fraction": [1.0], "peak_snr": [10.0],
                        "trail_length_px": [0.0],
                        **{f"{a}_{t}_px": [v] for t in ("start", "mid")
                           for a, v in (("x", 20.0), ("y", 10.0))}})
    frame = SimpleNamespace(labels=lab, clean_e=np.zeros((100, 100), np.float32))
    det = pd.DataFrame({"x_px": [20.0, 21.0, 51.5, 80.0], "y_px": [10.0, 11.0, 40.2, 80.0]})
    res = SimpleNamespace(truth_anchor="mid", detections=det, info={}, method="none",
                          image=np.zeros((100, 100), np.float32))
    m = score(res, frame, sc, defects=defects).metrics
    assert (m["found"], m["false"], m["false_on_defect"]) == (1, 3, 2)
    assert score(res, frame, sc, defects=defects.iloc[:0]).metrics["false_on_defect"] == 0


def test_render_cli_writes_the_defect_labels(tmp_path, capsys):
    import json

    from starbench.eval.cli import main

    out = tmp_path / "f.exr"
    assert main(["render", "--omega", "0", "--seed", "3", "--out", str(out), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    defects = pd.read_parquet(d["defects"])
    assert d["hot_pixels"] == int((defects.kind == "hot").sum()) > 0
    assert set(defects.kind) <= {"hot", "cosmic"}


def test_rts_pixels_switch_between_two_levels():
    """Random-telegraph pixels: high in about half the frames, then amplitude x T more dark
    signal (the DN difference of the high and low ones, against the closed form)."""
    from starbench.sim.noise._noise import rts_pixels

    sc = _small(rts_pixel_fraction=0.02, rts_amplitude_e_s=2000.0, dsnu=False)
    s = sc.sensor
    idx = rts_pixels(sc)
    assert idx.size == round(0.02 * N)
    dn, defects = apply_noise(np.zeros(SHAPE, np.float32), sc, 8, defects=True)
    on = defects[defects.kind == "rts"]
    high = np.zeros(N, bool)
    high[on.row * SHAPE[1] + on.col] = True
    assert abs(high[idx].mean() - 0.5) < Z * math.sqrt(0.25 / idx.size)
    flat = dn.reshape(-1).astype(np.float64)
    diff = flat[idx[high[idx]]].mean() - flat[idx[~high[idx]]].mean()
    g = s.conversion_gain_e_per_dn
    sd = float(noise_sigma_e(sc, 0.0, dsnu=False)) / g
    expect = 2000.0 * s.exposure_s / g
    assert abs(diff - expect) < Z * sd * math.sqrt(4.0 / idx.size) + 0.05


def test_master_flat_removes_the_prnu():
    """A flat-lit frame, dark- and flat-calibrated, keeps only its temporal noise; with the
    dark alone the 1 % PRNU of 20,000 e- (200 e-) dominates."""
    from starbench.sim import master_flat

    sc = _small(prnu_frac=0.02)
    g = sc.sensor.conversion_gain_e_per_dn
    lit = np.full(SHAPE, 20000.0, np.float32)
    raw = apply_noise(lit, sc, 9)
    md = master_dark(sc, 16)
    dark_only = calibrate(raw, dark=md)
    both = calibrate(raw, dark=md, flat=master_flat(sc, 20000.0, 16))
    temporal = float(noise_sigma_e(sc, 20000.0, dsnu=False)) / g
    assert dark_only.std() > 1.5 * temporal
    # the flat's own noise adds 1/N (16 frames) of the frame's temporal variance
    assert both.std() == pytest.approx(temporal * math.sqrt(1 + 1 / 16), rel=0.05)


def test_hot_pixel_dark_currents_follow_the_stated_pareto_tail():
    """Hot pixels' dark signal / (min factor x mean) - 1 is Lomax (Pareto II) distributed with
    the stated tail index (KS test; whole-e- rounding is < 1e-4 of the values)."""
    from starbench.sim import fixed_patterns

    sc = _small(hot_pixel_fraction=0.02, hot_pixel_pareto_index=2.0, width_px=512,
                height_px=512)
    s = sc.sensor
    _, dark = fixed_patterns(sc)
    hot = hot_pixel_mask(sc)
    x = dark[hot] / (s.hot_pixel_min_factor * s.dark_current_e_s * s.exposure_s) - 1.0
    x = x[x < 4 * s.full_well_e / (s.hot_pixel_min_factor * 645.4) - 2]  # below the cap
    assert stats.kstest(x, stats.lomax(c=2.0).cdf).pvalue > 1e-4

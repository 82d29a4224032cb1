"""Noise model: each term's mean and variance against theory; fast path == direct model."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import stats

from starbench.scenes import load_scene
from starbench.sim import apply_noise, fixed_patterns
from starbench.sim.noise._noise import apply_noise_direct

SHAPE = (256, 256)
N = SHAPE[0] * SHAPE[1]
# Means are tested to 5 standard errors; variances to 5 standard errors of the sample
# variance (sqrt(2/N) relative for near-Gaussian data): false alarms ~6e-7 per assertion.
Z = 5.0


def _scene(**kw):
    base = dict(width_px=SHAPE[1], height_px=SHAPE[0], shot=False, dark=False, dsnu=False,
                prnu=False, read=False, quantize=False, saturate=False, bias_dn=0.0,
                hot_pixel_fraction=0.0, cosmic_rate_cm2_s=0.0)
    base.update(kw)
    return load_scene("star1000", **base)


def _check_mean_var(x, mean, var):
    x = np.asarray(x, dtype=np.float64).ravel()
    assert abs(x.mean() - mean) < Z * math.sqrt(var / x.size) + 1e-12
    assert abs(x.var() - var) < Z * var * math.sqrt(2.0 / x.size) + 1e-12


def test_shot_noise_is_poisson():
    sc = _scene(shot=True)
    clean = np.full(SHAPE, 40.0, dtype=np.float32)
    dn = apply_noise(clean, sc, 1) * sc.gain_e_per_dn  # back to e-
    _check_mean_var(dn, 40.0, 40.0)


def test_dark_current_with_and_without_dsnu():
    sc = _scene(dark=True, dark_clamp=False)
    lam = sc.sensor.dark_current_e_s * sc.sensor.exposure_s
    e = apply_noise(np.zeros(SHAPE, np.float32), sc, 2) * sc.gain_e_per_dn
    _check_mean_var(e, round(lam), round(lam))
    sc2 = _scene(dark=True, dsnu=True, dark_clamp=False)
    _, dark = fixed_patterns(sc2, SHAPE)
    dsnu_e = sc2.sensor.dsnu_e_s * sc2.sensor.exposure_s
    assert dark.std() == pytest.approx(dsnu_e, rel=0.02)  # the fixed pattern's rms
    e2 = apply_noise(np.zeros(SHAPE, np.float32), sc2, 3) * sc2.gain_e_per_dn
    # Total variance = Poisson (mean of the map) + the map's own variance.
    _check_mean_var(e2, dark.mean(), dark.mean() + dark.var())


def test_read_noise_gain_bias_and_quantisation():
    sc = _scene(read=True, bias_dn=400.0)  # 6 sigma above the ADC's 0 DN clip
    s = sc.sensor
    dn = apply_noise(np.zeros(SHAPE, np.float32), sc, 4)
    _check_mean_var(dn, 400.0, (s.read_noise_e / sc.gain_e_per_dn) ** 2)
    q = apply_noise(np.zeros(SHAPE, np.float32), sc.replace(quantize=True), 4)
    assert np.all(q == np.round(q))
    # Rounding adds 1/12 DN^2 (Sheppard) to the variance.
    _check_mean_var(q, 400.0, (s.read_noise_e / sc.gain_e_per_dn) ** 2 + 1.0 / 12.0)


def test_prnu_is_a_fixed_pattern():
    sc = _scene(prnu=True)
    clean = np.full(SHAPE, 1000.0, dtype=np.float32)
    a = apply_noise(clean, sc, 5)
    b = apply_noise(clean, sc, 6)
    assert np.array_equal(a, b)  # no temporal noise on: the pattern alone, same each frame
    gain = a * sc.gain_e_per_dn / 1000.0
    _check_mean_var(gain, 1.0, sc.sensor.prnu_frac ** 2)
    other = apply_noise(clean, sc.replace(sensor_seed=1), 5)
    assert not np.array_equal(a, other)


def test_saturation_and_adc_range():
    sc = _scene(saturate=True, quantize=True)
    clean = np.full(SHAPE, 1e7, dtype=np.float32)
    assert np.all(apply_noise(clean, sc, 0) == sc.sensor.adc_max_dn)


def test_paper_mode_is_additive_gaussian_clipped():
    sc = load_scene("star1000", width_px=SHAPE[1], height_px=SHAPE[0], mode="paper",
                    sigma_dn=70.0, quantize=False)
    level = 500.0
    dn = apply_noise(np.full(SHAPE, level * sc.gain_e_per_dn, np.float32), sc, 7)
    _check_mean_var(dn, level, 70.0 ** 2)  # 500 DN is 7 sigma from both clip limits


@pytest.mark.parametrize("mode", ["physical", "paper"])
def test_fast_path_matches_direct_model(mode):
    """The alias-table sampler (default, quantised) and the draw-by-draw model agree in
    distribution: chi-square on the DN histogram of dark pixels, KS on star pixels."""
    sc = load_scene("star1000", width_px=SHAPE[1], height_px=SHAPE[0], mode=mode)
    clean = np.zeros(SHAPE, np.float32)
    clean[100:110, 100:200] = 300.0
    fast = apply_noise(clean, sc, 11)
    direct = apply_noise_direct(clean, sc, 12)
    dark = clean == 0
    edges = np.arange(-0.5, sc.sensor.adc_max_dn + 1.5, 8)
    h1, _ = np.histogram(fast[dark], edges)
    h2, _ = np.histogram(direct[dark], edges)
    keep = (h1 + h2) > 20
    _, p, _, _ = stats.chi2_contingency(np.vstack([h1[keep], h2[keep]]))
    assert p > 1e-4
    assert stats.ks_2samp(fast[~dark], direct[~dark]).pvalue > 1e-4


def test_same_seed_same_bytes_and_bad_input():
    sc = load_scene("star1000", width_px=128, height_px=128)
    clean = np.random.default_rng(0).uniform(0, 50, (128, 128)).astype(np.float32)
    assert apply_noise(clean, sc, 42).tobytes() == apply_noise(clean, sc, 42).tobytes()
    assert apply_noise(clean, sc, 42).tobytes() != apply_noise(clean, sc, 43).tobytes()
    bad = clean.copy()
    bad[3, 4] = np.nan
    with pytest.raises(ValueError, match=r"clean_e must be finite: 1 NaN/inf pixel\(s\), "
                                         r"first at \(row 3, col 4\)"):
        apply_noise(bad, sc, 0)
    with pytest.raises(ValueError, match="must be a 2-D array"):
        apply_noise(clean[None], sc, 0)
    with pytest.raises(ValueError, match=">= 0 e-"):
        apply_noise(-clean, sc, 0)


def test_compiled_sfc64_words_are_numpys():
    """The physical-mode sampler steps SFC64 itself: with a table whose every column draws
    its own index, the output is the top bits of each word; those, and the generator state
    after all the words, equal numpy's SFC64 from the same state."""
    from starbench.sim.noise import _alias

    k, n = 1 << 16, 50_000
    packed = _alias.pack_alias(np.ones((1, k)), np.arange(k)[None, :])  # prob 1: no aliases
    ref = np.random.SFC64(2024)
    state = np.array(ref.state["state"]["state"], dtype=np.uint64)
    out = np.empty(n, np.float32)
    _alias.sample_dark_sfc(out, state, np.arange(n), np.array([0, n]), packed)
    words = ref.random_raw(n)
    assert np.array_equal(out.astype(np.int64), (words >> np.uint64(48)).astype(np.int64))
    assert np.array_equal(state, np.array(ref.state["state"]["state"], dtype=np.uint64))


@pytest.mark.parametrize(("signal_e", "read"), [(0.05, True), (0.3, True), (0.49, True),
                                               (0.51, True), (2.0, True), (0.3, False),
                                               (2.0, False)])
def test_faint_star_pixels_by_thinning_match_the_direct_model(signal_e, read):
    """Star pixels below THIN_BELOW_E draw their star electrons alone and keep the dark-pixel
    draw when there are none (Poisson thinning). On a low-noise sensor (3 e- dark, 0.5 e-
    read, so one electron is visible in the DN histogram) the DN distribution matches the
    draw-by-draw model: chi-square on the histogram, and the mean to 5 standard errors.
    Without read noise the same compiled path runs with no read-noise draws."""
    sc = _scene(shot=True, dark=True, read=read, quantize=True, saturate=True, prnu=True,
                dark_current_e_s=15.0, read_noise_e=0.5, bias_dn=20.0, gain_e_per_dn=0.7)
    clean = np.full(SHAPE, signal_e, np.float32)
    fast = apply_noise(clean, sc, 21).ravel()
    direct = apply_noise_direct(clean, sc, 22).ravel()
    edges = np.arange(-0.5, 60.5)
    h1, _ = np.histogram(fast, edges)
    h2, _ = np.histogram(direct, edges)
    keep = (h1 + h2) > 20
    _, p, _, _ = stats.chi2_contingency(np.vstack([h1[keep], h2[keep]]))
    assert p > 1e-4
    se = math.sqrt(fast.var() / fast.size + direct.var() / direct.size)
    assert abs(fast.mean() - direct.mean()) < Z * se

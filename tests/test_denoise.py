"""Tests of starbench.processing.denoise, estimate_noise_sigma and starbench.eval.psnr.

Test frames are built here with an erf-integrated (pixel-integrated) Gaussian PSF, independent
of starbench.sim.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.special import erf
from skimage import data as skdata
from skimage.restoration import denoise_wavelet

from starbench.eval import psnr
from starbench.eval.bench._denoise import bench_denoise
from starbench.processing import DENOISE_METHODS, denoise, estimate_noise_sigma

#: Agreement with scikit-image's BayesShrink/VisuShrink, dB: the issue's bound. (With the same
#: wavelet, level, extension mode and sigma the two agree to ~1e-13 DN in practice.)
SKIMAGE_PSNR_ATOL_DB = 0.2
#: Relative error of the MAD noise estimator on pure Gaussian noise. On a 512 x 512 frame HH_1
#: has ~68 000 coefficients, the median's standard error is ~0.5 %, so 3 % is a 6-sigma bound.
SIGMA_RTOL = 0.03
#: Same, with half the frame masked to exactly 0: the ~8 HH_1 columns whose 16-tap filters
#: straddle the mask edge see partly zero input and bias the median low by a few per cent
#: (without the zero exclusion the estimate would collapse towards 0).
MASKED_SIGMA_RTOL = 0.08
#: Round-trip error with zero thresholds, DN, for values up to ~1000 DN: float64 DWT
#: reconstruction is exact to ~1e-12 relative; float32 carries ~1e-7 relative per operation
#: through ~2 x 4 filter levels.
ROUNDTRIP_ATOL_F64_DN = 1e-8
ROUNDTRIP_ATOL_F32_DN = 2e-3
#: The issue's bound on the centroid shift of a bright isolated star, px.
CENTROID_ATOL_PX = 0.05

WAVELET_METHODS = ("adaptthr", "bayes", "sure", "visu")
FULL_SCALE_DN = 1023.0


# --------------------------------------------------------------------------- frames
def add_star(frame: np.ndarray, x: float, y: float, flux_dn: float, sigma_psf_px: float = 1.0):
    """Add a pixel-integrated Gaussian star (pixel centres at integers, x = column)."""
    half = int(math.ceil(6 * sigma_psf_px))
    s = sigma_psf_px * math.sqrt(2.0)
    cols = np.arange(round(x) - half, round(x) + half + 1)
    rows = np.arange(round(y) - half, round(y) + half + 1)
    keep_c = (cols >= 0) & (cols < frame.shape[1])
    keep_r = (rows >= 0) & (rows < frame.shape[0])
    px = 0.5 * (erf((cols + 0.5 - x) / s) - erf((cols - 0.5 - x) / s))
    py = 0.5 * (erf((rows + 0.5 - y) / s) - erf((rows - 0.5 - y) / s))
    frame[np.ix_(rows[keep_r], cols[keep_c])] += flux_dn * np.outer(py[keep_r], px[keep_c])


def star_field(size: int, n_stars: int, rng: np.random.Generator) -> np.ndarray:
    """Static stars, sigma_PSF = 1 px, peaks 150-1000 DN, zero background (float64)."""
    frame = np.zeros((size, size))
    for _ in range(n_stars):
        x, y = rng.uniform(8, size - 8, 2)
        add_star(frame, x, y, rng.uniform(150.0, 1000.0) * 2 * math.pi)
    return frame


def windowed_centroid(image, x0, y0, *, threshold_dn, half_px=5):
    """Thresholded centre of gravity in a (2 half + 1)^2 window around (x0, y0)."""
    ix, iy = round(x0), round(y0)
    w = np.maximum(
        image[iy - half_px : iy + half_px + 1, ix - half_px : ix + half_px + 1] - threshold_dn, 0.0
    )
    yy, xx = np.mgrid[iy - half_px : iy + half_px + 1, ix - half_px : ix + half_px + 1]
    return float((w * xx).sum() / w.sum()), float((w * yy).sum() / w.sum())


@pytest.fixture(scope="module")
def star_frame():
    rng = np.random.default_rng(3)
    clean = star_field(256, 20, rng)
    noisy = clean + rng.normal(0.0, 70.0, clean.shape)
    return clean, noisy


# --------------------------------------------------------------------------- references
@pytest.mark.parametrize(
    ("method", "sk_method"), [("bayes", "BayesShrink"), ("visu", "VisuShrink")]
)
@pytest.mark.parametrize("scene", ["stars", "camera"])
def test_matches_skimage(method, sk_method, scene, star_frame):
    if scene == "stars":
        clean, noisy = star_frame
        sigma_dn, data_range = 70.0, FULL_SCALE_DN
    else:
        clean = skdata.camera().astype(np.float64)  # 512 x 512, 8 bit
        noisy = clean + np.random.default_rng(5).normal(0.0, 20.0, clean.shape)
        sigma_dn, data_range = 20.0, 255.0
    ours = denoise(noisy, method, wavelet="sym8", level=4, mode="symmetric", sigma_dn=sigma_dn)
    # Float input: skimage neither rescales nor clips; wavedecn's default mode is 'symmetric'.
    ref = denoise_wavelet(
        noisy,
        sigma=sigma_dn,
        wavelet="sym8",
        mode="soft",
        wavelet_levels=4,
        method=sk_method,
        rescale_sigma=False,
    )
    p_ours = psnr(clean, ours, data_range=data_range)
    p_ref = psnr(clean, ref, data_range=data_range)
    assert abs(p_ours - p_ref) <= SKIMAGE_PSNR_ATOL_DB
    assert p_ours > psnr(clean, noisy, data_range=data_range)


@pytest.mark.parametrize("sigma_dn", [5.0, 70.0])
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_sigma_estimator_on_pure_noise(sigma_dn, dtype):
    noise = np.random.default_rng(11).normal(100.0, sigma_dn, (512, 512)).astype(dtype)
    assert estimate_noise_sigma(noise) == pytest.approx(sigma_dn, rel=SIGMA_RTOL)


def test_sigma_estimator_ignores_exact_zeros():
    noise = np.random.default_rng(12).normal(0.0, 30.0, (512, 512))
    noise[:, :256] = 0.0  # a masked half: its HH_1 coefficients are exactly zero
    assert estimate_noise_sigma(noise) == pytest.approx(30.0, rel=MASKED_SIGMA_RTOL)
    assert estimate_noise_sigma(np.zeros((64, 64))) == 0.0


# --------------------------------------------------------------------------- invariants
@pytest.mark.parametrize("method", WAVELET_METHODS)
@pytest.mark.parametrize("zero", [{"threshold_scale": 0.0}, {"sigma_dn": 0.0}])
def test_zero_thresholds_reconstruct_perfectly(method, zero, star_frame):
    _, noisy = star_frame
    out = denoise(noisy, method, **zero)
    np.testing.assert_allclose(out, noisy, rtol=0, atol=ROUNDTRIP_ATOL_F64_DN)
    out32 = denoise(noisy.astype(np.float32), method, **zero)
    np.testing.assert_allclose(out32, noisy.astype(np.float32), rtol=0, atol=ROUNDTRIP_ATOL_F32_DN)


def test_zero_thresholds_literal_variant(star_frame):
    _, noisy = star_frame
    out = denoise(noisy, "adaptthr", paper_literal=True, threshold_scale=0.0)
    np.testing.assert_allclose(out, noisy, rtol=0, atol=ROUNDTRIP_ATOL_F64_DN)


@settings(max_examples=8, deadline=None)
@given(
    rows=st.integers(240, 270),
    cols=st.integers(240, 270),
    method=st.sampled_from(WAVELET_METHODS),
    seed=st.integers(0, 2**32 - 1),
)
def test_roundtrip_property_any_shape(rows, cols, method, seed):
    img = np.random.default_rng(seed).uniform(0.0, FULL_SCALE_DN, (rows, cols))
    out = denoise(img, method, threshold_scale=0.0)
    assert out.shape == img.shape
    np.testing.assert_allclose(out, img, rtol=0, atol=ROUNDTRIP_ATOL_F64_DN)


@pytest.mark.parametrize("method", DENOISE_METHODS)
def test_dtype_shape_and_purity(method, star_frame):
    _, noisy = star_frame
    for dtype in (np.float32, np.float64):
        img = noisy[:251, :].astype(dtype)  # odd, non-square: waverec2 returns one more row
        before = img.copy()
        out = denoise(img, method)
        assert out.dtype == dtype
        assert out.shape == img.shape
        assert np.all(np.isfinite(out))
        np.testing.assert_array_equal(img, before)
        pre = denoise(img, method, presegment_dn=128.0)
        assert pre.dtype == dtype
        assert np.all(pre[img < 128.0] == 0)


def test_int_input_becomes_float64(star_frame):
    _, noisy = star_frame
    img = np.clip(noisy, 0, FULL_SCALE_DN).astype(np.uint16)
    assert denoise(img, "adaptthr").dtype == np.float64


@pytest.mark.parametrize("method", DENOISE_METHODS)
def test_bright_isolated_star_keeps_centroid(method):
    """Peak 900 DN, noise 3 DN (peak SNR 300), mean over 4 noise draws, two sub-pixel phases.

    The bound holds for every method only at high SNR: the decimated DWT is shift-variant, so
    thresholding moves a star by an amount that grows with the threshold (~sigma). Measured on
    this star (zero background, 10-bit clip, centroid above 128 DN, mean of 16 draws): at
    sigma = 20 DN adaptthr ~0.05 px, bayes ~0.06, sure ~0.09, visu ~0.1; at sigma = 70 DN
    adaptthr ~0.1, bayes ~0.13, sure and visu ~0.2, while fixed, lowpass and matched stay
    <= 0.06 px. Not asserted; reported.
    """
    sigma_dn = 3.0
    for x0, y0 in [(128.3, 127.6), (131.75, 124.2)]:
        clean = np.zeros((256, 256))
        add_star(clean, x0, y0, 900.0 * 2 * math.pi)
        shifts = []
        for seed in range(4):
            noisy = clean + np.random.default_rng(seed).normal(0.0, sigma_dn, clean.shape)
            out = denoise(noisy.astype(np.float32), method)
            cx, cy = windowed_centroid(out.astype(np.float64), x0, y0, threshold_dn=3 * sigma_dn)
            shifts.append((cx - x0, cy - y0))
        mean_shift = np.mean(shifts, axis=0)
        assert np.all(np.abs(mean_shift) <= CENTROID_ATOL_PX), (method, (x0, y0), mean_shift)


def test_adaptthr_beats_noisy_and_fixed_on_paper_setup():
    """Paper §5.1 setup: zero background, sigma = 70 DN, clipped to 10 bit, methods run after
    the Th = 128 DN segmentation. Without that segmentation AdaptThr only beats the noisy frame
    (and is about level with the fixed threshold), which is asserted too."""
    rng = np.random.default_rng(7)
    clean = star_field(512, 80, rng)
    noisy = np.clip(clean + rng.normal(0.0, 70.0, clean.shape), 0.0, FULL_SCALE_DN)
    noisy = noisy.astype(np.float32)
    p_noisy = psnr(clean, noisy)
    p_fixed = psnr(clean, denoise(noisy, "fixed", threshold_dn=128.0))
    p_adapt = psnr(clean, denoise(noisy, "adaptthr", presegment_dn=128.0))
    assert p_adapt > p_noisy
    assert p_adapt > p_fixed
    assert psnr(clean, denoise(noisy, "adaptthr")) > p_noisy


def test_literal_variant_differs_and_runs(star_frame):
    _, noisy = star_frame
    a = denoise(noisy, "adaptthr")
    b = denoise(noisy, "adaptthr", paper_literal=True)
    assert not np.array_equal(a, b)


# --------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    ("image", "match"),
    [
        (np.zeros((3, 4, 5)), r"image must be 2-D, got shape \(3, 4, 5\)"),
        (np.zeros(300), r"image must be 2-D, got shape \(300,\)"),
        (np.zeros((256, 256), complex), r"image must be real-valued"),
        (np.zeros((0, 256)), r"image must be 2-D|must not be empty"),
    ],
)
def test_bad_image_shape_or_type(image, match):
    with pytest.raises(ValueError, match=match):
        denoise(image)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("method", ["adaptthr", "fixed"])
def test_non_finite_pixels(bad, method):
    img = np.zeros((256, 256), np.float32)
    img[10, 10] = bad
    with pytest.raises(ValueError, match=r"finite values, got 1 NaN/inf pixel"):
        denoise(img, method)
    with pytest.raises(ValueError, match=r"finite values"):
        estimate_noise_sigma(img)


@pytest.mark.parametrize("method", WAVELET_METHODS)
def test_image_too_small_for_level(method):
    too_small = r"too small for a level-4 'sym8'.*>= 240 px.*\(100, 300\)"
    with pytest.raises(ValueError, match=too_small):
        denoise(np.zeros((100, 300)), method)
    with pytest.raises(ValueError, match=r"too small for a level-6 'sym8'.*>= 960 px"):
        denoise(np.zeros((256, 256)), method, level=6)


def test_unknown_method_lists_valid_sorted():
    with pytest.raises(ValueError, match="method only takes values from") as info:
        denoise(np.zeros((256, 256)), "wiener")
    listed = str(list(sorted(DENOISE_METHODS)))
    assert listed in str(info.value)
    assert "'wiener'" in str(info.value)
    assert list(DENOISE_METHODS) == sorted(DENOISE_METHODS)
    assert {"adaptthr", "fixed", "bayes", "sure", "lowpass", "visu", "matched"} <= set(
        DENOISE_METHODS
    )


@pytest.mark.parametrize("method", WAVELET_METHODS)
def test_unknown_or_non_orthogonal_wavelet(method):
    with pytest.raises(ValueError, match=r"wavelet must be a discrete wavelet.*got 'sym99'"):
        denoise(np.zeros((256, 256)), method, wavelet="sym99")
    with pytest.raises(ValueError, match=r"wavelet must be orthogonal.*got 'bior2.2'"):
        denoise(np.zeros((256, 256)), method, wavelet="bior2.2")
    with pytest.raises(ValueError, match=r"wavelet must be a discrete wavelet"):
        estimate_noise_sigma(np.zeros((256, 256)), wavelet="nope")


def test_bad_options():
    img = np.zeros((256, 256))
    with pytest.raises(TypeError, match=r"unknown option\(s\) \['windwo'\].*'adaptthr'"):
        denoise(img, "adaptthr", windwo=4)
    with pytest.raises(TypeError, match=r"unknown option\(s\) \['level'\] for method 'fixed'"):
        denoise(img, "fixed", level=4)
    with pytest.raises(ValueError, match=r"sigma_dn must be a finite number >= 0 DN, got -1"):
        denoise(img, "bayes", sigma_dn=-1.0)
    with pytest.raises(ValueError, match=r"mode must be one of \['antireflect'"):
        denoise(img, "visu", mode="mirror")
    with pytest.raises(ValueError, match=r"level must be an integer >= 1, got 0"):
        denoise(img, "sure", level=0)
    with pytest.raises(ValueError, match=r"window must be an integer >= 1, got 0"):
        denoise(img, "adaptthr", window=0)
    with pytest.raises(ValueError, match=r"cutoff_cyc_per_px must be a finite number > 0"):
        denoise(img, "lowpass", cutoff_cyc_per_px=0.0)
    with pytest.raises(ValueError, match=r"sigma_psf_px must be a finite number > 0 px"):
        denoise(img, "matched", sigma_psf_px=-1.0)
    with pytest.raises(ValueError, match=r"presegment_dn must be a finite number"):
        denoise(img, "matched", presegment_dn=float("nan"))


# --------------------------------------------------------------------------- psnr
def test_psnr_definition():
    clean = np.zeros((8, 8))
    assert psnr(clean, clean + 1.0) == pytest.approx(20 * math.log10(1023.0))
    assert psnr(clean, clean + 2.0, data_range=255.0) == pytest.approx(
        10 * math.log10(255.0**2 / 4.0)
    )
    assert psnr(clean, clean) == math.inf


def test_psnr_bad_input():
    with pytest.raises(ValueError, match=r"same shape, got \(2, 2\) and \(3, 3\)"):
        psnr(np.zeros((2, 2)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"data_range must be a finite number > 0 DN, got 0"):
        psnr(np.zeros((2, 2)), np.ones((2, 2)), data_range=0)
    with pytest.raises(ValueError, match=r"finite values"):
        psnr(np.zeros((2, 2)), np.full((2, 2), np.nan))


# --------------------------------------------------------------------------- bench
def test_bench_denoise_smoke():
    out = bench_denoise(size=256, repeats=1, seed=1)
    assert set(out["methods_ms"]) == set(DENOISE_METHODS)
    for key in ("pywt_roundtrip_ms", "skimage_bayes_ms", "ratio_adaptthr_vs_pywt"):
        assert out[key] > 0
    assert out["ratio_adaptthr_vs_pywt"] == pytest.approx(
        out["methods_ms"]["adaptthr"] / out["pywt_roundtrip_ms"]
    )

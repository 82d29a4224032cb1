"""process(): method registry, the paper's auto rule, per-star window restoration, bad inputs.

Frames are built here from erf-integrated stamps (tests/_starframes.py) along tracks from
``starbench.sim.track_px``, independent of the renderer, except the one full-frame check.
"""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from _starframes import add_star, add_trail, random_positions, window_centroid

from starbench.processing import (
    DENOISE_METHODS,
    PROCESS_METHODS,
    MotionBlur,
    NoStarsFoundWarning,
    ProcessOptions,
    ProcessResult,
    motion_blur_for,
    process,
    restore,
    restore_windows,
)
from starbench.scenes import Calibration, Camera, Rate, load_scene
from starbench.sim import calibration_for, track_px

F_PX = 54.646e-3 / 15e-6  # Table 1: focal length / pixel pitch
T_S = 0.2
W_PX, H_PX = 360, 300
#: window restoration of a noiseless roll trail with the true local PSF: the window's PSF is
#: the exact track at the predicted anchor (prediction error ~0.1 px -> PSF error ~0.004 px);
#: what is left is the stamps' time sampling (300 steps) and Wiener's small constant
WINDOW_ATOL_PX = 0.1
#: flux of a restored noiseless star in an 11 x 11 box: a = 1e-3 rings beyond the window's
#: interior (trail footprint + 5 px halo), and that light is not composed back (measured
#: 1-3 % on these trails)
FLUX_RTOL = 0.05
#: Wiener noise propagation: the predicted sigma sqrt(mean |W|^2) assumes stationary noise over
#: the whole FFT window, but the pad is tapered and the filter spreads each interior pixel's
#: noise over +-l (a 17 px trail in a ~27 px interior), so the prediction is an upper bound:
#: measured 0.85-0.9 of it; each core holds >= 300 px (std scatter ~4 %)
NOISE_UPPER_RTOL = 0.05
NOISE_LOWER_FRACTION = 0.75
#: blurred trails at 10 deg/s roll are > 1 px from their exposure start (Table 3's point)
BLURRED_MIN_ERR_PX = 1.0
#: restored centroids against the exposure start: the issue's "within 1 px"
RESTORED_MAX_ERR_PX = 1.0


def _roll_frame(n=10, seed=1, flux=2e4, omega=10.0):
    cam = Camera(W_PX, H_PX, F_PX)
    rng = np.random.default_rng(seed)
    xy = random_positions(rng, n, W_PX, H_PX, margin_px=30, min_sep_px=45)
    v0 = cam.unproject(xy[:, 0], xy[:, 1])
    t = (np.arange(300) + 0.5) / 300 * T_S
    tx, ty = track_px(cam, v0, np.deg2rad([0.0, 0.0, omega]), t)
    img = np.zeros((H_PX, W_PX))
    for k in range(n):
        add_trail(img, tx[k], ty[k], flux)
    centres = np.stack([tx.mean(axis=1), ty.mean(axis=1)], axis=1)
    return cam, xy, centres, img


def _blur(cam, omega=10.0):
    return MotionBlur(omega_rad_s=Rate.from_deg_s(omega, "z").omega_rad_s, exposure_s=T_S,
                      focal_length_px=F_PX,
                      principal_point_px=(cam.cx, cam.cy))


def _scene(omega, **kw):
    return load_scene("star1000", width_px=W_PX, height_px=H_PX, omega_deg_s=omega, **kw)


def _process(image, sc, *, method, prepared=None, **options):
    """process() of a frame of scene ``sc``: its camera, true rate and calibration."""
    noise = None if prepared is not None else calibration_for(sc)
    return process(image, sc.camera, sc.rate, method=method, noise=noise,
                   options=ProcessOptions(**options), prepared=prepared)


# ----------------------------------------------------------------------------- registry
def test_process_methods_list_every_method_once():
    assert PROCESS_METHODS[0] == "none" and PROCESS_METHODS[-1] == "auto"
    assert set(PROCESS_METHODS) == {"none", "auto", "wiener", "richardson_lucy", "trail_matched",
                                    "trail_fit",
                                    *DENOISE_METHODS}
    assert len(set(PROCESS_METHODS)) == len(PROCESS_METHODS)


@pytest.mark.parametrize(("omega", "expected", "anchor"),
                         [(1.5, "adaptthr", "mid"), (2.0, "adaptthr", "mid"),
                          (10.0, "wiener", "start")])
def test_auto_is_the_papers_rule(omega, expected, anchor):
    sc = _scene(omega)
    cam, _, _, img = _roll_frame(n=3, omega=omega)
    rng = np.random.default_rng(0)
    noisy = img / sc.gain_e_per_dn + 100.0 + rng.normal(0, 10.0, img.shape)
    res = _process(noisy, sc, method="auto")
    assert isinstance(res, ProcessResult)
    assert res.method == expected and res.truth_anchor == anchor
    assert res.info["requested_method"] == "auto"
    # the dynamic range is the scene's: widen it and 10 deg/s is denoised instead
    wide = sc.replace(dynamic_range_deg_s=20.0)
    assert _process(noisy, wide, method="auto").method == "adaptthr"


# ----------------------------------------------------------------------------- windows
def test_window_restore_recovers_exposure_start_of_roll_trails():
    cam, xy, centres, blurred = _roll_frame()
    blur = _blur(cam)
    res = restore_windows(blurred, blur, centres, balance=1e-3, noise_sigma=0.0)
    assert res.image.dtype == np.float32 and res.image.shape == blurred.shape
    assert len(res.windows) == len(xy)
    for (x, y) in xy:
        cx, cy, flux = window_centroid(res.image, x, y)
        assert abs(cx - x) <= WINDOW_ATOL_PX and abs(cy - y) <= WINDOW_ATOL_PX
        assert flux == pytest.approx(2e4, rel=FLUX_RTOL)
    # the predicted anchors are the exposure-start positions
    d = np.hypot(*(res.windows[["x_anchor_px", "y_anchor_px"]].to_numpy() - xy).T)
    assert d.max() < 0.5
    # and the public restore() gives the same frame through spatial="windows"
    same = restore(blurred, blur, balance=1e-3, noise_sigma=0.0, positions_px=centres)
    np.testing.assert_array_equal(same, res.image)


def test_window_restore_agrees_with_tiled_restore():
    cam, xy, centres, blurred = _roll_frame(n=4, seed=5)
    blur = _blur(cam)
    win = restore(blurred, blur, balance=1e-3, noise_sigma=0.0, positions_px=centres)
    tiles = restore(blurred, blur, balance=1e-3, noise_sigma=0.0, spatial="tiles")
    for x, y in xy:
        a = window_centroid(win, x, y)
        b = window_centroid(tiles, x, y)
        # tiles use the PSF at the tile centre (<= 0.25 px, test_restore), windows the star's
        assert np.hypot(a[0] - b[0], a[1] - b[1]) < 0.3
        assert np.hypot(a[0] - x, a[1] - y) <= np.hypot(b[0] - x, b[1] - y) + 0.02


def test_window_noise_propagation_matches_restored_noise():
    size = 1024
    cam = Camera(size, size, F_PX)
    blur = _blur(cam)
    rng = np.random.default_rng(4)
    sigma = 20.0
    noise = 100.0 + rng.normal(0.0, sigma, (size, size))
    pos = np.array([[100.0, 100.0], [900.0, 150.0], [150.0, 880.0], [880.0, 900.0]])
    res = restore_windows(noise, blur, pos, balance=0.05, noise_sigma=sigma)
    assert len(res.windows) == len(pos)
    for w in res.windows.itertuples():
        y0, y1, x0, x1 = int(w.y0) + 3, int(w.y1) - 3, int(w.x0) + 3, int(w.x1) - 3
        core = res.image[y0:y1, x0:x1]
        assert core.size >= 300
        predicted = res.rms[(y0 + y1) // 2, (x0 + x1) // 2]
        assert NOISE_LOWER_FRACTION * predicted <= np.std(core)
        assert np.std(core) <= (1 + NOISE_UPPER_RTOL) * predicted
        assert w.noise_gain > 1.0  # a small constant amplifies the noise


def test_window_restore_is_fast_and_tiles_are_not_needed_for_speed():
    """Not a timing test: the windows touch only the trails' neighbourhood."""
    cam, _, centres, blurred = _roll_frame()
    res = restore_windows(blurred, _blur(cam), centres, balance=1e-3, noise_sigma=0.0)
    assert res.mask.mean() < 0.5  # most of the frame is left as it was
    outside = ~res.mask
    np.testing.assert_array_equal(res.image[outside], blurred.astype(np.float32)[outside])


# ----------------------------------------------------------------------------- process
def test_process_restored_beats_blurred_on_synthetic_roll_frame():
    sc = _scene(10.0)
    cam, xy, centres, img = _roll_frame(n=8, seed=3, flux=3e4)
    rng = np.random.default_rng(9)
    noisy = img / sc.gain_e_per_dn + 100.0 + rng.normal(0, 15.0, img.shape)
    blurred = _process(noisy, sc, method="none")
    restored = _process(noisy, sc, method="wiener")
    assert restored.truth_anchor == "start" and blurred.truth_anchor == "mid"
    assert {"x_px", "y_px", "flux"} <= set(restored.detections.columns)
    assert {"restore", "detect", "centroid", "total"} <= set(restored.timings_ms)
    assert restored.image.dtype == np.float32
    from starbench.eval import match_stars

    mr = match_stars(xy, restored.detections[["x_px", "y_px"]].to_numpy(), radius_px=3.0)
    assert mr.n_lost == 0 and mr.n_false == 0
    assert mr.mean_abs_sum_px < 0.5 * RESTORED_MAX_ERR_PX
    mb = match_stars(centres, blurred.detections[["x_px", "y_px"]].to_numpy(), radius_px=3.0)
    assert mb.n_found == len(xy)
    err_vs_start = np.abs(blurred.detections[["x_px", "y_px"]].to_numpy()[
        mb.table.detected_index] - xy).sum(axis=1)
    assert err_vs_start.mean() > BLURRED_MIN_ERR_PX


@pytest.mark.parametrize("method", ["none", "adaptthr", "richardson_lucy"])
def test_every_family_returns_a_result(method):
    sc = _scene(10.0)
    _, xy, _, img = _roll_frame(n=4, seed=2, flux=5e4)
    rng = np.random.default_rng(1)
    noisy = img / sc.gain_e_per_dn + 100.0 + rng.normal(0, 10.0, img.shape)
    res = _process(noisy, sc, method=method)
    assert res.method == method
    assert len(res.detections) >= 1
    assert np.all(np.isfinite(res.detections[["x_px", "y_px", "flux"]].to_numpy()))


def test_full_frame_at_10_deg_s_restored_within_a_pixel_of_start():
    """The rendered star1000 field (physical noise): restored error vs start < 1 px."""
    from starbench.sim import apply_noise, render

    sc = load_scene("star1000", omega_deg_s=10.0)
    frame = render(sc, seed=0)
    noisy = apply_noise(frame.clean_e, sc, np.random.default_rng(0))
    res = _process(noisy, sc, method="wiener")
    from starbench.eval import match_stars

    lab = frame.labels
    m = match_stars(lab[["x_start_px", "y_start_px"]].to_numpy(),
                    res.detections[["x_px", "y_px"]].to_numpy(), radius_px=3.0)
    assert m.n_found >= 20
    assert m.mean_abs_sum_px < RESTORED_MAX_ERR_PX
    blur = motion_blur_for(sc.camera, sc.rate)
    assert blur.principal_point_px == (511.5, 511.5)


# ----------------------------------------------------------------------------- bad inputs
def test_bad_inputs_and_empty_frames():
    sc = _scene(10.0)
    img = np.full((H_PX, W_PX), 100.0)
    with pytest.raises(ValueError, match=r"method only takes values from: \['adaptthr'"):
        _process(img, sc, method="deblur")
    bad = img.copy()
    bad[5, 7] = np.nan
    with pytest.raises(ValueError, match=r"image_dn must be finite.*\(row 5, col 7\)"):
        _process(bad, sc, method="none")
    with pytest.raises(ValueError, match="threshold_sigma must be > 0"):
        ProcessOptions(threshold_sigma=-1.0)
    with pytest.raises(ValueError, match=r"restore_spatial only takes values from"):
        ProcessOptions(restore_spatial="polar")
    with pytest.raises(ValueError, match="image_dn must not be empty"):
        _process(np.zeros((0, 0)), sc, method="none")
    rng = np.random.default_rng(0)
    noise = 100.0 + rng.normal(0, 10.0, (H_PX, W_PX))
    for method in ("none", "wiener"):
        with pytest.warns(NoStarsFoundWarning, match="no stars found"):
            res = _process(noise, sc, method=method)
        assert len(res.detections) == 0 and {"x_px", "y_px"} <= set(res.detections.columns)


def test_static_stars_are_not_moved_by_restoration():
    """omega = 0: the window PSF is a delta; restoration must leave positions alone."""
    sc = _scene(0.0)
    rng = np.random.default_rng(6)
    xy = random_positions(rng, 6, W_PX, H_PX, margin_px=20, min_sep_px=30)
    img = np.zeros((H_PX, W_PX))
    for x, y in xy:
        add_star(img, x, y, 2e4)
    noisy = img + 100.0 + rng.normal(0, 10.0, img.shape)
    res = _process(noisy, sc, method="wiener")
    from starbench.eval import match_stars

    m = match_stars(xy, res.detections[["x_px", "y_px"]].to_numpy(), radius_px=2.0)
    assert m.n_lost == 0 and m.n_false == 0 and m.rms_px < 0.1


def test_detection_in_windows_equals_whole_frame_detection():
    """The mosaic detection of restored windows against detect() on the whole frame with the
    smoothed rms infinite outside the windows: the same components with the same values
    (barycentres to float round-off, the mosaic sums j - offset), including windows at the
    frame edges and corners (edge-padded cuts) and overlapping windows (merged cuts)."""
    import pandas as pd

    from starbench.processing import WindowRestore, detect
    from starbench.processing._process import _detect_in_windows
    from starbench.processing.detection._detect import Background

    h, w = 200, 240
    rng = np.random.default_rng(3)
    img = rng.normal(10.0, 1.0, (h, w)).astype(np.float32)
    for x, y in ((0.3, 5.0), (120.0, 0.2), (239.6, 199.5), (60.0, 100.0), (70.0, 104.0),
                 (180.0, 60.0), (5.0, 195.0)):
        add_star(img, x, y, 400.0, sigma_px=1.2)
    boxes = [(0, 14, 0, 12), (0, 10, 110, 131), (188, 200, 228, 240), (92, 110, 50, 66),
             (96, 114, 62, 80), (50, 70, 170, 190), (185, 200, 0, 16)]
    mask = np.zeros((h, w), bool)
    srms = np.full((h, w), np.nan, np.float32)
    rms = np.full((h, w), 1.0, np.float32)
    for y0, y1, x0, x1 in boxes:
        mask[y0:y1, x0:x1] = True
        srms[y0:y1, x0:x1] = rng.uniform(0.3, 0.6)
        rms[y0:y1, x0:x1] = rng.uniform(1.0, 2.0)
    windows = pd.DataFrame([{"x0": x0, "x1": x1, "y0": y0, "y1": y1}
                            for y0, y1, x0, x1 in boxes])
    res = WindowRestore(image=img, rms=rms, smoothed_rms=srms, mask=mask, windows=windows)
    level = np.full((h, w), 10.0, np.float32) + np.linspace(0, 1, w, dtype=np.float32)
    bkg = Background(level=level, rms=rms, global_rms=1.0)
    got = _detect_in_windows(img, res, bkg, threshold_sigma=6.0, filter_sigma_px=1.0,
                             min_area_px=5)
    whole = Background(level=level, rms=rms, global_rms=1.0,
                       smoothed_rms=np.where(mask, srms, np.inf).astype(np.float32))
    want = detect(img, threshold_sigma=6.0, filter_sigma_px=1.0, min_area_px=5,
                  background=whole)
    assert len(want) >= 6  # the stars, the edge and corner ones included
    assert list(got.columns) == list(want.columns)
    pd.testing.assert_frame_equal(got.drop(columns=["x", "y"]), want.drop(columns=["x", "y"]))
    np.testing.assert_allclose(got[["x", "y"]].to_numpy(), want[["x", "y"]].to_numpy(),
                               rtol=0, atol=1e-9)


# ----------------------------------------------------------------------------- structure
def test_prepared_frame_changes_no_result_and_is_checked():
    """process(prepared=...) shares the calibration, background and plain detection pass of
    one frame between methods; each result equals the method run alone."""
    from starbench.eval import make_frame
    from starbench.processing import prepare_frame

    sc = load_scene("star1000", omega_deg_s=10.0)
    noisy = make_frame(sc, 4).noisy_dn
    noise = calibration_for(sc)
    prep = prepare_frame(noisy, noise=noise)
    for method in ("none", "adaptthr", "wiener"):
        alone = process(noisy, sc.camera, sc.rate, method=method, noise=noise)
        shared = process(noisy, sc.camera, sc.rate, method=method, noise=noise, prepared=prep)
        pd.testing.assert_frame_equal(alone.detections, shared.detections)
        np.testing.assert_array_equal(alone.image, shared.image)
    with pytest.raises(ValueError, match="prepared was made from another frame"):
        process(noisy.copy(), sc.camera, sc.rate, method="none", prepared=prep)
    with pytest.raises(ValueError, match="is not the calibration prepared was made with"):
        process(noisy, sc.camera, sc.rate, method="none", noise=Calibration(), prepared=prep)


def test_restore_windows_checks_method_and_needs_positions():
    blurred = np.zeros((64, 64), np.float32)
    blur = _blur(Camera(64, 64, F_PX))
    with pytest.raises(ValueError, match=r"method only takes values from: \['richardson_lucy', "
                                         r"'wiener'\], got 'lucy'"):
        restore_windows(blurred, blur, np.array([[32.0, 32.0]]), "lucy")
    with pytest.raises(ValueError, match="positions_px is required"):
        restore_windows(blurred, blur, None)


def test_caches_can_be_seen_and_cleared_without_changing_results():
    from starbench.processing import cache_info, clear_caches, restore

    rng = np.random.default_rng(0)
    img = rng.normal(100.0, 3.0, (96, 96)).astype(np.float32)
    psf = np.zeros((1, 9), np.float32)
    psf[0] = 1.0 / 9
    first = restore(img, psf, balance=0.05)
    assert cache_info()["deconvolve.otf"]["size"] >= 1
    clear_caches()
    assert all(v["size"] == 0 for v in cache_info().values())
    np.testing.assert_array_equal(restore(img, psf, balance=0.05), first)

"""Hot pixels in the trail methods, and the ideal detector the scorer compares found stars with.

- A hot pixel's dark charge is subtracted by the master dark, its shot noise is not: with the
  gain given, ``hot_pixel_mask`` marks the pixels whose dark shot variance reaches the
  background's, and ``trail_matched`` / ``trail_fit`` give them no weight (on 20 frames of
  1 deg/s about z the unmasked detector put 7 of its 22 false detections on hot pixels).
- ``found_over_ideal``: an ideal detector at the oracle's threshold u sees N(s, 1) for a star
  of oracle SNR s (Kay vol. II, Sec. 4.3), so it finds it with probability Phi(s - u); the
  scorer's ``oracle_ideal`` is checked against a Monte Carlo of that detector.
"""

from __future__ import annotations

import numpy as np
import pytest

#: hot pixels drawn at this many sigma of their own shot noise: each alone a matched-filter
#: excursion well above the ~5.3 sigma threshold of a compact template
HOT_SIGMAS = 6.0
#: Monte Carlo draws of the ideal detector, and the tolerance in its standard errors
MC_DRAWS = 4000
MC_SIGMAS = 5.0


def _hot_frame(seed=1):
    from starbench.scenes import Calibration, load_scene

    scene = load_scene("star1000").replace(omega_deg_s=1.0, axis="z")
    s = scene.sensor
    g = float(scene.gain_e_per_dn)
    h, w = s.height_px, s.width_px
    rng = np.random.default_rng(seed)
    bias, dark_dn, rms_dn = 100.0, 5.0, 1.3
    dark = np.full((h, w), dark_dn)
    # 40 hot pixels of 30,000 e- (~680 DN: shot sigma sqrt(680 / g) = 3.9 DN, 3x the rms)
    iy = rng.integers(40, h - 40, 40)
    ix = rng.integers(40, w - 40, 40)
    dark[iy, ix] += 30000.0 / g
    raw = bias + dark + rng.normal(0.0, rms_dn, (h, w))
    hot_sigma = np.sqrt(30000.0) / g
    raw[iy, ix] += HOT_SIGMAS * hot_sigma  # each an upward fluctuation of its shot noise
    cal = Calibration(dark_dn=(bias + dark).astype(np.float32), pedestal_dn=bias)
    return scene, raw.astype(np.float32), cal, np.column_stack([ix, iy]), g


def test_hot_pixel_mask_marks_the_noisy_pixels():
    from starbench.processing import background_mesh
    from starbench.processing._process import hot_pixel_mask

    scene, raw, cal, hot_xy, g = _hot_frame()
    bkg = background_mesh((raw - cal.dark_dn + cal.pedestal_dn).astype(np.float32))
    m = hot_pixel_mask(cal, g, bkg.rms)
    assert m is not None and m[hot_xy[:, 1], hot_xy[:, 0]].all()
    assert int(m.sum()) == len({tuple(p) for p in hot_xy.tolist()})
    assert hot_pixel_mask(cal, None, bkg.rms) is None  # no gain: no variance to compare
    assert hot_pixel_mask(None, g, bkg.rms) is None


@pytest.mark.parametrize("method", ["trail_matched", "trail_fit"])
def test_hot_pixels_make_no_detections(method, monkeypatch):
    from scipy.spatial import cKDTree

    import starbench.processing.centroids._trail_fit as tfm
    from starbench.processing import ProcessOptions, process
    from starbench.processing import _process as pm

    # the sharp-pixel (cosmic-ray) test off: a hot pixel's fluctuation is sharp too; and the
    # trail fit's own defences (its PSF width test and the lone-detection rule), so that the
    # mask alone is tested
    monkeypatch.setattr(pm, "SHARP_PIXEL_SIGMAS", np.inf)
    monkeypatch.setattr(tfm, "PSF_WIDTH_REJECT_SIGMA", np.inf)
    monkeypatch.setattr(tfm, "SINGLE_PRUNE_MARGIN_SIGMA", np.inf)

    scene, raw, cal, hot_xy, g = _hot_frame()

    def near_hot(gain):
        res = process(raw, scene.camera, scene.rate, method=method, noise=cal,
                      options=ProcessOptions(gain_e_per_dn=gain))
        d = res.detections[["x_px", "y_px"]].to_numpy(float)
        if len(d) == 0:
            return 0, res
        return int((cKDTree(hot_xy).query(d)[0] <= 2.0).sum()), res

    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        n_off, _ = near_hot(None)
        n_on, res = near_hot(g)
    assert n_off >= 20  # unmasked, the hot pixels' fluctuations are detected as stars
    assert n_on == 0
    assert res.info["n_hot_pixels"] == len({tuple(p) for p in hot_xy.tolist()})


def test_oracle_ideal_is_the_ideal_detector():
    from scipy.spatial import cKDTree

    from starbench.eval import make_frame
    from starbench.eval._score import BLEND_RADIUS_PX, SCORED_FRACTION, score
    from starbench.processing import process
    from starbench.scenes import load_scene
    from starbench.sim import calibration_for, field_stars, render

    scene = load_scene("star1000").replace(omega_deg_s=2.0, axis="x")
    frame = render(scene, field_stars(scene), seed=0)
    draw = make_frame(scene, (0, 0, 0), frame=frame)
    res = process(draw.noisy_dn, scene.camera, scene.rate, method="trail_matched",
                  noise=calibration_for(scene))
    sc = score(res, draw, scene)
    lab = frame.labels
    assert {"oracle_threshold", "oracle_snr"} <= set(lab)
    # the scored oracle-detectable stars, less those within the blend radius of a brighter one
    xy = lab[["x_mid_px", "y_mid_px"]].to_numpy(float)
    e = lab["electrons"].to_numpy(float)
    blended = np.zeros(len(lab), bool)
    for i, j in cKDTree(xy).query_pairs(BLEND_RADIUS_PX):
        blended[j if (e[i], -i) > (e[j], -j) else i] = True
    sel = ((lab["in_frame_fraction"].to_numpy() >= SCORED_FRACTION)
           & lab["oracle_detectable"].to_numpy(bool) & ~blended)
    assert sel.sum() == sc["oracle_detectable"] > 5
    s = lab["oracle_snr"].to_numpy(float)[sel]
    u = lab["oracle_threshold"].to_numpy(float)[sel]
    assert np.all(s >= u)
    # Monte Carlo of the ideal detector: its statistic N(s, 1) against u
    rng = np.random.default_rng(7)
    hits = (rng.normal(s, 1.0, (MC_DRAWS, s.size)) >= u).sum(axis=1)
    se = hits.std() / np.sqrt(MC_DRAWS)
    assert abs(hits.mean() - sc["oracle_ideal"]) <= MC_SIGMAS * se + 1e-9
    assert sc["oracle_ideal"] < sc["oracle_detectable"]
    assert sc["found_over_ideal"] == pytest.approx(sc["found_oracle"] / sc["oracle_ideal"])


def _spike_frame(seed=2):
    """Background noise, 30 compact stars (pixel-integrated Gaussian of the camera's PSF) and
    30 cosmic-ray-like hits of 1-2 pixels (40 DN each pixel)."""
    from scipy.special import ndtr

    from starbench.scenes import load_scene

    scene = load_scene("star1000").replace(omega_deg_s=1.0, axis="z")
    s = scene.sensor
    h, w = s.height_px, s.width_px
    sig = float(scene.camera.psf_sigma_px)
    rng = np.random.default_rng(seed)
    img = 100.0 + rng.normal(0.0, 1.3, (h, w))
    stars = rng.uniform(50, min(h, w) - 50, (30, 2))
    for x0, y0 in stars:  # 2,000 DN each: its peak pixel ~300 DN
        c = np.arange(-6, 7)
        px = ndtr((c + 0.5 - (x0 - round(x0))) / sig) - ndtr((c - 0.5 - (x0 - round(x0))) / sig)
        py = ndtr((c + 0.5 - (y0 - round(y0))) / sig) - ndtr((c - 0.5 - (y0 - round(y0))) / sig)
        img[round(y0) - 6:round(y0) + 7, round(x0) - 6:round(x0) + 7] += 2000.0 * np.outer(py, px)
    hits = rng.integers(60, min(h, w) - 60, (30, 2))
    for k, (x, y) in enumerate(hits):
        img[y, x] += 40.0
        if k % 2:
            img[y, x + 1] += 40.0  # a two-pixel track
    return scene, img.astype(np.float32), stars, hits


def test_sharp_pixels_are_cosmic_rays_not_stars():
    from scipy.spatial import cKDTree

    from starbench.processing import background_mesh
    from starbench.processing._process import sharp_pixel_mask

    scene, img, stars, hits = _spike_frame()
    bkg = background_mesh(img)
    m = sharp_pixel_mask(img, bkg.level, bkg.rms, float(scene.gain_e_per_dn),
                         float(scene.camera.psf_sigma_px))
    assert m[hits[:, 1], hits[:, 0]].all()
    yy, xx = np.nonzero(m)
    d_star = cKDTree(stars).query(np.column_stack([xx, yy]))[0]
    assert (d_star > 4).all(), d_star.min()  # no pixel of a star masked


def _sharp_reference(frame, level, rms, gain, psf_sigma_px):
    """The cosmic-ray test in numpy's float32 expressions (whole-array temporaries)."""
    from starbench.processing._process import SHARP_PIXEL_SIGMAS, sharp_pixel_ratio

    r = frame - level
    var = np.square(rms, dtype=np.float32) + np.maximum(r, 0.0) / np.float32(gain)
    h, w = r.shape
    cy, cx = np.divmod(np.flatnonzero(r > 2.0 * np.sqrt(var)), w)
    nb = np.stack([r[np.maximum(cy - 1, 0), cx], r[np.minimum(cy + 1, h - 1), cx],
                   r[cy, np.maximum(cx - 1, 0)], r[cy, np.minimum(cx + 1, w - 1)]])
    med = 0.5 * (nb.sum(axis=0) - nb.max(axis=0) - nb.min(axis=0))
    k = np.float32(sharp_pixel_ratio(psf_sigma_px))
    vc = var[cy, cx]
    flag = (r[cy, cx] - k * med) > np.float32(SHARP_PIXEL_SIGMAS) * np.sqrt(
        vc * (1.0 + k * k / 2.0))
    mask = np.zeros((h, w), bool)
    for y, x in zip(cy[flag], cx[flag], strict=True):
        mask[max(y - 1, 0):y + 2, max(x - 1, 0):x + 2] = True
    return mask


def test_sharp_pixel_mask_matches_its_numpy_expressions():
    """The compiled one-pass test flags exactly the pixels of the numpy expressions (float32
    throughout), on the spike frame and on a star1000 frame with its own cosmic rays."""
    from starbench.eval._frame import make_frame
    from starbench.processing import background_mesh, process
    from starbench.processing._process import sharp_pixel_mask
    from starbench.scenes import load_scene
    from starbench.sim import calibration_for

    scene, img, _, _ = _spike_frame()
    sc = load_scene("star1000").replace(omega_deg_s=5.0, axis="y")
    cal = process(make_frame(sc, (2, 0, 0)).noisy_dn, sc.camera, sc.rate, method="none",
                  noise=calibration_for(sc)).image
    for frame, gain, psf in ((img, float(scene.gain_e_per_dn), float(scene.camera.psf_sigma_px)),
                             (np.asarray(cal, np.float32), float(sc.gain_e_per_dn),
                              float(sc.camera.psf_sigma_px))):
        bkg = background_mesh(frame)
        got = sharp_pixel_mask(frame, bkg.level, bkg.rms, gain, psf)
        want = _sharp_reference(frame, bkg.level, bkg.rms, gain, psf)
        assert want.any()
        assert np.array_equal(got, want), (got.sum(), want.sum())


#: a detection this near a cosmic-ray hit (and not within 2 px of a star) is the hit's: a
#: trail fit started on a one- or two-pixel spike (a model of PSF sigma 1 px cannot fit it)
#: ends up to ~7 px from it
HIT_MATCH_PX = 8.0


@pytest.mark.parametrize("method", ["trail_matched", "trail_fit"])
def test_cosmic_rays_make_no_detections(method, monkeypatch):
    import warnings

    from scipy.spatial import cKDTree

    from starbench.processing import _process as pm
    from starbench.processing import process

    scene, img, stars, hits = _spike_frame()

    def run():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            res = process(img, scene.camera, scene.rate, method=method)
        d = res.detections[["x_px", "y_px"]].to_numpy(float)
        at_star = cKDTree(stars).query(d)[0] <= 2.0
        return (int(((cKDTree(hits).query(d)[0] <= HIT_MATCH_PX) & ~at_star).sum()),
                int(at_star.sum()))

    import starbench.processing.centroids._trail_fit as tfm

    on_hits, on_stars = run()
    assert on_hits == 0 and on_stars == len(stars)
    monkeypatch.setattr(pm, "SHARP_PIXEL_SIGMAS", np.inf)  # the test off
    width_hits, width_stars = run()  # trail_fit: its PSF width and lone tests drop many
    assert width_stars == len(stars)
    monkeypatch.setattr(tfm, "PSF_WIDTH_REJECT_SIGMA", np.inf)  # and those off too
    monkeypatch.setattr(tfm, "SINGLE_PRUNE_MARGIN_SIGMA", np.inf)
    off_hits, off_stars = run()
    assert off_hits >= 20 and off_stars == len(stars)
    if method == "trail_fit":
        assert width_hits <= 0.6 * off_hits, (width_hits, off_hits)

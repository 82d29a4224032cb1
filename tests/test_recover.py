"""The catalogue-guided recovery (processing/centroids/_trail_recover.py,
processing/identification/_guide.py) against references it does not share code with: the
forced test's null distribution on white Gaussian noise (N(0, 1)), its response on trails
drawn with the bound's numpy model (``trail_model`` of processing/centroids/_trail_crlb.py
along eval/_trail_bound.py's ``star_track``) against their own matched-filter SNR, and, on a
simulated frame, the scorer's matching of each recovered detection to the rendered star it
was predicted from.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from starbench.eval._trail_bound import star_track
from starbench.processing import Background, fit_trails, motion_blur_for, trail_model, trail_window
from starbench.processing.centroids._trail_recover import (
    RING_PX,
    guided_trails,
    trail_template_z,
)
from starbench.scenes import Camera, Rate

F_PX = 3643.0
T_S = 0.2
SIGMA_DN = 3.0
LEVEL_DN = 20.0
#: 10 deg/s about x: trails of ~127 px along y on the star1000's focal length
OMEGA = (math.radians(10.0), 0.0, 0.0)
#: z of N(0, 1) over N_NULL near-independent positions: mean within 4 / sqrt(N), sd within
#: 4 / sqrt(2 N) of 1 (4 standard errors)
N_NULL = 300
NULL_MEAN_ATOL = 4.0 / math.sqrt(N_NULL)
NULL_SD_ATOL = 4.0 / math.sqrt(2 * N_NULL)
#: a fit within this many sigma of its covariance (Mahalanobis) of the truth
FIT_TRUTH_SIGMAS = 4.0
#: on a noiseless trail the forced test keeps this share of the known-background SNR at
#: least (module notes of _trail_recover: the background profiled over the model box grown by
#: RING_PX loses (sum g)^2 / (n sum g^2) ~ 6 % of s^2 on a 127 px trail)
PROFILE_SNR_FLOOR = 0.95
#: a template 3 px across the trail from the star sees at most this share of its SNR
#: (exp(-9 / 4) = 0.105 for the Gaussian's autocorrelation at sigma 1 px)
MISPLACED_SNR_CEIL = 0.2


def _camera(size=512):
    return Camera(size, size, F_PX, exposure_s=T_S, psf_sigma_px=1.0)


def _blur(cam):
    return motion_blur_for(cam, Rate(OMEGA), anchor="mid")


def _trail(cam, x, y, shape):
    """The unit-flux trail at mid-exposure (x, y) with the bound's model (module notes)."""
    n = 400
    times = (np.arange(n) + 0.5) / n * T_S
    xs, ys, jac = star_track(cam, x, y, 0.5 * T_S, np.asarray(OMEGA), times)
    rows, cols = trail_window(xs, ys, psf_sigma_px=1.0, shape=shape)
    m = trail_model(xs, ys, psf_sigma_px=1.0, rows=rows, cols=cols,
                    weights=np.full(n, 1.0 / n), jac=jac[:, :, :2])
    out = np.zeros(shape)
    out[np.ix_(rows, cols)] = m.g
    return out


def _background(shape):
    return Background(level=np.full(shape, LEVEL_DN, np.float32),
                      rms=np.full(shape, SIGMA_DN, np.float32), global_rms=SIGMA_DN)


def test_forced_test_is_standard_normal_on_noise():
    cam = _camera()
    shape = (cam.height_px, cam.width_px)
    rng = np.random.default_rng(11)
    img = LEVEL_DN + rng.normal(0.0, SIGMA_DN, shape)
    var = np.full(shape, SIGMA_DN ** 2)
    x = rng.uniform(20, 490, N_NULL)
    y = rng.uniform(80, 430, N_NULL)
    z, _ = trail_template_z(img, var, cam, _blur(cam), x, y)
    assert np.all(np.isfinite(z))
    assert abs(float(z.mean())) < NULL_MEAN_ATOL
    assert abs(float(z.std()) - 1.0) < NULL_SD_ATOL


def test_forced_test_keeps_the_trails_snr_and_falls_off_across():
    cam = _camera()
    shape = (cam.height_px, cam.width_px)
    flux = 400.0
    g = _trail(cam, 255.3, 250.6, shape)
    img = LEVEL_DN + flux * g
    var = np.full(shape, SIGMA_DN ** 2)
    s_known = flux * math.sqrt(float((g * g).sum())) / SIGMA_DN  # background known
    z, f = trail_template_z(img, var, cam, _blur(cam), [255.3, 258.3], [250.6, 250.6])
    assert PROFILE_SNR_FLOOR * s_known <= z[0] <= s_known * (1 + 1e-6)
    assert abs(f[0] / flux - 1.0) < 1e-2  # the least-squares flux, background profiled
    assert z[1] < MISPLACED_SNR_CEIL * s_known
    assert RING_PX > 0


def test_guided_trail_beside_a_bright_one_recovered_and_fitted():
    """A faint trail (SNR ~ 5) 4 px across a bright one (SNR ~ 150) the blind fit reports:
    the forced test on the frame less the bright one's model finds it, and its fit lands
    within 4 sigma of its covariance on the truth; an empty candidate is not reported."""
    cam = _camera()
    shape = (cam.height_px, cam.width_px)
    rng = np.random.default_rng(5)
    bright = (250.2, 256.4, 12000.0)
    faint = (254.2, 251.9, 0.0)
    gb = _trail(cam, *bright[:2], shape)
    gf = _trail(cam, *faint[:2], shape)
    norm = math.sqrt(float((gf * gf).sum())) / SIGMA_DN
    faint = (faint[0], faint[1], 6.0 / norm)
    img = LEVEL_DN + bright[2] * gb + faint[2] * gf + rng.normal(0.0, SIGMA_DN, shape)
    bkg = _background(shape)
    blur = _blur(cam)
    det = pd.DataFrame({"x_mid_px": [bright[0] + 0.3], "y_mid_px": [bright[1] - 0.5],
                        "flux": [bright[2] * 0.9], "snr": [150.0],
                        "trail_length_px": [127.0]})
    fitted = fit_trails(img, cam, blur, det, background=bkg).detections
    cand = pd.DataFrame({"x_mid_px": [faint[0], 400.0], "y_mid_px": [faint[1], 100.0],
                         "tyc_id": ["faint", "empty"]})
    rec, z, joint = guided_trails(img, cam, blur, fitted, cand, background=bkg,
                                  threshold_sigma=3.0)
    assert z[0] > 3.0 and z[1] < 3.0
    assert list(joint.index) == [0]  # the bright trail overlaps the faint one: refitted with it
    assert list(rec["tyc_id"]) == ["faint"]
    e = np.array([rec["x_px"][0] - faint[0], rec["y_px"][0] - faint[1]])
    c = np.array([[rec["cov_xx"][0], rec["cov_xy"][0]], [rec["cov_xy"][0], rec["cov_yy"][0]]])
    assert float(e @ np.linalg.solve(c, e)) < FIT_TRUTH_SIGMAS ** 2


@pytest.fixture(scope="module")
def frame10x():
    """Frame 3 of ``eval limit``'s 10 deg/s about x (star1000, 75 guide stars tested there):
    processed by the trail fit, identified, recovered."""
    from starbench.catalog import star_index_for
    from starbench.eval._frame import make_frame
    from starbench.eval._identify import (
        db_for_scene,
        identify_result,
        random_pointing,
        recover_result,
    )
    from starbench.eval._limit import _prnu
    from starbench.eval._trail_bound import calibrated_noise_dn, labels_with_bounds
    from starbench.processing import ProcessOptions, process
    from starbench.scenes import load_scene
    from starbench.sim import calibration_for, field_stars, processing_rate, render

    base = load_scene("star1000").replace(omega_deg_s=10.0, axis="x")
    index = star_index_for(None)
    ra, dec, roll = random_pointing(0, 3)
    sc = base.replace(ra_deg=ra, dec_deg=dec, roll_deg=roll)
    frame = render(sc, field_stars(sc, index=index), seed=0)
    draw = make_frame(sc, (0, 3, 0), frame=frame)
    labels_with_bounds(sc, frame.labels)
    opts = ProcessOptions(gain_e_per_dn=float(sc.gain_e_per_dn), prnu_frac=_prnu(sc),
                          saturation_dn=calibrated_noise_dn(sc)["saturation"])
    rate, _ = processing_rate(sc, np.random.default_rng(np.random.SeedSequence([0, 3, 3])))
    res = process(draw.noisy_dn, sc.camera, rate, method="trail_fit",
                  noise=calibration_for(sc), options=opts)
    _, idn = identify_result(sc, frame, draw.noisy_dn, db_for_scene(sc), res,
                             return_identification=True)
    assert idn.status == "solved"
    return sc, draw, res, idn, index, recover_result(sc, res, idn, index)


def test_recovered_stars_are_the_predicted_ones(frame10x):
    from starbench.eval._score import score

    sc, draw, res, _, _, rec = frame10x
    before, after = score(res, draw, sc), score(rec, draw, sc)
    info = rec.info["recover"]
    assert info["n_recovered"] >= 3 and info["n_tested"] >= info["n_recovered"]
    # one test a candidate: far below the blind detector's threshold over the frame
    assert 2.5 < info["threshold_sigma"] < float(res.fit_state["threshold_sigma"]) - 1.0
    assert after["found_oracle"] > before["found_oracle"]
    assert after["false"] <= before["false"]
    # each recovered detection of an oracle-detectable star is matched by the scorer (on
    # the truth labels) to the very rendered star whose catalogue entry predicted it (below
    # the oracle's threshold a long trail's fitted position wanders along it by tens of px,
    # the change-point regime of _trail_fit's notes, and may land on another faint star)
    det = rec.detections
    stars = after.stars
    lab = draw.labels
    # (the scorer's per-star table carries its matched detection's position)
    pos = {(float(x), float(y)): str(t) for x, y, t, f in zip(
        stars["x_px"], stars["y_px"], lab["tyc_id"], stars["found"], strict=True) if f}
    detectable = set(lab["tyc_id"].astype(str)[lab["oracle_detectable"].to_numpy(bool)])
    k_rec = [k for k in np.flatnonzero(det["recovered"].to_numpy(bool))
             if str(det["tyc_id"].iloc[k]) in detectable]
    assert len(k_rec) >= 2
    got = [pos.get((float(det["x_px"].iloc[k]), float(det["y_px"].iloc[k]))) for k in k_rec]
    assert got == [str(det["tyc_id"].iloc[k]) for k in k_rec]


def test_unexplained_faint_trail_dropped_bright_one_kept(frame10x):
    """Two made-up detections where no catalogue star is: one at F / sigma = u + 1 (noise
    can put one there) is dropped, one at u + 10 is kept; the catalogue is complete far
    below this frame's reach (``depth_snr`` below u - 2) so the rule applies."""
    import dataclasses

    from starbench.eval._identify import recover_result

    sc, _, res, idn, index, _ = frame10x
    u = float(res.fit_state["threshold_sigma"])
    fake = res.detections.iloc[:2].copy()
    fake[["x_px", "y_px"]] = [[30.0, 500.0], [990.0, 520.0]]
    fake["fit_snr"] = [u + 1.0, u + 10.0]
    res2 = dataclasses.replace(res, detections=pd.concat([res.detections, fake],
                                                         ignore_index=True))
    out = recover_result(sc, res2, idn, index)
    info = out.info["recover"]
    assert info["confirmed"] and info["depth_snr"] < u - 2.0
    xy = out.detections[["x_px", "y_px"]].to_numpy(float)
    assert not np.any(np.all(np.isclose(xy, [30.0, 500.0]), axis=1))
    assert np.any(np.all(np.isclose(xy, [990.0, 520.0]), axis=1))
    assert info["n_unexplained_dropped"] >= 1


def test_recover_stars_checks_its_input(frame10x):
    import dataclasses

    from starbench.processing import recover_stars

    sc, _, res, idn, _, _ = frame10x
    g = pd.DataFrame({"ra_deg": [0.0], "dec_deg": [0.0], "v_mag": [5.0], "tyc_id": ["x"]})
    with pytest.raises(ValueError, match="method='trail_fit'"):
        recover_stars(dataclasses.replace(res, method="trail_matched"), sc.camera, idn, g)
    with pytest.raises(ValueError, match="false_alarms_per_frame must be finite and > 0"):
        recover_stars(res, sc.camera, idn, g, false_alarms_per_frame=0.0)
    with pytest.raises(ValueError, match=r"guide must have the columns .* without \['v_mag'\]"):
        recover_stars(res, sc.camera, idn, g.drop(columns="v_mag"))
    with pytest.raises(ValueError, match="guide_depth_mag must be a finite V magnitude"):
        recover_stars(res, sc.camera, idn, g, guide_depth_mag=float("nan"))
    none = dataclasses.replace(idn, status="no_match")
    out = recover_stars(res, sc.camera, none, g)
    assert out.info["recover"]["skipped"] == "not identified"
    assert len(out.detections) == len(res.detections)


def test_neighbour_light_taken_out_before_the_refit():
    """A bright trail (SNR ~ 100) with a catalogue neighbour 2.5 px across it far below any
    threshold (SNR ~ 3, unreported): on the noiseless frame the blind fit is pulled across
    towards the neighbour; refitted with the neighbour's light at its true flux taken out
    (``guided_trails``' neighbours, no candidate) the pull is gone, and with the flux 1.5 x
    off (a zero point's colour error) at least halved."""
    cam = _camera()
    shape = (cam.height_px, cam.width_px)
    blur = _blur(cam)
    star, nb = (250.3, 256.2), (252.8, 259.0)
    gs, gn = _trail(cam, *star, shape), _trail(cam, *nb, shape)
    f_star = 100.0 / (math.sqrt(float((gs * gs).sum())) / SIGMA_DN)
    f_nb = 3.0 / (math.sqrt(float((gn * gn).sum())) / SIGMA_DN)
    img = LEVEL_DN + f_star * gs + f_nb * gn
    bkg = _background(shape)
    det0 = pd.DataFrame({"x_mid_px": [star[0]], "y_mid_px": [star[1]], "flux": [f_star],
                         "snr": [100.0], "trail_length_px": [127.0]})
    fit = fit_trails(img, cam, blur, det0, background=bkg).detections
    # across the trail (the trail runs along y at rotation about x): the x offset
    pull = float(fit["x_px"][0] - star[0])
    assert abs(pull) > 0.01
    none = pd.DataFrame({"x_mid_px": [], "y_mid_px": []})
    for scale, share in ((1.0, 0.05), (1.5, 0.5)):
        rec, _, joint = guided_trails(img, cam, blur, fit, none, background=bkg,
                                      threshold_sigma=3.0, neighbours=pd.DataFrame(
                                          {"x_px": [nb[0]], "y_px": [nb[1]],
                                           "flux": [scale * f_nb]}))
        assert len(rec) == 0 and list(joint.index) == [0]
        assert abs(float(joint["x_px"][0] - star[0])) < share * abs(pull)


#: the fit's model against the bound's 400-sample erf model, relative to the trail's peak:
#: its time samples one PSF sigma apart (TIME_STEP_SIGMA) leave 0.8 % of the peak at a
#: 127 px trail's two ends (measured), the tabulated profile ~2e-6
MODEL_RTOL = 0.015
#: the batch against the fit's own one-star kernel: the same model, every trail sampled at
#: the longest one's count (4.6e-5 of the peak at the ends here, measured)
BATCH_RTOL = 5e-4


def test_batched_trail_models_match_the_bounds_model():
    """``add_trail_models`` (one batch of tracks, the numba kernel) against the bound's
    numpy ``trail_model`` along ``star_track`` for three trails, one cut by the frame's
    edge."""
    from starbench.processing.centroids._trail_fit import add_trail_models, unit_trail_box

    cam = _camera()
    shape = (cam.height_px, cam.width_px)
    stars = [(250.3, 256.2, 500.0), (100.7, 30.1, 80.0), (400.2, 480.9, 1500.0)]
    ref = sum(f * _trail(cam, x, y, shape) for x, y, f in stars)
    got = add_trail_models(np.zeros(shape), cam, _blur(cam), *np.array(stars).T)
    assert np.max(np.abs(got - ref)) < MODEL_RTOL * float(ref.max())
    one = np.zeros(shape)
    for x, y, f in stars:
        (y0, y1, x0, x1), g = unit_trail_box(cam, _blur(cam), x, y, shape)
        one[y0:y1 + 1, x0:x1 + 1] += f * g
    assert np.max(np.abs(got - one)) < BATCH_RTOL * float(one.max())


#: Gauss-Newton steps from 0.3 px off on a noiseless trail drawn with the bound's model land
#: on its true position within this (px): the two models' difference (MODEL_RTOL of the peak
#: at the trail's ends) moves the optimum by ~1e-3 px
GN_TRUTH_ATOL_PX = 5e-3
#: ... and its flux within this fraction, its background within this (DN)
GN_TRUTH_FLUX_RTOL = 1e-3
GN_TRUTH_BACKGROUND_ATOL_DN = 1e-3


def test_gauss_newton_steps_reach_the_true_trail():
    """``gauss_newton_trails`` from a start 0.3 px across and 0.2 px along a noiseless
    trail (the bound's numpy model, flux and background 10 % and 2 DN off) converges to its
    position, flux and background in three steps; a start at the truth stays there; a start
    3 px off is refused (``gn_ok`` False, the input returned)."""
    from starbench.processing.centroids._trail_fit import GN_MAX_STEP_PX, gauss_newton_trails

    cam = _camera()
    shape = (cam.height_px, cam.width_px)
    blur = _blur(cam)
    x, y, flux = 250.4, 256.7, 5000.0
    img = LEVEL_DN + flux * _trail(cam, x, y, shape)
    var = np.full(shape, SIGMA_DN ** 2)
    rows = pd.DataFrame({"x_px": [x + 0.3, x, x + 3.0], "y_px": [y - 0.2, y, y],
                         "flux": [1.1 * flux, flux, flux],
                         "background": [LEVEL_DN + 2.0, LEVEL_DN, LEVEL_DN]})
    out = [gauss_newton_trails(img, cam, blur, rows.iloc[[k]], variance=var, steps=3)
           for k in range(3)]
    for o in out[:2]:
        r = o.iloc[0]
        assert bool(r["gn_ok"])
        assert abs(float(r["x_px"]) - x) < GN_TRUTH_ATOL_PX
        assert abs(float(r["y_px"]) - y) < GN_TRUTH_ATOL_PX
        assert abs(float(r["flux"]) / flux - 1.0) < GN_TRUTH_FLUX_RTOL
        assert abs(float(r["background"]) - LEVEL_DN) < GN_TRUTH_BACKGROUND_ATOL_DN
    far = out[2].iloc[0]
    assert not bool(far["gn_ok"]) and float(far["gn_step_px"]) > GN_MAX_STEP_PX
    assert float(far["x_px"]) == x + 3.0
    assert list(out[2].index) == [2]  # indexed as the rows given


def test_trail_boxes_hold_the_trails_light():
    """Every pixel where a trail drawn with the bound's model holds 1e-6 of its peak lies in
    ``trail_boxes``' box (at 10 deg/s about x and about z, the frame's edge clipping some)."""
    from starbench.processing.centroids._trail_fit import trail_boxes

    cam = _camera()
    shape = (cam.height_px, cam.width_px)
    pts = [(250.4, 256.7), (12.0, 30.5), (500.2, 480.9), (130.0, 400.0)]
    for omega in (OMEGA, (0.0, 0.0, math.radians(10.0))):
        blur = motion_blur_for(cam, Rate(omega), anchor="mid")
        boxes = trail_boxes(cam, blur, [p[0] for p in pts], [p[1] for p in pts], shape)
        for (x, y), (y0, y1, x0, x1) in zip(pts, boxes, strict=True):
            n = 400
            times = (np.arange(n) + 0.5) / n * T_S
            xs, ys, jac = star_track(cam, x, y, 0.5 * T_S, np.asarray(omega), times)
            rows, cols = trail_window(xs, ys, psf_sigma_px=1.0, shape=shape)
            g = trail_model(xs, ys, psf_sigma_px=1.0, rows=rows, cols=cols,
                            weights=np.full(n, 1.0 / n), jac=jac[:, :, :2]).g
            r, c = np.nonzero(g > 1e-6 * g.max())
            assert rows[r].min() >= y0 and rows[r].max() <= y1
            assert cols[c].min() >= x0 and cols[c].max() <= x1


def test_one_star_a_trail_the_fainter_beside_it_in_a_blend():
    """``_explained``: one reported trail between two catalogue stars 4 px apart (the blind
    fit took both): the brighter is found, the fainter is in the blend; two trails, one at
    each star: both found, no blend; a star near no trail: neither."""
    from starbench.processing.identification._guide import _explained

    gx, gy = np.array([100.0, 103.0, 300.0]), np.array([200.0, 202.6, 50.0])
    vmag = np.array([6.2, 5.6, 7.0])
    d = np.tile([0.0, 1.0], (3, 1))  # trails along y
    half = np.full(3, 6.0)
    one = pd.DataFrame({"x_px": [101.6], "y_px": [201.4], "cov_xx": [0.01], "cov_xy": [0.0],
                        "cov_yy": [0.04]})
    found, blend = _explained(gx, gy, d, half, vmag, one)
    assert found.tolist() == [False, True, False] and blend.tolist() == [True, False, False]
    two = pd.DataFrame({"x_px": [100.1, 103.0], "y_px": [200.2, 202.5],
                        "cov_xx": [0.01, 0.01], "cov_xy": [0.0, 0.0], "cov_yy": [0.04, 0.04]})
    found, blend = _explained(gx, gy, d, half, vmag, two)
    assert found.tolist() == [True, True, False] and not blend.any()


def test_forced_candidate_fitted_below_the_threshold():
    """A candidate marked ``forced`` (a catalogue star in a reported trail's blend) is fitted
    with the trail it overlaps, and reported, at a threshold its forced test misses; both
    land within 4 sigma of their truths."""
    cam = _camera()
    shape = (cam.height_px, cam.width_px)
    rng = np.random.default_rng(8)
    blur = _blur(cam)
    a, b = (250.3, 240.2), (253.1, 247.4)  # 3 px across, 7 px along: one blind trail
    ga, gb = _trail(cam, *a, shape), _trail(cam, *b, shape)
    fa = 60.0 / (math.sqrt(float((ga * ga).sum())) / SIGMA_DN)
    fb = 40.0 / (math.sqrt(float((gb * gb).sum())) / SIGMA_DN)
    img = LEVEL_DN + fa * ga + fb * gb + rng.normal(0.0, SIGMA_DN, shape)
    bkg = _background(shape)
    mid = (0.6 * a[0] + 0.4 * b[0], 0.6 * a[1] + 0.4 * b[1])
    det0 = pd.DataFrame({"x_mid_px": [mid[0]], "y_mid_px": [mid[1]], "flux": [fa + fb],
                         "snr": [70.0], "trail_length_px": [127.0]})
    blend_fit = fit_trails(img, cam, blur, det0, background=bkg).detections
    cand = pd.DataFrame({"x_mid_px": [b[0]], "y_mid_px": [b[1]], "tyc_id": ["b"]})
    _, z, _ = guided_trails(img, cam, blur, blend_fit, cand, background=bkg,
                            threshold_sigma=3.0)
    thr = float(z[0]) + 0.5  # a threshold its test (on the frame less a's fit) misses
    rec, _, _ = guided_trails(img, cam, blur, blend_fit, cand, background=bkg,
                              threshold_sigma=thr)
    assert len(rec) == 0
    rec, _, joint = guided_trails(img, cam, blur, blend_fit, cand.assign(forced=True),
                                  background=bkg, threshold_sigma=thr)
    assert list(rec["tyc_id"]) == ["b"] and list(joint.index) == [0]
    for (x, y), r in ((b, rec.iloc[0]), (a, joint.iloc[0])):
        e = np.array([r["x_px"] - x, r["y_px"] - y])
        c = np.array([[r["cov_xx"], r["cov_xy"]], [r["cov_xy"], r["cov_yy"]]])
        assert float(e @ np.linalg.solve(c, e)) < FIT_TRUTH_SIGMAS ** 2


def test_partner_of_a_rejected_candidate_refitted_with_its_predicted_light():
    """A reported trail fitted with a forced candidate that is then not kept (its free fit
    below the threshold) is refitted with that candidate's light at its predicted flux: it
    lands within 4 sigma of its truth; without a prediction it keeps its blind fit (no row)."""
    cam = _camera()
    shape = (cam.height_px, cam.width_px)
    rng = np.random.default_rng(12)
    blur = _blur(cam)
    a, b = (250.3, 240.2), (251.8, 244.2)  # 1.5 px across, 4 px along
    ga, gb = _trail(cam, *a, shape), _trail(cam, *b, shape)
    fa = 33.0 / (math.sqrt(float((ga * ga).sum())) / SIGMA_DN)
    fb = 4.0 / (math.sqrt(float((gb * gb).sum())) / SIGMA_DN)
    img = LEVEL_DN + fa * ga + fb * gb + rng.normal(0.0, SIGMA_DN, shape)
    bkg = _background(shape)
    det0 = pd.DataFrame({"x_mid_px": [a[0]], "y_mid_px": [a[1]], "flux": [fa + fb],
                         "snr": [33.0], "trail_length_px": [127.0]})
    blind = fit_trails(img, cam, blur, det0, background=bkg).detections
    cand = pd.DataFrame({"x_mid_px": [b[0]], "y_mid_px": [b[1]], "tyc_id": ["b"],
                         "forced": [True]})
    thr = 50.0  # no fit of b reaches it: b is not kept
    rec, _, joint = guided_trails(img, cam, blur, blind, cand.assign(predicted_flux=fb),
                                  background=bkg, threshold_sigma=thr)
    assert len(rec) == 0 and list(joint.index) == [0]
    r = joint.iloc[0]
    e = np.array([r["x_px"] - a[0], r["y_px"] - a[1]])
    c = np.array([[r["cov_xx"], r["cov_xy"]], [r["cov_xy"], r["cov_yy"]]])
    assert float(e @ np.linalg.solve(c, e)) < FIT_TRUTH_SIGMAS ** 2
    flux_sd = float(r["flux"]) / float(r["fit_snr"])
    assert abs(float(r["flux"]) - fa) < FIT_TRUTH_SIGMAS * flux_sd
    rec, _, joint = guided_trails(img, cam, blur, blind, cand, background=bkg,
                                  threshold_sigma=thr)
    assert len(rec) == 0 and 0 not in joint.index


def test_model_variance_and_residual_in_one_pass():
    """``model_variance`` is the noise model's expression (rms^2, squared in the mesh's
    float32, + model / gain + (prnu model)^2, inf where saturated), and with ``image`` also
    gives ``image - model``, to the bit."""
    from starbench.processing.centroids._trail_recover import model_variance

    rng = np.random.default_rng(4)
    shape = (30, 40)
    bkg = Background(level=np.full(shape, LEVEL_DN, np.float32),
                     rms=rng.uniform(1.0, 3.0, shape).astype(np.float32), global_rms=2.0)
    model = np.maximum(rng.normal(50.0, 80.0, shape), -5.0)
    img = (LEVEL_DN + model + rng.normal(0.0, 2.0, shape)).astype(np.float32)
    sat = rng.random(shape) < 0.05
    gain, prnu = 2.5, 0.01
    rms2 = np.square(bkg.rms).astype(np.float64)
    want = rms2 + np.maximum(model, 0.0) * (1.0 / gain) + (prnu * model) ** 2
    want[sat] = np.inf
    var = model_variance(bkg, model, gain, prnu, sat)
    np.testing.assert_allclose(var, want, rtol=1e-15)
    var2, resid = model_variance(bkg, model, gain, prnu, sat, image=img)
    assert np.array_equal(var2, var)
    assert np.array_equal(resid, img - model)

"""The matched-filter trail detector (processing/detection/_trail_detect.py).

References the detector did not write: a brute-force sum and scipy.signal.correlate for the
filter; trails built here from erf-integrated stamps along ``starbench.sim.track_px`` tracks
(tests/_starframes.py), whose optimal SNR ``phi sqrt(sum t^2) / sigma`` is computed from the
test's own trail image; the normal distribution for detection probabilities; a Poisson count
for false alarms on pure white-noise frames.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from _starframes import add_trail
from scipy.signal import correlate
from scipy.stats import norm

from starbench.processing import MotionBlur, process
from starbench.processing.detection._detect import Background
from starbench.processing.detection._trail_detect import (
    FALSE_ALARMS_PER_FRAME,
    detect_trails,
    expected_false_alarms,
    matched_filter,
    threshold_for_false_alarms,
    tile_size_px,
    trail_template,
)
from starbench.scenes import Camera, Rate
from starbench.sim import track_px

F_PX = 54.646e-3 / 15e-6  # Table 1: focal length / pixel pitch
T_S = 0.2
#: the filter against a brute-force sum: float64 FFT round-off on sums of ~1e3 terms
FILTER_ATOL = 1e-9
#: the template (motion_psf's exact track, erf footprint) against the test's trail (300 time
#: samples of erf stamps): their normalised overlap is 1 to this
TEMPLATE_MISMATCH = 0.01
#: sub-pixel position of a noiseless trail's light centre: across the trail the 3x3 quadratic
#: fit of a Gaussian ridge; along it the fit of the rounded triangle of the autocorrelation
CROSS_ATOL_PX = 0.05
ALONG_ATOL_PX = 0.35
#: a detection is the trail's within these of its light centre (noise moves the along-trail
#: maximum of the flat-topped correlation by several px at SNR ~5)
MATCH_CROSS_PX = 2.0
MATCH_ALONG_PX = 20.0


def _blur(omega, axis, shape):
    h, w = shape
    return MotionBlur(omega_rad_s=Rate.from_deg_s(omega, axis).omega_rad_s, exposure_s=T_S,
                      focal_length_px=F_PX,
                      principal_point_px=((w - 1) / 2.0, (h - 1) / 2.0))


def _white_bkg(shape, sigma=1.0):
    return Background(level=np.zeros(shape, np.float32),
                      rms=np.full(shape, sigma, np.float32), global_rms=float(sigma))


def _trail_grid(shape, omega_deg_s, axis_vec, *, dx_px, dy_px, margin_px):
    """Unit-flux trails (sum 1) on a grid: (image, light centres (n, 2), one trail's stamp)."""
    h, w = shape
    cam = Camera(w, h, F_PX)
    xs = np.arange(margin_px, w - margin_px, dx_px)
    ys = np.arange(margin_px, h - margin_px, dy_px)
    xy = np.array([(x, y) for y in ys for x in xs], float)
    v0 = cam.unproject(xy[:, 0], xy[:, 1])
    t = (np.arange(300) + 0.5) / 300 * T_S
    tx, ty = track_px(cam, v0, np.deg2rad(omega_deg_s) * np.asarray(axis_vec, float), t)
    img = np.zeros(shape)
    for k in range(len(xy)):
        add_trail(img, tx[k], ty[k], 1.0)
    one = np.zeros(shape)
    add_trail(one, tx[0], ty[0], 1.0)
    return img, np.stack([tx.mean(axis=1), ty.mean(axis=1)], axis=1), one


def _matches(det, centres, along_axis=1):
    """For each centre, whether a detection lies within the match box (trail along y)."""
    if len(det) == 0:
        return np.zeros(len(centres), bool)
    d = det[["x_px", "y_px"]].to_numpy()
    cross = np.abs(d[None, :, 1 - along_axis] - centres[:, None, 1 - along_axis])
    along = np.abs(d[None, :, along_axis] - centres[:, None, along_axis])
    return np.any((cross <= MATCH_CROSS_PX) & (along <= MATCH_ALONG_PX), axis=1)


# ----------------------------------------------------------------------------- the filter
@pytest.mark.parametrize("omega, axis", [(3.0, "x"), (2.0, (0.6, 0.8, 0.0)), (8.0, "z")])
def test_matched_filter_is_the_correlation_with_the_template(omega, axis):
    rng = np.random.default_rng(3)
    r = rng.normal(size=(48, 61))
    tpl = trail_template(_blur(omega, axis, (400, 400)), 330.0, 90.0, psf_sigma_px=1.0,
                         background_margin_px=2)
    k, (oy, ox) = tpl.kernel, tpl.origin_rc
    c = matched_filter(r, tpl)
    # brute force: C(p) = sum_k K[k] r(p - origin + k), zero outside the frame
    kh, kw = k.shape
    ref = np.zeros_like(r)
    for py in range(r.shape[0]):
        for px in range(r.shape[1]):
            s = 0.0
            for i in range(kh):
                yy = py - oy + i
                if 0 <= yy < r.shape[0]:
                    x0, x1 = px - ox, px - ox + kw
                    lo, hi = max(x0, 0), min(x1, r.shape[1])
                    if lo < hi:
                        s += float(np.dot(k[i, lo - x0:hi - x0], r[yy, lo:hi]))
            ref[py, px] = s
    np.testing.assert_allclose(c, ref, rtol=0, atol=FILTER_ATOL)
    full = correlate(r, k, mode="full", method="direct")
    np.testing.assert_allclose(c, full[kh - 1 - oy: kh - 1 - oy + r.shape[0],
                                       kw - 1 - ox: kw - 1 - ox + r.shape[1]],
                               rtol=0, atol=FILTER_ATOL)


def test_template_matches_an_independently_built_trail():
    shape = (201, 201)
    img, centres, one = _trail_grid(shape, 5.0, (1, 0, 0), dx_px=500, dy_px=500,
                                    margin_px=100)
    tpl = trail_template(_blur(5.0, "x", shape), *centres[0], psf_sigma_px=1.0)
    k = tpl.kernel
    assert abs(k.sum() - 1.0) < 1e-12 and np.all(k >= 0)
    oy, ox = tpl.origin_rc
    # the template placed at the trail's mid-exposure position overlaps the trail fully
    mid_x = centres[0, 0] - tpl.centroid_offset_px[0]
    mid_y = centres[0, 1] - tpl.centroid_offset_px[1]
    py, px = int(round(mid_y)), int(round(mid_x))
    stamp = one[py - oy: py - oy + k.shape[0], px - ox: px - ox + k.shape[1]]
    overlap = float(np.sum(stamp * k) / math.sqrt(np.sum(one**2) * np.sum(k**2)))
    assert overlap > 1.0 - TEMPLATE_MISMATCH
    # a zero-mean template sums to 0 and keeps the kernel's shape
    z = trail_template(_blur(5.0, "x", shape), *centres[0], psf_sigma_px=1.0,
                       background_margin_px=4)
    assert abs(z.kernel.sum()) < 1e-12
    assert z.kernel.shape == (k.shape[0] + 8, k.shape[1] + 8)
    assert z.origin_rc == (oy + 4, ox + 4)


# ----------------------------------------------------------------------------- positions
@pytest.mark.parametrize("omega", [5.0, 10.0])
def test_noiseless_trails_are_found_at_their_light_centres(omega):
    # trails 2 L apart along y: closer, their correlations overlap into one excursion
    shape = (560, 260)
    img, centres, _ = _trail_grid(shape, omega, (1, 0, 0), dx_px=37, dy_px=300,
                                  margin_px=90 if omega > 5 else 60)
    img = 1e4 * img + np.random.default_rng(0).normal(0.0, 1e-3, shape)
    det = detect_trails(img, _blur(omega, "x", shape), psf_sigma_px=1.0,
                        background=_white_bkg(shape, 1.0), background_margin_px=0)
    assert len(det) == len(centres)
    d = det[["x_px", "y_px"]].to_numpy()
    j = np.argmin(np.hypot(*(d[None] - centres[:, None]).transpose(2, 0, 1)), axis=1)
    err = d[j] - centres
    assert np.max(np.abs(err[:, 0])) <= CROSS_ATOL_PX
    assert np.max(np.abs(err[:, 1])) <= ALONG_ATOL_PX
    np.testing.assert_allclose(det["flux"].to_numpy(), 1e4, rtol=0.02)


# ----------------------------------------------------------------------------- detection
def test_detection_probability_follows_the_analytic_snr():
    """Trails of SNR s = phi sqrt(sum t^2) / sigma (t: the test's own unit trail) are found
    with probability P(z > u) = Phi(s - u) (z ~ N(s, 1) at the star): checked at s = u - 1.5,
    u, u + 1.5 over 340 trails each (68 a frame, 5 frames)."""
    shape = (512, 512)
    omega = 5.0
    img, centres, one = _trail_grid(shape, omega, (1, 0, 0), dx_px=24, dy_px=100,
                                    margin_px=60)
    unit_snr = math.sqrt(float(np.sum(one**2)))  # per unit flux, sigma = 1
    u = 4.5
    rng = np.random.default_rng(11)
    blur = _blur(omega, "x", shape)
    for s_offset in (-1.5, 0.0, 1.5):
        phi = (u + s_offset) / unit_snr
        found = []
        zs = []
        for _ in range(5):
            frame = phi * img + rng.normal(size=shape)
            det, z, _ = detect_trails(frame, blur, psf_sigma_px=1.0, threshold_sigma=u,
                                      background=_white_bkg(shape), background_margin_px=0,
                                      return_map=True)
            found.append(_matches(det, centres))
            mid = np.round(centres).astype(int)
            zs.append(z[mid[:, 1], mid[:, 0]])
        found = np.concatenate(found)
        zs = np.concatenate(zs)
        # z at the (rounded) light centre: mean s (less the sub-pixel offset's small loss)
        assert abs(np.mean(zs) - (u + s_offset)) < 0.15
        assert abs(np.std(zs) - 1.0) < 0.12
        p = norm.cdf(s_offset)
        # the maximum over the excursion lies a little above z at the centre, so the
        # detection probability is at or above Phi(s - u): measured +0.05, +0.11, +0.01 at
        # s - u = -1.5, 0, 1.5 (seed 11)
        se = math.sqrt(p * (1 - p) / len(found))
        assert p - 4 * se <= found.mean() <= p + 0.12 + 4 * se, (s_offset, found.mean(), p)


def test_false_alarms_on_pure_noise_match_the_stated_rate():
    """White N(0, 1) frames: the number of detections at the threshold for 5 expected per
    frame is Poisson with that mean (20 frames: 100 +- 10); the default setting's threshold
    gives 0.1 per frame (at most a few in 20 frames)."""
    shape = (512, 512)
    blur = _blur(5.0, "x", shape)
    rng = np.random.default_rng(5)
    n_frames = 20
    counts = []
    counts_default = []
    for _ in range(n_frames):
        frame = rng.normal(size=shape)
        det, z, u = detect_trails(frame, blur, psf_sigma_px=1.0, background=_white_bkg(shape),
                                  false_alarms_per_frame=5.0, return_map=True)
        counts.append(len(det))
        counts_default.append(int((det["snr"] > threshold_for_false_alarms(
            FALSE_ALARMS_PER_FRAME, int(np.isfinite(z).sum()),
            trail_template(blur, 255.5, 255.5, psf_sigma_px=1.0,
                           background_margin_px=16).kernel)).sum()))
    total = sum(counts)
    expected = 5.0 * n_frames
    # Poisson 3.5 sigma, and the Euler-characteristic count is an approximation at u ~ 4
    assert abs(total - expected) <= 3.5 * math.sqrt(expected) + 0.1 * expected, total
    assert sum(counts_default) <= 6  # expected 2; P(>= 7) = 0.005
    tpl = trail_template(blur, 255.5, 255.5, psf_sigma_px=1.0, background_margin_px=16)
    uu = threshold_for_false_alarms(5.0, 1e5, tpl.kernel)
    assert abs(expected_false_alarms(uu, 1e5, tpl.kernel) - 5.0) < 1e-4


def test_roll_tiles_follow_the_spatially_varying_trail():
    shape = (400, 400)
    blur = _blur(10.0, "z", shape)
    assert tile_size_px(blur, shape) < 256  # roll: the template changes over the field
    assert tile_size_px(_blur(5.0, "x", shape), shape) == 256
    img, centres, _ = _trail_grid(shape, 10.0, (0, 0, 1), dx_px=60, dy_px=60, margin_px=30)
    frame = 400.0 * img + np.random.default_rng(2).normal(size=shape)
    det = detect_trails(frame, blur, psf_sigma_px=1.0, background=_white_bkg(shape))
    d = det[["x_px", "y_px"]].to_numpy()
    dist = np.min(np.hypot(*(d[None] - centres[:, None]).transpose(2, 0, 1)), axis=1)
    # roll trails at the field edge are ~13 px long; all but those whose template leaves the
    # frame are found within 1 px
    inner = np.all((centres > 45) & (centres < 355), axis=1)
    assert np.all(dist[inner] < 1.0)


# ----------------------------------------------------------------------------- pipeline
def test_process_matched_on_a_rendered_frame():
    """Every bright (SNR > 10), isolated trail whose template lies in the frame is found (a trail
    overlapping another's along its length merges with it into one excursion, one detection:
    the detector's limit, not tested), and more stars than restoration finds."""
    from starbench.scenes import load_scene
    from starbench.sim import apply_noise, calibration_for, field_stars, render

    sc = load_scene("star1000", omega_deg_s=10.0, axis="x")
    frame = render(sc, field_stars(sc), seed=0)
    noisy = apply_noise(frame.clean_e, sc, np.random.default_rng(1))
    res = process(noisy, sc.camera, sc.rate, method="trail_matched", noise=calibration_for(sc))
    assert res.method == "trail_matched" and res.truth_anchor == "mid"
    assert res.info["threshold_sigma"] > 4.0
    lab = frame.labels
    xy = lab[["x_centroid_px", "y_centroid_px"]].to_numpy()
    length = float(lab["trail_length_px"].max())
    dx = np.abs(xy[:, None, 0] - xy[None, :, 0])
    dy = np.abs(xy[:, None, 1] - xy[None, :, 1])
    # no trail of a star brighter than V 6.5 overlaps
    near = (dx < 6.0) & (dy < length) & (lab["v_mag"].to_numpy() < 6.5)[None, :]
    isolated = near.sum(axis=1) <= 1
    margin = length / 2 + 4 + 16 + 2  # half the trail, the PSF, the background margin
    # V < 5.2: > 13,000 e, SNR > 10 at 10 deg/s (V 5.5-6 trails are at SNR 5-8, found
    # with probability < 1)
    pick = ((lab["v_mag"] < 5.2) & (lab["in_frame_fraction"] >= 0.999) & isolated
            & (xy[:, 1] > margin) & (xy[:, 1] < sc.sensor.height_px - 1 - margin)).to_numpy()
    assert pick.sum() >= 3
    assert _matches(res.detections, xy[pick]).all()
    wiener = process(noisy, sc.camera, sc.rate, method="wiener",
                     noise=calibration_for(sc))
    assert len(res.detections) > len(wiener.detections)


def test_bad_input_is_refused_with_the_rule():
    shape = (64, 64)
    blur = _blur(5.0, "x", shape)
    img = np.zeros(shape)
    with pytest.raises(ValueError, match="threshold_sigma must be > 0"):
        detect_trails(img, blur, psf_sigma_px=1.0, threshold_sigma=-1.0)
    with pytest.raises(ValueError, match="false_alarms_per_frame must be > 0"):
        detect_trails(img, blur, psf_sigma_px=1.0, false_alarms_per_frame=0.0)
    with pytest.raises(ValueError, match="psf_sigma_px must be >= 0 px"):
        trail_template(blur, 1.0, 1.0, psf_sigma_px=float("nan"))


def test_eval_identify_blurred_frames_use_the_trail_detector():
    """Above the dynamic range eval identify feeds identification with the trail detector and
    its tolerances: 10 deg/s about x, where restoration (wiener) identified 0.13 of frames.
    The bench measures the rates (README); here 3 frames, every identified star right. (Under
    the correct-attitude rule of 60 arcsec cross-boresight / 300 arcsec roll, frame 1's
    attitude from the detector's centroids is 336 arcsec off in roll: 2 of 3 correct; the
    trail fit of issue 27 is to close that.)"""
    from starbench.eval._identify import TRAIL_ID_TOLERANCES, id_options, identify_eval

    assert id_options("trail_matched") == TRAIL_ID_TOLERANCES
    assert id_options("wiener") == {} and id_options("none") == {}
    summary, table = identify_eval(frames=3, omega_deg_s=10.0, axis="x", progress=False)
    assert set(table["method_used"]) == {"trail_matched"}
    assert summary["none_rate"] == 0.0 and summary["correct_rate"] >= 2 / 3
    assert np.all(table["misidentified"] == 0)
    assert np.all(table["n_identified"] >= 10)


# ----------------------------------------------------------------------------- the sensor
def _tool(name):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "tools" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


#: the Euler-characteristic count is an approximation at u ~ 4 and one detection per source
#: merges a few noise maxima: the measured count is within this fraction of the stated rate
#: (beyond the Poisson error) on the sensor's own noise
FALSE_ALARM_RTOL = 0.25


@pytest.mark.parametrize("axis", ["x", "z"])
def test_false_alarms_on_star_free_sensor_frames_match_the_stated_rate(axis):
    """The star1000's sensor with no star (sky, dark current with its fixed pattern and hot
    pixels, read noise, quantisation, cosmic rays; dark-calibrated as process does) at
    10 deg/s: at the threshold for 5 false detections a frame, 12 frames give 60 +-
    3.5 sqrt(60) + 25 %; at the default FALSE_ALARMS_PER_FRAME (0.1) none but a few."""
    false_alarms = _tool("trail_false_alarms").false_alarms
    n = 12
    got = false_alarms("star1000", 10.0, axis, n, seed=3, false_alarms_per_frame=5.0)
    expected = 5.0 * n
    total = got["false_per_frame"] * n
    assert abs(total - expected) <= 3.5 * math.sqrt(expected) + FALSE_ALARM_RTOL * expected
    default = false_alarms("star1000", 10.0, axis, n, seed=4)
    # expected 1.2 in 12 frames; P(Poisson(1.2 x 1.25) >= 6) < 0.005
    assert default["false_per_frame"] * n <= 5


def test_a_bright_trail_is_found_once_and_a_shift_in_is_the_shift_out():
    """A trail of SNR ~60 in white noise, built here from erf stamps along the exact track
    (tests/_starframes.py), at two sub-pixel positions: one detection each (no fragment),
    at the track's mid-exposure point (starbench.sim.track_px at T / 2), and the difference
    of the two detections is the shift put in."""
    shape = (300, 200)
    cam = Camera(shape[1], shape[0], F_PX)
    omega = Rate.from_deg_s(8.0, "x").omega_rad_s
    blur = _blur(8.0, "x", shape)
    t = (np.arange(400) + 0.5) / 400 * T_S
    out = []
    rng = np.random.default_rng(8)
    for x0, y0 in ((97.3, 121.6), (97.3 + 0.37, 121.6 - 0.41)):
        v0 = cam.unproject(np.array([x0]), np.array([y0]))
        tx, ty = track_px(cam, v0, omega, t)
        mx, my = track_px(cam, v0, omega, np.array([T_S / 2]))
        img = np.zeros(shape)
        add_trail(img, tx[0], ty[0], 1.0)
        phi = 60.0 / math.sqrt(float(np.sum(img ** 2)))  # SNR = phi sqrt(sum t^2) / sigma
        frame = phi * img + rng.normal(size=shape)
        det = detect_trails(frame, blur, psf_sigma_px=1.0, background=_white_bkg(shape))
        # detections on the trail's light (within 5 px across, its length along): one
        on = det[(np.abs(det["x_px"] - mx[0, 0]) < 5.0) & (np.abs(det["y_px"] - my[0, 0]) < 130)]
        assert len(on) == 1, det[["x_px", "y_px", "snr"]]
        det = on
        d = det.iloc[0]
        assert abs(d["snr"] - 60.0) < 5.0
        # across (x) ~1 / SNR px; along (y) the change-point scale 2 L / SNR^2 ~ 2 px
        assert abs(d["x_px"] - mx[0, 0]) < 0.1 and abs(d["y_px"] - my[0, 0]) < 2.0
        out.append((d["x_px"], d["y_px"], mx[0, 0], my[0, 0]))
    (xa, ya, mxa, mya), (xb, yb, mxb, myb) = out
    assert abs((xb - xa) - (mxb - mxa)) < 0.1
    assert abs((yb - ya) - (myb - mya)) < 3.0


def test_a_trail_whose_background_box_leaves_the_frame_is_still_found():
    """The template's zero-mean box is cut at the frame's edge and refitted on its part
    inside: a trail 6 px from the top edge along x (its box reaches 16 px beyond) is found
    at its mid point; the part of its template inside the frame is tested, not dropped."""
    shape = (200, 300)
    cam = Camera(shape[1], shape[0], F_PX)
    omega = Rate.from_deg_s(5.0, "y").omega_rad_s  # about y: trails along x
    blur = _blur(5.0, "y", shape)
    t = (np.arange(300) + 0.5) / 300 * T_S
    v0 = cam.unproject(np.array([150.2]), np.array([6.4]))
    tx, ty = track_px(cam, v0, omega, t)
    mx, my = track_px(cam, v0, omega, np.array([T_S / 2]))
    img = np.zeros(shape)
    add_trail(img, tx[0], ty[0], 1.0)
    phi = 30.0 / math.sqrt(float(np.sum(img ** 2)))
    frame = phi * img + np.random.default_rng(9).normal(size=shape)
    det, z, _ = detect_trails(frame, blur, psf_sigma_px=1.0, background=_white_bkg(shape),
                              return_map=True)
    assert np.isfinite(z[6, 150])
    near = det[np.hypot(det["x_px"] - mx[0, 0], det["y_px"] - my[0, 0]) < 3.0]
    assert len(near) == 1 and abs(near.iloc[0]["y_px"] - my[0, 0]) < 0.2


def test_two_trails_side_by_side_are_two_detections():
    """Two parallel trails 5 px apart across and 30 px apart along (overlapping over most of
    their 127 px): one excursion of z, two sources (the fainter's z less what the brighter
    predicts there still passes the threshold); a lone bright trail gives one."""
    shape = (400, 200)
    cam = Camera(shape[1], shape[0], F_PX)
    omega = Rate.from_deg_s(10.0, "x").omega_rad_s
    blur = _blur(10.0, "x", shape)
    t = (np.arange(500) + 0.5) / 500 * T_S
    img = np.zeros(shape)
    mids = []
    for (x0, y0), snr in (((100.0, 180.0), 40.0), ((105.0, 210.0), 20.0)):
        v0 = cam.unproject(np.array([x0]), np.array([y0]))
        tx, ty = track_px(cam, v0, omega, t)
        one = np.zeros(shape)
        add_trail(one, tx[0], ty[0], 1.0)
        img += snr / math.sqrt(float(np.sum(one ** 2))) * one
        mids.append(np.ravel(track_px(cam, v0, omega, np.array([T_S / 2]))))
    frame = img + np.random.default_rng(10).normal(size=shape)
    det = detect_trails(frame, blur, psf_sigma_px=1.0, background=_white_bkg(shape))
    assert len(det) == 2
    for m in mids:
        d = np.hypot(det["x_px"] - m[0], det["y_px"] - m[1])
        assert d.min() < 5.0


@pytest.mark.parametrize("omega_deg_s", [(5.0, 0.0, 0.0), (10.0, 0.0, 0.0), (7.0, 7.0, 0.0),
                                         (0.0, 0.0, 10.0), (3.0, 0.0, 5.0)])
def test_rate_grid_snr_loss_below_one_percent(omega_deg_s):
    """The plan's rate grid (grid_rate): a template at the rate off by half a grid step in
    every component (the cell's corners) keeps > 99 % of the matched filter's SNR on the exact
    trail, i.e. their normalised correlation (maximised over the lag, as the peak search
    does; scipy.signal.correlate) exceeds 0.99, at the centre and a corner of the frame."""
    import itertools

    from starbench.processing.detection._trail_detect import (
        BACKGROUND_MARGIN_PX,
        RATE_GRID_END_PX,
        rate_grid_rad_s,
    )

    f_px, shape = 3643.0, (1024, 1024)
    exact = MotionBlur(omega_rad_s=tuple(math.radians(v) for v in omega_deg_s),
                       exposure_s=0.2, focal_length_px=f_px,
                       principal_point_px=(511.5, 511.5), anchor="mid")
    step = rate_grid_rad_s(exact, shape)
    # the roll step holds the end points to RATE_GRID_END_PX at the farthest pixel
    assert 511.5 * math.sqrt(2) * step[2] * 0.2 / 4 == pytest.approx(RATE_GRID_END_PX)
    worst = 1.0
    for x, y in ((511.5, 511.5), (40.0, 980.0)):
        k0 = trail_template(exact, x, y, psf_sigma_px=1.0,
                            background_margin_px=BACKGROUND_MARGIN_PX).kernel
        for signs in itertools.product((-1, 1), repeat=3):
            om = np.asarray(exact.omega_rad_s) + 0.5 * step * np.asarray(signs)
            blur = MotionBlur(omega_rad_s=tuple(om), exposure_s=0.2, focal_length_px=f_px,
                              principal_point_px=(511.5, 511.5), anchor="mid")
            k1 = trail_template(blur, x, y, psf_sigma_px=1.0,
                                background_margin_px=BACKGROUND_MARGIN_PX).kernel
            rho = correlate(k0, k1, mode="full").max() / math.sqrt(
                np.sum(k0 * k0) * np.sum(k1 * k1))
            worst = min(worst, float(rho))
    assert worst > 0.99


#: the compiled loops against numpy: the same operations, but another compiler may order or
#: contract them differently (SIMD, FMA), so a few ulps of float64 and none of the indices
LOOP_RTOL = 1e-12
LOOP_ATOL = 1e-12


def test_compiled_detector_loops_are_the_numpy_expressions():
    """The detector's compiled loops (processing/detection/_trail_kernels.py) against the
    numpy expressions they stand for, on a noise field with NaNs, a frame border and a
    plateau of ties: the summed-area table, the 3x3 maxima and each tile's z / amplitude."""
    from starbench.processing.detection._trail_kernels import maxima_3x3, summed_area, tile_z

    rng = np.random.default_rng(11)
    a = rng.normal(size=(37, 53)).astype(np.float32)
    ref = np.zeros((38, 54))
    np.cumsum(np.cumsum(a, axis=0, dtype=np.float64), axis=1, out=ref[1:, 1:])
    np.testing.assert_allclose(summed_area(a), ref, rtol=LOOP_RTOL, atol=LOOP_ATOL)

    z = rng.normal(size=(40, 50)).astype(np.float32)
    z[5, 7] = np.nan
    z[20:22, 30:32] = 9.0  # a plateau: its first pixel in row-major order is the maximum
    z[0, 10] = 12.0  # on the border: never a maximum (its neighbourhood leaves the map)
    mask = rng.random(z.shape) > 0.2
    for m in (None, mask):
        lo = np.float32(0.5)
        zf = np.where(np.isfinite(z), z, -np.inf).astype(np.float32)
        zp = np.pad(zf, 1, constant_values=-np.inf)
        cand = np.flatnonzero((zf > lo) if m is None else ((zf > lo) & m))
        cy, cx = np.divmod(cand, z.shape[1])
        nb = np.stack([zp[cy + 1 + dy, cx + 1 + dx] for dy in (-1, 0, 1) for dx in (-1, 0, 1)],
                      axis=1)
        keep = (np.all(nb[:, 4:5] >= nb, axis=1) & np.all(np.isfinite(nb), axis=1)
                & ~np.any(nb[:, :4] == nb[:, 4:5], axis=1))
        r, c, n = maxima_3x3(z, lo, np.zeros((1, 1), bool) if m is None else m, m is not None)
        np.testing.assert_array_equal(r, cy[keep])
        np.testing.assert_array_equal(c, cx[keep])
        np.testing.assert_array_equal(n, nb[keep].astype(np.float64))
        if m is None:  # the plateau's first pixel, and none of its other three
            found = set(zip(r.tolist(), c.tolist(), strict=True))
            assert (20, 30) in found
            assert not found & {(20, 31), (21, 30), (21, 31), (0, 10)}

    num = rng.normal(size=(30, 40)).astype(np.float32)
    wvar = rng.uniform(0.5, 2.0, (60, 70)).astype(np.float32)
    ly, lx = rng.integers(0, 60, 30), rng.integers(0, 70, 40)
    den_k = rng.normal(1.0, 0.5, (30, 40))
    ok = rng.random((30, 40)) > 0.1
    for use in (False, True):
        dk = den_k if use else np.full((30, 40), 0.7)
        okk = ok if use else np.ones((30, 40), bool)
        den = wvar[np.ix_(ly, lx)] * dk
        with np.errstate(divide="ignore", invalid="ignore"):
            zr = np.where(okk & (den > 0), num / np.sqrt(den), np.nan)
            fr = np.where(okk & (den > 0), num / den, np.nan)
        zt, ft, z32, f32 = tile_z(num, 0.7, den_k, use, ok, use, wvar, ly, lx)
        np.testing.assert_allclose(zt, zr, rtol=LOOP_RTOL, atol=0.0)  # NaN where numpy has NaN
        np.testing.assert_allclose(ft, fr, rtol=LOOP_RTOL, atol=0.0)
        np.testing.assert_array_equal(z32, zt.astype(np.float32))  # numpy's cast, NaN too
        np.testing.assert_array_equal(f32, ft.astype(np.float32))


def test_whitening_pass_matches_its_numpy_expressions():
    """The detector's compiled whitening gives numpy's float32 values to the bit: the
    residual over the variance (rms^2, or a variance map given) and the inverse variance,
    for float32 and float64 background maps."""
    from starbench.processing.detection._trail_kernels import whiten

    rng = np.random.default_rng(3)
    h, w, py, px = 40, 50, 7, 3
    img = (100.0 + rng.normal(0.0, 5.0, (h, w))).astype(np.float32)
    for dtype in (np.float32, np.float64):
        level = (100.0 + rng.normal(0.0, 0.3, (h, w))).astype(dtype)
        rms = (2.0 + rng.uniform(0.0, 1.0, (h, w))).astype(dtype)
        for var in (None, (rms * rms * 1.3).astype(np.float32)):
            want_var = np.square(rms, dtype=np.float32) if var is None else var
            want = np.zeros((h + 2 * py, w + 2 * px), np.float32)
            inner = want[py:py + h, px:px + w]
            np.subtract(img, level, out=inner, casting="same_kind")
            np.divide(inner, want_var, out=inner)
            got = np.zeros_like(want)
            wvar = whiten(img, level, rms, np.zeros((1, 1), np.float32) if var is None
                          else var, var is not None, got, py, px)
            assert np.array_equal(got, want)
            assert np.array_equal(wvar, 1.0 / want_var)


def test_detection_table_order_is_sort_values_descending():
    """The detector's table order (``_descending``) is pandas' ``sort_values(ascending=False)``
    on the flux, ties and NaNs included (small integer values: many ties)."""
    import pandas as pd

    from starbench.processing.detection._trail_detect import _descending

    rng = np.random.default_rng(5)
    for _ in range(300):
        n = int(rng.integers(0, 30))
        v = rng.integers(0, 5, n).astype(float)
        v[rng.random(n) < 0.2] = np.nan
        want = pd.DataFrame({"f": v, "i": np.arange(n)}).sort_values(
            "f", ascending=False, ignore_index=True)["i"].to_numpy()
        assert np.array_equal(_descending(v), want)

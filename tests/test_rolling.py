"""Rolling-shutter read-out (issue 14): the renderer against closed forms, labels, processing.

Closed forms for a star whose image moves at a constant v px/s, row y open over
[t_row(y), t_row(y) + T] with t_row = tau y (reading down):

- along the read-out (v along +y): the row under the star opens at g(t) = t - tau y(t) = 0
  and closes at g = T; g grows at 1 - v tau, so the star is seen for T / (1 - v tau), leaves
  a trail of v T / (1 - v tau) and deposits Phi T / (1 - v tau); against the read-out
  (v along -y, or reading up) 1 + v tau;
- across the rows (v along x): row y's segment starts v tau y later, so the trail is sheared
  by dx/dy = v tau and each star's light centre moves by v tau (its row - the first row).
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from starbench.catalog import unit_to_radec
from starbench.processing import MotionBlur
from starbench.processing.attitude._rolling_shutter import detection_times_s, directions_at
from starbench.scenes import ConfigError, Rate, load_scene, sensor_from_icrs
from starbench.sim import camera_for, render

# Trail length from the second moment (the tolerance); the track's projection
# speeds the star up by sec^2 of its field angle, < 4e-4 within 70 px of the boresight.
LENGTH_RTOL = 5e-3
# Deposited flux (the tolerance); the renderer's time sampling (0.5 px steps) keeps
# it to ~1e-4.
FLUX_RTOL = 1e-3
# Shear and row-dependent shift (the tolerance); projection effects < 2e-3.
SHEAR_RTOL = 1e-2
# float32 pixels: a zero line time gives the global frame up to rounding.
ZERO_LINE_RTOL = 1e-5

GLOBAL_CASES = {
    "static": {},
    "omega10_x": {"omega_deg_s": 10.0, "axis": "x"},
    "omega10_z": {"omega_deg_s": 10.0, "axis": "z"},
    "omega5_y_pillbox": {"omega_deg_s": 5.0, "axis": "y", "psf_kind": "gauss_pillbox",
                         "defocus_um": 60.0},
}
COMPARED_LABELS = ["ra_deg", "dec_deg", "v_mag", "electrons", "x_start_px", "y_start_px",
                 "x_mid_px", "y_mid_px", "x_end_px", "y_end_px", "x_centroid_px",
                 "y_centroid_px", "trail_length_px", "in_frame_fraction", "peak_e", "peak_snr"]


def _stars_at(scene, xy_px, v_mag=5.0):
    """Catalogue rows for stars that project to the given pixel positions at t = 0."""
    cam = camera_for(scene)
    xy_px = np.asarray(xy_px, dtype=float)
    v = cam.unproject(xy_px[:, 0], xy_px[:, 1])
    ra, dec = unit_to_radec(v @ sensor_from_icrs(scene.pointing))
    return pd.DataFrame({"tyc_id": [f"T-{i}" for i in range(len(ra))], "ra_deg": ra,
                         "dec_deg": dec, "v_mag": np.full(len(ra), v_mag)})


def _moments(img):
    img = np.asarray(img, dtype=np.float64)
    yy, xx = np.indices(img.shape)
    tot = img.sum()
    mx, my = (img * xx).sum() / tot, (img * yy).sum() / tot
    vx = (img * (xx - mx) ** 2).sum() / tot
    vy = (img * (yy - my) ** 2).sum() / tot
    cxy = (img * (xx - mx) * (yy - my)).sum() / tot
    return tot, mx, my, vx, vy, cxy


def _speed_px_s(scene) -> float:
    """Image speed at the boresight: f |omega| (px/s)."""
    return scene.sensor.focal_length_px * math.radians(abs(scene.motion.omega_deg_s))


@pytest.mark.parametrize("case", sorted(GLOBAL_CASES))
def test_global_frames_unchanged(case):
    """``readout = 'global'`` on the rolling scene renders star1000's frame bit for bit (one
    code path on one machine; that star1000's frames stay what they were across CPUs is the
    fixed-set reference's job, tests/test_fixed_reference.py)."""
    frames = []
    for sc in (load_scene("star1000", **GLOBAL_CASES[case]),
               load_scene("star1000_rolling", readout="global", **GLOBAL_CASES[case])):
        fr = render(sc)
        frames.append(fr)
        assert np.all(fr.labels["t_first_s"] == 0.0)
        assert np.all(fr.labels["t_last_s"] == sc.sensor.exposure_s)
    np.testing.assert_array_equal(frames[0].clean_e, frames[1].clean_e)
    np.testing.assert_array_equal(frames[0].labels[COMPARED_LABELS].to_numpy(float),
                                  frames[1].labels[COMPARED_LABELS].to_numpy(float))


@pytest.mark.parametrize(("omega", "direction", "sign"),
                         [(10.0, "down", -1), (10.0, "up", +1), (-10.0, "down", +1),
                          (6.0, "down", -1)])
def test_trail_along_readout_closed_form(omega, direction, sign):
    """Along the read-out the trail is v T / (1 - v tau), against it v T / (1 + v tau)
    (second moment along the trail), and the flux Phi T / (1 -+ v tau)."""
    sc = load_scene("star1000_rolling", omega_deg_s=omega, axis="x",
                    readout_direction=direction, mode="none")
    s = sc.sensor
    v, tau, T = _speed_px_s(sc), s.line_time_s, s.exposure_s
    expect_len = v * T / (1.0 + sign * v * tau)
    # start the star so that its trail is centred on the boresight (+y for omega > 0)
    cam = camera_for(sc)
    y0 = cam.cy - math.copysign(0.5 * expect_len, omega) - math.copysign(
        v * (0.5 * s.readout_span_s - 0.5 * T), omega)
    stars = _stars_at(sc, [[cam.cx, y0]])
    fr = render(sc, stars)
    tot, _, my, _, vy, _ = _moments(fr.clean_e)
    assert abs(my - cam.cy) < 40.0  # the trail lies near the boresight
    length = math.sqrt(12.0 * (vy - s.psf_sigma_px ** 2 - 1.0 / 12.0))
    assert length == pytest.approx(expect_len, rel=LENGTH_RTOL)
    other = v * T / (1.0 - sign * v * tau)
    assert abs(length - other) > 10 * LENGTH_RTOL * expect_len  # tells the two apart
    # flux: Phi T is the global-shutter frame's electrons for the same star
    phi_t = render(sc.replace(readout="global"), stars).labels["electrons"].iloc[0]
    assert tot / phi_t == pytest.approx(1.0 / (1.0 + sign * v * tau), rel=FLUX_RTOL)
    lab = fr.labels.iloc[0]
    assert lab.electrons == pytest.approx(tot, rel=FLUX_RTOL)  # in_frame_fraction ~ 1
    assert lab.trail_length_px == pytest.approx(expect_len, rel=LENGTH_RTOL)
    assert lab.t_last_s - lab.t_first_s == pytest.approx(T / (1.0 + sign * v * tau),
                                                         rel=LENGTH_RTOL)
    # the star's window opens when the row under it does
    assert lab.t_first_s == pytest.approx(float(s.row_start_s(lab.y_start_px)), abs=1e-12)


def test_shear_and_row_shift_across_rows():
    """Across the rows: shear cov(x, y) / var(y) = v tau, and each star's light centre and
    mid-exposure position move by v tau (its row - the first row)."""
    sc = load_scene("star1000_rolling", omega_deg_s=10.0, axis="y", mode="none")
    s = sc.sensor
    cam = camera_for(sc)
    vx = -_speed_px_s(sc)  # rotation about +y moves stars towards -x
    tau = s.line_time_s
    # one star on the boresight's row: its trail is straight along x
    one = _stars_at(sc, [[cam.cx + 64.0, cam.cy]])
    *_, vy, cxy = _moments(render(sc, one).clean_e)
    assert cxy / vy == pytest.approx(vx * tau, rel=SHEAR_RTOL)
    # stars on several rows: light centres (measured in the images) rolling - global
    rows = np.array([100.0, 300.0, 511.5, 700.0, 900.0])
    stars = _stars_at(sc, np.column_stack([np.full(rows.size, cam.cx + 64.0), rows]))
    roll, glob = render(sc, stars), render(sc.replace(readout="global"), stars)
    for k, y in enumerate(rows):
        band = slice(int(y) - 8, int(y) + 9)
        _, mx_r, *_ = _moments(roll.clean_e[band])
        _, mx_g, *_ = _moments(glob.clean_e[band])
        expect = vx * tau * (y - s.first_row)
        assert mx_r - mx_g == pytest.approx(expect, rel=SHEAR_RTOL, abs=0.01)
        lab_r, lab_g = roll.labels.iloc[k], glob.labels.iloc[k]
        assert lab_r.x_mid_px - lab_g.x_mid_px == pytest.approx(expect, rel=SHEAR_RTOL)
        assert lab_r.x_centroid_px == pytest.approx(mx_r, abs=0.01)


def test_zero_line_time_is_the_global_frame():
    sc = load_scene("star1000_rolling", omega_deg_s=10.0, axis="z", line_time_us=0.0)
    roll, glob = render(sc), render(sc.replace(readout="global"))
    peak = float(glob.clean_e.max())
    assert np.max(np.abs(roll.clean_e - glob.clean_e)) <= ZERO_LINE_RTOL * peak
    assert roll.labels["x_start_px"].to_numpy() == pytest.approx(
        glob.labels["x_start_px"].to_numpy(), abs=1e-9)


def test_star1000_rolling_is_star1000_read_row_by_row():
    a, b = load_scene("star1000"), load_scene("star1000_rolling")
    assert (a.sensor.readout, b.sensor.readout) == ("global", "rolling")
    assert b.sensor.line_time_us == a.sensor.line_time_us == 88.0
    assert b.replace(readout="global", name="star1000", notes=a.notes) == a
    # 1024 rows x 88 us: the frame is read in 90 ms
    assert (b.sensor.height_px * b.sensor.line_time_us * 1e-3) == pytest.approx(90.1, abs=0.1)


def test_bad_readout_settings_name_the_key():
    with pytest.raises(ConfigError, match=r"readout must be one of \['global', 'rolling'\]"):
        load_scene("star1000", readout="snapshot")
    with pytest.raises(ConfigError, match=r"line_time_us must be >= 0 us, got -1"):
        load_scene("star1000", line_time_us=-1.0)
    with pytest.raises(ConfigError, match=r"readout_direction must be one of \['down', 'up'\]"):
        load_scene("star1000", readout_direction="left")


def test_mitsuba_renders_rolling_with_the_analytic_windows():
    """renderer='mitsuba' gates each row by its own shutter window in the sensor plugin:
    the star's exposure window, electrons and light centre agree with the analytic
    renderer (the per-star flux and centroid comparison is in test_mitsuba)."""
    mitsuba = pytest.importorskip("starbench.sim.mitsuba")
    try:
        mitsuba.load_mitsuba()
    except ImportError as exc:
        pytest.skip(f"Mitsuba cannot run here: {exc}")
    sc = load_scene("star1000_rolling", omega_deg_s=10.0, axis="x")
    stars = _stars_at(sc, [[500.0, 500.0]])
    la = render(sc, stars).labels.iloc[0]
    try:
        fm = render(sc, stars, renderer="mitsuba")
    except ImportError as exc:
        pytest.skip(f"Mitsuba cannot run here: {exc}")
    lm = fm.labels.iloc[0]
    assert lm.t_first_s == pytest.approx(la.t_first_s) and lm.t_last_s == pytest.approx(la.t_last_s)
    assert la.t_first_s > 0.01  # row 500 opens 44 ms after row 0: the window really moved
    # the physical camera collects cos(theta) of the light (0.99998 this near the axis)
    assert lm.electrons == pytest.approx(la.electrons, rel=1e-3)
    assert fm.clean_e.sum() == pytest.approx(la.electrons, rel=5e-3)


def test_exr_header_has_row_timing(tmp_path):
    from starbench.sim import read_frame, write_frame

    sc = load_scene("star1000_rolling", omega_deg_s=2.0, axis="x", readout_direction="up")
    fr = render(sc, _stars_at(sc, [[500.0, 500.0]]))
    path, _ = write_frame(tmp_path / "f.exr", fr)
    back, _ = read_frame(path)
    rt = back.meta["row_timing"]
    assert rt["readout"] == "rolling" and rt["readout_direction"] == "up"
    assert rt["first_row"] == sc.sensor.height_px - 1
    assert rt["line_time_s"] == pytest.approx(88e-6)
    assert rt["reference_time_s"] == pytest.approx(0.5 * (0.2 + 1023 * 88e-6))
    assert back.labels["t_first_s"].iloc[0] == pytest.approx(fr.labels["t_first_s"].iloc[0])


@pytest.mark.parametrize("anchor", ["start", "mid", "end"])
def test_motion_psf_uses_the_stars_own_window(anchor):
    """The restoration PSF of a star has the rendered trail's length and its anchor at that
    star's own instant (the renderer's labels, computed independently)."""
    sc = load_scene("star1000_rolling", omega_deg_s=10.0, axis="x", mode="none")
    s = sc.sensor
    cam = camera_for(sc)
    lab = render(sc, _stars_at(sc, [[cam.cx + 100.0, 300.0]])).labels.iloc[0]
    blur = MotionBlur(omega_rad_s=Rate.from_deg_s(10.0, "x").omega_rad_s,
                      exposure_s=s.exposure_s,
                      focal_length_px=s.focal_length_px, principal_point_px=(cam.cx, cam.cy),
                      anchor=anchor, line_time_s=s.line_time_s)
    pos = {"start": ("x_start_px", "y_start_px"), "mid": ("x_mid_px", "y_mid_px"),
           "end": ("x_end_px", "y_end_px")}[anchor]
    psf = blur.psf_at(lab[pos[0]], lab[pos[1]])
    assert psf.length_px == pytest.approx(lab.trail_length_px, rel=1e-6)
    frac = {"start": 0.0, "mid": 0.5, "end": 1.0}[anchor]
    assert psf.anchor_time_s == pytest.approx(
        lab.t_first_s + frac * (lab.t_last_s - lab.t_first_s), abs=1e-9)
    assert psf.end_offset_px[1] - psf.start_offset_px[1] == pytest.approx(
        lab.y_end_px - lab.y_start_px, abs=1e-6)


def test_directions_carried_to_the_reference_time():
    """A star seen at its own instant and carried to mid-frame is where the renderer's exact
    track puts it at mid-frame."""
    sc = load_scene("star1000_rolling", omega_deg_s=10.0, axis="y", mode="none")
    cam = camera_for(sc)
    stars = _stars_at(sc, [[300.0, 200.0], [700.0, 800.0]])
    lab = render(sc, stars).labels
    t = detection_times_s(sc.camera, lab["y_start_px"].to_numpy(), "start")
    assert t == pytest.approx(lab["t_first_s"].to_numpy(), abs=1e-12)
    t_ref = sc.sensor.reference_time_s
    carried = directions_at(cam.unproject(lab["x_start_px"], lab["y_start_px"]),
                            sc.motion.omega_rad_s, t, t_ref)
    from starbench.sim.tracks._exact_tracks import star_directions, track_xy

    v0, axis, wmag = star_directions(sc, stars)
    x, y = track_xy(cam, v0, axis, wmag, np.full((2, 1), t_ref))
    direct = cam.unproject(x[:, 0], y[:, 0])
    assert np.max(np.abs(carried - direct)) < 1e-12


def test_readout_is_sweepable():
    from starbench.eval.sweep._grammar import Sweep

    assert Sweep.parse("readout=global,rolling").values == ("global", "rolling")
    lt = Sweep.parse("line_time=0,50,90")
    assert (lt.name, lt.values) == ("line_time_us", (0, 50, 90))
    assert Sweep.parse("line_time_us=0..90:45").values == (0, 45, 90)
    sc = load_scene("star1000").replace(readout="rolling", line_time_us=50)
    assert sc.sensor.line_time_s == pytest.approx(50e-6)


def test_cli_render_rolling(tmp_path, capsys):
    import json

    from starbench.eval.cli import main
    from starbench.sim import read_frame

    out = tmp_path / "f.exr"
    assert main(["render", "--readout", "rolling", "--line-time-us", "90", "--omega", "10",
                 "--axis", "x", "--noise", "none", "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert (summary["readout"], summary["line_time_us"]) == ("rolling", 90.0)
    frame, _ = read_frame(out)
    assert frame.meta["row_timing"]["line_time_s"] == pytest.approx(90e-6)
    # trails along the read-out: longer than the global 127 px by 1 / (1 - v tau)
    v = frame.meta["scene"]["sensor"]["focal_length_mm"] * 1e3 / 15.0 * math.radians(10.0)
    assert summary["median_trail_length_px"] == pytest.approx(
        127.2 / (1.0 - v * 90e-6), rel=0.02)


def test_rolling_aware_restoration_finds_stars_at_their_own_start():
    """Trails along the read-out (about x): restored with each star's own window, the stars
    sit where they were when their rows opened (the labels' start); restored as if the frame
    were global they are lost or misplaced."""
    from starbench.eval._match import match_stars
    from starbench.processing import ProcessOptions, process
    from starbench.sim import apply_noise

    sc = load_scene("star1000_rolling", omega_deg_s=10.0, axis="x", mode="paper",
                    sigma_dn=3.0)
    xy = [[200.0, 250.0], [800.0, 300.0], [300.0, 700.0], [650.0, 650.0], [850.0, 800.0]]
    fr = render(sc, _stars_at(sc, xy, v_mag=5.5))
    noisy = apply_noise(fr.clean_e, sc, np.random.default_rng(1))
    truth = fr.labels[["x_start_px", "y_start_px"]].to_numpy()
    errs = {}
    for aware in (True, False):
        res = process(noisy, sc.camera, sc.rate, method="wiener",
                      options=ProcessOptions(readout_aware=aware))
        assert res.info["readout"] == ("rolling" if aware else "global")
        t = match_stars(truth, res.detections[["x_px", "y_px"]].to_numpy(), radius_px=3.0).table
        errs[aware] = (int(t["found"].sum()), float(t["abs_sum_px"][t["found"]].mean()))
    assert errs[True][0] == len(xy)
    assert errs[True][1] < 0.3  # px, mean |dx| + |dy|
    assert errs[False][0] <= len(xy) - 2  # unaware: the trail is 6 % longer than it assumes


def test_cli_eval_rolling(tmp_path, capsys):
    import json

    from starbench.eval.cli import main

    assert main(["eval", "rolling", "--omega", "5", "--axes", "y", "--runs", "1", "--out",
                 str(tmp_path), "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert (tmp_path / "rolling.png").exists() and (tmp_path / "rolling.csv").exists()
    names = [p["variant"] for p in d["points"]]
    assert names == ["global blurred", "global restored", "rolling blurred",
                     "rolling restored, rolling-aware", "rolling restored, rolling-unaware"]
    for p in d["points"]:
        assert p["n_truth"] > 20
    assert [p["axis"] for p in d["paired"]] == ["y"]
    assert (tmp_path / "rolling_stars.csv").exists()
    assert main(["eval", "rolling", "--axes", "q", "--out", str(tmp_path)]) == 2


def test_pooled_errors_weights_frames_by_found_stars():
    from starbench.eval.paper._rolling import pooled_errors

    rows = pd.DataFrame({"axis": ["x"] * 3, "omega_deg_s": [10.0] * 3, "run": [0, 1, 2],
                         "variant": ["v"] * 3, "readout": ["rolling"] * 3,
                         "readout_aware": [True] * 3, "centroid_err_px": [1.0, 0.4, np.nan],
                         "found": [1, 3, 0], "lost": [4, 2, 5], "false": [0, 1, 2],
                         "n_truth": [5, 5, 5], "attitude_err_arcsec": [10.0, 30.0, np.nan]})
    p = pooled_errors(rows).iloc[0]
    assert p["mean_err_px"] == pytest.approx((1.0 * 1 + 0.4 * 3) / 4)
    assert p["mean_err_ci95_lo_px"] <= p["mean_err_px"] <= p["mean_err_ci95_hi_px"]
    assert (p["stars_found"], p["lost"], p["attitude_median_arcsec"]) == (4, 11 / 3, 20.0)


@pytest.mark.parametrize(("anchor", "columns", "atol_arcsec"),
                         [("start", ("x_start_px", "y_start_px"), 1e-3),
                          ("mid", ("x_centroid_px", "y_centroid_px"), 2.0)])
def test_attitude_at_mid_frame_from_perfect_detections(anchor, columns, atol_arcsec):
    """Detections exactly at the truth, timed by their rows and carried to mid-frame, give the
    true mid-frame attitude; the same detections taken as one global snapshot do not. (The
    light centre is where the star is at the middle of its window only to first order in the
    track's acceleration: on a global-shutter frame the same perfect light centres give
    1.2 arcsec at mid-exposure, this frame 1.4 arcsec at mid-frame.) Scored by the one scorer
    (eval/_score.py), as eval run, table3, fig10 and eval rolling do."""
    from types import SimpleNamespace

    from starbench.eval import SCORED_FRACTION, score

    sc = load_scene("star1000_rolling", omega_deg_s=10.0, axis="x", mode="none")
    fr = render(sc)
    lab = fr.labels[fr.labels["in_frame_fraction"] >= SCORED_FRACTION].reset_index(drop=True)
    fr = type(fr)(fr.clean_e, lab, fr.meta)
    det = pd.DataFrame(lab[list(columns)].to_numpy(), columns=["x_px", "y_px"])
    errs = {}
    for readout in ("rolling", "global"):
        res = SimpleNamespace(truth_anchor=anchor, detections=det, info={"readout": readout},
                              image=np.zeros(fr.clean_e.shape, np.float32), method="none")
        errs[readout] = score(res, fr, sc).metrics["attitude_err_arcsec"]
    assert errs["rolling"] < atol_arcsec
    assert errs["global"] > 100.0


def test_paired_errors_use_stars_found_by_both():
    from starbench.eval.paper._rolling import paired_errors

    a, b = "global restored", "rolling restored, rolling-aware"
    stars = pd.DataFrame({
        "axis": ["x"] * 5, "omega_deg_s": [10.0] * 5, "run": [0, 0, 0, 1, 1],
        "variant": [a, b, a, a, b], "tyc_id": ["s1", "s1", "s2", "s3", "s3"],
        "abs_sum_px": [0.2, 0.4, 9.0, 0.6, 0.5]})
    p = paired_errors(stars).iloc[0]
    assert p["pairs"] == 2  # s2 was found by one variant only
    assert (p["mean_a_px"], p["mean_b_px"]) == pytest.approx((0.4, 0.45))
    assert p["mean_diff_px"] == pytest.approx(0.05)
    assert p["mean_diff_se_px"] == pytest.approx(np.std([0.2, -0.1], ddof=1) / np.sqrt(2))


# Restored-frame reference: start positions against the pinhole track solved in the test
# (scipy's Rotation, t = tau y(t) by fixed point); flux to the 1e-3.
START_ATOL_PX = 0.02


def _window_on_pinhole(cam, tau_s, omega_rad_s, xy0, level_s):
    """Exact (t, x, y) when the row under a star (at pixel xy0 at t = 0, sensor turning at
    omega_rad_s) has been open for level_s: t = level_s + tau y(t), reading down."""
    from scipy.spatial.transform import Rotation

    v0 = cam.unproject(*xy0)
    t = level_s
    for _ in range(60):  # contraction by v tau ~ 0.06 a step
        v = Rotation.from_rotvec(-np.asarray(omega_rad_s) * t).apply(v0)
        x, y = cam.cx + cam.focal_length_px * v[0] / v[2], cam.cy + cam.focal_length_px * v[
            1] / v[2]
        t = level_s + tau_s * y
    return t, x, y


def test_restored_reference_of_a_rolling_frame_is_each_star_at_its_own_start():
    """A perfect restoration of a rolling frame puts each star where it was when its rows
    opened, with the light of its own window Phi (t_last - t_first) (along the read-out about
    Phi T / (1 - v tau)), not where it was at t = 0."""
    from starbench.eval._reference import reference_frames_dn
    from starbench.sim import start_frame_e

    sc = load_scene("star1000_rolling", omega_deg_s=10.0, axis="x", mode="none")
    s = sc.sensor
    cam = camera_for(sc)
    tau, T = s.line_time_s, s.exposure_s
    w = np.asarray(sc.motion.omega_rad_s)
    xy0 = np.array([[300.0, 380.0], [450.0, 450.0], [600.0, 520.0], [750.0, 590.0]])
    stars = _stars_at(sc, xy0)
    fr = render(sc, stars)
    phi_t = render(sc.replace(readout="global"), stars).labels["electrons"].to_numpy()
    ref_e = start_frame_e(sc, fr.labels)
    v = _speed_px_s(sc)
    for k in range(len(xy0)):
        t1, x1, y1 = _window_on_pinhole(cam, tau, w, xy0[k], 0.0)
        t2, *_ = _window_on_pinhole(cam, tau, w, xy0[k], T)
        i, j = int(round(y1)), int(round(x1))
        tot, mx, my, *_ = _moments(ref_e[i - 12:i + 13, j - 12:j + 13])
        assert j - 12 + mx == pytest.approx(x1, abs=START_ATOL_PX)
        assert i - 12 + my == pytest.approx(y1, abs=START_ATOL_PX)
        assert tot / phi_t[k] == pytest.approx((t2 - t1) / T, rel=FLUX_RTOL)
        assert (t2 - t1) / T == pytest.approx(1.0 / (1.0 - v * tau), rel=LENGTH_RTOL)
        assert y1 - xy0[k, 1] > 20.0  # the t = 0 frame would put it 23-35 px higher
    ref = reference_frames_dn(fr, sc, static_e=render(sc.replace(omega_deg_s=0.0),
                                                      stars).clean_e)
    assert np.allclose(ref["start"], ref_e / sc.gain_e_per_dn, atol=1e-3)
    assert np.array_equal(ref["mid"], np.clip(fr.clean_e / sc.gain_e_per_dn, 0,
                                              s.adc_max_dn).astype(np.float32))


def test_restored_reference_of_a_global_frame_is_the_static_frame():
    """On a global shutter the start frame built from the labels is the frame rendered with
    omega = 0 (the reference eval run has always used, which it keeps)."""
    from starbench.sim import field_stars, start_frame_e

    sc = load_scene("star1000", omega_deg_s=10.0, axis="x", mode="none")
    stars = field_stars(sc)
    static = render(sc.replace(omega_deg_s=0.0), stars).clean_e
    built = start_frame_e(sc, render(sc, stars).labels)
    assert float(static.max()) > 1e3
    assert np.allclose(built, static, rtol=0, atol=1e-4 * float(static.max()))


class _ImageSink:
    def __init__(self):
        self.images = {}

    def log_frame(self, *, images, **_):
        self.images.update(images)


def test_eval_run_psnr_of_restored_rolling_frames_uses_the_rolling_start_frame():
    """eval run's restored-frame PSNR on a rolling scene is measured against each star at its
    own start (sim.start_frame_e of the frame's labels), not the t = 0 static frame."""
    from starbench.eval import clean_dn
    from starbench.eval._metrics import psnr
    from starbench.eval.sweep._runner import RunConfig, compute_point
    from starbench.sim import start_frame_e

    cfg = RunConfig(scene="star1000_rolling", sweeps=("omega=10",), axis="x",
                    methods=("wiener",), runs=1)
    params = cfg.points()[0]
    sink = _ImageSink()
    row = compute_point(cfg.to_json(), 0, params, sink=sink)["frames"][0]
    img = np.clip(sink.images["restored/wiener"], 0, None)
    sc = cfg.base_scene().replace(omega_deg_s=10.0)
    fr = render(sc, _stars_for_cfg(sc))
    top = float(sc.sensor.adc_max_dn)
    own = psnr(clean_dn(start_frame_e(sc, fr.labels), sc), np.minimum(img, top),
               data_range=top)
    t0 = psnr(clean_dn(render(sc.replace(omega_deg_s=0.0), _stars_for_cfg(sc)).clean_e, sc),
              np.minimum(img, top), data_range=top)
    assert row["psnr_static_db"] == pytest.approx(own, abs=1e-6)
    assert abs(own - t0) > 0.01


def _stars_for_cfg(sc):
    from starbench.eval.sweep._runner import _stars

    return _stars(sc, None)


def test_process_records_the_rate_it_was_given():
    from starbench.processing import process
    from starbench.sim import apply_noise

    sc = load_scene("star1000_rolling", omega_deg_s=3.0, axis=(0.6, 0.8, 0.0),
                    mode="paper", sigma_dn=3.0)
    noisy = apply_noise(render(sc, _stars_at(sc, [[300.0, 300.0]])).clean_e, sc,
                        np.random.default_rng(0))
    res = process(noisy, sc.camera, sc.rate, method="none")
    assert np.allclose(res.info["omega_rad_s"], math.radians(3.0) * np.array([0.6, 0.8, 0.0]))


def test_runner_attitude_carries_detections_with_the_processing_rate():
    """The row-time correction uses the rate the processing was given: the true rate gives
    the mid-frame attitude from perfect start positions; a zero rate (no correction) does
    not, nor does a rate 5 % off (in proportion). Scored by the one scorer."""
    from types import SimpleNamespace

    from starbench.eval import SCORED_FRACTION, score

    sc = load_scene("star1000_rolling", omega_deg_s=10.0, axis="y", mode="none")
    fr = render(sc)
    lab = fr.labels[fr.labels["in_frame_fraction"] >= SCORED_FRACTION].reset_index(drop=True)
    fr = type(fr)(fr.clean_e, lab, fr.meta)
    det = pd.DataFrame(lab[["x_start_px", "y_start_px"]].to_numpy(), columns=["x_px", "y_px"])
    w = np.asarray(sc.motion.omega_rad_s)
    err = {}
    for k, r in (("true", w), ("zero", 0 * w), ("off5", 1.05 * w)):
        res = SimpleNamespace(truth_anchor="start", detections=det, method="wiener",
                              image=np.zeros(fr.clean_e.shape, np.float32),
                              info={"readout": "rolling", "omega_rad_s": tuple(r)})
        err[k] = score(res, fr, sc).metrics["attitude_err_arcsec"]
    assert err["true"] < 1e-3
    assert err["zero"] > 100.0
    # 5 % of the rate: about 5 % of the zero-rate error
    assert 0.02 * err["zero"] < err["off5"] < 0.1 * err["zero"]


@pytest.mark.parametrize(("omega", "axis"), [(10.0, "y"), (2.0, "y"), (10.0, "x")])
@pytest.mark.parametrize(("anchor", "columns", "atol_arcsec"),
                         [("start", ("x_start_px", "y_start_px"), 1e-3),
                          ("mid", ("x_centroid_px", "y_centroid_px"), 2.0)])
def test_lost_in_space_attitude_at_mid_frame(omega, axis, anchor, columns, atol_arcsec):
    """Lost-in-space identification (eval identify / eval run's id_* columns) of a noiseless
    rolling frame's perfect detections: timed by row and carried to mid-frame, the stars are
    identified and the attitude is the true mid-frame one; with the row timing ignored the
    identification fails (10 deg/s: the pattern is stretched 6 %) or is off by > 1000 arcsec
    (2 deg/s)."""
    from types import SimpleNamespace

    from starbench.eval._identify import sweep_metrics

    sc = load_scene("star1000_rolling", omega_deg_s=omega, axis=axis, mode="none")
    fr = render(sc)
    lab = fr.labels[fr.labels["in_frame_fraction"] >= 0.999].reset_index(drop=True)
    det = pd.DataFrame({"x_px": lab[columns[0]], "y_px": lab[columns[1]],
                        "flux": lab["electrons"]})
    out = {}
    for readout in ("rolling", "global"):
        res = SimpleNamespace(truth_anchor=anchor, detections=det, method="wiener",
                              info={"readout": readout,
                                    "omega_rad_s": tuple(sc.motion.omega_rad_s)})
        out[readout] = sweep_metrics(sc, fr, res, None)
    assert out["rolling"]["id_status"] == "correct"
    assert out["rolling"]["n_identified"] >= 40
    assert out["rolling"]["id_attitude_err_arcsec"] < atol_arcsec
    ignored = out["global"]["id_attitude_err_arcsec"]
    assert out["global"]["id_status"] != "correct" or ignored > 1000.0


@pytest.mark.parametrize(("axis", "direction", "sign"),
                         [("x", "down", -1), ("x", "up", +1), ("y", "down", 0)])
def test_matched_exposure_is_the_rolling_window_at_the_boresight(axis, direction, sign):
    """eval rolling --matched-exposure: the control global frame is exposed T / (1 -+ v tau)
    (v = f omega at the boresight), T when the stars run across the rows."""
    from starbench.eval.paper._rolling import matched_exposure_s

    sc = load_scene("star1000_rolling", omega_deg_s=10.0, axis=axis,
                    readout_direction=direction)
    s = sc.sensor
    v = _speed_px_s(sc)
    assert matched_exposure_s(sc) == pytest.approx(
        s.exposure_s / (1.0 + sign * v * s.line_time_s), rel=1e-5)
    assert matched_exposure_s(sc.replace(readout="global")) == s.exposure_s


def test_paired_ratio_and_its_interval():
    from starbench.eval.paper._rolling import paired_errors

    a, b = "global restored", "rolling restored, rolling-aware"
    rng = np.random.default_rng(3)
    n_runs = 40
    ea = rng.exponential(0.4, (n_runs, 3))
    eb = 0.8 * ea + rng.normal(0, 0.02, ea.shape)
    stars = pd.DataFrame([
        {"axis": "x", "omega_deg_s": 10.0, "run": r, "variant": v, "tyc_id": f"s{k}",
         "abs_sum_px": float(e[r, k])}
        for v, e in ((a, ea), (b, eb)) for r in range(n_runs) for k in range(3)])
    p = paired_errors(stars).iloc[0]
    assert p["ratio_b_a"] == pytest.approx(eb.sum() / ea.sum())
    assert p["ratio_ci95_lo"] < p["ratio_b_a"] < p["ratio_ci95_hi"]
    assert 0.7 < p["ratio_ci95_lo"] and p["ratio_ci95_hi"] < 0.9


def test_rolling_rows_random_attitudes_hold_different_stars():
    """--attitudes random: each run its own pointing (the same for both read-outs), so the
    runs hold different stars; 'fixed' repeats the scene's field."""
    from starbench.eval._identify import random_pointing
    from starbench.eval.paper._rolling import rolling_rows

    rows, stars = rolling_rows(omegas_deg_s=[5.0], axes=["y"], runs=2, progress=False,
                               star_rows=True, attitudes="random")
    ids = [set(stars.loc[stars["run"] == r, "tyc_id"]) for r in (0, 1)]
    assert ids[0] and ids[1] and not ids[0] & ids[1]
    # the same pointing for the global and the rolling frame of a run: shared stars
    r0 = stars[stars["run"] == 0]
    assert set(r0.loc[r0["variant"] == "global blurred", "tyc_id"]) & set(
        r0.loc[r0["variant"] == "rolling blurred", "tyc_id"])
    assert random_pointing(0, 0) != random_pointing(0, 1)
    with pytest.raises(ValueError, match="attitudes only takes values from"):
        rolling_rows(omegas_deg_s=[5.0], attitudes="spin")

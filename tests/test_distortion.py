"""Brown-Conrady lens distortion (scene keys ``distortion_k1/k2/p1/p2``) in the camera, both
renderers, the labels and the attitude step, against references written here.

- The forward model is written out in this file (``_forward``: the OpenCV / Brown 1966
  equations) and the inverse is solved with ``scipy.optimize.least_squares`` on it, not with
  the camera's Newton iteration.
- Pixel-integrated centroids of rendered static stars are measured on the frame and compared
  with this file's forward model of the stars' directions (chosen here with scipy
  rotations), and with the labels.
- The attitude from the distorted positions is solved by Wahba (SVD) with the camera's
  undistortion and with a plain pinhole.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from starbench.catalog import radec_to_unit
from starbench.scenes import UNDISTORT_TOL, BrownConrady, ConfigError, load_scene
from starbench.sim import camera_for, field_stars, render

#: the round trip's tolerance in normalised coordinates (the issue's 1e-10; the camera
#: iterates to UNDISTORT_TOL = 1e-12 on the forward residual, the Jacobian is ~1)
ROUND_TRIP_TOL = 1e-10
#: centroid of a rendered static star vs its distorted label (the brief's 0.02 px); the
#: pixel-integrated Gaussian's centroid is exact to ~exp(-2 pi^2 sigma^2) and the window
#: holds 5 sigma
CENTROID_ATOL_PX = 0.02
#: Mitsuba vs analytic per star (the issue's 0.01 px)
RENDERER_ATOL_PX = 0.01
#: attitude from the truth positions, undistorted (the brief's 0.1 arcsec)
ATTITUDE_ARCSEC = 0.1

# a strong lens: ~12 px of radial distortion at the corner of star1000 (r = 0.199), ~1 px
# tangential
LENS = {"distortion_k1": 0.8, "distortion_k2": -2.0, "distortion_p1": 2e-4,
        "distortion_p2": -3e-4}
COEFS = [(0.0, 0.0, 0.0, 0.0), (0.8, -2.0, 2e-4, -3e-4), (-0.5, 0.0, 0.0, 0.0),
         (0.0, 0.0, 1e-3, 1e-3), (-0.3, 0.9, -5e-4, 2e-4)]


def _forward(x, y, k1, k2, p1, p2):
    """Brown-Conrady on normalised coordinates, written for the test (OpenCV's
    ``projectPoints`` model with k3 = 0)."""
    r2 = x ** 2 + y ** 2
    xd = x * (1 + k1 * r2 + k2 * r2 ** 2) + 2 * p1 * x * y + p2 * (r2 + 2 * x ** 2)
    yd = y * (1 + k1 * r2 + k2 * r2 ** 2) + p1 * (r2 + 2 * y ** 2) + 2 * p2 * x * y
    return xd, yd


def _grid(scene, n=21):
    """Pixel centres across the whole frame, corners included."""
    s = scene.sensor
    xx, yy = np.meshgrid(np.linspace(-0.5, s.width_px - 0.5, n),
                         np.linspace(-0.5, s.height_px - 0.5, n))
    return xx.ravel(), yy.ravel()


@pytest.mark.parametrize("coef", COEFS)
def test_round_trip_over_the_field(coef):
    sc = load_scene("star1000", **dict(zip(("distortion_k1", "distortion_k2", "distortion_p1",
                                             "distortion_p2"), coef, strict=True)))
    cam = camera_for(sc)
    f = cam.focal_length_px
    x, y = _grid(sc)
    v = cam.unproject(x, y)
    assert np.allclose(np.linalg.norm(v, axis=1), 1.0)
    xb, yb = cam.project(v)
    assert np.max(np.hypot(xb - x, yb - y)) / f < ROUND_TRIP_TOL
    # and project then unproject, from directions
    xn, yn = cam.normalised(x, y)
    v2 = cam.unproject(*cam.project(np.stack([xn, yn, np.ones_like(xn)], axis=1)))
    assert np.max(np.linalg.norm(v2 - v, axis=1)) < ROUND_TRIP_TOL


@pytest.mark.parametrize("coef", COEFS[1:])
def test_against_the_forward_model_and_a_numeric_inverse(coef):
    sc = load_scene("star1000", **dict(zip(("distortion_k1", "distortion_k2", "distortion_p1",
                                             "distortion_p2"), coef, strict=True)))
    cam = camera_for(sc)
    s = sc.sensor
    f, cx, cy = s.focal_length_px, (s.width_px - 1) / 2, (s.height_px - 1) / 2
    # directions: scipy rotations of the boresight over the field
    rng = np.random.default_rng(3)
    rot = Rotation.from_rotvec(np.column_stack([rng.uniform(-0.15, 0.15, (40, 2)),
                                                np.zeros(40)]))
    v = rot.apply([0.0, 0.0, 1.0])
    xd, yd = _forward(v[:, 0] / v[:, 2], v[:, 1] / v[:, 2], *coef)
    px, py = cam.project(v)
    assert np.max(np.hypot(px - (cx + f * xd), py - (cy + f * yd))) < 1e-9
    # beyond the range where the polynomial stands for the lens, nothing is imaged
    r_max = sc.sensor.distortion_field_radius
    far = np.array([[1.01 * r_max, 0.0, 1.0], [0.0, -1.01 * r_max, 1.0]])
    assert np.all(np.isnan(cam.project(far)[0]))
    assert np.all(np.isfinite(cam.project(far * [0.99, 0.99, 1.0])[0]))
    # the inverse by a general least-squares solve of the test's forward model
    x, y = _grid(sc, 9)
    xn_cam, yn_cam = cam.normalised(x, y)
    for k in range(len(x)):
        target = np.array([(x[k] - cx) / f, (y[k] - cy) / f])
        sol = least_squares(lambda p, t=target: np.array(_forward(p[0], p[1], *coef)) - t,
                            target, xtol=1e-15, ftol=1e-15, gtol=1e-15)
        assert abs(sol.x[0] - xn_cam[k]) < ROUND_TRIP_TOL
        assert abs(sol.x[1] - yn_cam[k]) < ROUND_TRIP_TOL


def test_closed_forms_and_jacobian():
    # pure radial on the x axis: x_d = x (1 + k1 x^2 + k2 x^4)
    d = BrownConrady(k1=0.3, k2=-0.7)
    xd, yd = d.distort(0.1, 0.0)
    assert xd == pytest.approx(0.1 * (1 + 0.3e-2 - 0.7e-4), rel=1e-15) and yd == 0.0
    # the identity changes nothing, bit for bit
    z = BrownConrady()
    x = np.linspace(-0.2, 0.2, 7)
    assert np.array_equal(z.undistort(x, -x)[0], x)
    # Jacobian against central differences of the test's forward model
    coef = (0.8, -2.0, 2e-4, -3e-4)
    bc = BrownConrady(*coef)
    h = 1e-6
    for px, py in [(0.11, -0.07), (-0.15, 0.13), (0.0, 0.19)]:
        a, b, c, e = bc.jacobian(px, py)
        fx1, fy1 = _forward(px + h, py, *coef)
        fx0, fy0 = _forward(px - h, py, *coef)
        gx1, gy1 = _forward(px, py + h, *coef)
        gx0, gy0 = _forward(px, py - h, *coef)
        num = np.array([(fx1 - fx0), (gx1 - gx0), (fy1 - fy0), (gy1 - gy0)]) / (2 * h)
        assert np.allclose([a, b, c, e], num, atol=1e-8)
    # far outside the one-to-one region the inversion reports NaN, not a wrong point
    bad = BrownConrady(k1=-20.0)
    xu, _ = bad.undistort(np.array([0.5]), np.array([0.0]))
    assert np.isnan(xu[0])
    assert UNDISTORT_TOL <= ROUND_TRIP_TOL


def test_scene_keys_default_and_validation():
    sc = load_scene("star1000")
    assert all(getattr(sc.sensor, k) == 0.0 for k in LENS)
    assert not sc.sensor.has_distortion and camera_for(sc).distortion is None
    sd = load_scene("star1000", **LENS)
    d = camera_for(sd).distortion
    assert (d.k1, d.k2, d.p1, d.p2) == (0.8, -2.0, 2e-4, -3e-4)
    assert d.valid_radius == sd.sensor.distortion_field_radius > 0.199
    with pytest.raises(ConfigError, match="distortion_k1 must be a number"):
        load_scene("star1000", distortion_k1="big")
    with pytest.raises(ConfigError, match="distortion_p2 must be finite"):
        load_scene("star1000", distortion_p2=math.inf)
    # barrel so strong that the map folds over inside the field (r_fold = 1/sqrt(3 x 20))
    with pytest.raises(ConfigError, match="distortion_k1 = -20.0.*one-to-one over the field"):
        load_scene("star1000", distortion_k1=-20.0)
    # the fold just outside the frame's corner (r = 0.199) but inside the 1.25 x cover
    with pytest.raises(ConfigError, match="Jacobian determinant"):
        load_scene("star1000", distortion_k1=-1.0 / (3 * (1.2 * 0.1988) ** 2))
    # the same TOML round trip as any key
    from starbench.scenes import scene_to_toml

    txt = scene_to_toml(sd)
    assert "distortion_k1 = 0.8" in txt


def _tool():
    """tools/distortion_numbers.py: the README's distortion numbers and the helpers they share
    with these tests (one copy: the tool owns them)."""
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "tools" / "distortion_numbers.py"
    spec = importlib.util.spec_from_file_location("distortion_numbers", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


_TOOL = _tool()
_stars_at_directions = _TOOL.stars_at_directions
_window_centroid = _TOOL.window_centroid
_field_directions = _TOOL.field_directions
_moments = _TOOL.moments


def test_rendered_static_stars_land_at_the_distorted_labels():
    sc = load_scene("star1000", **LENS)
    s = sc.sensor
    f, cx, cy = s.focal_length_px, (s.width_px - 1) / 2, (s.height_px - 1) / 2
    v = _field_directions()
    frame = render(sc, _stars_at_directions(sc, v))
    lab = frame.labels
    assert len(lab) == len(v)
    xd, yd = _forward(v[:, 0] / v[:, 2], v[:, 1] / v[:, 2],
                      *(LENS[k] for k in ("distortion_k1", "distortion_k2", "distortion_p1",
                                          "distortion_p2")))
    x_ref, y_ref = cx + f * xd, cy + f * yd
    x_pin, y_pin = cx + f * v[:, 0] / v[:, 2], cy + f * v[:, 1] / v[:, 2]
    for col in ("start", "mid", "end", "centroid"):
        assert np.allclose(lab[f"x_{col}_px"], x_ref, atol=1e-8, rtol=0)
        assert np.allclose(lab[f"y_{col}_px"], y_ref, atol=1e-8, rtol=0)
    for k in range(len(v)):
        xm, ym = _window_centroid(frame.clean_e, x_ref[k], y_ref[k])
        assert math.hypot(xm - x_ref[k], ym - y_ref[k]) < CENTROID_ATOL_PX
        if k > 0:  # off axis the undistorted position is several px away
            assert math.hypot(xm - x_pin[k], ym - y_pin[k]) > 3.0
    # the default scene renders the same stars at the pinhole positions
    plain = render(load_scene("star1000"), _stars_at_directions(sc, v)).labels
    assert np.allclose(plain.x_mid_px, x_pin, atol=1e-8, rtol=0)


@pytest.mark.parametrize("motion", [{"omega_deg_s": 10.0, "axis": "x"},
                                    {"omega_deg_s": 10.0, "axis": "z"}])
def test_moving_star_centroid_is_the_distorted_track_average(motion):
    sc = load_scene("star1000", **LENS, **motion)
    s = sc.sensor
    f, cx, cy = s.focal_length_px, (s.width_px - 1) / 2, (s.height_px - 1) / 2
    v0 = Rotation.from_rotvec([[0.11, 0.1, 0.0], [-0.1, 0.11, 0.0], [0.1, -0.105, 0.0]]).apply(
        [0.0, 0.0, 1.0])
    t = (np.arange(4001) + 0.5) / 4001 * s.exposure_s
    coef = [LENS[k] for k in ("distortion_k1", "distortion_k2", "distortion_p1",
                              "distortion_p2")]
    for k in range(len(v0)):
        frame = render(sc, _stars_at_directions(sc, v0[[k]]))
        lab = frame.labels
        assert lab.in_frame_fraction.iloc[0] > 0.999
        vt = Rotation.from_rotvec(-t[:, None] * sc.motion.omega_rad_s[None, :]).apply(v0[k])
        xd, yd = _forward(vt[:, 0] / vt[:, 2], vt[:, 1] / vt[:, 2], *coef)
        xr, yr = cx + f * xd.mean(), cy + f * yd.mean()
        assert lab.x_centroid_px.iloc[0] == pytest.approx(xr, abs=1e-3)
        assert lab.y_centroid_px.iloc[0] == pytest.approx(yr, abs=1e-3)
        assert lab.x_start_px.iloc[0] == pytest.approx(cx + f * xd[0], abs=0.05)
        xm, ym = _moments(frame.clean_e)
        assert math.hypot(xm - xr, ym - yr) < CENTROID_ATOL_PX


def _wahba(b, r):
    """Sensor-from-ICRS rotation minimising sum |b - A r|^2 (SVD), written for the test."""
    u, _, vt = np.linalg.svd(b.T @ r)
    d = np.sign(np.linalg.det(u) * np.linalg.det(vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt


def test_attitude_recovered_only_when_undistorted():
    from starbench.processing import attitude_error_arcsec, solve_attitude
    from starbench.scenes import attitude_at

    sc = load_scene("star1000", **LENS)
    frame = render(sc, field_stars(sc))
    lab = frame.labels[frame.labels.in_frame_fraction > 0.999]
    assert len(lab) >= 10
    ref = radec_to_unit(lab.ra_deg.to_numpy(), lab.dec_deg.to_numpy())
    truth = attitude_at(sc.pointing, sc.motion, 0.0)
    x, y = lab.x_mid_px.to_numpy(), lab.y_mid_px.to_numpy()
    body = camera_for(sc).unproject(x, y)
    err = attitude_error_arcsec(solve_attitude(body, ref), truth)["total_arcsec"]
    assert err < ATTITUDE_ARCSEC
    # the same by this file's Wahba
    a = _wahba(body, ref)
    ang = Rotation.from_matrix(a @ np.asarray(truth).T).magnitude()
    assert math.degrees(ang) * 3600 < ATTITUDE_ARCSEC
    # a plain pinhole on the distorted positions is far off
    s = sc.sensor
    pin = np.column_stack([x - (s.width_px - 1) / 2, y - (s.height_px - 1) / 2,
                           np.full(len(x), s.focal_length_px)])
    pin /= np.linalg.norm(pin, axis=1, keepdims=True)
    err_pin = attitude_error_arcsec(solve_attitude(pin, ref), truth)["total_arcsec"]
    assert err_pin > 100 * ATTITUDE_ARCSEC


def test_score_and_rolling_paths_undistort():
    """The scorer's attitude (eval/_score.py) and the rolling read-out's directions
    (processing/attitude/_rolling_shutter.py) go through the camera."""
    from starbench.processing import attitude_error_arcsec, solve_attitude
    from starbench.processing.attitude._rolling_shutter import body_at_reference, undistorted_xy
    from starbench.scenes import attitude_at

    sc = load_scene("star1000_rolling", omega_deg_s=2.0, axis="x", **LENS)
    frame = render(sc, field_stars(sc))
    lab = frame.labels[frame.labels.in_frame_fraction > 0.999]
    ref = radec_to_unit(lab.ra_deg.to_numpy(), lab.dec_deg.to_numpy())
    body = body_at_reference(sc.camera, lab.x_start_px.to_numpy(), lab.y_start_px.to_numpy(),
                             anchor="start", omega_rad_s=sc.motion.omega_rad_s)
    t_ref = sc.sensor.reference_time_s
    err = attitude_error_arcsec(solve_attitude(body, ref),
                                attitude_at(sc.pointing, sc.motion, t_ref))["total_arcsec"]
    assert err < ATTITUDE_ARCSEC
    # undistorted_xy: where the ideal pinhole images the same directions
    xy = undistorted_xy(sc.camera, lab[["x_mid_px", "y_mid_px"]].to_numpy())
    v = camera_for(sc).unproject(lab.x_mid_px.to_numpy(), lab.y_mid_px.to_numpy())
    s = sc.sensor
    assert np.allclose(xy[:, 0], (s.width_px - 1) / 2 + s.focal_length_px * v[:, 0] / v[:, 2],
                       atol=1e-7, rtol=0)


def test_barrel_distortion_widens_the_catalogue_query():
    """Barrel distortion shows sky beyond the pinhole's field: every star that lands in the
    frame (from a much wider query) is among field_stars."""
    from starbench.catalog import StarIndex, load_tycho2

    sc = load_scene("star1000", distortion_k1=-2.0)
    wide = StarIndex(load_tycho2()).query(sc.pointing.ra_deg, sc.pointing.dec_deg,
                                          fov_deg=30.0, roll_deg=0.0, mag_limit=sc.mag_limit,
                                          margin_deg=0.0)
    landed = set(render(sc, wide.reset_index(drop=True)).labels.tyc_id)
    got = set(field_stars(sc).tyc_id)
    assert landed <= got
    pinhole = field_stars(load_scene("star1000"), depth_mag=0.0)  # the database's stars, as wide
    pinhole_only = set(render(sc, pinhole).labels.tyc_id)
    assert len(landed) > len(pinhole_only)  # the test sees the wider field


def test_cli_render_distortion(tmp_path, capsys):
    from starbench.eval.cli import main
    from starbench.sim import read_frame

    out = tmp_path / "d.exr"
    rc = main(["render", "--distortion-k1", "0.5", "--distortion-p2", "1e-4", "--noise",
               "none", "--mag-limit", "5", "--out", str(out)])
    assert rc == 0
    back, labels = read_frame(out)
    assert back.meta["scene"]["sensor"]["distortion_k1"] == 0.5
    assert back.meta["scene"]["sensor"]["distortion_p2"] == 1e-4
    capsys.readouterr()
    rc = main(["render", "--distortion-k1", "-40", "--out", str(tmp_path / "bad.exr")])
    assert rc == 2
    assert "one-to-one" in capsys.readouterr().err


try:
    from starbench.sim.mitsuba import load_mitsuba, render_mitsuba

    _mi, _dr, _VARIANT = load_mitsuba()
    _MI_SKIP = None if not _VARIANT.startswith("scalar") else f"Mitsuba variant {_VARIANT}"
except ImportError as exc:
    _MI_SKIP = f"Mitsuba cannot run here: {exc}"


@pytest.mark.skipif(_MI_SKIP is not None, reason=_MI_SKIP or "")
@pytest.mark.parametrize("psf", [{}, {"psf_kind": "pillbox", "defocus_um": 80.0,
                                      "psf_sigma_px": 0.0}])
@pytest.mark.parametrize("motion", [{}, {"omega_deg_s": 10.0, "axis": "x"}])
def test_mitsuba_agrees_with_analytic_per_star(motion, psf):
    """The thin-lens plugin distorts the chief ray as the analytic kernels do: per-star
    centroids within 0.01 px (falloff 'none': both deliver the same electrons)."""
    sc = load_scene("star1000", **LENS, **motion, **psf)
    v = _field_directions()[[1, 3, 6]]
    for k in range(len(v)):
        one = _stars_at_directions(sc, v[[k]])
        fa = render(sc, one)
        fm = render_mitsuba(sc, one, seed=k, falloff="none", samples_per_px=256)
        xa, ya = _moments(fa.clean_e)
        xm, ym = _moments(fm.clean_e)
        assert math.hypot(xm - xa, ym - ya) < RENDERER_ATOL_PX
        assert math.hypot(xm - fm.labels.x_centroid_px.iloc[0],
                          ym - fm.labels.y_centroid_px.iloc[0]) < RENDERER_ATOL_PX
        assert fm.clean_e.sum() == pytest.approx(fa.clean_e.sum(), rel=5e-3)


@pytest.mark.parametrize("renderer", ["analytic", "mitsuba"])
def test_sky_beyond_the_polynomial_range_is_not_folded_in(renderer):
    """k1 = -2: the polynomial folds a star 31 deg off axis (r = 0.6) back to r_d = 0.168,
    inside the frame's corner; the lens model's range (valid_radius, 0.29 here) keeps it out,
    while a star inside the range is imaged."""
    if renderer == "mitsuba" and _MI_SKIP is not None:
        pytest.skip(_MI_SKIP)
    sc = load_scene("star1000", distortion_k1=-2.0)
    r = 0.6 / math.sqrt(2.0)
    xd, _ = _forward(r, r, -2.0, 0.0, 0.0, 0.0)
    assert abs(xd) * sc.sensor.focal_length_px < 511  # the fold would land in the frame
    v = np.array([[r, r, 1.0], [0.1, 0.1, 1.0]])
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    frame = render(sc, _stars_at_directions(sc, v), renderer=renderer)
    assert list(frame.labels.tyc_id) == ["T-1"]
    xm, ym = _moments(frame.clean_e)
    assert math.hypot(xm - frame.labels.x_mid_px.iloc[0], ym - frame.labels.y_mid_px.iloc[0]) < 0.05

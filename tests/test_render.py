"""The analytic renderer against analytic results and astropy's TAN projection."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from astropy.wcs import WCS

from starbench.catalog import unit_to_radec
from starbench.scenes import load_scene, sensor_from_icrs
from starbench.sim import camera_for, pillbox_table, render

# Flux: the Gaussian window drops < 6e-7 of a star's flux; the issue asks for 1e-4.
FLUX_RTOL = 1e-4
# Centroids: discretisation of the time integral and float32 pixels; the issue asks 1e-3 px.
CENTROID_ATOL_PX = 1e-3
# TAN cross-check: two implementations of the same gnomonic projection in float64.
TAN_ATOL_PX = 1e-6
# Trail length at the boresight: f tan(omega T) / pitch = 127.2 px +- 0.1 px (issue).
TRAIL_ATOL_PX = 0.1


def _stars_at(scene, xy_px, v_mag=5.0):
    """Catalogue rows for stars that project to the given pixel positions at t = 0."""
    cam = camera_for(scene)
    v = cam.unproject(np.asarray(xy_px)[:, 0], np.asarray(xy_px)[:, 1])
    u = v @ sensor_from_icrs(scene.pointing)  # sensor -> ICRS
    ra, dec = unit_to_radec(u)
    return pd.DataFrame({"tyc_id": [f"T-{i}" for i in range(len(ra))], "ra_deg": ra,
                         "dec_deg": dec, "v_mag": np.full(len(ra), v_mag)})


def _window_centroid(img, x, y, half):
    i0, j0 = int(round(y)) - half, int(round(x)) - half
    w = img[i0:i0 + 2 * half + 1, j0:j0 + 2 * half + 1].astype(np.float64)
    yy, xx = np.mgrid[i0:i0 + 2 * half + 1, j0:j0 + 2 * half + 1]
    return (w * xx).sum() / w.sum(), (w * yy).sum() / w.sum(), w.sum()


@pytest.mark.parametrize("kind", ["gaussian", "pillbox", "gauss_pillbox"])
def test_static_flux_and_centroid(kind):
    sc = load_scene("star1000", psf_kind=kind, defocus_um=60.0 if kind != "gaussian" else 0.0)
    if kind == "gaussian":
        pos = np.array([[300.3, 400.71], [700.5, 200.5], [511.5, 511.5], [100.02, 900.98]])
    else:
        # A sharp-edged disk's pixel-sum centroid is biased at general sub-pixel phases (the
        # physical S-curve); it is exact by symmetry at pixel centres and corners.
        pos = np.array([[300.0, 400.0], [700.5, 200.5], [511.5, 511.0]])
    f = render(sc, _stars_at(sc, pos))
    lab = f.labels
    assert np.allclose(lab[["x_start_px", "y_start_px"]], pos, atol=1e-9)
    np.testing.assert_allclose(lab.in_frame_fraction, 1.0, rtol=FLUX_RTOL)
    assert f.clean_e.sum() == pytest.approx(lab.electrons.sum(), rel=FLUX_RTOL)
    for (x, y), e in zip(pos, lab.electrons, strict=True):
        cx, cy, tot = _window_centroid(f.clean_e, x, y, 12)
        assert tot == pytest.approx(e, rel=FLUX_RTOL)
        assert abs(cx - x) < CENTROID_ATOL_PX and abs(cy - y) < CENTROID_ATOL_PX


def test_boresight_trail_length_and_offaxis_stretch():
    sc = load_scene("star1000", omega_deg_s=10.0, axis="x")
    cam = camera_for(sc)
    f = render(sc, _stars_at(sc, np.array([[cam.cx, cam.cy], [cam.cx, cam.cy + 200]])))
    lab = f.labels
    expect = sc.sensor.focal_length_px * math.tan(math.radians(10.0) * 0.2)
    assert expect == pytest.approx(127.2, abs=0.05)
    d0 = math.hypot(lab.x_end_px[0] - lab.x_start_px[0], lab.y_end_px[0] - lab.y_start_px[0])
    assert d0 == pytest.approx(expect, abs=TRAIL_ATOL_PX)
    assert lab.trail_length_px[0] == pytest.approx(expect, abs=TRAIL_ATOL_PX)
    # Off axis along the motion the trail is longer: y(t) = f tan(atan(y0 / f) + omega t).
    fpx = sc.sensor.focal_length_px
    th0 = math.atan(200.0 / fpx)
    longer = fpx * (math.tan(th0 + math.radians(10.0) * 0.2) - math.tan(th0))
    assert longer > expect + 0.5
    assert lab.trail_length_px[1] == pytest.approx(longer, abs=TRAIL_ATOL_PX)
    # Rotation about +x moves stars towards +y (v' = -omega x v).
    assert lab.y_end_px[0] > lab.y_start_px[0]


def test_roll_trail_is_an_arc_about_the_principal_point():
    omega = 10.0
    sc = load_scene("star1000", omega_deg_s=omega, axis="z")
    cam = camera_for(sc)
    r0 = 300.0
    f = render(sc, _stars_at(sc, np.array([[cam.cx + r0, cam.cy]])))
    lab = f.labels.iloc[0]
    pts = np.array([[lab.x_start_px, lab.y_start_px], [lab.x_mid_px, lab.y_mid_px],
                    [lab.x_end_px, lab.y_end_px]]) - [cam.cx, cam.cy]
    radii = np.hypot(pts[:, 0], pts[:, 1])
    np.testing.assert_allclose(radii, r0, atol=1e-9)
    ang = np.arctan2(pts[:, 1], pts[:, 0])
    assert abs(ang[2] - ang[0]) == pytest.approx(math.radians(omega) * 0.2, abs=1e-12)
    # Arc length r * omega * T (Eq. 10 with t = T), and the image centroid is the arc's
    # mean point (inside the chord, not on it).
    assert lab.trail_length_px == pytest.approx(r0 * math.radians(omega) * 0.2, abs=TRAIL_ATOL_PX)
    cx, cy, _ = _window_centroid(f.clean_e, lab.x_mid_px, lab.y_mid_px, 25)
    assert abs(cx - lab.x_centroid_px) < CENTROID_ATOL_PX
    assert abs(cy - lab.y_centroid_px) < CENTROID_ATOL_PX
    half = math.radians(omega) * 0.2 / 2
    expect_r = r0 * math.sin(half) / half  # mean of a uniform arc
    assert math.hypot(cx - cam.cx, cy - cam.cy) == pytest.approx(expect_r, abs=CENTROID_ATOL_PX)


def test_time_discretisation_is_converged():
    sc = load_scene("star1000", omega_deg_s=7.0, axis="0.3,0.5,0.8")
    st = _stars_at(sc, np.array([[200.0, 300.0], [800.0, 700.0]]))
    a = render(sc, st).labels
    b = render(sc, st, time_step_px=0.02).labels
    np.testing.assert_allclose(a.x_centroid_px, b.x_centroid_px, atol=CENTROID_ATOL_PX)
    np.testing.assert_allclose(a.y_centroid_px, b.y_centroid_px, atol=CENTROID_ATOL_PX)


def test_partly_outside_star_is_clipped():
    sc = load_scene("star1000", omega_deg_s=10.0, axis="y")
    f = render(sc, _stars_at(sc, np.array([[60.0, 500.0], [511.0, 511.0]])))
    lab = f.labels
    assert 0.0 < lab.in_frame_fraction[0] < 0.9
    assert lab.in_frame_fraction[1] == pytest.approx(1.0, rel=FLUX_RTOL)
    assert f.clean_e.sum() == pytest.approx((lab.electrons * lab.in_frame_fraction).sum(),
                                            rel=1e-5)


@pytest.mark.parametrize("roll", [0.0, 23.0, -140.0])
def test_projection_matches_astropy_tan(tycho2, roll):
    sc = load_scene("star1000", roll_deg=roll)
    f = render(sc, catalog=None)
    lab = f.labels
    assert len(lab) > 20
    cam = camera_for(sc)
    c, s = math.cos(math.radians(roll)), math.sin(math.radians(roll))
    k = 180.0 / math.pi / cam.focal_length_px
    w = WCS(naxis=2)
    w.wcs.ctype = ["RA---TAN", "DEC--TAN"]
    w.wcs.crval = [sc.pointing.ra_deg, sc.pointing.dec_deg]
    w.wcs.crpix = [cam.cx + 1, cam.cy + 1]  # FITS pixels are 1-based
    # Image axes: x = -xi cos(roll) - eta sin(roll), y = xi sin(roll) - eta cos(roll).
    w.wcs.cd = k * np.array([[-c, s], [-s, -c]])
    x, y = w.wcs_world2pix(lab.ra_deg, lab.dec_deg, 0)
    np.testing.assert_allclose(lab.x_start_px, x, atol=TAN_ATOL_PX)
    np.testing.assert_allclose(lab.y_start_px, y, atol=TAN_ATOL_PX)


def test_orientation_north_up_east_left_roll_ccw():
    sc = load_scene("star1000")
    cam = camera_for(sc)
    st = pd.DataFrame({"tyc_id": ["N", "E"], "ra_deg": [150.0, 151.0], "dec_deg": [16.0, 15.0],
                       "v_mag": [5.0, 5.0]})
    lab = render(sc, st).labels.set_index("tyc_id")
    assert lab.loc["N", "y_start_px"] < cam.cy and abs(lab.loc["N", "x_start_px"] - cam.cx) < 1e-6
    assert lab.loc["E", "x_start_px"] < cam.cx
    lab = render(sc.replace(roll_deg=90.0), st).labels.set_index("tyc_id")
    # North turned counter-clockwise on the display: from up to left.
    assert lab.loc["N", "x_start_px"] < cam.cx and abs(lab.loc["N", "y_start_px"] - cam.cy) < 1e-6


def test_table_psf_matches_gaussian():
    sc = load_scene("star1000", omega_deg_s=3.0, axis="x")
    st = _stars_at(sc, np.array([[400.3, 500.6]]))
    g = render(sc, st).clean_e
    os_ = 8
    yy, xx = (np.mgrid[0:15 * os_, 0:15 * os_] + 0.5) / os_ - 7.5
    table = np.exp(-0.5 * (xx ** 2 + yy ** 2))
    t = render(sc.replace(psf_kind="table"), st, psf_table=table, psf_oversample=os_).clean_e
    assert t.sum() == pytest.approx(g.sum(), rel=1e-4)
    # The table is the Gaussian point-sampled at 1/8 px cell centres (not cell-integrated):
    # O(h^2 / 24) relative error in the curvature, ~0.3 % of the peak.
    assert np.abs(t - g).max() < 5e-3 * g.max()


def test_pillbox_pixels_match_brute_force_integration():
    sc = load_scene("star1000", psf_kind="pillbox", defocus_um=60.0)
    r = sc.sensor.pillbox_radius_px
    x0, y0 = 300.3, 400.71
    f = render(sc, _stars_at(sc, np.array([[x0, y0]])))
    e = f.labels.electrons[0]
    # Brute force: 400 x 400 points per pixel over a 7 x 7 pixel window.
    n = 400
    sub = (np.arange(n) + 0.5) / n - 0.5
    got, want = [], []
    for i in range(398, 404):
        for j in range(297, 304):
            xs = j + sub[None, :] - x0
            ys = i + sub[:, None] - y0
            frac = ((xs ** 2 + ys ** 2) <= r * r).mean()
            want.append(frac / (math.pi * r * r))
            got.append(f.clean_e[i, j] / e)
    # The table discretises the disk in 1/8 px cells: edge pixels differ by < 1 % of the peak.
    np.testing.assert_allclose(got, want, atol=0.01 * max(want))


def test_pillbox_radius_from_optics():
    sc = load_scene("star1000", psf_kind="pillbox", defocus_um=100.0)
    s = sc.sensor
    expect = (40.0 / 2) * 0.1 / (54.646 + 0.1) / 0.015
    assert s.pillbox_radius_px == pytest.approx(expect)
    tab = pillbox_table(s.pillbox_radius_px)
    assert tab.values.sum() == pytest.approx(1.0)


def test_default_field_renders_with_labels():
    sc = load_scene("star1000", omega_deg_s=1.0)
    f = render(sc, seed=3)
    lab = f.labels
    for col in ("tyc_id", "ra_deg", "dec_deg", "v_mag", "electrons", "x_start_px", "y_start_px",
                "x_mid_px", "y_mid_px", "x_end_px", "y_end_px", "x_centroid_px",
                "y_centroid_px", "trail_length_px", "in_frame_fraction", "peak_snr"):
        assert col in lab.columns
    # the database's stars (V < 6.95) and the sky rendered 2 mag fainter (SKY_DEPTH_MAG)
    assert 40 < lab["in_database"].sum() < 90 and f.clean_e.dtype == np.float32
    assert lab.loc[lab["in_database"], "v_mag"].max() < sc.mag_limit <= lab["v_mag"].max()
    assert 5 * lab["in_database"].sum() < len(lab) < 20 * lab["in_database"].sum()
    for key in ("q_icrs_from_sensor_start", "q_icrs_from_sensor_mid", "q_icrs_from_sensor_end",
                "omega_rad_s", "exposure_s", "scene_name", "noise", "seed", "starbench_version"):
        assert key in f.meta
    assert f.meta["seed"] == 3

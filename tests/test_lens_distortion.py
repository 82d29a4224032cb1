"""A traced lens's distortion in the camera (issue 24's labels, issue 27 deliverable 4):
``scene.camera`` of ``star1000_lens`` carries the map from the pinhole image to the light
centroid (sim/optics/_lens_camera.py), the labels come from it, and both agree with a trace of the
prescription by optiland (a library we did not write) on a ray lattice of its own."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_lens import FIELDS_DEG, LAUNCH_OVERFILL, _optiland

from starbench.scenes import Camera, RadialDistortion, load_scene
from starbench.sim import beam_launch, best_focus_mm, paraxial, render, spot_on_plane

#: labels and camera vs the independent trace: the light centroid within 0.01 px (issue 24)
CENTROID_TOL_PX = 0.01
#: the atlas frame's light (1 px cells) vs its labels: the two interpolations of one table
#: (INTERP_TOL_PX) and float32 pixels; measured 0.0007 px
RENDER_TOL_PX = 3e-3
#: the camera's spline vs the atlas's own interpolation of the same nodes (what the analytic
#: renderer images with): both interpolate one table, so far below the tolerance
INTERP_TOL_PX = 2e-3
#: pinhole radii (px) between the atlas's 16 px nodes, out to the frame's corner (724 px)
RADII_PX = (40.0, 131.0, 254.7, 392.0, 515.3, 600.0, 724.0)
#: the reference's own lattice: a different spacing and a shifted origin from the atlas's
REF_RAYS_ACROSS = 457
REF_SHIFT_CELLS = (0.37, 0.21)


@pytest.fixture(scope="module")
def lens_scene():
    return load_scene("star1000_lens")


def _optiland_centroid_px(lens, field_deg, wavelength_nm, det_mm, pitch_mm):
    """optiland's trace of a square lattice of parallel rays (equal power each) filling the
    entrance pupil at ``field_deg``: the passing rays' centroid radius, px."""
    pytest.importorskip("optiland", reason="optiland (the test extra) is not installed")
    r_ep = paraxial(lens, wavelength_nm).entrance_pupil_radius_mm
    o = _optiland(lens, det_mm, launch_epd_mm=2 * LAUNCH_OVERFILL * r_ep)
    max_field_deg = max(FIELDS_DEG)  # the optic's field normalisation (its largest field)
    ep_z = float(np.asarray(o.paraxial.entrance_pupil_axial_position()).reshape(-1)[0])
    r_launch = float(np.asarray(o.paraxial.EPD()).reshape(-1)[0]) / 2
    origins, dirs, cell, rim = beam_launch(lens, field_deg, wavelength_nm,
                                           rays_across=REF_RAYS_ACROSS, overfill=1.3)
    h = math.sqrt(cell)
    origins = origins + np.array([REF_SHIFT_CELLS[0] * h, REF_SHIFT_CELLS[1] * h, 0.0])
    at_pupil = spot_on_plane(origins, dirs, ep_z)
    rays = o.trace_generic(0.0, field_deg / max_field_deg, at_pupil[:, 0] / r_launch,
                           at_pupil[:, 1] / r_launch, wavelength_nm * 1e-3)
    y, i = (np.asarray(a, dtype=float) for a in (rays.y, rays.i))
    ok = (i > 0) & np.isfinite(y)
    assert not np.any(ok & rim), "the reference beam does not overfill the apertures"
    return float(y[ok].mean()) / pitch_mm


@pytest.mark.filterwarnings("ignore::numba.core.errors.NumbaIRAssumptionWarning")
def test_camera_is_the_light_centroid_of_an_independent_trace(lens_scene):
    """scene.camera maps a star's pinhole radius to the light centroid optiland traces."""
    s = lens_scene.sensor
    cam = lens_scene.camera
    assert isinstance(cam.distortion, RadialDistortion) and cam.is_distorted
    # as `starbench scene info` prints it: best focus at the design wavelength + defocus
    det = best_focus_mm(s.lens, s.lens.design_wavelength_nm) + s.defocus_um * 1e-3
    f = cam.focal_length_px
    rows = []
    for rho in RADII_PX:
        field = math.degrees(math.atan(rho / f))
        ref = _optiland_centroid_px(s.lens, field, s.wavelength_nm, det,
                                    s.pixel_pitch_um * 1e-3)
        got = float(cam.distortion.radial(rho / f)) * f
        rows.append((rho, got - rho, ref - rho, got - ref))
    for r in rows:
        print(f"rho {r[0]:6.1f} px: camera {r[1]:+.4f} px, optiland {r[2]:+.4f} px, "
              f"diff {r[3]:+.5f} px")
    err = np.array([r[3] for r in rows])
    assert np.abs(err).max() <= CENTROID_TOL_PX
    # the distortion is real: +1.2 px at 4 deg, -3.6 px at the corner (issue 24's numbers)
    assert rows[2][2] == pytest.approx(1.3, abs=0.15)
    assert rows[-1][2] == pytest.approx(-3.64, abs=0.15)


def _window_centroids(image, x, y, half):
    """First moments of ``image`` over the pixels within ``half`` px of the nearest pixels of
    (x, y)."""
    out = np.full((len(x), 2), np.nan)
    for k, (xk, yk) in enumerate(zip(x, y, strict=True)):
        j, i = round(xk), round(yk)
        win = image[i - half:i + half + 1, j - half:j + half + 1].astype(float)
        jj, ii = np.meshgrid(np.arange(j - half, j + half + 1), np.arange(i - half, i + half + 1))
        win = np.where(np.hypot(jj - j, ii - i) <= half, win, 0.0)
        out[k] = (win * jj).sum() / win.sum(), (win * ii).sum() / win.sum()
    return out


def test_analytic_frame_puts_the_light_where_the_labels_say(lens_scene):
    """The atlas renderer (its own interpolation of the traced offsets) deposits each isolated
    static star's light with its centroid on the label (the camera's spline). Rendered with
    the atlas's 1 px cells, whose pixel image keeps the light centroid exactly (no
    sub-pixel-phase bias, sim/renderers/_lens_atlas.py), so the comparison is the positions
    alone."""
    from starbench.sim import atlas_for, render_lens

    fr = render_lens(lens_scene, fine=False)
    lab = fr.labels
    x, y = lab["x_start_px"].to_numpy(), lab["y_start_px"].to_numpy()
    half = int(math.ceil(atlas_for(lens_scene.sensor).reach_px))
    d = np.hypot(x[:, None] - x[None, :], y[:, None] - y[None, :])
    np.fill_diagonal(d, np.inf)
    s = lens_scene.sensor
    iso = ((d.min(axis=1) > 2 * half + 2) & (x > half + 1) & (x < s.width_px - half - 2)
           & (y > half + 1) & (y < s.height_px - half - 2))
    assert iso.sum() >= 20
    cen = _window_centroids(fr.clean_e, x[iso], y[iso], half)
    err = np.hypot(cen[:, 0] - x[iso], cen[:, 1] - y[iso])
    r = np.hypot(x[iso] - lens_scene.camera.cx, y[iso] - lens_scene.camera.cy)
    print(f"{iso.sum()} isolated stars, r up to {r.max():.0f} px: |centroid - label| max "
          f"{err.max():.4f} px, rms {np.sqrt(np.mean(err ** 2)):.4f} px")
    assert err.max() <= RENDER_TOL_PX
    # and the labels are not the pinhole's: the lens moves the outer stars by > 1 px
    pin = Camera(s.width_px, s.height_px, s.focal_length_px)
    xp, yp = pin.project(lens_scene.camera.unproject(x, y))
    assert np.hypot(xp - x, yp - y).max() > 1.0


def test_camera_spline_matches_the_atlas_interpolation(lens_scene):
    """Two interpolations of one table: the camera's spline and the atlas's cubic Lagrange."""
    from starbench.sim import reference_offset_px

    cam = lens_scene.camera
    f = cam.focal_length_px
    rho = np.linspace(0.0, 740.0, 2961)
    g = cam.distortion.radial(rho / f) * f
    e = np.abs(g - (rho + reference_offset_px(lens_scene.sensor, rho)))
    assert e.max() <= INTERP_TOL_PX


def test_radial_distortion_round_trip_and_jacobian():
    """undistort inverts distort to UNDISTORT_TOL; the Jacobian is the map's derivative."""
    r = np.linspace(0.0, 0.3, 16)
    d = RadialDistortion(tuple(r), tuple(r * (1 - 0.2 * r ** 2) + 0.01 * r ** 3))
    rng = np.random.default_rng(0)
    xy = rng.uniform(-0.2, 0.2, (2, 500))
    xd, yd = d.distort(*xy)
    xu, yu = d.undistort(xd, yd)
    np.testing.assert_allclose(np.c_[xu, yu], xy.T, atol=1e-11)
    h = 1e-6
    a, b, c, e = d.jacobian(*xy)
    ax = (np.array(d.distort(xy[0] + h, xy[1])) - np.array(d.distort(xy[0] - h, xy[1]))) / 2 / h
    ay = (np.array(d.distort(xy[0], xy[1] + h)) - np.array(d.distort(xy[0], xy[1] - h))) / 2 / h
    np.testing.assert_allclose(np.c_[a, c], ax.T, atol=1e-7)
    np.testing.assert_allclose(np.c_[b, e], ay.T, atol=1e-7)
    assert np.isnan(d.distort(0.31, 0.0)[0])
    with pytest.raises(ValueError, match="increasing"):
        RadialDistortion((0.0, 0.1, 0.2, 0.3), (0.0, 0.1, 0.09, 0.3))


# ------------------------------------------------------------------ kernels along the track
#: the README's strong test lens (tests/test_distortion.py), on star1000
BC_LENS = {"distortion_k1": 0.8, "distortion_k2": -2.0, "distortion_p1": 2e-4,
           "distortion_p2": -3e-4}
#: kernel track length vs the rendered trail (both sample the same track; the midpoint rule's
#: chords differ by ~L / n^2)
LENGTH_RTOL = 1e-4
#: the kernel's first moment (the blurred star's centroid) vs the rendered trail's pixel
#: centroid (a pixel-integrated Gaussian of sigma 1 px: exact to ~1e-8 px; the window holds
#: the trail and 6 sigma around it)
TRAIL_CENTROID_TOL_PX = 0.01
#: solve with the lens's distortion given vs the undistorted sky's solve (same detector and
#: centroids): the residual and attitude error at the centroid noise level, within 1.5x (the
#: distorted frame's stars sit elsewhere on the pixel grid)
RESIDUAL_RATIO = 1.5


@pytest.mark.parametrize("axis", ["x", "z"])
def test_kernel_follows_the_distorted_trail(axis):
    """A corner star's 10 deg/s trail through the README's lens: the restoration kernel
    (motion_blur_for(scene.camera)) is as long as the rendered trail and its first moment lands
    on the rendered trail's centroid; the pinhole kernel is ~2 % short."""
    from scipy.spatial.transform import Rotation
    from test_distortion import _stars_at_directions

    from starbench.processing import motion_blur_for, motion_psf

    sc = load_scene("star1000", **BC_LENS, omega_deg_s=10.0, axis=axis)
    cam = sc.camera
    v0 = Rotation.from_rotvec([[0.12, -0.115, 0.0]]).apply([0.0, 0.0, 1.0])
    fr = render(sc, _stars_at_directions(sc, v0))
    lab = fr.labels.iloc[0]
    assert lab.in_frame_fraction > 0.999
    blur = motion_blur_for(cam, sc.rate, anchor="mid")
    psf = blur.psf_at(float(lab.x_mid_px), float(lab.y_mid_px))
    pin = motion_psf(omega_rad_s=sc.rate.omega_rad_s, exposure_s=cam.exposure_s,
                     focal_length_px=cam.focal_length_px,
                     position_px=tuple(cam.undistort_px(lab.x_mid_px, lab.y_mid_px)),
                     principal_point_px=cam.principal_point_px, anchor="mid")
    print(f"axis {axis}: rendered trail {lab.trail_length_px:.2f} px, distorted kernel "
          f"{psf.length_px:.2f} px, pinhole kernel {pin.length_px:.2f} px")
    assert psf.length_px == pytest.approx(lab.trail_length_px, rel=LENGTH_RTOL)
    assert abs(pin.length_px / lab.trail_length_px - 1) > 0.01  # the defect this fixes
    # the ends and the centroid, measured on the frame
    assert lab.x_start_px - lab.x_mid_px == pytest.approx(psf.start_offset_px[0], abs=1e-6)
    assert lab.y_end_px - lab.y_mid_px == pytest.approx(psf.end_offset_px[1], abs=1e-6)
    img = fr.clean_e.astype(float)
    ys, xs = np.nonzero(img > 0)
    w = img[ys, xs]
    xm, ym = (w * xs).sum() / w.sum(), (w * ys).sum() / w.sum()
    assert xm == pytest.approx(lab.x_mid_px + psf.centroid_offset_px[0],
                               abs=TRAIL_CENTROID_TOL_PX)
    assert ym == pytest.approx(lab.y_mid_px + psf.centroid_offset_px[1],
                               abs=TRAIL_CENTROID_TOL_PX)


# ------------------------------------------------------------------ solve with distortion
def test_solve_with_the_given_distortion(tmp_path, capsys):
    """A static star1000 frame through the README's lens (16-bit PNG): `starbench solve
    --distortion` solves with residuals at the centroid noise level and the true attitude;
    without it the residuals carry the distortion (~12 px at the corner)."""
    import imageio.v3 as iio
    from test_solve import _err, _solve

    from starbench.eval._frame import make_frame

    sc = load_scene("star1000", **BC_LENS)
    draw = make_frame(sc, (0, 0, 0))
    path = tmp_path / "f.png"
    iio.imwrite(path, np.clip(np.round(draw.noisy_dn), 0, 65535).astype(np.uint16))
    truth = load_scene("star1000").replace()  # the pointing is the scene's
    from starbench.scenes import sensor_from_icrs

    m_true = sensor_from_icrs(truth.pointing)
    code, with_d, _ = _solve(capsys, path, "--fov-deg", "16",
                             "--distortion", "0.8,-2,2e-4,-3e-4")
    assert code == 0 and with_d["status"] == "solved"
    code, plain, _ = _solve(capsys, path, "--fov-deg", "16")
    err = _err(with_d, m_true)
    print(f"with --distortion: {with_d['n_identified']} stars, rms residual "
          f"{with_d['rms_residual_arcsec']:.2f} arcsec, attitude error "
          f"{err['total_arcsec']:.2f} arcsec; pinhole: {plain['status']}, rms "
          f"{plain.get('rms_residual_arcsec')}")
    # the centroid noise level: the same frame's sky without the lens, solved with the same
    # (unrefined centre-of-gravity) centroids
    from starbench.catalog import load_pattern_db
    from starbench.processing import solve_image

    base = make_frame(load_scene("star1000"), (0, 0, 0))
    db = load_pattern_db(None, fov_min_deg=15.36, fov_max_deg=16.64, mag_limit=6.95)
    f_px = 512.0 / math.tan(math.radians(8.0))
    ref, _ = solve_image(base.noisy_dn.astype(np.float32), db, focal_length_px=f_px,
                         psf_sigma_px=None)
    print(f"pinhole frame, same centroids: rms {ref.rms_residual_arcsec:.2f} arcsec")
    assert ref.status == "solved"
    assert with_d["rms_residual_arcsec"] <= RESIDUAL_RATIO * ref.rms_residual_arcsec
    assert err["total_arcsec"] <= RESIDUAL_RATIO * _err_of(ref, m_true)
    assert plain["status"] != "solved" or plain["rms_residual_arcsec"] > 3 * with_d[
        "rms_residual_arcsec"]


def _err_of(idn, truth):
    from starbench.processing import attitude_error_arcsec

    return attitude_error_arcsec(idn.matrix, truth)["total_arcsec"]


#: the fitted coefficients vs the true ones, in units of their fitted 1-sigma
FIT_SIGMAS = 3.0
#: the solved TAN-SIP WCS at the stars' true positions vs their catalogue directions: the
#: attitude's error (~10 arcsec here, 0.2 px of centroid noise over ~50 stars) and the fitted
#: distortion's (a fraction of a px at the corner)
WCS_MEDIAN_ARCSEC = 20.0


def test_solve_fits_the_distortion(tmp_path, capsys):
    """`starbench solve --distortion fit` on the README lens's frame: the fitted k1, k2, p1,
    p2 are the true ones within 3 sigma of the fit's own uncertainty, the second solve's
    residuals are at the centroid noise level, and --wcs writes TAN-SIP that maps the
    identified stars' pixels to their catalogue directions."""
    import imageio.v3 as iio
    from astropy.io import fits
    from astropy.wcs import WCS
    from test_solve import _err, _solve

    from starbench.eval._frame import make_frame
    from starbench.scenes import sensor_from_icrs

    sc = load_scene("star1000", **BC_LENS)
    draw = make_frame(sc, (0, 0, 0))
    path = tmp_path / "f.png"
    iio.imwrite(path, np.clip(np.round(draw.noisy_dn), 0, 65535).astype(np.uint16))
    code, out, _ = _solve(capsys, path, "--fov-deg", "16", "--distortion", "fit",
                          "--wcs", str(tmp_path / "f.wcs"))
    assert code == 0 and out["status"] == "solved"
    d = out["distortion"]
    assert d["source"] == "fitted"
    # the solve's focal length: 512 / tan(8 deg), 0.03 % off star1000's 3643.07 px; the
    # truth is the scene's on its own focal length, so compare in the frame's pixels at the
    # corner rather than coefficient by coefficient where they are not comparable
    f_solve = 512.0 / math.tan(math.radians(8.0))
    f_true = sc.sensor.focal_length_px
    print("fitted:", {k: (d[k], d["sigma"][k]) for k in ("k1", "k2", "p1", "p2")},
          f"rms {d['rms_px']:.3f} px, {d['n_stars']} stars; f solve {f_solve:.2f} vs "
          f"{f_true:.2f} px; second solve rms {out['rms_residual_arcsec']:.2f} arcsec")
    if abs(f_solve / f_true - 1) < 1e-3:
        for k, key in (("k1", "distortion_k1"), ("k2", "distortion_k2"),
                       ("p1", "distortion_p1"), ("p2", "distortion_p2")):
            assert abs(d[k] - BC_LENS[key]) <= FIT_SIGMAS * d["sigma"][k], k
    err = _err(out, sensor_from_icrs(sc.pointing))
    assert err["total_arcsec"] < 10.0
    assert out["rms_residual_arcsec"] < 15.0
    import warnings

    from astropy.wcs import FITSFixedWarning

    with warnings.catch_warnings():  # a .wcs file is a header without data: NAXIS = 0
        warnings.simplefilter("ignore", FITSFixedWarning)
        w = WCS(fits.getheader(tmp_path / "f.wcs"))
    assert w.sip is not None
    # the WCS maps the stars' true (noiseless) positions to their catalogue directions
    lab = draw.frame.labels
    lab = lab[lab.in_frame_fraction > 0.999]
    ra, dec = w.all_pix2world(lab.x_mid_px.to_numpy(), lab.y_mid_px.to_numpy(), 0)
    from starbench.catalog import radec_to_unit

    cos = np.sum(radec_to_unit(ra, dec) * radec_to_unit(lab.ra_deg.to_numpy(),
                                                        lab.dec_deg.to_numpy()), axis=1)
    sep = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))) * 3600.0
    print(f"WCS vs catalogue over {len(sep)} stars: median {np.median(sep):.2f}, max "
          f"{sep.max():.2f} arcsec")
    assert np.median(sep) < WCS_MEDIAN_ARCSEC


#: a pixel image's centroid vs the light centroid of the same rays: the sub-pixel-phase bias
#: of star1000_lens's spot, measured up to 0.031 px (tests/test_lens_atlas.py), plus Mitsuba's
#: MC error (< 0.005 px at the default rays)
PHASE_BIAS_ATOL_PX = 0.04


def test_mitsuba_labels_are_the_light_centroid():
    """Mitsuba through the glass (it traces the lens itself): each static star's pixel
    centroid lies on its start label (the light centroid through scene.camera) to within the
    pixel-phase bias, while the pinhole position is > 1 px away (at 300 and 665 px)."""
    import pandas as pd

    from starbench.sim.mitsuba._glass import render_lens as render_mitsuba_lens

    sc = load_scene("star1000_lens", mode="none")
    cam = sc.camera
    pin = Camera(cam.width_px, cam.height_px, cam.focal_length_px)
    xy_pin = np.array([[cam.cx + 212.0, cam.cy + 212.0], [cam.cx - 470.0, cam.cy + 470.0]])
    from starbench.catalog import unit_to_radec
    from starbench.scenes import sensor_from_icrs

    ra, dec = unit_to_radec(pin.unproject(xy_pin[:, 0], xy_pin[:, 1])
                            @ sensor_from_icrs(sc.pointing))
    stars = pd.DataFrame({"tyc_id": ["a", "b"], "ra_deg": ra, "dec_deg": dec,
                          "v_mag": [4.0, 4.0]})
    fr = render_mitsuba_lens(sc, stars, replicas=2)
    img = fr.clean_e.astype(float)
    assert len(fr.labels) == 2
    for k, row in fr.labels.iterrows():
        cen = _window_centroids(img, [row.x_start_px], [row.y_start_px], 24)[0]
        err = math.hypot(cen[0] - row.x_start_px, cen[1] - row.y_start_px)
        shift = math.hypot(row.x_start_px - xy_pin[k, 0], row.y_start_px - xy_pin[k, 1])
        print(f"star {k}: Mitsuba centroid - label {err:.4f} px; label - pinhole {shift:.3f} px")
        assert err <= PHASE_BIAS_ATOL_PX
        assert shift > 1.0

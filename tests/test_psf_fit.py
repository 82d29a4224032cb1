"""The local-PSF centroid (method 'psf_fit', processing/centroids/_psf_grid_fit.py) and the
camera's PSF grid (starbench.scenes.PSFGrid, starbench.sim.lens_psf).

The lens frame's labels are the light centroids of the sequential trace (checked against
optiland's trace in tests/test_lens_distortion.py); the Gaussian case is checked against the
'gauss' method and an erf image written here."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from scipy.spatial import cKDTree
from scipy.special import erf

from starbench.processing import centroid, detect, fit_psf_grid, pixel_psf, process
from starbench.scenes import Camera, PSFGrid, load_scene
from starbench.sim import lens_psf, render

#: the PSF fit of a noise-free atlas star vs its light-centroid label (px): the grid's linear
#: blend between 16 px nodes, the bilinear turn of the stamp and the 0.125 px lattice; measured
#: 0.021 px at most over 273 isolated stars, median 0.005 (issue 27: bias << 0.05 px)
LABEL_TOL_PX = 0.03
#: median over the isolated stars (measured 0.005 px)
LABEL_MEDIAN_TOL_PX = 0.01
#: an integer shift of the frame and the grid vs the shift of the fit (px): the same
#: arithmetic on shifted numbers (rounding only)
SHIFT_TOL_PX = 1e-6
#: fitted flux vs the label's delivered electrons (relative; measured median 1.004: the
#: stamp's turn keeps the sum to 1e-3, the rest is the window's share of the model)
FLUX_RTOL = 0.02
#: the Gaussian grid vs the 'gauss' fit of the same noise-free Gaussian stars (px): the
#: grid's 0.125 px samples summed over a pixel by the trapezoid rule vs the exact erf
GAUSS_TOL_PX = 2e-3
#: an isolated star has no other label row within this (px)
ISOLATION_PX = 12.0


@pytest.fixture(scope="module")
def lens_frame():
    sc = load_scene("star1000_lens")
    fr = render(sc, seed=0)
    g = sc.gain_e_per_dn
    # noise-free DN plus a 1e-3 DN floor, so that the detector has a background rms
    img = fr.clean_e / g + np.random.default_rng(0).normal(0.0, 1e-3, fr.clean_e.shape)
    lab = fr.labels[fr.labels["in_frame_fraction"] >= 0.999].reset_index(drop=True)
    allxy = fr.labels[["x_centroid_px", "y_centroid_px"]].to_numpy(float)
    mxy = lab[["x_mid_px", "y_mid_px"]].to_numpy(float)
    d2, _ = cKDTree(allxy).query(lab[["x_centroid_px", "y_centroid_px"]].to_numpy(float), k=2)
    det = detect(img)
    dist, j = cKDTree(mxy).query(det[["x", "y"]].to_numpy(float))
    keep = (dist < 3.0) & (d2[j, 1] > ISOLATION_PX)
    return sc, img, lab, det[keep].reset_index(drop=True), j[keep], g


def test_psf_fit_lands_on_the_light_centroid_across_the_field(lens_frame):
    """Isolated noise-free stars from the axis to the corner: the PSF fit within LABEL_TOL_PX
    of the traced light centroid, where the thresholded CoG is off by tenths of a pixel."""
    sc, img, lab, det, j, _ = lens_frame
    cam = sc.camera
    txy = lab[["x_mid_px", "y_mid_px"]].to_numpy(float)[j]
    rho = np.hypot(txy[:, 0] - cam.cx, txy[:, 1] - cam.cy)
    assert rho.min() < 150 and rho.max() > 650, "the stars span the field"
    c = centroid(img, det, "psf_fit", psf=cam.psf)
    err = np.hypot(c["x"] - txy[:, 0], c["y"] - txy[:, 1]).to_numpy()
    ok = np.isfinite(err)
    assert ok.mean() > 0.98
    for lo, hi in ((0, 200), (200, 450), (450, 800)):  # every part of the field
        sel = ok & (rho >= lo) & (rho < hi)
        assert sel.sum() >= 10
        assert np.max(err[sel]) < LABEL_TOL_PX, (lo, hi, np.max(err[sel]))
    assert np.median(err[ok]) < LABEL_MEDIAN_TOL_PX
    cog = centroid(img, det, "cog_threshold")
    err_cog = np.hypot(cog["x"] - txy[:, 0], cog["y"] - txy[:, 1]).to_numpy()
    assert np.median(err_cog) > 10 * np.median(err[ok])  # the bias the fit removes


def test_shift_in_shift_out(lens_frame):
    """Rolling the frame and the grid's principal point by whole pixels moves the fitted light
    centroids by the same (the fit is translation-covariant); a sub-pixel move of a star is in
    the Gaussian test below (stars written at random sub-pixel positions)."""
    sc, img, _, det, _, _ = lens_frame
    psf = sc.camera.psf
    sel = det[(det["x"] > 40) & (det["x"] < 980) & (det["y"] > 40) & (det["y"] < 980)].head(25)
    a = centroid(img, sel, "psf_fit", psf=psf)
    dy, dx = 3, -5
    moved = sel.copy()
    for col in ("x", "x_peak", "x_min", "x_max"):
        moved[col] = moved[col] + dx
    for col in ("y", "y_peak", "y_min", "y_max"):
        moved[col] = moved[col] + dy
    cx, cy = psf.principal_point_px
    psf_moved = PSFGrid(psf.radii_px, psf.stamps, psf.sample_px, (cx + dx, cy + dy), psf.band)
    b = centroid(np.roll(img, (dy, dx), axis=(0, 1)), moved, "psf_fit", psf=psf_moved)
    ok = np.isfinite(a["x"]) & np.isfinite(b["x"])
    assert ok.sum() >= 20
    np.testing.assert_allclose((b["x"] - a["x"])[ok], dx, atol=SHIFT_TOL_PX)
    np.testing.assert_allclose((b["y"] - a["y"])[ok], dy, atol=SHIFT_TOL_PX)
    # the grid left where it is: the PSF model of a point 6 px away, within the model's error
    c = centroid(np.roll(img, (dy, dx), axis=(0, 1)), moved, "psf_fit", psf=psf)
    ok = np.isfinite(a["x"]) & np.isfinite(c["x"])
    assert np.max(np.hypot(c["x"] - a["x"] - dx, c["y"] - a["y"] - dy)[ok]) < 2 * LABEL_TOL_PX


def test_flux_is_conserved(lens_frame):
    """The fit's flux is the star's whole light (the window holds ~95 %), as delivered."""
    sc, img, lab, det, j, g = lens_frame
    c = centroid(img, det, "psf_fit", psf=sc.camera.psf)
    ratio = (c["flux"].to_numpy() * g / lab["electrons"].to_numpy()[j])
    ratio = ratio[np.isfinite(ratio)]
    assert abs(np.median(ratio) - 1.0) < FLUX_RTOL / 2
    assert np.mean(np.abs(ratio - 1.0) < FLUX_RTOL) > 0.9


def _erf_stars(xy, flux, sigma, shape, bkg):
    """Pixel-integrated circular Gaussians (erf), written here from the definition."""
    h, w = shape
    img = np.full(shape, float(bkg))
    s2 = np.sqrt(2.0) * sigma
    jj, ii = np.arange(w), np.arange(h)
    for (x, y), f in zip(xy, flux, strict=True):
        gx = 0.5 * (erf((jj + 0.5 - x) / s2) - erf((jj - 0.5 - x) / s2))
        gy = 0.5 * (erf((ii + 0.5 - y) / s2) - erf((ii - 0.5 - y) / s2))
        img += f * np.outer(gy, gx)
    return img


def test_gaussian_grid_reproduces_the_gauss_method():
    """A one-node Gaussian PSFGrid fits Gaussian stars as the 'gauss' method (fixed sigma)
    does, and both find the stars written at sub-pixel positions."""
    rng = np.random.default_rng(3)
    sigma = 1.1
    # spread apart, so that each window holds one star
    xy = np.column_stack([20 + 14 * np.arange(12) + rng.uniform(0, 1, 12),
                          20 + 12 * np.arange(12) + rng.uniform(0, 1, 12)])
    flux = rng.uniform(2e3, 2e4, 12)
    img = _erf_stars(xy, flux, sigma, (200, 200), 10.0)
    img_n = img + rng.normal(0.0, 0.001, img.shape)
    det = detect(img_n)
    dist, order = cKDTree(xy).query(det[["x", "y"]].to_numpy(float))
    det, order = det[dist < 1.5].reset_index(drop=True), order[dist < 1.5]
    assert sorted(order) == list(range(12))
    grid = PSFGrid.gaussian(sigma, principal_point_px=(100.0, 100.0))
    a = centroid(img_n, det, "psf_fit", psf=grid)
    b = centroid(img_n, det, "gauss", psf_sigma_px=sigma)
    np.testing.assert_allclose(a["x"], b["x"], atol=GAUSS_TOL_PX)
    np.testing.assert_allclose(a["y"], b["y"], atol=GAUSS_TOL_PX)
    np.testing.assert_allclose(a["x"], xy[order, 0], atol=GAUSS_TOL_PX)
    np.testing.assert_allclose(a["y"], xy[order, 1], atol=GAUSS_TOL_PX)
    np.testing.assert_allclose(a["flux"], flux[order], rtol=1e-3)


def test_fit_sigma_is_the_scatter():
    """On noisy Gaussian stars the fit's sigma describes its scatter (a noise-limited fit):
    the normalised errors have unit rms within the sampling error of 400 draws."""
    rng = np.random.default_rng(5)
    sigma, n = 1.0, 400
    grid = PSFGrid.gaussian(sigma)
    x0 = 10.0 + rng.uniform(-0.5, 0.5, n)
    y0 = 10.0 + rng.uniform(-0.5, 0.5, n)
    z = []
    for k in range(n):
        img = _erf_stars([(x0[k], y0[k])], [800.0], sigma, (21, 21), 5.0)
        img = img + rng.normal(0.0, 4.0, img.shape)
        f = fit_psf_grid(img, [10.0], [10.0], grid, rms=4.0)
        z += [(f["x"][0] - x0[k]) / f["sigma_px"][0], (f["y"][0] - y0[k]) / f["sigma_px"][0]]
    z = np.asarray(z)
    assert np.all(np.isfinite(z))
    assert abs(np.sqrt(np.mean(z**2)) - 1.0) < 0.1
    assert abs(np.mean(z)) < 0.1


def test_pixel_psf_collects_each_pixels_light():
    """The pixel-integrated stamp is the light in a pixel at that offset: erf, exactly for the
    Gaussian grid's cell masses (the pixel's edges on cell edges)."""
    sig = 0.8
    g = PSFGrid.gaussian(sig)
    q, lo = pixel_psf(g.stamps[0], g.sample_px)
    k = np.sqrt(2) * sig

    def light(a, b):
        return 0.5 * (erf(b / k) - erf(a / k))

    for i, j in ((0, 0), (3, -9), (12, 5)):
        ci, cj = int(round(-lo)) + i, int(round(-lo)) + j
        yo, xo = (ci + lo) * g.sample_px, (cj + lo) * g.sample_px
        exact = light(yo - 0.5, yo + 0.5) * light(xo - 0.5, xo + 0.5)
        assert q[ci, cj] == pytest.approx(exact, rel=1e-5)  # the grid is cut at 5 sigma
    assert q.sum() * g.sample_px**2 == pytest.approx(1.0, rel=1e-5)


def test_lens_psf_grid_is_centred_and_carried():
    """The lens scene's camera carries its traced PSF grid (centred stamps, unit sums, the
    radii of the light centroid); a Gaussian scene's camera carries none."""
    sc = load_scene("star1000_lens")
    grid = sc.camera.psf
    assert grid is lens_psf(sc.sensor)
    assert grid.stamps.shape[0] == grid.radii_px.size >= 40
    np.testing.assert_allclose(grid.stamps.sum(axis=(1, 2)), 1.0, rtol=1e-12)
    # the node radii are the distortion's image of the atlas's pinhole radii
    cam = sc.camera
    f = cam.focal_length_px
    g_rho = cam.distortion.distort(np.array([100.0, 400.0]) / f, np.zeros(2))[0] * f
    assert np.interp(g_rho, grid.radii_px, grid.radii_px) == pytest.approx(g_rho)
    assert np.all(np.diff(grid.radii_px) > 15.0)
    assert load_scene("star1000").camera.psf is None
    assert lens_psf(load_scene("star1000").sensor) is None
    # turned to a star's azimuth: centroid still at the centre, light still 1
    for xy in ((900.0, 120.0), (60.0, 1000.0)):
        st = grid.stamp_at(*xy)
        n = st.shape[0]
        u = (np.arange(n) - 0.5 * (n - 1)) * grid.sample_px
        assert st.sum() == pytest.approx(1.0, abs=2e-3)
        assert abs(np.sum(st.sum(axis=0) * u)) < 3e-3
        assert abs(np.sum(st.sum(axis=1) * u)) < 3e-3


def test_psf_grid_rejects_bad_input():
    st = PSFGrid.gaussian(1.0).stamps
    with pytest.raises(ValueError, match="radii_px"):
        PSFGrid(np.array([1.0, 0.5]), np.repeat(st, 2, axis=0), 0.125, (0.0, 0.0))
    with pytest.raises(ValueError, match="stamps must be"):
        PSFGrid(np.array([0.0, 1.0]), st, 0.125, (0.0, 0.0))
    with pytest.raises(ValueError, match="centroid"):
        PSFGrid(np.array([0.0]), np.roll(st, 3, axis=1), 0.125, (0.0, 0.0))
    with pytest.raises(ValueError, match="sample_px"):
        PSFGrid(np.array([0.0]), st, 1.5, (0.0, 0.0))
    with pytest.raises(ValueError, match="psf must be"):
        Camera(64, 64, 100.0, psf="gauss")
    img = np.zeros((32, 32))
    det = pd.DataFrame({c: [10] for c in ("x", "y", "x_peak", "y_peak", "x_min", "x_max",
                                          "y_min", "y_max", "background", "rms")})
    with pytest.raises(ValueError, match="psf_fit.*needs psf"):
        centroid(img, det, "psf_fit")


def test_process_uses_the_psf_fit_on_a_static_lens_frame(lens_frame):
    """process(method='none') of a lens camera's static frame centroids by the local PSF's
    fit (info['centroid']); a moving frame, or a camera without a grid, keeps the CoG."""
    sc, img, lab, _, _, _ = lens_frame
    res = process(img, sc.camera, sc.rate, method="none")
    assert res.info["centroid"] == "psf_fit"
    d = res.detections
    mxy = lab[["x_mid_px", "y_mid_px"]].to_numpy(float)
    dist, _ = cKDTree(mxy).query(d[["x_px", "y_px"]].to_numpy(float))
    bright = d["flux"].to_numpy() > np.quantile(d["flux"], 0.5)
    assert np.median(dist[bright]) < 0.05  # the blended ones included
    from starbench.scenes import Rate

    res2 = process(img, sc.camera, Rate.from_deg_s(0.5, "x"), method="none")
    assert res2.info["centroid"] == "cog_threshold"
    res3 = process(img, load_scene("star1000").camera, sc.rate, method="none")
    assert res3.info["centroid"] == "cog_threshold"


def test_solve_fits_the_local_psf_on_a_lens_frame(lens_frame):
    """processing.solve with the lens camera: the static detections and the refine fit its
    local PSF, so the identified stars sit on their light centroids (the CoG's radial bias
    gone), and solve passes the camera's distortion: the boresight within 2 arcsec (0.46 on
    this frame; 6.6 with the CoG's centroids)."""
    from starbench.catalog import load_pattern_db
    from starbench.processing import apply_calibration, attitude_error_arcsec, solve
    from starbench.scenes import attitude_at
    from starbench.sim import apply_noise, calibration_for

    sc, _, lab, _, _, _ = lens_frame
    fr = render(sc, seed=0)
    noisy = apply_noise(fr.clean_e, sc, np.random.default_rng(2))
    img = apply_calibration(noisy, calibration_for(sc))
    fov = sc.sensor.derived_fov_deg
    db = load_pattern_db(fov_min_deg=0.95 * fov, fov_max_deg=1.05 * fov,
                         mag_limit=float(sc.mag_limit))
    idn, det = solve(img, sc.camera, database=db)
    assert idn.status == "solved"
    xy = np.column_stack([np.asarray(det["x_px"]), np.asarray(det["y_px"])])
    xy = xy[idn.detection_index]
    mxy = lab[["x_mid_px", "y_mid_px"]].to_numpy(float)
    dist, _ = cKDTree(mxy).query(xy)
    assert np.median(dist) < 0.2  # the CoG's median is ~0.9 px on this frame
    err = attitude_error_arcsec(idn.matrix, attitude_at(sc.pointing, sc.motion,
                                                        0.5 * sc.sensor.exposure_s))
    assert err["cross_boresight_arcsec"] < 2.0

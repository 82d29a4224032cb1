"""Motion kernels with the camera's local PSF (``motion_psf(psf=...)``, the trail detector's
templates): against the erf-integrated Gaussian kernel for a Gaussian grid, and against the
lens renderer's own trails on star1000_lens (sim/renderers/_lens_atlas.py, which lays the
traced atlas's cells on the pixels, not this kernel's lattice convolution)."""

from __future__ import annotations

import numpy as np
import pytest

from starbench.processing import MotionBlur, motion_psf
from starbench.processing.detection._trail_detect import trail_template
from starbench.scenes import PSFGrid, Rate, load_scene

PP = (511.5, 511.5)
F_PX = 3643.0
#: a Gaussian grid's kernel against the erf-integrated Gaussian kernel (L2 of the
#: difference over the kernel's; measured 0.2-1.5 % for sigma 1.5-0.7 px, the 0.25 px lattice)
GAUSS_L2_TOL = 0.02
#: ... and their first moments (px)
CENTROID_TOL_PX = 1e-3
#: the lens renderer's trail of one star against the kernel at its mid-exposure position:
#: the local PSF's residual (L2 over the trail's) at most this (measured median 0.064 on 12
#: stars of 3 pointings, largest 0.12) ...
LENS_RESIDUAL_MAX = 0.15
#: ... and the Gaussian kernel's residual at least this many times the local one's, median
#: (measured 6.0, smallest 2.3 near the axis, where the lens PSF is closest to a 1 px Gaussian)
LENS_GAIN_MIN = 3.0
#: stars whose mid-exposure position is this close to a pixel centre (the kernel's origin is
#: a pixel centre; a 0.15 px phase costs a compact PSF a few per cent of residual)
PHASE_MAX_PX = 0.15


def _placed(p, size=400):
    m = np.zeros((size, size))
    oy, ox = p.origin_rc
    c = size // 2
    m[c - oy:c - oy + p.kernel.shape[0], c - ox:c - ox + p.kernel.shape[1]] = p.kernel
    return m


@pytest.mark.parametrize("sigma_px", [0.7, 1.0, 1.5])
@pytest.mark.parametrize(("omega_deg_s", "axis", "pos"), [
    (10.0, "x", (900.0, 200.0)), (10.0, "z", (100.0, 900.0)), (0.5, "y", PP),
    (0.0, "x", (300.0, 300.0)),
])
def test_gaussian_grid_matches_the_erf_gaussian_kernel(sigma_px, omega_deg_s, axis, pos):
    grid = PSFGrid.gaussian(sigma_px, principal_point_px=PP, half_width_px=6 * sigma_px)
    kw = {"omega_rad_s": Rate.from_deg_s(omega_deg_s, axis).omega_rad_s, "exposure_s": 0.2,
          "focal_length_px": F_PX, "position_px": pos, "principal_point_px": PP, "anchor": "mid"}
    ref = motion_psf(psf_sigma_px=sigma_px, **kw)
    got = motion_psf(psf=grid, **kw)
    assert got.kernel.sum() == pytest.approx(1.0, abs=1e-12)
    assert np.all(got.kernel >= 0)
    a, b = _placed(ref), _placed(got)
    assert np.linalg.norm(a - b) / np.linalg.norm(a) < GAUSS_L2_TOL
    np.testing.assert_allclose(got.centroid_offset_px, ref.centroid_offset_px,
                               atol=CENTROID_TOL_PX)
    assert got.length_px == pytest.approx(ref.length_px, rel=1e-9)
    assert got.start_offset_px == pytest.approx(ref.start_offset_px, abs=1e-9)


def test_local_psf_and_gaussian_sigma_exclude_each_other():
    grid = PSFGrid.gaussian(1.0, principal_point_px=PP)
    with pytest.raises(ValueError, match="psf_sigma_px"):
        motion_psf(omega_rad_s=(0.0, 0.1, 0.0), exposure_s=0.2, focal_length_px=F_PX,
                   psf=grid, psf_sigma_px=1.0)


def test_template_takes_the_blurs_local_psf():
    grid = PSFGrid.gaussian(1.2, principal_point_px=PP)
    blur = MotionBlur(omega_rad_s=Rate.from_deg_s(5.0, "x").omega_rad_s, exposure_s=0.2,
                      focal_length_px=F_PX, principal_point_px=PP)
    import dataclasses

    local = trail_template(dataclasses.replace(blur, psf=grid), 700.0, 300.0, psf_sigma_px=1.0)
    gauss = trail_template(blur, 700.0, 300.0, psf_sigma_px=1.2)
    other = trail_template(blur, 700.0, 300.0, psf_sigma_px=1.0)
    assert local.kernel.sum() == pytest.approx(1.0, abs=1e-12)
    # the grid's 1.2 px Gaussian, not the 1.0 px psf_sigma_px (kernels placed by origin)
    a, b, c = (_placed(t) for t in (local, gauss, other))
    d_gauss = np.linalg.norm(a - b) / np.linalg.norm(b)
    assert d_gauss < GAUSS_L2_TOL
    assert d_gauss < 0.5 * np.linalg.norm(c - b) / np.linalg.norm(b)


def test_lens_trail_kernel_follows_the_rendered_trail():
    from starbench.sim import field_stars, render

    scene = load_scene("star1000_lens").replace(omega_deg_s=10.0, axis="x", ra_deg=40.0,
                                                dec_deg=30.0, roll_deg=0.0)
    cam = scene.camera
    stars = field_stars(scene)
    lab = render(scene, stars, seed=0).labels
    h, w = cam.height_px, cam.width_px
    xy = lab[["x_mid_px", "y_mid_px"]].to_numpy(float)
    frac = np.abs(xy - np.round(xy)).max(axis=1)
    inside = (xy[:, 0] > 60) & (xy[:, 0] < w - 60) & (xy[:, 1] > 100) & (xy[:, 1] < h - 100)
    pick = [i for i in np.argsort(-lab["electrons"].to_numpy())
            if inside[i] and frac[i] <= PHASE_MAX_PX][:4]
    assert len(pick) == 4
    res_local, res_gauss = [], []
    for i in pick:
        one = render(scene, stars[stars["tyc_id"] == lab["tyc_id"].iloc[i]], seed=0)
        img = np.asarray(one.clean_e, float)
        x, y = one.labels[["x_mid_px", "y_mid_px"]].to_numpy(float)[0]
        xi, yi = round(x), round(y)
        electrons = float(one.labels["electrons"].iloc[0])
        for out, kw in ((res_gauss, {"psf_sigma_px": float(cam.psf_sigma_px)}),
                        (res_local, {"psf": cam.psf})):
            p = motion_psf(omega_rad_s=scene.rate.omega_rad_s, exposure_s=cam.exposure_s,
                           focal_length_px=cam.focal_length_px,
                           position_px=(float(xi), float(yi)),
                           principal_point_px=cam.principal_point_px, anchor="mid",
                           distortion=cam.distortion, **kw)
            model = np.zeros_like(img)
            oy, ox = p.origin_rc
            kh, kw = p.kernel.shape
            model[yi - oy:yi - oy + kh, xi - ox:xi - ox + kw] = p.kernel
            # the flux: the rendered star's total; the kernel holds all of it (sum 1)
            assert img.sum() == pytest.approx(electrons, rel=1e-6)
            out.append(np.linalg.norm(img - electrons * model) / np.linalg.norm(img))
    res_local, res_gauss = np.array(res_local), np.array(res_gauss)
    assert res_local.max() < LENS_RESIDUAL_MAX
    assert np.all(res_local < res_gauss)
    assert np.median(res_gauss / res_local) > LENS_GAIN_MIN


#: restored lone lens stars (10 deg/s about x): the half-maximum centre of gravity's error at
#: least this many times smaller with the local PSF in the kernels, median (measured 0.77 px
#: motion only against 0.13 px on 6 stars, 5.9x), and more light within 2 px of the star
RESTORED_COG_GAIN_MIN = 3.0


def test_restoring_with_the_local_psf_restores_the_optics_too():
    import dataclasses

    from starbench.processing import motion_blur_for, restore_windows
    from starbench.sim import field_stars, render

    scene = load_scene("star1000_lens").replace(omega_deg_s=10.0, axis="x", ra_deg=40.0,
                                                dec_deg=30.0, roll_deg=0.0)
    cam = scene.camera
    stars = field_stars(scene)
    lab = render(scene, stars, seed=0).labels
    xy = lab[["x_start_px", "y_start_px"]].to_numpy(float)
    inside = (xy[:, 0] > 60) & (xy[:, 0] < 964) & (xy[:, 1] > 40) & (xy[:, 1] < 860)
    pick = [i for i in np.argsort(-lab["electrons"].to_numpy()) if inside[i]][:4]
    blur = motion_blur_for(cam, scene.rate, anchor="start")
    errs = {"motion": [], "local": []}
    for i in pick:
        one = render(scene, stars[stars["tyc_id"] == lab["tyc_id"].iloc[i]], seed=0)
        noise = np.random.default_rng(1).normal(0.0, 1.0, one.clean_e.shape)
        img = np.asarray(one.clean_e, float) + 10.0 + noise
        x0, y0 = one.labels[["x_start_px", "y_start_px"]].to_numpy(float)[0]
        pos = one.labels[["x_centroid_px", "y_centroid_px"]].to_numpy(float)
        ee = {}
        for name, b in (("motion", blur), ("local", dataclasses.replace(blur, psf=cam.psf))):
            r = restore_windows(img, b, pos, "wiener", noise_sigma=1.0).image - 10.0
            yy, xx = np.mgrid[:r.shape[0], :r.shape[1]]
            d = np.hypot(xx - x0, yy - y0)
            win = d < 15
            ee[name] = r[d < 2].sum() / r[win].sum()
            m = win & (r > 0.5 * r[win].max())
            cx, cy = (r[m] * xx[m]).sum() / r[m].sum(), (r[m] * yy[m]).sum() / r[m].sum()
            errs[name].append(np.hypot(cx - x0, cy - y0))
        assert ee["local"] > ee["motion"]
    assert np.median(errs["motion"]) > RESTORED_COG_GAIN_MIN * np.median(errs["local"])

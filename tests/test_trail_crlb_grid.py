"""The trail bound with a local PSF grid (eval/_trail_bound.py, ``psf=``): on a grid of
Gaussian stamps it is the Gaussian (erf-integrated, analytic-derivative) bound, and a grid of
another sigma is not."""

import numpy as np
import pytest

#: grid bound vs Gaussian bound for the same sigma: the kernel interpolates the
#: pixel-integrated PSF on a 0.25 px lattice (motion_psf's LOCAL_PSF_LATTICE_PX) and cuts it at
#: 99 % of its light; seen 0.7 % along, 0.3 % across, 0.2 % in the oracle SNR (sigma 1 px)
GRID_VS_GAUSS_RTOL = 0.02
#: the finite-difference step's own error: GRID_FD_STEP_PX = 0.01 px against 0.002 px
FD_STEP_RTOL = 1e-2
COLUMNS = ("crlb_along_px", "crlb_across_px", "crlb_along_start_px", "crlb_across_start_px",
           "crlb_along_free_px", "crlb_across_free_px", "oracle_snr")


def _gauss_grid(sigma_px, pp, sample_px=1 / 8, half_px=7.0):
    from starbench.scenes import PSFGrid

    n = round(half_px / sample_px) * 2 + 1
    u = (np.arange(n) - (n - 1) / 2) * sample_px
    g = np.exp(-0.5 * (u[:, None] ** 2 + u[None, :] ** 2) / sigma_px ** 2)
    return PSFGrid(np.array([0.0, 1000.0]), np.stack([g, g]), sample_px, pp)


@pytest.fixture(scope="module")
def frame():
    from starbench.eval._trail_bound import star_bounds
    from starbench.scenes import load_scene
    from starbench.sim import field_stars, render

    sc = load_scene("star1000", omega_deg_s=10.0, axis="x")
    fr = render(sc, field_stars(sc, depth_mag=0.0))
    lab = fr.labels[fr.labels["in_frame_fraction"] >= 0.999].reset_index(drop=True)
    lab = lab.nsmallest(3, "v_mag").reset_index(drop=True)
    return sc, lab, star_bounds(sc, lab, all_bounds=True, psf=None)


def test_gaussian_grid_bound_is_the_gaussian_bound(frame):
    from starbench.eval._trail_bound import star_bounds

    sc, lab, gauss = frame
    sigma = float(sc.sensor.psf_sigma_px)
    pp = sc.camera.principal_point_px
    grid = star_bounds(sc, lab, all_bounds=True, psf=_gauss_grid(sigma, pp))
    wrong = star_bounds(sc, lab, all_bounds=True, psf=_gauss_grid(1.1 * sigma, pp))
    for c in COLUMNS:
        np.testing.assert_allclose(grid[c], gauss[c], rtol=GRID_VS_GAUSS_RTOL, err_msg=c)
    # the same check tells a 10 % wider PSF apart
    for c in ("crlb_along_px", "crlb_across_px", "oracle_snr"):
        assert np.all(np.abs(wrong[c] / gauss[c] - 1) > GRID_VS_GAUSS_RTOL), c
    assert grid["oracle_detectable"].equals(gauss["oracle_detectable"])


def test_grid_derivative_step(frame, monkeypatch):
    import starbench.eval._trail_bound as tb

    sc, lab, _ = frame
    grid = _gauss_grid(float(sc.sensor.psf_sigma_px), sc.camera.principal_point_px)
    a = tb.star_bounds(sc, lab.iloc[:1], all_bounds=True, psf=grid)
    monkeypatch.setattr(tb, "GRID_FD_STEP_PX", 0.002)
    b = tb.star_bounds(sc, lab.iloc[:1], all_bounds=True, psf=grid)
    for c in COLUMNS:
        np.testing.assert_allclose(a[c], b[c], rtol=FD_STEP_RTOL, err_msg=c)
    # and the step matters: a 25x larger one moves the bound by more than that
    monkeypatch.setattr(tb, "GRID_FD_STEP_PX", 0.25)
    c = tb.star_bounds(sc, lab.iloc[:1], all_bounds=True, psf=grid)
    assert abs(float(c["crlb_across_px"].iloc[0] / b["crlb_across_px"].iloc[0]) - 1) > FD_STEP_RTOL


def test_grid_on_rolling_shutter_refused():
    from starbench.eval._trail_bound import star_fisher
    from starbench.scenes import load_scene
    from starbench.sim import field_stars, render

    sc = load_scene("star1000_rolling", omega_deg_s=10.0, axis="x", width_px=256,
                    height_px=256)
    lab = render(sc, field_stars(sc, depth_mag=0.0)).labels
    row = lab.iloc[0]
    with pytest.raises(ValueError, match="global shutter"):
        star_fisher(sc, row, psf=_gauss_grid(1.0, sc.camera.principal_point_px))

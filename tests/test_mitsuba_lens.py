"""Mitsuba traces the lens (sim/mitsuba/_glass.py) vs the sequential numpy trace of the same
prescription (sim/optics/_raytrace.py, itself checked against optiland in tests/test_lens.py).

Statistical: each figure is the mean over REPLICAS independent Sobol scramblings, its Monte
Carlo error their standard error; the tolerances are issue 24's."""

from __future__ import annotations

import math

import numpy as np
import pytest

from starbench.scenes import load_lens, load_scene
from starbench.sim import best_focus_mm, spot_rays

mitsuba_variant = pytest.importorskip("starbench.sim.mitsuba._variant")
if mitsuba_variant.find_libllvm() is None:
    pytest.skip("llvm_ad_mono needs LLVM >= 16 (libllvm19)", allow_module_level=True)
pytest.importorskip("mitsuba")

from starbench.sim.mitsuba._glass import glass_scene_for, spectral_bands  # noqa: E402

PITCH_MM = 0.015
#: issue 24's agreement with the reference: centroid (px), RMS radius and relative
#: illumination (relative)
CENTROID_ATOL_PX = 0.01
RMS_RTOL = 0.01
RI_RTOL = 0.005
#: the MC error must be well below the tolerances for the comparison to mean anything
MC_FRACTION = 0.4
#: a static rolling frame vs the global one at 2^12 rays x 2 replicas
ROLLING_FLUX_RTOL = 0.005
ROLLING_CENTROID_ATOL_PX = 0.02
#: a trailed star at 2^13 rays x 2 replicas vs its traced label (measured 0.002 px apart at
#: 2^15 x 8, 0.026 px at 2^13 x 2 before the label was pixel-sampled)
MOVING_CENTROID_ATOL_PX = 0.05
REPLICAS = 8
RAYS = 10946  # a Fibonacci number: the shifted lattice's size
FIELDS_DEG = (0.0, 4.0, 8.0, 11.3)
WAVELENGTH_NM = 550.0


@pytest.fixture(scope="module")
def traced():
    """Both traces of star1000_lens's double Gauss at its detector distance."""
    scene = load_scene("star1000_lens")
    lens = load_lens("double_gauss")
    det = best_focus_mm(lens, lens.design_wavelength_nm) + scene.sensor.defocus_um * 1e-3
    gs = glass_scene_for(scene)  # the renderer's (cached: test_render_through_the_lens too)
    gs.set_wavelength(WAVELENGTH_NM)
    assert gs.launch.radius_mm > 0 and max(FIELDS_DEG) < 12.0
    beams = gs.beams(FIELDS_DEG, RAYS, range(REPLICAS))
    out = {}
    for f in FIELDS_DEG:
        ref, cell = spot_rays(lens, f, WAVELENGTH_NM, detector_distance_mm=det)
        c_ref = ref.mean(axis=0)
        rms_ref = math.sqrt(np.mean(np.sum((ref - c_ref) ** 2, axis=1)))
        cen, rms, area = [], [], []
        for r in range(REPLICAS):
            xy, w, cell_m = beams[(f, r)]
            c = (w[:, None] * xy).sum(axis=0) / w.sum()
            cen.append(c)
            rms.append(math.sqrt(np.sum(w * np.sum((xy - c) ** 2, axis=1)) / w.sum()))
            area.append(w.sum() * cell_m)
        out[f] = {"c_ref": c_ref, "rms_ref": rms_ref, "area_ref": len(ref) * cell,
                  "cen": np.array(cen), "rms": np.array(rms), "area": np.array(area)}
    return out


def _mean_se(a):
    a = np.asarray(a, float)
    return a.mean(axis=0), a.std(axis=0, ddof=1) / math.sqrt(len(a))


@pytest.mark.parametrize("field_deg", FIELDS_DEG)
def test_centroid_and_rms_radius(traced, field_deg):
    t = traced[field_deg]
    c, c_se = _mean_se(t["cen"])
    d_px = (c - t["c_ref"]) / PITCH_MM
    assert np.all(c_se / PITCH_MM < MC_FRACTION * CENTROID_ATOL_PX), c_se / PITCH_MM
    assert np.all(np.abs(d_px) <= CENTROID_ATOL_PX), d_px
    r, r_se = _mean_se(t["rms"])
    assert r_se / t["rms_ref"] < MC_FRACTION * RMS_RTOL
    assert abs(r / t["rms_ref"] - 1.0) <= RMS_RTOL, (r, t["rms_ref"])


def test_relative_illumination(traced):
    """RI(theta) = cos(theta) A(theta) / A(0) from the power reaching the detector."""
    a0, _ = _mean_se(traced[0.0]["area"])
    for f in FIELDS_DEG[1:]:
        a, a_se = _mean_se(traced[f]["area"])
        ri, ri_ref = a / a0, traced[f]["area_ref"] / traced[0.0]["area_ref"]
        assert a_se / a < MC_FRACTION * RI_RTOL
        assert abs(ri / ri_ref - 1.0) <= RI_RTOL, (f, ri, ri_ref)


def test_spectral_bands_cover_the_response():
    s = load_scene("star1000_lens").sensor
    wl, edges, fractions = spectral_bands(s, 5)
    assert len(wl) == 5 and np.all(np.diff(wl) > 0) and np.all(np.diff(edges) > 0)
    f = fractions([0.0, 1.5])
    np.testing.assert_allclose(f.sum(axis=1), 1.0, rtol=1e-12)
    np.testing.assert_allclose(f[0], 0.2, atol=1e-2)  # equal A0V response per band
    assert f[1, -1] > f[0, -1]  # a red star puts more of its light in the red band


def test_render_through_the_lens():
    """render(..., renderer='mitsuba') on a lens scene: the frame's star centroids within
    their MC error (and CENTROID_ATOL_PX) of the sequential trace's light centres."""
    import pandas as pd

    scene = load_scene("star1000_lens", omega_deg_s=0.0, mode="none")
    stars = pd.DataFrame({"tyc_id": ["a", "b"], "ra_deg": [150.0, 152.5],
                          "dec_deg": [15.0, 17.0], "v_mag": [4.0, 4.0]})
    from starbench.sim import render

    fr = render(scene, stars, renderer="mitsuba")
    assert fr.meta["mitsuba"]["wavelengths_nm"] == [WAVELENGTH_NM]
    img = fr.clean_e.astype(float)
    assert img.sum() > 0
    lab = fr.labels
    assert len(lab) == 2
    for _, row in lab.iterrows():
        j0, i0 = int(row.x_centroid_px) - 30, int(row.y_centroid_px) - 30
        win = img[i0:i0 + 61, j0:j0 + 61]
        yy, xx = np.mgrid[i0:i0 + 61, j0:j0 + 61]
        cx, cy = (win * xx).sum() / win.sum(), (win * yy).sum() / win.sum()
        assert abs(cx - row.x_centroid_px) < CENTROID_ATOL_PX
        assert abs(cy - row.y_centroid_px) < CENTROID_ATOL_PX
        np.testing.assert_allclose(win.sum(), row.electrons, rtol=1e-3)


def test_fresnel_transmittance_near_the_axis():
    """fresnel=True: a paraxial ray carries the product of the normal-incidence Fresnel
    transmittances 4 n n' / (n + n')^2 of the refracting surfaces (Mitsuba's mi.fresnel)."""
    gs = glass_scene_for(load_scene("star1000_lens"))
    gs.set_wavelength(WAVELENGTH_NM)
    n = load_lens("double_gauss").indices(WAVELENGTH_NM)
    expect = np.prod([4 * a * b / (a + b) ** 2 for a, b in zip(n[:-1], n[1:], strict=True)])
    o = np.array([[0.0, 0.0, gs.launch.z_mm], [0.05, -0.03, gs.launch.z_mm]])
    d = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    gs.fresnel = True
    try:
        _, _, ok, w = gs.trace(o, d)
    finally:
        gs.fresnel = False
    assert ok.all()
    np.testing.assert_allclose(w, expect, rtol=1e-5)
    assert 0.5 < expect < 0.7  # ten uncoated surfaces


def test_rolling_static_frame_matches_the_global_one():
    """A static star read out row by row collects what a global shutter collects (each row
    open for T): times are sampled over the read-out and gated by the row they land on."""
    import pandas as pd

    from starbench.sim.mitsuba._glass import render_lens

    stars = pd.DataFrame({"tyc_id": ["a"], "ra_deg": [151.0], "dec_deg": [16.0],
                          "v_mag": [4.0]})
    out = {}
    for readout in ("global", "rolling"):
        scene = load_scene("star1000_lens", omega_deg_s=0.0, mode="none", readout=readout)
        fr = render_lens(scene, stars, rays_per_star=2 ** 12, replicas=2)
        img = fr.clean_e.astype(float)
        yy, xx = np.mgrid[:img.shape[0], :img.shape[1]]
        out[readout] = (img.sum(), (img * xx).sum() / img.sum(), (img * yy).sum() / img.sum())
    g, r = out["global"], out["rolling"]
    # measured 0.04 % and 0.004 px apart at 2^13 x 2; the rolling frame's times add MC error
    np.testing.assert_allclose(r[0], g[0], rtol=ROLLING_FLUX_RTOL)
    assert abs(r[1] - g[1]) < ROLLING_CENTROID_ATOL_PX
    assert abs(r[2] - g[2]) < ROLLING_CENTROID_ATOL_PX


def test_a_trailed_star_centroid_matches_the_traced_label():
    """10 deg/s about x (a 128 px trail): the frame's light centre vs the sequential trace's
    (the label, 5 times along the track), within MOVING_CENTROID_ATOL_PX."""
    import pandas as pd

    from starbench.sim.mitsuba._glass import render_lens

    stars = pd.DataFrame({"tyc_id": ["a"], "ra_deg": [151.0], "dec_deg": [16.0],
                          "v_mag": [4.0]})
    scene = load_scene("star1000_lens", omega_deg_s=10.0, axis="x", mode="none")
    fr = render_lens(scene, stars, rays_per_star=2 ** 13, replicas=2)
    img = fr.clean_e.astype(float)
    yy, xx = np.mgrid[:img.shape[0], :img.shape[1]]
    lab = fr.labels.iloc[0]
    assert lab.trail_length_px > 100
    assert abs((img * xx).sum() / img.sum() - lab.x_centroid_px) < MOVING_CENTROID_ATOL_PX
    assert abs((img * yy).sum() / img.sum() - lab.y_centroid_px) < MOVING_CENTROID_ATOL_PX


def test_the_singlet_too():
    """The other shipped prescription (stop on the first surface, f/2.4): centroid, RMS
    radius and collecting area at 0 and 5 deg, 50 um behind best focus."""
    from starbench.sim.mitsuba._glass import GlassScene, launch_plane

    lens = load_lens("singlet_bk7")
    det = best_focus_mm(lens, WAVELENGTH_NM) + 0.05
    gs = GlassScene(lens, detector_distance_mm=det, detector_half_mm=12.0,
                    launch=launch_plane(lens, WAVELENGTH_NM, max_field_deg=5.0))
    gs.set_wavelength(WAVELENGTH_NM)
    beams = gs.beams((0.0, 5.0), 4181, range(REPLICAS))
    for f in (0.0, 5.0):
        ref, cell = spot_rays(lens, f, WAVELENGTH_NM, detector_distance_mm=det)
        c_ref = ref.mean(axis=0)
        rms_ref = math.sqrt(np.mean(np.sum((ref - c_ref) ** 2, axis=1)))
        reps = [beams[(f, r)] for r in range(REPLICAS)]
        c, c_se = _mean_se([xy.mean(axis=0) for xy, _, _ in reps])
        r, _ = _mean_se([math.sqrt(np.mean(np.sum((xy - xy.mean(axis=0)) ** 2, axis=1)))
                         for xy, _, _ in reps])
        a, _ = _mean_se([len(xy) * cl for xy, _, cl in reps])
        assert np.all(c_se / PITCH_MM < MC_FRACTION * CENTROID_ATOL_PX)
        assert np.all(np.abs(c - c_ref) / PITCH_MM <= CENTROID_ATOL_PX)
        assert abs(r / rms_ref - 1.0) <= RMS_RTOL
        assert abs(a / (len(ref) * cell) - 1.0) <= RI_RTOL

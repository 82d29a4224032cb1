"""The diffraction PSF (psf_kind 'airy', 'airy_pillbox'; issue 15) against closed forms.

References written here, not through sim/optics/_airy.py: the Airy encircled energy
1 - J0(v)^2 - J1(v)^2 (Born & Wolf, Principles of Optics, Eq. 8.5(21)), the first dark ring
at v = 3.8317 (the first zero of J1: r = 1.2197 lambda f / D) and the FWHM 1.029 lambda f / D
(the half-maximum of [2 J1(v)/v]^2 at v = 1.6163, found here with brentq), all at
v = pi D r / (lambda f).
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from scipy.interpolate import RegularGridInterpolator
from scipy.optimize import brentq
from scipy.special import j0, j1, jn_zeros

from starbench.scenes import ConfigError, load_scene
from starbench.sim import diffraction_psf_for, render

#: Table 1's sensor at 550 nm: lambda f / D in px (0.55 um x 54.646 / 40 / 15 um)
SCALE_550_PX = 0.55 * 54.646 / 40.0 / 15.0
#: encircled energy of the table vs Born & Wolf: the cells' coverage of the circle is sampled
#: 16 x 16 here, and the table's cells average the Airy over 1/16 lambda f / D sub-points;
#: the table is piecewise constant in cells of 1/16 lambda f / D, steepest near 0.6 lambda f
#: / D (measured worst 1.3e-3 there)
EE_ATOL = 2e-3
#: dark ring and FWHM: the table's cells are 1/16 of lambda f / D; cubic interpolation of the
#: cell averages puts the minimum 0.09 % and the half maximum 0.06 % off (measured)
RING_RTOL = 0.005
FWHM_RTOL = 0.005
#: flux and centroid of a rendered static star (table normalised to 1; symmetric table)
FLUX_RTOL = 1e-6
CENTROID_ATOL_PX = 1e-4


def _ee_reference(r_px, scale_px):
    v = math.pi * np.asarray(r_px) / scale_px
    return 1.0 - j0(v) ** 2 - j1(v) ** 2


def _table_ee(table, r_px, sub=16):
    """Energy of the table within radius r (px) about its centre: each cell's coverage of
    the circle sampled sub x sub."""
    os_ = table.oversample
    n = table.values.shape[0]
    s = (np.arange(n * sub) + 0.5) / (sub * os_) - table.centre_px
    out = []
    for r in np.atleast_1d(r_px):
        inside = (s[None, :] ** 2 + s[:, None] ** 2) <= r * r
        cover = inside.reshape(n, sub, n, sub).mean(axis=(1, 3))
        out.append(float((cover * table.values).sum()))
    return np.array(out)


def _profile(table):
    """Cubic interpolant of the table's cell values at cell-centre coordinates (px, about
    the PSF centre)."""
    n = table.values.shape[0]
    c = (np.arange(n) + 0.5) / table.oversample - table.centre_px
    return RegularGridInterpolator((c, c), table.values, method="cubic")


def test_scale_and_table_radius():
    """lambda f / D of Table 1's optics at 550 nm; the table keeps >= 99 % of the light and
    says what it leaves out."""
    d = diffraction_psf_for(load_scene("star1000", psf_kind="airy", psf_sigma_px=0.0).sensor)
    assert d.scale_px == pytest.approx(SCALE_550_PX, rel=1e-12)
    assert _ee_reference(d.airy_radius_px, SCALE_550_PX) == pytest.approx(0.99, abs=1e-9)
    assert 0.0 < d.energy_outside <= 0.01
    assert d.table.values.sum() == pytest.approx(1.0, abs=1e-12)
    half = d.table.values.shape[0] / d.table.oversample / 2
    assert half >= d.airy_radius_px


@pytest.mark.parametrize("wavelength_nm", [550.0, 800.0])
def test_encircled_energy_is_born_and_wolf(wavelength_nm):
    """EE(r) of the in-focus table, times the light it keeps, is 1 - J0^2 - J1^2."""
    sc = load_scene("star1000", psf_kind="airy", psf_sigma_px=0.0,
                    psf_wavelength_nm=wavelength_nm)
    d = diffraction_psf_for(sc.sensor)
    scale = SCALE_550_PX * wavelength_nm / 550.0
    r = np.array([0.3, 0.6, 1.0, 1.22, 1.6, 2.23, 3.0, 5.0, 10.0]) * scale
    r = np.append(r, d.airy_radius_px)
    got = _table_ee(d.table, r) * (1.0 - d.energy_outside)
    np.testing.assert_allclose(got, _ee_reference(r, scale), rtol=0, atol=EE_ATOL)


@pytest.mark.parametrize("wavelength_nm", [550.0, 800.0])
def test_first_dark_ring_and_fwhm(wavelength_nm):
    """The first minimum at 1.22 lambda f / D and the FWHM 1.029 lambda f / D."""
    sc = load_scene("star1000", psf_kind="airy", psf_sigma_px=0.0,
                    psf_wavelength_nm=wavelength_nm)
    d = diffraction_psf_for(sc.sensor)
    scale = SCALE_550_PX * wavelength_nm / 550.0
    f = _profile(d.table)
    x = np.linspace(0.0, 1.6 * scale, 4001)
    prof = f(np.stack([np.zeros_like(x), x], axis=1))
    ring = x[np.argmin(np.where(x > 0.9 * scale, prof, np.inf))]
    ring_ref = jn_zeros(1, 1)[0] / math.pi * scale
    assert ring == pytest.approx(ring_ref, rel=RING_RTOL)
    assert ring_ref == pytest.approx(1.2197 * scale, rel=1e-4)
    half_v = brentq(lambda v: (2 * j1(v) / v) ** 2 - 0.5, 0.5, 3.0)
    fwhm_ref = 2 * half_v / math.pi * scale
    assert fwhm_ref == pytest.approx(1.029 * scale, rel=1e-3)
    peak = float(f([[0.0, 0.0]])[0])
    r_half = brentq(lambda r: float(f([[0.0, r]])[0]) - peak / 2, 0.1 * scale, 1.0 * scale)
    assert 2 * r_half == pytest.approx(fwhm_ref, rel=FWHM_RTOL)


def _stars_at(sc, xy, v_mag):
    from starbench.catalog import unit_to_radec
    from starbench.scenes import sensor_from_icrs
    from starbench.sim import camera_for

    cam = camera_for(sc)
    xy = np.asarray(xy, dtype=float)
    v = cam.unproject(xy[:, 0], xy[:, 1])
    ra, dec = unit_to_radec(v @ sensor_from_icrs(sc.pointing))
    return pd.DataFrame({"tyc_id": [f"s{k}" for k in range(len(xy))], "ra_deg": ra,
                         "dec_deg": dec, "v_mag": np.full(len(xy), v_mag)})


@pytest.mark.parametrize(("kind", "defocus_um", "sigma_px"),
                         [("airy", 0.0, 0.0), ("airy_pillbox", 80.0, 0.0),
                          ("airy_pillbox", 40.0, 1.0)])
def test_rendered_star_flux_and_centroid(kind, defocus_um, sigma_px):
    """A rendered static star keeps its electrons (the table is normalised to 1) and its
    centre of gravity is the label: exactly at pixel-symmetric positions, and within
    CENTROID_ATOL_PX anywhere when the Gaussian (sigma = 1 px: its transfer at 1 cycle/px is
    exp(-2 pi^2) = 3e-9) smooths the pixel sampling away."""
    sc = load_scene("star1000", width_px=64, height_px=64, psf_kind=kind,
                    defocus_um=defocus_um, psf_sigma_px=sigma_px, mag_limit=12.0)
    xy = [[20.0, 20.0], [40.5, 20.5], [20.0, 40.5]]
    if sigma_px > 0:
        xy.append([40.37, 41.91])
    f = render(sc, _stars_at(sc, xy, 3.0))
    img = f.clean_e.astype(np.float64)
    assert img.min() >= 0.0
    assert img.sum() == pytest.approx(f.labels.electrons.sum(), rel=FLUX_RTOL)
    for _, star in f.labels.iterrows():
        i0, j0 = int(round(star.y_centroid_px)) - 10, int(round(star.x_centroid_px)) - 10
        w = img[i0:i0 + 21, j0:j0 + 21]
        yy, xx = np.mgrid[i0:i0 + 21, j0:j0 + 21]
        assert w.sum() == pytest.approx(star.electrons, rel=1e-5)
        xm, ym = (w * xx).sum() / w.sum(), (w * yy).sum() / w.sum()
        assert np.hypot(xm - star.x_centroid_px, ym - star.y_centroid_px) < CENTROID_ATOL_PX


def test_defocus_disk_second_moment():
    """Airy ⊛ disk: the disk of (D/2) delta / (f + delta) dominates <r^2> at 80 um: R^2/2
    plus the Airy's (truncated) <r^2>, measured on the in-focus table."""
    sc = load_scene("star1000", psf_kind="airy_pillbox", defocus_um=80.0, psf_sigma_px=0.0)
    d = diffraction_psf_for(sc.sensor)
    d0 = diffraction_psf_for(load_scene("star1000", psf_kind="airy", psf_sigma_px=0.0).sensor)

    def r2(t):
        n = t.values.shape[0]
        c = (np.arange(n) + 0.5) / t.oversample - t.centre_px
        return float((t.values * (c[None, :] ** 2 + c[:, None] ** 2)).sum())

    radius = sc.sensor.pillbox_radius_px
    # moments add under convolution; each table's own cells add 1/(6 os^2) px^2
    assert r2(d.table) == pytest.approx(radius ** 2 / 2 + r2(d0.table), rel=5e-3)


@pytest.mark.parametrize(("kw", "match"), [
    ({"psf_kind": "airy_pillbox", "defocus_um": 0.0},
     r"defocus_um must be > 0 um for psf_kind='airy_pillbox', got 0\.0"),
    ({"psf_kind": "airy", "defocus_um": 80.0}, r"defocus_um must be 0 um for psf_kind='airy'"),
    ({"psf_kind": "airy", "psf_wavelength_nm": -550.0},
     r"psf_wavelength_nm must be >= 100 nm, got -550\.0"),
])
def test_bad_diffraction_scenes(kw, match):
    with pytest.raises(ConfigError, match=match):
        load_scene("star1000", **kw)


def test_off_by_default():
    s = load_scene("star1000").sensor
    assert s.psf_kind == "gaussian"
    assert s.psf_wavelength_nm == 550.0


def test_study_against_closed_forms():
    """The study's numbers where closed forms exist: the Gaussian's centred peak fraction
    erf(1 / (2 sqrt(2) sigma))^2 and pixel sigma sqrt(sigma^2 + 1/12) (Sheppard); a disk much
    wider than the pixel and the Airy gives its centre pixel 1 / (pi R^2); the in-focus
    Airy's centre pixel holds between the Airy energy within 0.5 px and within 0.5 sqrt(2)
    px (Born & Wolf), scaled by the light the table keeps."""
    from scipy.special import erf

    from starbench.eval.paper._diffraction import diffraction_study

    rows = diffraction_study(defocus_um=(0.0, 120.0), n_sub=2)
    g = rows.iloc[0]
    assert g.peak_fraction_gauss == pytest.approx(erf(0.5 / math.sqrt(2.0)) ** 2, rel=1e-5)
    assert g.sigma_px_gauss == pytest.approx(math.sqrt(1 + 1 / 12), rel=1e-3)
    wide = rows.iloc[1]
    assert wide.peak_fraction == pytest.approx(1 / (math.pi * wide.blur_radius_px ** 2),
                                               rel=2e-3)
    keep = 1.0 - g.airy_energy_outside
    lo, hi = _ee_reference([0.5, 0.5 * math.sqrt(2.0)], SCALE_550_PX) / keep
    assert lo < g.peak_fraction < hi
    assert bool(g.breaks) == (max(abs(g.sigma_px_rel), abs(g.peak_fraction_rel),
                                  abs(g.cog_rms_px_rel)) > 0.10)
    assert g.peak_fraction_rel == pytest.approx(g.peak_fraction / g.peak_fraction_gauss - 1)


def test_cli_diffraction(tmp_path, capsys):
    import json

    from starbench.eval.cli import main

    rc = main(["eval", "diffraction", "--defocus-um", "0,80", "--n-sub", "2", "--out",
               str(tmp_path), "--json"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    assert [r["defocus_um"] for r in res["rows"]] == [0.0, 80.0]
    assert (tmp_path / "diffraction.png").exists()
    assert main(["eval", "diffraction", "--defocus-um", "0,-5", "--out", str(tmp_path)]) == 2
    assert "--defocus-um must be a comma list of finite numbers >= 0 um" in (
        capsys.readouterr().err)
    assert main(["eval", "diffraction", "--v-mag", "30", "--out", str(tmp_path)]) == 2
    assert "--v-mag must be within" in capsys.readouterr().err


def test_degenerate_scale_refused():
    from starbench.sim import diffraction_psf

    with pytest.raises(ValueError, match="sub-points across the Airy table"):
        diffraction_psf(1e-6)


def test_trailed_in_focus_airy_is_even_along_the_trail():
    """A 30 px trail of the 0.05 px Airy core: each row inside the trail holds e- / length
    (the light per px of a uniformly moving point); time samples 0.25 px apart, the other
    tables' step, leave a 9 % ripple, the diffraction table's own step (half lambda f / D)
    2e-5."""
    sc = load_scene("star1000", width_px=48, height_px=96, psf_kind="airy", psf_sigma_px=0.0,
                    mag_limit=12.0, omega_deg_s=2.36, axis="x")
    f = render(sc, _stars_at(sc, [[24.3, 30.2]], 3.0))
    lab = f.labels.iloc[0]
    y0, y1 = sorted([lab.y_start_px, lab.y_end_px])
    rows = f.clean_e.astype(np.float64).sum(axis=1)[int(np.ceil(y0)) + 2:int(np.floor(y1)) - 1]
    assert len(rows) > 20
    np.testing.assert_allclose(rows, lab.electrons / lab.trail_length_px, rtol=1e-3)


@pytest.mark.parametrize(("defocus", "kind"), [("80", "airy_pillbox"), ("0", "airy")])
def test_render_cli_keeps_diffraction(tmp_path, defocus, kind):
    """`render --defocus-um` on a diffraction scene adds or removes the disk and keeps the
    Airy pattern (it does not fall back to the Gaussian kinds)."""
    from starbench.eval.cli import main
    from starbench.scenes import scene_to_toml
    from starbench.sim import read_frame

    toml = tmp_path / "airy.toml"
    toml.write_text(scene_to_toml(load_scene("star1000", width_px=96, height_px=96,
                                             psf_kind="airy", psf_sigma_px=0.0)))
    out = tmp_path / "f.exr"
    rc = main(["render", "--scene", str(toml), "--omega", "0", "--defocus-um", defocus,
               "--noise", "none", "--out", str(out)])
    assert rc == 0
    frame, _ = read_frame(out)
    assert frame.meta["scene"]["sensor"]["psf_kind"] == kind
    assert frame.meta["scene"]["sensor"]["psf_wavelength_nm"] == 550.0

"""Lens prescriptions (scenes/lenses/*.toml) and the sequential tracer (sim/optics/_raytrace.py),
checked
against the thick-lens formula and against optiland, an optical-design library we did not
write (issue 24, deliverable 3).

The reference traces the same prescription with optiland's own copy of the SCHOTT catalogue
(so a mistyped coefficient in our TOML shows up twice: in the glass test and in the traces).
The spot comparisons hand both tracers the same rays (our lattice, expressed as optiland's
normalised pupil coordinates on its own paraxial entrance pupil) and let each decide which
rays its apertures pass and where they land.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from starbench.scenes import ConfigError, lens_from_dict, lens_names, load_lens
from starbench.sim import (
    beam_launch,
    best_focus_mm,
    lens_summary,
    paraxial,
    spot_on_plane,
    trace_rays,
)

PIXEL_MM = 0.015  # Table 1's 15 um pixel
FIELDS_DEG = (0.0, 4.0, 8.0, 11.3)  # on axis, ..., the 1024 px frame's corner (11.24 deg)
DEFOCUS_MM = 0.080  # delta: the detector 80 um behind best focus
WAVELENGTH_NM = 550.0

# Issue 24's tolerances (tracer vs the reference library)
EFL_RTOL = 1e-4  # 0.01 %
CENTROID_ATOL_MM = 0.01 * PIXEL_MM  # 0.01 px
RMS_RTOL = 0.01  # 1 %
RI_ATOL = 0.005  # 0.5 % of the on-axis star's flux
# Glass: our Sellmeier transcription vs optiland's catalogue copy, same published formula
INDEX_ATOL = 1e-9
# Thick-lens formula vs the paraxial matrices: both exact, only rounding differs
ANALYTIC_RTOL = 1e-12
# Rays across the pupil's diameter for the comparisons (~1e5 rays per field)
RAYS_ACROSS = 301
# The compared beam covers 1.3 paraxial pupil radii (it must overfill the real pupil at every
# field); optiland launches it from a nominal pupil 1.35 radii wide (its coordinates stop at 1)
BEAM_OVERFILL = 1.3
LAUNCH_OVERFILL = 1.35


# ----------------------------------------------------------------------------- prescriptions

def test_shipped_lenses_load():
    assert {"double_gauss", "singlet_bk7"} <= set(lens_names())
    for name in lens_names():
        lens = load_lens(name)
        assert lens.surfaces[lens.stop_index].stop
        assert lens.source and all(g.catalogue for g in lens.glasses)


def test_double_gauss_is_table_1():
    """Scaled to the paper's optics: EFL 54.646 mm, entrance pupil 40 mm (f/1.37)."""
    px = paraxial(load_lens("double_gauss"), WAVELENGTH_NM)
    assert px.efl_mm == pytest.approx(54.646, rel=1e-6)
    assert 2 * px.entrance_pupil_radius_mm == pytest.approx(40.0, rel=1e-6)


def _singlet_dict(**surface0):
    d = {"name": "t", "surface": [
        {"radius_mm": 50.0, "thickness_mm": 5.0, "material": "N-BK7", "semi_diameter_mm": 10.0,
         "stop": True},
        {"radius_mm": -50.0, "thickness_mm": 47.0, "material": "air", "semi_diameter_mm": 10.0}],
        "glass": {"N-BK7": {"b1": 1.03961212, "b2": 0.231792344, "b3": 1.01046945,
                            "c1_um2": 0.00600069867, "c2_um2": 0.0200179144,
                            "c3_um2": 103.560653, "catalogue": "SCHOTT"}}}
    d["surface"][1].update(surface0)
    return d


@pytest.mark.parametrize(("key", "value", "words"), [
    ("semi_diameter_mm", -1.0, ["surface 1", "semi_diameter_mm", "> 0 mm", "-1.0"]),
    ("semi_diameter_mm", 60.0, ["surface 1", "semi_diameter_mm", "|radius_mm| = 50 mm", "60.0"]),
    ("thickness_mm", float("nan"), ["surface 1", "thickness_mm", "mm", "nan"]),
    ("thickness_mm", -2.0, ["surface 1", "thickness_mm", ">= 0 mm", "-2.0"]),
    ("radius_mm", "flat", ["surface 1", "radius_mm", "number (mm)", "'flat'"]),
    ("material", "N-SF6", ["surface 1", "material", "['N-BK7', 'air']", "'N-SF6'"]),
    ("stop", True, ["exactly one surface", "stop", "[0, 1]"]),
    ("colour", "red", ["surface 1", "unknown keys", "colour"]),
])
def test_loader_errors_name_surface_field_unit_value(key, value, words):
    with pytest.raises(ConfigError) as err:
        lens_from_dict(_singlet_dict(**{key: value}))
    for w in words:
        assert w in str(err.value)


def test_loader_refuses_crossing_surfaces_and_glass_in_image_space():
    with pytest.raises(ConfigError, match="surface 0: thickness_mm 0.1 mm makes it cross"):
        d = _singlet_dict()
        d["surface"][0]["thickness_mm"] = 0.1
        lens_from_dict(d)
    with pytest.raises(ConfigError, match="surface 1: material must be 'air'"):
        lens_from_dict(_singlet_dict(material="N-BK7"))


def test_lens_is_frozen_and_hashable():
    lens = load_lens("double_gauss")
    assert hash(lens) == hash(load_lens("double_gauss"))
    with pytest.raises(AttributeError):
        lens.name = "x"


# ----------------------------------------------------------------------------- analytic

def test_singlet_thick_lens_focal_length():
    """1/f = (n − 1)[1/R1 − 1/R2 + (n − 1) t / (n R1 R2)], BFD = f (1 − (n − 1) t / (n R1))."""
    lens = load_lens("singlet_bk7")
    s0, s1 = lens.surfaces
    for wl in (450.0, 550.0, 800.0):
        n = float(lens.glass("N-BK7").index(wl))
        r1, r2, t = s0.radius_mm, s1.radius_mm, s0.thickness_mm
        f = 1.0 / ((n - 1) * (1 / r1 - 1 / r2 + (n - 1) * t / (n * r1 * r2)))
        px = paraxial(lens, wl)
        assert px.efl_mm == pytest.approx(f, rel=ANALYTIC_RTOL)
        assert px.bfd_mm == pytest.approx(f * (1 - (n - 1) * t / (n * r1)), rel=ANALYTIC_RTOL)


def test_n_bk7_index_is_the_catalogue_value():
    """N-BK7 nd = 1.51680 at the d line (587.56 nm), SCHOTT's data sheet."""
    n = load_lens("singlet_bk7").glass("N-BK7").index(587.5618)
    assert n == pytest.approx(1.51680, abs=1e-5)


def test_snell_and_flat_plate():
    """A tilted ray through a flat plate leaves parallel to itself, shifted by the plate."""
    lens = lens_from_dict({"name": "plate", "surface": [
        {"radius_mm": 0.0, "thickness_mm": 10.0, "material": "g", "semi_diameter_mm": 50.0,
         "stop": True},
        {"radius_mm": 0.0, "thickness_mm": 10.0, "material": "air", "semi_diameter_mm": 50.0}],
        "glass": {"g": {"b1": 1.25, "b2": 0.0, "b3": 0.0, "c1_um2": 0.0, "c2_um2": 0.0,
                        "c3_um2": 0.0, "catalogue": "n = 1.5 exactly"}}})
    th = math.radians(20.0)
    d0 = np.array([[0.0, math.sin(th), math.cos(th)]])
    arr = ([0.0, 0.0], lens.vertex_z_mm(), [50.0, 50.0], lens.indices(550.0))
    p, d, ok = trace_rays(*arr, np.array([[0.0, 0.0, -1.0]]), d0)
    assert ok[0]
    np.testing.assert_allclose(d, d0, atol=1e-15)
    th_in = math.asin(math.sin(th) / 1.5)  # Snell
    want_y = math.tan(th) + 10.0 * math.tan(th_in)
    assert p[0, 1] == pytest.approx(want_y, rel=1e-14)


@settings(max_examples=25, deadline=None)
@given(phi=st.floats(-math.pi, math.pi), field=st.floats(0.0, 11.3),
       wavelength=st.floats(420.0, 950.0))
def test_trace_is_rotationally_symmetric(phi, field, wavelength):
    """Turning the incoming rays about the axis turns the traced rays by the same angle."""
    lens = load_lens("double_gauss")
    arr = ([s.curvature_per_mm for s in lens.surfaces], lens.vertex_z_mm(),
           [s.semi_diameter_mm for s in lens.surfaces], lens.indices(wavelength))
    o, d, _, _ = beam_launch(lens, field, wavelength, rays_across=21)
    rot = np.array([[math.cos(phi), -math.sin(phi), 0.0], [math.sin(phi), math.cos(phi), 0.0],
                    [0.0, 0.0, 1.0]])
    p1, d1, ok1 = trace_rays(*arr, o, d)
    p2, d2, ok2 = trace_rays(*arr, o @ rot.T, d @ rot.T)
    # rays on an aperture's rim may go either way by rounding; none of the lattice's do here
    np.testing.assert_array_equal(ok1, ok2)
    np.testing.assert_allclose(p2[ok2], p1[ok1] @ rot.T, atol=1e-9)
    np.testing.assert_allclose(d2[ok2], d1[ok1] @ rot.T, atol=1e-12)


# ----------------------------------------------------------------------------- the reference

def _scalar(v) -> float:
    return float(np.asarray(v, dtype=float).reshape(-1)[0])


def _optiland(lens, image_distance_mm, *, launch_epd_mm=None):
    """The prescription as an optiland Optic: tools/lens_figure.py's ``optiland_optic`` (its
    catalogue glass, every semi-diameter a radial aperture, the stop's size fixing the pupil
    unless ``launch_epd_mm`` is given), the image plane where we ask."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "tools" / "lens_figure.py"
    spec = importlib.util.spec_from_file_location("lens_figure", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    assert mod.FIELDS_DEG == FIELDS_DEG and mod.WAVELENGTH_NM == WAVELENGTH_NM
    return mod.optiland_optic(lens, image_distance_mm, launch_epd_mm)


@pytest.fixture(scope="module", params=["double_gauss", "singlet_bk7"])
def traced(request):
    pytest.importorskip("optiland", reason="optiland (the test extra) is not installed")
    lens = load_lens(request.param)
    best = lens_summary(lens, wavelength_nm=WAVELENGTH_NM, fields_deg=FIELDS_DEG,
                        rays_across=RAYS_ACROSS)
    defocused = lens_summary(lens, wavelength_nm=WAVELENGTH_NM, fields_deg=FIELDS_DEG,
                             rays_across=RAYS_ACROSS, defocus_mm=DEFOCUS_MM)
    return lens, best, defocused


pytestmark = pytest.mark.filterwarnings(
    # optiland's numba kernels trip numba's own pedantic IR check (a numba-internal warning)
    "ignore::numba.core.errors.NumbaIRAssumptionWarning")


def test_glass_matches_optiland_catalogue(traced):
    from optiland.materials import Material

    lens = traced[0]
    wl = np.array([400.0, 486.1, 550.0, 656.3, 800.0, 1000.0])
    for g in lens.glasses:
        ref = np.asarray(Material(g.name, "schott").n(wl * 1e-3), dtype=float)
        np.testing.assert_allclose(g.index(wl), ref, rtol=0, atol=INDEX_ATOL, err_msg=g.name)


def test_efl_bfd_vs_optiland(traced):
    lens, best, _ = traced
    o = _optiland(lens, best.best_focus_mm)
    efl = _scalar(o.paraxial.f2())
    bfd = _scalar(o.paraxial.F2()) + best.best_focus_mm  # F2 is from the image plane
    epd = _scalar(o.paraxial.EPD())
    assert best.efl_mm == pytest.approx(efl, rel=EFL_RTOL)
    assert best.bfd_mm == pytest.approx(bfd, rel=EFL_RTOL)
    assert best.entrance_pupil_diameter_mm == pytest.approx(epd, rel=EFL_RTOL)
    print(f"{lens.name}: EFL {best.efl_mm:.9f} vs {efl:.9f} mm "
          f"({best.efl_mm / efl - 1:+.2e}); BFD {best.bfd_mm:.9f} vs {bfd:.9f} mm")


@pytest.mark.parametrize("wavelength_nm", [450.0, 656.3, 900.0])
def test_efl_bfd_per_wavelength_vs_optiland(traced, wavelength_nm):
    """The Sellmeier index per wavelength: the chromatic change of focus and focal length."""
    lens, best, _ = traced
    o = _optiland(lens, best.best_focus_mm)
    o.wavelengths.add(value=wavelength_nm * 1e-3, is_primary=True)
    px = paraxial(lens, wavelength_nm)
    assert px.efl_mm == pytest.approx(_scalar(o.paraxial.f2()), rel=EFL_RTOL)
    bfd = _scalar(o.paraxial.F2()) + best.best_focus_mm
    assert px.bfd_mm == pytest.approx(bfd, rel=EFL_RTOL)
    assert px.efl_mm != pytest.approx(best.efl_mm, rel=1e-5)  # glass disperses


def _reference_spot(lens, field_deg, image_distance_mm):
    """optiland's trace of our lattice of rays at ``field_deg`` onto the image plane."""
    r_ep = paraxial(lens, WAVELENGTH_NM).entrance_pupil_radius_mm
    o = _optiland(lens, image_distance_mm, launch_epd_mm=2 * LAUNCH_OVERFILL * r_ep)
    ep_z = _scalar(o.paraxial.entrance_pupil_axial_position())
    r_launch = _scalar(o.paraxial.EPD()) / 2
    origins, dirs, _, rim = beam_launch(lens, field_deg, WAVELENGTH_NM, rays_across=RAYS_ACROSS,
                                        overfill=BEAM_OVERFILL)
    at_pupil = spot_on_plane(origins, dirs, ep_z)  # the same lines, where they cross the pupil
    rays = o.trace_generic(0.0, field_deg / max(FIELDS_DEG), at_pupil[:, 0] / r_launch,
                           at_pupil[:, 1] / r_launch, WAVELENGTH_NM * 1e-3)
    x, y, i = (np.asarray(a, dtype=float) for a in (rays.x, rays.y, rays.i))
    ok = (i > 0) & np.isfinite(x) & np.isfinite(y)
    assert not np.any(ok & rim), "the reference beam does not overfill the apertures"
    return np.stack([x[ok], y[ok]], axis=1), len(origins), ok.sum()


def _chief_ray_reference(lens, field_deg, image_distance_mm):
    o = _optiland(lens, image_distance_mm)
    o.ray_tracer.set_aiming("iterative", max_iter=50, tol=1e-12)
    rays = o.trace_generic(0.0, field_deg / max(FIELDS_DEG), 0.0, 0.0, WAVELENGTH_NM * 1e-3)
    stop_y = float(np.asarray(o.surfaces.y)[lens.stop_index + 1][0])
    return float(np.asarray(rays.y, dtype=float)[0]), stop_y


@pytest.mark.parametrize("which", ["best", "defocused"])
def test_fields_vs_optiland(traced, which):
    """Per field: chief-ray height, spot centroid, RMS radius, relative illumination."""
    lens, best, defocused = traced
    summary = best if which == "best" else defocused
    rows = []
    for f in summary.fields:
        h_ref, stop_y = _chief_ray_reference(lens, f.field_deg, summary.detector_distance_mm)
        assert abs(stop_y) < 1e-6, "optiland's chief ray did not reach the stop's centre"
        xy, _, n_ok = _reference_spot(lens, f.field_deg, summary.detector_distance_mm)
        cen = xy.mean(axis=0)
        rms = float(np.sqrt(np.mean(np.sum((xy - cen) ** 2, axis=1))))
        rows.append((f, h_ref, cen, rms, n_ok))
    n0 = rows[0][4]
    for f, h_ref, cen, rms, n_ok in rows:
        ri_ref = math.cos(math.radians(f.field_deg)) * n_ok / n0
        print(f"{lens.name} {which} {f.field_deg:5.1f} deg: chief {f.chief_ray_y_mm:.7f} vs "
              f"{h_ref:.7f} mm ({(f.chief_ray_y_mm - h_ref) / PIXEL_MM:+.1e} px); centroid "
              f"{f.centroid_y_mm:.7f} vs {cen[1]:.7f} mm "
              f"({(f.centroid_y_mm - cen[1]) / PIXEL_MM:+.1e} px); RMS {f.rms_radius_mm:.6f} vs "
              f"{rms:.6f} mm ({f.rms_radius_mm / rms - 1:+.1e}); RI {f.relative_illumination:.5f}"
              f" vs {ri_ref:.5f} ({f.relative_illumination - ri_ref:+.1e})")
        assert f.chief_ray_y_mm == pytest.approx(h_ref, abs=CENTROID_ATOL_MM)
        assert f.centroid_x_mm == pytest.approx(cen[0], abs=CENTROID_ATOL_MM)
        assert f.centroid_y_mm == pytest.approx(cen[1], abs=CENTROID_ATOL_MM)
        assert f.rms_radius_mm == pytest.approx(rms, rel=RMS_RTOL)
        assert f.relative_illumination == pytest.approx(ri_ref, abs=RI_ATOL)


def test_best_focus_is_the_reference_minimum(traced):
    """optiland's on-axis RMS on our best-focus plane is below its RMS 5 um either side."""
    lens, best, _ = traced
    rms = []
    for dz in (-0.005, 0.0, 0.005):
        xy, _, _ = _reference_spot(lens, 0.0, best.best_focus_mm + dz)
        rms.append(float(np.sqrt(np.mean(np.sum((xy - xy.mean(axis=0)) ** 2, axis=1)))))
    assert rms[1] < rms[0] and rms[1] < rms[2]


def test_best_focus_closed_form_matches_a_scan():
    lens = load_lens("singlet_bk7")
    z = best_focus_mm(lens, WAVELENGTH_NM, rays_across=101)
    dz = np.linspace(-0.2, 0.2, 81)
    o, d, _, _ = beam_launch(lens, 0.0, WAVELENGTH_NM, rays_across=101)
    arr = ([s.curvature_per_mm for s in lens.surfaces], lens.vertex_z_mm(),
           [s.semi_diameter_mm for s in lens.surfaces], lens.indices(WAVELENGTH_NM))
    p, dd, ok = trace_rays(*arr, o, d)
    z_last = lens.vertex_z_mm()[-1]
    scan = [np.mean(np.sum((xy - xy.mean(axis=0)) ** 2, axis=1))
            for xy in (spot_on_plane(p[ok], dd[ok], z_last + z + e) for e in dz)]
    assert int(np.argmin(scan)) == 40


# ----------------------------------------------------------------------------- scenes

def test_scenes_choose_the_optics():
    from starbench.scenes import load_scene

    assert load_scene("star1000").sensor.optics == "psf"  # Table 1's Gaussian stays
    assert load_scene("star1000").sensor.lens is None
    sc = load_scene("star1000_lens")
    assert sc.sensor.optics == "lens:double_gauss"
    assert sc.sensor.lens == load_lens("double_gauss")
    for bad in ("lens:nope", "gauss", 3.0, "lens:"):
        with pytest.raises(ConfigError, match=r"optics must be one of \['psf', 'lens:double"):
            load_scene("star1000", optics=bad)


def test_lens_scene_round_trips_through_toml(tmp_path):
    from starbench.scenes import load_scene, scene_to_toml

    sc = load_scene("star1000_lens")
    path = tmp_path / "s.toml"
    path.write_text(scene_to_toml(sc), encoding="utf-8")
    assert load_scene(path) == sc


def test_unknown_lens_and_bad_glass():
    with pytest.raises(ConfigError, match=r"unknown lens 'nope'; valid: \['double_gauss'"):
        load_lens("nope")
    d = _singlet_dict()
    d["glass"]["N-BK7"]["catalogue"] = ""
    with pytest.raises(ConfigError, match="glass 'N-BK7': catalogue must name the source"):
        lens_from_dict(d)
    d = _singlet_dict()
    d["glass"]["N-BK7"]["b1"] = -1.0
    with pytest.raises(ConfigError, match="glass 'N-BK7': b1 must be >= 0, got -1.0"):
        lens_from_dict(d)


def test_scene_info_prints_the_lens(capsys):
    import json

    from starbench.eval.cli import main

    assert main(["scene", "info", "--scene", "star1000_lens", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    want = lens_summary(load_lens("double_gauss"), fields_deg=(), defocus_mm=0.080)
    assert d["lens"]["efl_mm"] == pytest.approx(54.646, rel=1e-6)
    assert d["lens"]["bfd_mm"] == pytest.approx(want.bfd_mm, rel=1e-12)
    assert d["detector_distance_mm"] == pytest.approx(want.best_focus_mm + 0.080, rel=1e-12)
    assert main(["scene", "info", "--json"]) == 0
    assert "lens" not in json.loads(capsys.readouterr().out)

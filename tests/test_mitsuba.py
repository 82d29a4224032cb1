"""The Mitsuba renderer (thin-lens sensor plugin + particle tracer) against references it
does not share code with.

- An independent reference written here (``_disk_reference``): the geometric-optics image
  of a star, its exact track (scipy rotations, the pinhole written out) convolved with a
  uniform disk of the thin lens' radius, integrated over pixels by quadrature; compared per
  pixel with a chi-square on the Monte Carlo variance of independent renders.
- Closed forms: a uniform disk's <r^2> = R^2 / 2, a point source's cos(theta) falloff, the
  time average of a roll arc.
- The analytic renderer (written separately: erf-integrated Gaussians, tabulated disks) for
  per-star flux and centroid (the issue's 0.01 px and 0.5 %).
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest
from _disk_reference import disk_pixels, moments
from scipy.spatial.transform import Rotation

from starbench.catalog import unit_to_radec
from starbench.scenes import load_scene, sensor_from_icrs
from starbench.sim import LABEL_COLUMNS, field_stars, render

try:
    from starbench.sim.mitsuba import load_mitsuba, render_mitsuba

    _mi, _dr, VARIANT = load_mitsuba()
    _SKIP = None if not VARIANT.startswith("scalar") else (
        f"Mitsuba variant {VARIANT}: the renderer needs llvm_ad_mono (install libllvm19)")
except ImportError as exc:  # Mitsuba missing or no variant can run
    VARIANT = None
    _SKIP = f"Mitsuba cannot run here: {exc}"

pytestmark = pytest.mark.skipif(_SKIP is not None, reason=_SKIP or "")

# The issue's agreement criteria: per-star centroids within 0.01 px, fluxes within 0.5 %.
CENTROID_ATOL_PX = 0.01
FLUX_RTOL = 5e-3
# Flux of one render: each particle carries E_k / g_k x cos(theta); for a static star the
# window sum is E cos(theta) to float32 accumulation.
FALLOFF_RTOL = 1e-4
# The must-show: the blur radius from the second moment within 2 %.
RADIUS_RTOL = 0.02

SMALL = {"width_px": 192, "height_px": 192, "mag_limit": 8.5}
DEFOCUS = {"psf_kind": "pillbox", "defocus_um": 80.0, "psf_sigma_px": 0.0}
CASES = {"static": {}, "roll_z": {"omega_deg_s": 10.0, "axis": "z"},
         "cross_x": {"omega_deg_s": 10.0, "axis": "x"}}


def _pinhole_dirs(scene, xy_px):
    """Unit sensor-frame directions of pixel positions (the pinhole, written out)."""
    s = scene.sensor
    cx, cy = (s.width_px - 1) / 2.0, (s.height_px - 1) / 2.0
    xy = np.asarray(xy_px, dtype=float)
    v = np.stack([(xy[:, 0] - cx) / s.focal_length_px, (xy[:, 1] - cy) / s.focal_length_px,
                  np.ones(len(xy))], axis=1)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def _stars_at(scene, xy_px, v_mag=5.0):
    v = _pinhole_dirs(scene, xy_px)
    ra, dec = unit_to_radec(v @ sensor_from_icrs(scene.pointing))
    return pd.DataFrame({"tyc_id": [f"T-{i}" for i in range(len(ra))], "ra_deg": ra,
                         "dec_deg": dec, "v_mag": np.full(len(ra), v_mag)})


def _exact_track(scene, xy0_px, n_times):
    """Pixel positions at midpoint times of a star starting at xy0: v(t) = R(-omega t) v0
    (scipy's rotation), projected through the pinhole."""
    s = scene.sensor
    v0 = _pinhole_dirs(scene, [xy0_px])[0]
    t = (np.arange(n_times) + 0.5) / n_times * s.exposure_s
    rot = Rotation.from_rotvec(-t[:, None] * scene.motion.omega_rad_s[None, :])
    v = rot.apply(v0)
    cx, cy = (s.width_px - 1) / 2.0, (s.height_px - 1) / 2.0
    return cx + s.focal_length_px * v[:, 0] / v[:, 2], cy + s.focal_length_px * v[:, 1] / v[:, 2]


def _cos_theta(scene):
    s = scene.sensor
    x = (np.arange(s.width_px) - (s.width_px - 1) / 2) / s.focal_length_px
    y = (np.arange(s.height_px) - (s.height_px - 1) / 2) / s.focal_length_px
    return 1.0 / np.sqrt(1.0 + x[None, :] ** 2 + y[:, None] ** 2)


def _chi2_per_pixel(scene, stars, refs, j0, i0, *, replicas, spp):
    """chi^2 / dof of the mean of independent renders against each of ``refs`` (e-), with
    each pixel's variance estimated from the renders, on the pixels holding >= 2 % of the
    peak in either (where the disk only grazes a pixel a few particles land in it and the
    replicas' spread is far from Gaussian)."""
    h, w = refs[0].shape
    imgs = np.stack([render_mitsuba(scene, stars, replicas=1, samples_per_px=spp, seed=r)
                     .clean_e[i0:i0 + h, j0:j0 + w].astype(np.float64) for r in range(replicas)])
    mean = imgs.mean(axis=0)
    var_mean = imgs.var(axis=0, ddof=1) / replicas
    floor = (1e-6 * mean.max()) ** 2  # float32 resolution
    out = []
    for ref in refs:
        use = (ref >= 0.02 * ref.max()) | (mean >= 0.02 * ref.max())
        out.append(float(((mean - ref) ** 2 / np.maximum(var_mean, floor))[use].mean()))
    return (*out, mean)


@pytest.mark.parametrize(("motion", "xy0"), [({}, (511.5, 511.5)), ({}, (100.3, 900.7)),
                                             ({"omega_deg_s": 10.0, "axis": "x"}, (300.3, 380.7)),
                                             ({"omega_deg_s": 10.0, "axis": "z"}, (900.2, 200.6))])
def test_per_pixel_chi_square_against_the_geometric_optics_image(motion, xy0):
    """The frame of one defocused star (no Gaussian) is its exact track convolved with the
    uniform disk of the thin lens' radius, pixel-integrated (computed here by quadrature):
    chi^2 / dof on the Monte Carlo variance of 16 independent renders is that of noise alone
    (t^2 with 15 dof: mean 15/13; measured 0.93, 0.24, 1.22, 1.14 for the four cases), and a
    disk 2 % larger is rejected (chi^2 / dof 12 to 124)."""
    sc = load_scene("star1000", **DEFOCUS, **motion)
    stars = _stars_at(sc, [xy0])
    e = sc.sensor.electrons_for_mag(5.0)
    r = sc.sensor.pillbox_radius_px
    xs, ys = _exact_track(sc, xy0, 1 if not motion else 4000)
    f_px = sc.sensor.focal_length_px
    cos = 1.0 / np.sqrt(1.0 + ((xs - 511.5) ** 2 + (ys - 511.5) ** 2) / f_px ** 2)
    j0, i0 = int(math.floor(xs.min() - r)) - 2, int(math.floor(ys.min() - r)) - 2
    shape = (int(math.ceil(ys.max() + r)) + 3 - i0, int(math.ceil(xs.max() + r)) + 3 - j0)
    # the point source's collected light: cos(theta) of the pupil along the track
    ref = e * disk_pixels(xs, ys, r, j0, i0, shape, weights=cos)
    ref_big = e * disk_pixels(xs, ys, 1.02 * r, j0, i0, shape, weights=cos)
    chi2, chi2_big, mean = _chi2_per_pixel(sc, stars, [ref, ref_big], j0, i0, replicas=16,
                                           spp=64)
    # the upper bound is the test (a systematic difference raises chi^2); a few pixels of a
    # static disk can sit low (0.24 seen at 16 pixels: the replicas' scrambles are not
    # Gaussian errors), which says only that the error is smaller than estimated
    assert 0.1 < chi2 < 2.0, chi2
    assert chi2_big > 3.0, chi2_big
    assert mean.sum() == pytest.approx(ref.sum(), rel=1e-3)


@pytest.mark.parametrize("xy0", [(511.5, 511.5), (511.8, 512.3), (100.3, 900.7),
                                 (980.2, 40.9)])
def test_blur_radius_and_centroid_from_the_frame(xy0):
    """Static, no Gaussian: the radius from the second moment, <r^2> = R^2 / 2 for a uniform
    disk after the pixel term (its exact value for this disk and sub-pixel phase, from the
    quadrature reference, not Sheppard's 1/6 px^2), equals (D/2) delta / f / pitch within
    2 %; the centroid matches the label (``x/y_centroid_px``: the pixel-sampled centroid, which
    carries the pixel-integration bias of a sharp disk) within 0.01 px, and that label agrees
    with the quadrature reference's centroid."""
    sc = load_scene("star1000", **DEFOCUS)
    s = sc.sensor
    r_issue = (s.aperture_mm / 2) * (s.defocus_um * 1e-3) / s.focal_length_mm \
        / (s.pixel_pitch_um * 1e-3)
    f = render_mitsuba(sc, _stars_at(sc, [xy0]))
    lab = f.labels.iloc[0]
    assert (lab.x_start_px, lab.y_start_px) == pytest.approx(xy0, abs=1e-6)
    half = 6
    j0, i0 = int(round(xy0[0])) - half, int(round(xy0[1])) - half
    win = f.clean_e[i0:i0 + 2 * half + 1, j0:j0 + 2 * half + 1]
    _, xm, ym, r2 = moments(win, j0, i0)
    ref = disk_pixels(*xy0, s.pillbox_radius_px, j0, i0, win.shape)
    _, xr, yr, r2_ref = moments(ref, j0, i0)
    pixel_term = r2_ref - s.pillbox_radius_px ** 2 / 2
    radius = math.sqrt(2.0 * (r2 - pixel_term))
    assert radius == pytest.approx(r_issue, rel=RADIUS_RTOL)
    assert radius == pytest.approx(s.pillbox_radius_px, rel=5e-3)
    # the label's pixel-sampled centroid (bilinear-CDF table) vs the quadrature reference's
    assert abs(lab.x_centroid_px - xr) < 2e-3 and abs(lab.y_centroid_px - yr) < 2e-3
    assert abs(xm - lab.x_centroid_px) < CENTROID_ATOL_PX
    assert abs(ym - lab.y_centroid_px) < CENTROID_ATOL_PX
    assert abs(xm - xr) < 6e-3 and abs(ym - yr) < 6e-3  # a few x the MC error of one frame


@pytest.mark.parametrize("psf", ["defocus", "gaussian"])
@pytest.mark.parametrize("case", list(CASES))
def test_agrees_with_analytic_per_star(case, psf):
    """Each field star alone: Mitsuba (cos falloff divided out per pixel) vs analytic, with
    the same geometric defocus (or in focus with the Gaussian)."""
    sc = load_scene("star1000", **SMALL, **CASES[case], **(DEFOCUS if psf == "defocus" else {}))
    stars = field_stars(sc)
    cos = _cos_theta(sc)
    compared = 0
    for i in range(len(stars)):
        one = stars.iloc[[i]].reset_index(drop=True)
        fa = render(sc, one)
        if len(fa.labels) == 0 or fa.labels.in_frame_fraction.iloc[0] < 0.999:
            continue
        fm = render_mitsuba(sc, one, seed=i)
        ta, xa, ya, _ = moments(fa.clean_e, 0, 0)
        tm, xm, ym, _ = moments(fm.clean_e / cos, 0, 0)
        assert tm == pytest.approx(ta, rel=FLUX_RTOL)
        assert math.hypot(xm - xa, ym - ya) < CENTROID_ATOL_PX
        compared += 1
    assert compared >= 3


@pytest.mark.parametrize("motion", [{"axis": "x"}, {"axis": "y", "readout_direction": "up"}])
def test_rolling_readout_agrees_with_analytic(motion):
    """Rolling read-out: each row keeps the particles of its own shutter window (the
    sensor plugin); per-star flux and centroid as the analytic renderer's gated tracks."""
    sc = load_scene("star1000_rolling", omega_deg_s=10.0, **motion, **DEFOCUS)
    cos = _cos_theta(sc)
    for k, xy in enumerate([(500.3, 300.7), (200.2, 800.9)]):
        st = _stars_at(sc, [xy])
        fa, fm = render(sc, st), render_mitsuba(sc, st, seed=k)
        ta, xa, ya, _ = moments(fa.clean_e, 0, 0)
        tm, xm, ym, _ = moments(fm.clean_e / cos, 0, 0)
        assert tm == pytest.approx(ta, rel=FLUX_RTOL)
        assert math.hypot(xm - xa, ym - ya) < CENTROID_ATOL_PX
        assert fm.labels.t_first_s.iloc[0] == pytest.approx(fa.labels.t_first_s.iloc[0])


def test_labels_and_meta():
    """falloff='none': every star delivers electrons_for_mag; label columns, ids, in-frame
    fractions as the analytic renderer; the MC error is reported."""
    sc = load_scene("star1000", **SMALL, omega_deg_s=10.0, axis="z")
    stars = field_stars(sc)
    fa = render(sc, stars)
    fm = render_mitsuba(sc, stars, falloff="none")
    assert fm.clean_e.dtype == np.float32 and fm.clean_e.shape == fa.clean_e.shape
    assert fm.clean_e.min() >= 0.0
    assert list(fm.labels.columns) == LABEL_COLUMNS
    la, lm = fa.labels, fm.labels
    assert list(la.tyc_id) == list(lm.tyc_id)
    np.testing.assert_allclose(lm.in_frame_fraction, la.in_frame_fraction, atol=FLUX_RTOL)
    np.testing.assert_allclose(lm.electrons, la.electrons, rtol=1e-12)
    meta = fm.meta["mitsuba"]
    assert fm.meta["renderer"] == "mitsuba" and meta["variant"] == VARIANT
    assert meta["integrator"] == "ptracer" and meta["sensor"] == "starbench_thinlens"
    assert 0 < meta["mc_error_px"]["max"] < CENTROID_ATOL_PX
    assert fm.clean_e.sum() == pytest.approx((la.electrons * la.in_frame_fraction).sum(),
                                             rel=FLUX_RTOL)


def test_physical_falloff_is_cos_theta_of_the_star():
    """A point source's collected light falls off as cos(theta) (the pupil seen obliquely):
    frame sum / electrons_for_mag = cos(theta) at the star, on and far off axis."""
    sc = load_scene("star1000")
    pos = np.array([[511.5, 511.5], [40.25, 980.6], [900.0, 60.0]])
    stars = _stars_at(sc, pos)
    e = sc.sensor.electrons_for_mag(5.0)
    f = sc.sensor.focal_length_px
    cos_min = 1.0
    for k in range(len(pos)):
        fm = render_mitsuba(sc, stars.iloc[[k]].reset_index(drop=True))
        expected = 1.0 / math.sqrt(1.0 + ((pos[k] - 511.5) ** 2).sum() / f ** 2)
        assert fm.clean_e.sum(dtype=np.float64) / e == pytest.approx(expected, rel=FALLOFF_RTOL)
        assert fm.labels.electrons.iloc[0] / e == pytest.approx(expected, rel=FALLOFF_RTOL)
        _, xm, ym, r2 = moments(fm.clean_e, 0, 0)
        assert math.hypot(xm - pos[k, 0], ym - pos[k, 1]) < CENTROID_ATOL_PX
        # the Gaussian (sigma = 1 px) as a per-particle offset: <r^2> = 2 sigma^2 + 2 / 12
        assert r2 == pytest.approx(2.0 + 1.0 / 6.0, rel=0.02)
        cos_min = min(cos_min, expected)
    assert cos_min < 0.985  # the corner really is off axis: the falloff is 100x FALLOFF_RTOL


def test_roll_arc_and_deterministic():
    """A star far from the boresight under roll follows the arc: its centroid is the time
    average of the exact track (closed form for a circle); the same seed gives the same
    frame, bit for bit (the film is rendered on one Dr.Jit thread: issue 26), another seed
    another."""
    sc = load_scene("star1000", width_px=256, height_px=256, omega_deg_s=10.0, axis="z")
    x0, y0 = 240.0, 127.5
    stars = _stars_at(sc, [[x0, y0]])
    f1 = render_mitsuba(sc, stars, falloff="none", seed=5)
    f2 = render_mitsuba(sc, stars, falloff="none", seed=5)
    f3 = render_mitsuba(sc, stars, falloff="none", seed=6)
    peak = float(f1.clean_e.max())
    np.testing.assert_array_equal(f1.clean_e, f2.clean_e)
    assert np.abs(f1.clean_e - f3.clean_e).max() > 1e-3 * peak
    cx = cy = 127.5
    r = x0 - cx
    ang = math.radians(10.0) * sc.sensor.exposure_s
    _, xm, ym, _ = moments(f1.clean_e, 0, 0)
    mean_x = cx + r * math.sin(ang) / ang
    mean_y = cy - r * (1 - math.cos(ang)) / ang
    assert math.hypot(xm - mean_x, ym - mean_y) < CENTROID_ATOL_PX
    assert abs(ym - cy) > 0.5  # the star really moved along the arc


def test_bad_options():
    sc = load_scene("star1000", width_px=64, height_px=64)
    st = _stars_at(sc, [[30, 30]])
    with pytest.raises(ValueError, match="falloff must be one of"):
        render_mitsuba(sc, st, falloff="cos3")
    with pytest.raises(ValueError, match="samples_per_px must be a whole number >= 4"):
        render_mitsuba(sc, st, samples_per_px=2.5)
    with pytest.raises(ValueError, match="replicas must be a whole number >= 1"):
        render_mitsuba(sc, st, replicas=0)
    with pytest.raises(ValueError, match="psf_kind in"):
        render_mitsuba(sc.replace(psf_kind="table"), st)
    with pytest.raises(ValueError, match="variant must be one of"):
        load_mitsuba("cuda_ad_rgb")


def test_render_dispatch_and_cli(capsys, tmp_path):
    """render(..., renderer='mitsuba'), `starbench render --renderer mitsuba --defocus-um`
    and `starbench eval compare-renderers --json` (with "mc_error_px")."""
    import json

    from starbench.eval.cli import main
    from starbench.sim import read_frame

    sc = load_scene("star1000", width_px=64, height_px=64)
    f = render(sc, _stars_at(sc, [[20.0, 40.0]]), renderer="mitsuba")
    assert f.meta["renderer"] == "mitsuba"
    out = tmp_path / "m.exr"
    rc = main(["render", "--renderer", "mitsuba", "--omega", "0", "--defocus-um", "80",
               "--psf-sigma-px", "0", "--noise", "none", "--mag-limit", "5", "--out", str(out),
               "--json"])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    assert 0 < summary["mc_error_px"]["max"] < CENTROID_ATOL_PX
    back, _ = read_frame(out)
    assert back.meta["renderer"] == "mitsuba"
    assert back.meta["scene"]["sensor"]["psf_kind"] == "pillbox"
    rc = main(["eval", "compare-renderers", "--json", "--width-px", "128", "--height-px", "128",
               "--mag-limit", "8.5", "--max-stars", "4"])
    assert rc == 0
    res = json.loads(capsys.readouterr().out)
    assert [c["name"] for c in res["cases"]] == ["static", "roll_z", "cross_x"]
    assert 0 < res["mc_error_px"] < CENTROID_ATOL_PX
    for c in res["cases"]:
        if c["stars"]:
            assert c["max_centroid_diff_px"] < CENTROID_ATOL_PX
            assert c["rms_centroid_diff_px"] <= c["max_centroid_diff_px"]
            assert c["max_flux_diff_frac"] < FLUX_RTOL
            assert c["mc_error_px"] <= res["mc_error_px"]


def test_scalar_variant_is_refused():
    if VARIANT is None:
        pytest.skip("Mitsuba missing")
    if "scalar_rgb" not in _mi.variants():
        pytest.skip("no scalar_rgb in this build")
    sc = load_scene("star1000", width_px=32, height_px=32)
    with pytest.raises(ImportError, match="needs a vectorised Mitsuba variant"):
        render_mitsuba(sc, _stars_at(sc, [[14.3, 17.8]]), variant="scalar_rgb")
    load_mitsuba(VARIANT)  # leave the process on the variant the other tests use


def test_variant_choice(monkeypatch, tmp_path):
    """Env override; an LLVM older than 16 in DRJIT_LIBLLVM_PATH is never handed to Dr.Jit."""
    from starbench.sim.mitsuba import _variant

    monkeypatch.setenv(_variant.VARIANT_ENV, "scalar_rgb")
    assert _variant.choose_variant() == "scalar_rgb"
    assert _variant.choose_variant("llvm_ad_mono") == "llvm_ad_mono"  # argument beats env
    assert _variant.choose_variant("cuda_ad_mono") == "cuda_ad_mono"  # selectable
    monkeypatch.delenv(_variant.VARIANT_ENV)
    old = tmp_path / "libLLVM-15.so.1"
    old.write_bytes(b"")
    monkeypatch.setenv(_variant.LLVM_ENV, str(old))
    monkeypatch.setattr(_variant, "_LLVM_CANDIDATES", ())
    assert _variant.find_libllvm() is None
    assert _variant.choose_variant() == "scalar_rgb"
    new = tmp_path / "libLLVM.so.19.1"
    new.write_bytes(b"")
    monkeypatch.setenv(_variant.LLVM_ENV, str(new))
    assert _variant.find_libllvm() == str(new)
    assert _variant.choose_variant() == "llvm_ad_mono"


def test_particle_tracing_beats_path_tracing_at_equal_error():
    """The integrator choice, measured (``_integrators``): on Mitsuba's own thin lens and a
    distant disk star, ptracer at 64 spp has a smaller centroid error than path at 4096 spp
    (64x fewer samples). Which is faster in wall time is the benchmark's to say (it moves with
    the machine's load), not this test's."""
    from starbench.sim.mitsuba._integrators import compare_integrators

    res = compare_integrators(seeds=3)
    pt = {r["spp"]: r for r in res["integrators"]["ptracer"]["runs"]}
    pa = {r["spp"]: r for r in res["integrators"]["path"]["runs"]}
    assert pt[64]["rms_error_px"] < pa[4096]["rms_error_px"]

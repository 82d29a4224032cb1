"""The PSF atlas of a traced lens (sim/renderers/_lens_atlas.py) and the analytic renderer through
it, checked
against the sequential trace itself (sim/optics/_raytrace.py's ``spot_rays``, which
tests/test_lens.py
checks against optiland): issue 24, deliverable 4.

The references trace every star directly, with 301 rays across the pupil (the atlas uses 201)
at the star's own field angle (the atlas interpolates between nodes 16 px apart), rotated to
the star's azimuth about the principal point, and count each ray in the pixel it lands in:
the exact pixel image of the traced spot, whose centroid differs from the rays' own by a
sub-pixel-phase bias (up to 0.031 px here) that the renderer reproduces. Frames are 1100 px
square so that the 11.3 deg field (728 px from the centre along the diagonal) is wholly
inside.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pandas as pd
import pytest

from starbench.catalog import unit_to_radec
from starbench.scenes import load_scene, sensor_from_icrs
from starbench.sim import camera_for, render, spot_rays

FIELDS_DEG = (0.0, 4.0, 8.0, 11.3)  # on axis ... star1000's corner (11.24 deg)
WAVELENGTH_NM = 550.0
FRAME_PX = 1100
# rays across the pupil of the direct traces (as tests/test_lens.py's comparisons)
REFERENCE_RAYS_ACROSS = 301
# Issue 24's tolerances: rendered star vs the trace
CENTROID_ATOL_PX = 0.01
RMS_RTOL = 0.01
FLUX_RTOL = 0.005
# The label is the pixel image's centroid, summed in float64 from the same deposits the
# float32 frame holds: they differ by the float32 rounding of ~1e6 e- stars
LABEL_ATOL_PX = 1e-4
# A star shifted by whole pixels: its rendered centroid moves as its traced image does
# (distortion's slope is <= 0.02, so the comparison is against the traced shift, not the input's)
SHIFT_ATOL_PX = 2e-3
# The rays' pixel image (each ray in the pixel it lands in) vs their geometric centroid and RMS
# radius: its sub-pixel-phase bias, measured up to 0.031 px and 3.6 % (with Sheppard's 1/12
# px^2 per axis removed) on axis at 550 nm (tools/lens_atlas_numbers.py); the renderer
# reproduces that image, so it is this far from the geometric figures
PIXEL_VAR_PX2 = 2.0 / 12.0
PHASE_BIAS_ATOL_PX = 0.04
PHASE_RMS_RTOL = 0.045


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """A fresh on-disk table cache for this module (and a fresh in-process one)."""
    from starbench.sim import _diskcache
    from starbench.sim.renderers import _lens_atlas as _atlas

    mp = pytest.MonkeyPatch()
    folder = tmp_path_factory.mktemp("tables")
    mp.setattr(_diskcache, "table_cache_dir", lambda: folder)  # the catalogue's cache stays
    _atlas._atlas_cached.cache_clear()
    yield
    _atlas._atlas_cached.cache_clear()
    mp.undo()


@pytest.fixture(scope="module")
def scene(cache):
    return load_scene("star1000_lens", wavelength_nm=WAVELENGTH_NM, width_px=FRAME_PX,
                      height_px=FRAME_PX, mag_limit=6.95)


def _pinhole_camera(scene):
    """The scene's camera without its lens distortion: these tests place stars at pinhole
    positions and trace them (scene.camera maps to the traced light centroid)."""
    return dataclasses.replace(camera_for(scene), distortion=None)


def _stars_at(scene, xy_px, v_mag=5.0):
    cam = _pinhole_camera(scene)
    xy = np.atleast_2d(xy_px)
    v = cam.unproject(xy[:, 0], xy[:, 1])
    ra, dec = unit_to_radec(v @ sensor_from_icrs(scene.pointing))
    return pd.DataFrame({"tyc_id": [f"T-{i}" for i in range(len(ra))], "ra_deg": ra,
                         "dec_deg": dec, "v_mag": np.full(len(ra), v_mag)})


def _pinhole(scene, field_deg, azimuth_rad):
    cam = _pinhole_camera(scene)
    r = cam.focal_length_px * math.tan(math.radians(field_deg))
    return np.array([cam.cx + r * math.cos(azimuth_rad), cam.cy + r * math.sin(azimuth_rad)])


def _traced(scene, xy_px):
    """The star at pinhole position ``xy_px`` traced directly: its rays' landing points on the
    frame (px) and the lens's collecting area for it (mm^2)."""
    from starbench.sim.renderers._lens_atlas import _detector_distance_mm

    s = scene.sensor
    cam = _pinhole_camera(scene)
    d = np.asarray(xy_px, dtype=float) - [cam.cx, cam.cy]
    rho = float(np.hypot(*d))
    er = d / rho if rho > 0 else np.array([1.0, 0.0])
    et = np.array([-er[1], er[0]])
    field = math.degrees(math.atan(rho / cam.focal_length_px))
    xy, area = spot_rays(s.lens, field, s.wavelength_nm,
                         detector_distance_mm=_detector_distance_mm(s.lens, s.defocus_um),
                         rays_across=REFERENCE_RAYS_ACROSS)
    xy = xy / (s.pixel_pitch_um * 1e-3)
    pts = np.array([cam.cx, cam.cy]) + np.outer(xy[:, 1], er) + np.outer(xy[:, 0], et)
    return pts, len(xy) * area


def _moments(img):
    """(sum, x, y, second moment about (x, y)) of a frame's non-zero pixels."""
    rows = np.flatnonzero(img.any(axis=1))
    cols = np.flatnonzero(img.any(axis=0))
    img = img[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1].astype(np.float64)
    yy, xx = np.mgrid[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1]
    tot = img.sum()
    x, y = (img * xx).sum() / tot, (img * yy).sum() / tot
    return tot, x, y, (img * ((xx - x) ** 2 + (yy - y) ** 2)).sum() / tot


def _pixel_image_stats(pts):
    """(x, y, second moment) of the rays' own pixel image: each ray (equal power) counted in
    the pixel it lands in (the exact pixel integral of the traced spot)."""
    j = np.floor(pts[:, 0] + 0.5)
    i = np.floor(pts[:, 1] + 0.5)
    x, y = j.mean(), i.mean()
    return x, y, np.mean((j - x) ** 2 + (i - y) ** 2)


def _geometric_stats(pts):
    c = pts.mean(axis=0)
    return c[0], c[1], math.sqrt(np.mean(np.sum((pts - c) ** 2, axis=1)))


@pytest.mark.parametrize("field_deg", FIELDS_DEG)
def test_static_star_centroid_rms_and_flux_match_the_trace(scene, field_deg):
    """A static star at each field: the rendered centroid and RMS radius are those of the
    traced rays' pixel image, its electrons photons x collecting area x QE (the relative
    illumination of sim/optics/_raytrace.py times the on-axis area), its label centroid the rendered
    one and its start the rays' centroid."""
    s = scene.sensor
    # off the pixel axes, two sub-pixel phases (11.3 deg: near the frame's diagonals)
    azimuths = (0.8, 2.3) if field_deg < 11 else (math.pi / 4 + 0.02, 3 * math.pi / 4 - 0.03)
    for azimuth, phase in zip(azimuths, ((0.31, -0.17), (-0.08, 0.44)), strict=True):
        xy = _pinhole(scene, field_deg, azimuth) + phase
        frame = render(scene, _stars_at(scene, xy))
        tot, x, y, m2 = _moments(frame.clean_e)
        pts, area = _traced(scene, xy)
        px, py, pm2 = _pixel_image_stats(pts)
        assert abs(x - px) <= CENTROID_ATOL_PX and abs(y - py) <= CENTROID_ATOL_PX
        assert math.sqrt(m2) == pytest.approx(math.sqrt(pm2), rel=RMS_RTOL)
        gx, gy, grms = _geometric_stats(pts)
        assert math.hypot(x - gx, y - gy) <= PHASE_BIAS_ATOL_PX
        assert math.sqrt(m2 - PIXEL_VAR_PX2) == pytest.approx(grms, rel=PHASE_RMS_RTOL)
        want_e = s.electrons_for_mag(5.0) * area / (math.pi * (s.aperture_mm / 2) ** 2)
        assert tot == pytest.approx(want_e, rel=FLUX_RTOL)
        lab = frame.labels.iloc[0]
        assert lab["electrons"] == pytest.approx(want_e, rel=FLUX_RTOL)
        assert lab["in_frame_fraction"] == pytest.approx(1.0, abs=1e-12)
        assert abs(lab["x_centroid_px"] - x) <= LABEL_ATOL_PX
        assert abs(lab["y_centroid_px"] - y) <= LABEL_ATOL_PX
        # start = mid = end = the traced light centre
        assert abs(lab["x_start_px"] - gx) <= CENTROID_ATOL_PX
        assert abs(lab["y_mid_px"] - gy) <= CENTROID_ATOL_PX


def test_on_axis_area_is_the_traced_one(scene):
    """The traced on-axis collecting area is 3.8 % above the paraxial 40 mm pupil's, and the
    atlas uses it (not the pupil)."""
    from starbench.sim.renderers._lens_atlas import atlas_for

    atlas = atlas_for(scene.sensor)
    ratio = atlas.area_mm2[0, 0] / (math.pi * 20.0 ** 2)
    assert ratio == pytest.approx(1.038, abs=0.001)


def test_interpolation_between_nodes_is_bounded(scene):
    """Halfway between atlas nodes (where the linear blend of PSFs is worst) the atlas's
    centroid, RMS radius and area agree with a direct trace at that field."""
    from starbench.sim.renderers._lens_atlas import atlas_for

    atlas = atlas_for(scene.sensor)
    cam = camera_for(scene)
    h = atlas.spacing_px
    for rho in (0.5 * h, 1.5 * h, 7.5 * h, 15.5 * h, 30.5 * h, 44.5 * h):
        xy = np.array([cam.cx, cam.cy]) + rho * np.array([math.cos(0.83), math.sin(0.83)])
        frame = render(scene, _stars_at(scene, xy))
        tot, x, y, m2 = _moments(frame.clean_e)
        pts, area = _traced(scene, xy)
        px, py, pm2 = _pixel_image_stats(pts)
        assert math.hypot(x - px, y - py) <= CENTROID_ATOL_PX, rho
        assert math.sqrt(m2) == pytest.approx(math.sqrt(pm2), rel=RMS_RTOL), rho
        assert float(atlas.area_at(rho)[0]) == pytest.approx(area, rel=1e-3)


def test_a_shifted_star_gives_the_traced_shift(scene):
    """Shift in, shift out: moving a star by whole pixels moves its rendered centroid as the
    trace moves its image (the same sub-pixel phase), and by a sub-pixel step as the rays'
    pixel image moves; its label moves with it."""
    base = _pinhole(scene, 6.0, 2.0)
    for step, ref, tol in ((np.array([3.0, -2.0]), _geometric_stats, SHIFT_ATOL_PX),
                           (np.array([0.37, -0.46]), _pixel_image_stats, 2 * CENTROID_ATOL_PX)):
        frames = [render(scene, _stars_at(scene, base + d)) for d in (0.0 * step, step)]
        got = np.subtract(_moments(frames[1].clean_e)[1:3], _moments(frames[0].clean_e)[1:3])
        want = np.subtract(ref(_traced(scene, base + step)[0])[:2],
                           ref(_traced(scene, base)[0])[:2])
        np.testing.assert_allclose(got, want, rtol=0, atol=tol)
        lab = [f.labels.iloc[0] for f in frames]
        np.testing.assert_allclose([lab[1]["x_centroid_px"] - lab[0]["x_centroid_px"],
                                    lab[1]["y_centroid_px"] - lab[0]["y_centroid_px"]], got,
                                   rtol=0, atol=LABEL_ATOL_PX)


def test_trail_conserves_flux_and_labels_its_light_centre(scene):
    """At 10 deg/s about x a star's trail holds the time average of its traced flux, and its
    label centroid is the rendered one."""
    sc = load_scene("star1000_lens", wavelength_nm=WAVELENGTH_NM, width_px=FRAME_PX,
                    height_px=FRAME_PX, omega_deg_s=10.0, axis="x")
    frame = render(sc, _stars_at(sc, _pinhole(sc, 5.0, 0.4)))
    tot, x, y, _ = _moments(frame.clean_e)
    lab = frame.labels.iloc[0]
    assert lab["trail_length_px"] == pytest.approx(127, abs=3)
    assert tot == pytest.approx(lab["electrons"], rel=1e-6)
    assert abs(lab["x_centroid_px"] - x) <= LABEL_ATOL_PX
    assert abs(lab["y_centroid_px"] - y) <= LABEL_ATOL_PX


#: a 25 px trail (2 deg/s about x) through the strips vs the rays binned into pixels over its
#: exposure: across the track (where the pixel phase stays fixed and its bias survives)
#: measured within 0.0013 px on six stars (1 px cells: up to 0.028 px); along it within
#: 0.0032 px (the reference's lattice flux noise and the atlas's interpolation)
TRAIL_CROSS_ATOL_PX = 0.004
TRAIL_ALONG_ATOL_PX = 0.008
#: the 1 px cells' cross-track error on this star, which the strips remove (measured 0.028)
TRAIL_COARSE_BIAS_PX = 0.015
#: time steps of the reference trail (0.4 px apart) and its rays across the pupil
TRAIL_TIMES = 64
TRAIL_RAYS_ACROSS = 161


def test_trail_strips_render_the_rays_pixel_image(scene):
    """A 2 deg/s trail about x (its track along y, 25 px): the rendered centroid against the
    rays of the sequential trace at 64 times over the exposure (each at its own field angle,
    turned to its azimuth, weighted by its lattice's collecting area) counted in the pixels
    they land in; the 1 px cloud-in-cell cells (``fine=False``) miss the cross-track bias."""
    from starbench.sim.renderers._lens_atlas import _detector_distance_mm, render_lens
    from starbench.sim.tracks._exact_tracks import rotate_about, star_directions

    sc = load_scene("star1000_lens", wavelength_nm=WAVELENGTH_NM, omega_deg_s=2.0, axis="x",
                    mode="none")
    stars = pd.DataFrame({"tyc_id": ["a"], "ra_deg": [150.5], "dec_deg": [15.3],
                          "v_mag": [4.0]})
    fr = render_lens(sc, stars)
    coarse = render_lens(sc, stars, fine=False)
    assert fr.meta["optics"]["strip_stars"] == 1
    s = sc.sensor
    det = _detector_distance_mm(s.lens, s.defocus_um)
    pitch = s.pixel_pitch_um * 1e-3
    cx, cy = (s.width_px - 1) / 2.0, (s.height_px - 1) / 2.0
    v0, axis, wmag = star_directions(sc, stars)
    acc = np.zeros(3)
    for t in (np.arange(TRAIL_TIMES) + 0.5) / TRAIL_TIMES * s.exposure_s:
        d = rotate_about(v0[0], axis, -wmag * t)
        d = d / np.linalg.norm(d)
        th = math.degrees(math.acos(min(1.0, d[2])))
        a = math.atan2(d[1], d[0]) - math.pi / 2.0  # the trace's image lies at +y
        xy, cell = spot_rays(s.lens, th, WAVELENGTH_NM, detector_distance_mm=det,
                             rays_across=TRAIL_RAYS_ACROSS)
        x = cx + (math.cos(a) * xy[:, 0] - math.sin(a) * xy[:, 1]) / pitch
        y = cy + (math.sin(a) * xy[:, 0] + math.cos(a) * xy[:, 1]) / pitch
        acc += cell * np.array([len(x), np.floor(x + 0.5).sum(), np.floor(y + 0.5).sum()])
    ref = acc[1:] / acc[0]
    lab, lab_c = fr.labels.iloc[0], coarse.labels.iloc[0]
    assert lab["trail_length_px"] == pytest.approx(25.6, abs=0.5)
    assert abs(lab["x_centroid_px"] - ref[0]) <= TRAIL_CROSS_ATOL_PX
    assert abs(lab["y_centroid_px"] - ref[1]) <= TRAIL_ALONG_ATOL_PX
    assert abs(lab_c["x_centroid_px"] - ref[0]) > TRAIL_COARSE_BIAS_PX
    tot, x, y, _ = _moments(fr.clean_e)
    assert abs(lab["x_centroid_px"] - x) <= LABEL_ATOL_PX
    assert tot == pytest.approx(lab["electrons"], rel=1e-6)


def test_trail_strips_keep_mass_and_centroid():
    """trail_strips merges cells without moving their light centre or losing mass, along y or
    x, at any azimuth (Hypothesis would add little: the merge is a sum)."""
    from starbench.sim.renderers._lens_atlas import trail_strips

    rng = np.random.default_rng(3)
    cells = np.column_stack([rng.normal(0, 3, 5000), rng.normal(0.4, 2, 5000),
                             rng.random(5000)])
    for az in (0.0, 0.7, 2.9):
        c, s_ = math.cos(az), math.sin(az)
        x = cells[:, 1] * c - cells[:, 0] * s_
        y = cells[:, 1] * s_ + cells[:, 0] * c
        for along_y in (True, False):
            st = trail_strips(cells, c, s_, along_y, 0.125)
            assert st[:, 2].sum() == pytest.approx(cells[:, 2].sum(), rel=1e-12)
            m = cells[:, 2]
            assert np.sum(st[:, 2] * st[:, 1]) / st[:, 2].sum() == pytest.approx(
                np.sum(m * x) / m.sum(), abs=1e-9)
            assert np.sum(st[:, 2] * st[:, 0]) / st[:, 2].sum() == pytest.approx(
                np.sum(m * y) / m.sum(), abs=1e-9)
            # one strip per occupied 1 px (along the track's axis) x 0.125 px (across) bin
            along, cross = (y, x) if along_y else (x, y)
            bins = {(a, b) for a, b in zip(np.floor(along + 0.5), np.floor(cross / 0.125 + 0.5),
                                           strict=True)}
            assert len(st) == len(bins)


def test_short_trail_uses_fine_cells_and_keeps_its_light(scene):
    """A 3.8 px trail (0.3 deg/s about x) is laid with the fine cells in 0.25 px steps: its
    flux is the time average of its traced flux and its label centroid the rendered one."""
    sc = load_scene("star1000_lens", wavelength_nm=WAVELENGTH_NM, width_px=FRAME_PX,
                    height_px=FRAME_PX, omega_deg_s=0.3, axis="x")
    frame = render(sc, _stars_at(sc, _pinhole(sc, 7.0, 2.6)))
    assert frame.meta["optics"]["fine_cell_stars"] == 1
    tot, x, y, _ = _moments(frame.clean_e)
    lab = frame.labels.iloc[0]
    assert lab["trail_length_px"] == pytest.approx(3.8, abs=0.1)
    assert tot == pytest.approx(lab["electrons"], rel=1e-6)
    assert abs(lab["x_centroid_px"] - x) <= LABEL_ATOL_PX
    assert abs(lab["y_centroid_px"] - y) <= LABEL_ATOL_PX
    # the light centre lies on the traced track, between its start and end
    mid = np.array([lab["x_mid_px"], lab["y_mid_px"]])
    assert math.hypot(x - mid[0], y - mid[1]) <= PHASE_BIAS_ATOL_PX


def test_atlas_is_cached_on_disk(cache, monkeypatch):
    """A second build of the same atlas (a new process's) reads it from disk: no ray is traced."""
    from starbench.scenes import load_lens
    from starbench.sim.renderers import _lens_atlas as _atlas

    calls = []
    real = _atlas._node_rays

    def counted(*args):
        calls.append(args[1])
        return real(*args)

    monkeypatch.setattr(_atlas, "_node_rays", counted)
    kw = dict(detector_distance_mm=30.0, pixel_pitch_um=15.0, focal_length_px=3643.07,
              radii_px=(0.0, 100.0), wavelengths_nm=(500.0, 600.0))
    a = _atlas.build_atlas(load_lens("double_gauss"), **kw)
    assert len(calls) == 4
    b = _atlas.build_atlas(load_lens("double_gauss"), **kw)
    assert len(calls) == 4
    for ca, cb in zip(a.cells, b.cells, strict=True):
        np.testing.assert_array_equal(ca, cb)
    np.testing.assert_array_equal(a.offset_px, b.offset_px)
    _atlas.build_atlas(load_lens("double_gauss"), **{**kw, "detector_distance_mm": 30.01})
    assert len(calls) == 8  # another detector distance is another atlas


def test_bands_follow_the_colour_model():
    """Five bands of equal A0V shares; a star's band weights sum to 1 and redden with B-V;
    its electrons through the lens are the colour model's times its traced area."""
    from starbench.scenes._colour import colour_factor
    from starbench.sim.renderers._lens_atlas import band_weights, spectral_bands

    s = load_scene("star1000_lens", wavelength_nm=None).sensor  # the scene's file picks 550 nm
    wl, edges = spectral_bands(s)
    assert len(wl) == 5 and np.all(np.diff(wl) > 0) and np.all((wl > edges[:-1]) & (wl < edges[1:]))
    w = band_weights(s, np.array([0.0, 0.65, 1.5, np.nan]), edges)
    np.testing.assert_allclose(w.sum(axis=1), 1.0, rtol=1e-12)
    np.testing.assert_allclose(w[0], 0.2, atol=2e-3)  # A0V: equal shares by construction
    assert np.all(np.diff(w[:3, -1]) > 0) and np.all(np.diff(w[:3, 0]) < 0)
    np.testing.assert_allclose(w[3], band_weights(s, [s.default_bv_mag], edges)[0])
    assert colour_factor(0.65, s) > 0  # the electrons' colour factor is the scene's own
    one, e1 = spectral_bands(load_scene("star1000_lens", wavelength_nm=700.0).sensor)
    assert one.tolist() == [700.0] and band_weights(s, [1.0], e1).tolist() == [[1.0]]


def test_a_psf_table_is_refused_for_a_lens_scene():
    with pytest.raises(ValueError, match="psf_table applies to optics='psf'"):
        render(load_scene("star1000_lens"), _stars_at(load_scene("star1000_lens"), [512, 512]),
               psf_table=np.ones((4, 4)))


def test_cli_renders_the_lens_scene(tmp_path, cache):
    """``starbench render --scene star1000_lens --omega 10 --axis x`` (here at one wavelength
    and 1100 px, this module's atlas): a frame and labels for the whole field."""
    from starbench.eval.cli import main
    from starbench.scenes import scene_to_toml

    path = tmp_path / "lens550.toml"
    sc = load_scene("star1000_lens", wavelength_nm=WAVELENGTH_NM, width_px=FRAME_PX,
                    height_px=FRAME_PX)  # the other tests' atlas
    path.write_text(scene_to_toml(sc), encoding="utf-8")
    out = tmp_path / "f.exr"
    assert main(["render", "--scene", str(path), "--omega", "10", "--axis", "x", "--noise",
                 "none", "--out", str(out)]) == 0
    assert out.exists() and out.with_suffix(".parquet").exists()
    labels = pd.read_parquet(out.with_suffix(".parquet"))
    assert len(labels) > 40 and labels["trail_length_px"].median() > 100


def test_five_band_star_is_its_bands_traced_light(cache):
    """A red star through the 5-band atlas (an 80 px sensor, so the atlas stays small): its
    rendered centroid, RMS radius and flux are those of the five direct traces' rays, each band
    weighted by the star's share of electrons in it and the lens's area per ray there (201
    rays across, as the atlas: its RMS radii are within 0.05 % of 401's)."""
    from starbench.sim.renderers._lens_atlas import (
        _detector_distance_mm,
        band_weights,
        spectral_bands,
    )

    sc = load_scene("star1000_lens", width_px=80, height_px=80)
    s, cam = sc.sensor, _pinhole_camera(sc)
    xy = np.array([cam.cx + 17.3, cam.cy - 9.6])
    stars = _stars_at(sc, xy).assign(bv_mag=1.2)
    frame = render(sc, stars)
    tot, x, y, m2 = _moments(frame.clean_e)
    wl, edges = spectral_bands(s)
    w = band_weights(s, [1.2], edges)[0]
    d = xy - [cam.cx, cam.cy]
    rho = float(np.hypot(*d))
    er, field = d / rho, math.degrees(math.atan(rho / cam.focal_length_px))
    det = _detector_distance_mm(s.lens, s.defocus_um)
    pts, wts, area = [], [], 0.0
    for b in range(len(wl)):
        p, a = spot_rays(s.lens, field, wl[b], detector_distance_mm=det, rays_across=201)
        p = p / (s.pixel_pitch_um * 1e-3)
        pts.append(np.array([cam.cx, cam.cy]) + np.outer(p[:, 1], er)
                   + np.outer(p[:, 0], [-er[1], er[0]]))
        wts.append(np.full(len(p), w[b] * a))
        area += w[b] * a * len(p)
    pts, wts = np.concatenate(pts), np.concatenate(wts)
    j, i = np.floor(pts[:, 0] + 0.5), np.floor(pts[:, 1] + 0.5)
    px, py = np.average(j, weights=wts), np.average(i, weights=wts)
    pm2 = np.average((j - px) ** 2 + (i - py) ** 2, weights=wts)
    assert math.hypot(x - px, y - py) <= CENTROID_ATOL_PX
    assert math.sqrt(m2) == pytest.approx(math.sqrt(pm2), rel=RMS_RTOL)
    want_e = s.electrons_for_mag(5.0, np.array([1.2])) * area / (math.pi * (s.aperture_mm / 2) ** 2)
    assert tot == pytest.approx(want_e[0], rel=FLUX_RTOL)
    lab = frame.labels.iloc[0]
    assert abs(lab["x_centroid_px"] - x) <= LABEL_ATOL_PX
    assert abs(lab["x_start_px"] - np.average(pts[:, 0], weights=wts)) <= CENTROID_ATOL_PX


def test_dithered_blend_keeps_each_star_s_running_weight():
    """Error diffusion of the node blend along a trail: 0 or 1 per sample, and over every
    star's first k samples the ones sum to the weights' sum within 1/2."""
    from starbench.sim import dithered

    rng = np.random.default_rng(3)
    frac = rng.uniform(size=300)
    star = np.repeat([0, 1, 2], [7, 150, 143])
    d = dithered(frac, star)
    assert set(np.unique(d)) <= {0.0, 1.0}
    for s in range(3):
        run = np.cumsum(d[star == s]) - np.cumsum(frac[star == s])
        assert np.all(np.abs(run) <= 0.5 + 1e-12)


def test_rolling_readout_gates_the_rows_as_the_psf_path_does(scene):
    """Rolling read-out through the lens at 10 deg/s about x: each star's window (t_first,
    t_last) is the PSF path's, its light centre label the rendered centroid, and its flux the
    traced flux over that window."""
    kw = dict(wavelength_nm=WAVELENGTH_NM, width_px=FRAME_PX, height_px=FRAME_PX,
              omega_deg_s=10.0, axis="x", readout="rolling")
    sc = load_scene("star1000_lens", **kw)
    stars = _stars_at(sc, _pinhole(sc, 5.0, 0.4))
    frame = render(sc, stars)
    lab = frame.labels.iloc[0]
    ref = render(load_scene("star1000", **{k: v for k, v in kw.items()
                                           if k != "wavelength_nm"}), stars).labels.iloc[0]
    # the window is that of the row under the star's light (its label, through the lens's
    # distortion), which opens at t_first and closes at t_last (the PSF path's rule)
    s = sc.sensor
    assert lab["t_first_s"] == pytest.approx(float(s.row_start_s(lab["y_start_px"])), abs=1e-9)
    assert lab["t_last_s"] == pytest.approx(float(s.row_start_s(lab["y_end_px"]))
                                            + s.exposure_s, abs=1e-9)
    assert abs(lab["t_first_s"] - ref["t_first_s"]) < 3 * s.line_time_s  # a px or two apart
    tot, x, y, _ = _moments(frame.clean_e)
    assert abs(lab["x_centroid_px"] - x) <= LABEL_ATOL_PX
    assert abs(lab["y_centroid_px"] - y) <= LABEL_ATOL_PX
    # the rows' windows around the star's gate its PSF as the window of its centre row does
    assert tot == pytest.approx(lab["electrons"], rel=FLUX_RTOL)
    assert frame.meta["row_timing"]["readout"] == "rolling"

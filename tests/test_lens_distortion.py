"""A traced lens's distortion in the camera (issue 24's labels, issue 27 deliverable 4):
``scene.camera`` of ``star1000_lens`` carries the map from the pinhole image to the light
centroid (sim/_lens_camera.py), the labels come from it, and both agree with a trace of the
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

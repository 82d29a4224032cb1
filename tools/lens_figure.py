"""Spot diagrams and rendered stars across the field of star1000_lens (issue 24, deliverable 5):
``eval/figures/lens_psfs.png``.

Four stars on the frame's +y axis at 0, 4, 8 and 11.3 deg (the corner's field angle), static,
550 nm, 80 um behind best focus (star1000_lens's detector, ``starbench scene info``):

- top row: the reference library's spot diagram, optiland's trace of a square lattice of
  rays across the entrance pupil onto that detector (its own SCHOTT catalogue), on the pixel
  grid (lines: pixel edges);
- middle: Mitsuba's rendered star (``--renderer mitsuba``, the glass traced in Mitsuba,
  2^16 rays x 8 replicas), its pixel image (values to the power 0.35: the wings show);
- bottom: the analytic renderer's star through the PSF atlas.

Each title: the centroid's offset from the optiland rays counted in the pixels they land in
(the pixel image's centroid: both renderers reproduce it), and the RMS radius (about the
centroid, the pixel term 1/12 px^2 per axis removed) over the rays' own. The frame is 256 x
1500 px so that the 11.3 deg star (728 px off axis) lies wholly inside.

Run: ``.venv/bin/python tools/lens_figure.py [--out eval/figures/lens_psfs.png]`` (needs
optiland, the test extra, and Mitsuba's llvm variant; ~1-2 min on 2 cores).
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

FIELDS_DEG = (0.0, 4.0, 8.0, 11.3)
WAVELENGTH_NM = 550.0
RAYS_ACROSS = 201
HALF_BOX_PX = 8


def optiland_optic(lens, image_distance_mm: float, launch_epd_mm: float | None = None):
    """The prescription as an optiland Optic (its catalogue glass, every semi-diameter a radial
    aperture, the stop marked), the image plane ``image_distance_mm`` behind the last vertex.

    ``launch_epd_mm``: rays launched over a disk this wide (optiland's normalised pupil
    coordinates stop at 1, and an overfilled beam must reach past the pupil; the apertures,
    the stop's included, decide which pass); None: the stop's size fixes the pupil.
    tests/test_lens.py checks the trace against this Optic."""
    from optiland.materials import Material
    from optiland.optic import Optic
    from optiland.physical_apertures import RadialAperture

    o = Optic()
    o.surfaces.add(index=0, radius=np.inf, thickness=np.inf)
    last = len(lens.surfaces) - 1
    for i, s in enumerate(lens.surfaces):
        kw = {} if s.material == "air" else {"material": Material(s.material, "schott")}
        o.surfaces.add(index=i + 1, radius=np.inf if s.radius_mm == 0 else s.radius_mm,
                       thickness=image_distance_mm if i == last else s.thickness_mm,
                       is_stop=s.stop, aperture=RadialAperture(r_max=s.semi_diameter_mm), **kw)
    o.surfaces.add(index=last + 2)
    if launch_epd_mm is None:
        o.set_aperture(aperture_type="float_by_stop_size",
                       value=2 * lens.surfaces[lens.stop_index].semi_diameter_mm)
    else:
        o.set_aperture(aperture_type="EPD", value=launch_epd_mm)
    o.fields.set_type(field_type="angle")
    o.fields.add(y=0.0)
    o.fields.add(y=max(FIELDS_DEG))
    o.wavelengths.add(value=WAVELENGTH_NM * 1e-3, is_primary=True)
    return o


def optiland_spot(lens, field_deg: float, image_distance_mm: float) -> np.ndarray:
    """optiland's landing points (mm, the image at +y) of a lattice of parallel rays at
    ``field_deg`` overfilling the entrance pupil 1.5x (those that pass every aperture)."""
    from starbench.sim import beam_launch, paraxial, spot_on_plane

    r_ep = paraxial(lens, WAVELENGTH_NM).entrance_pupil_radius_mm
    o = optiland_optic(lens, image_distance_mm, 2 * 1.6 * r_ep)
    ep_z = float(np.ravel(o.paraxial.entrance_pupil_axial_position())[0])
    r_launch = float(np.ravel(o.paraxial.EPD())[0]) / 2
    origins, dirs, _, rim = beam_launch(lens, field_deg, WAVELENGTH_NM, rays_across=RAYS_ACROSS,
                                        overfill=1.5)
    at = spot_on_plane(origins, dirs, ep_z)
    rays = o.trace_generic(0.0, field_deg / max(FIELDS_DEG), at[:, 0] / r_launch,
                           at[:, 1] / r_launch, WAVELENGTH_NM * 1e-3)
    x, y, i = (np.asarray(a, dtype=float) for a in (rays.x, rays.y, rays.i))
    ok = (i > 0) & np.isfinite(x) & np.isfinite(y)
    if np.any(ok & rim):
        raise SystemExit("the reference beam does not overfill the apertures")
    return np.stack([x[ok], y[ok]], axis=1)


def _moments(img, box):
    (i0, i1), (j0, j1) = box
    w = img[i0:i1, j0:j1].astype(float)
    yy, xx = np.mgrid[i0:i1, j0:j1]
    m = w.sum()
    cx, cy = (w * xx).sum() / m, (w * yy).sum() / m
    var = (w * ((xx - cx) ** 2 + (yy - cy) ** 2)).sum() / m - 2.0 / 12.0
    return cx, cy, math.sqrt(max(var, 0.0))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="eval/figures/lens_psfs.png")
    ap.add_argument("--rays-per-star", type=int, default=2 ** 16)
    args = ap.parse_args(argv)

    from starbench.catalog import unit_to_radec
    from starbench.scenes import load_scene, sensor_from_icrs
    from starbench.sim import camera_for, render
    from starbench.sim.mitsuba import render_lens

    sc = load_scene("star1000_lens", width_px=256, height_px=1500, omega_deg_s=0.0,
                    mode="none", wavelength_nm=WAVELENGTH_NM)
    s = sc.sensor
    cam = camera_for(sc)
    r_px = cam.focal_length_px * np.tan(np.radians(FIELDS_DEG))
    v = cam.unproject(np.full(len(r_px), cam.cx), cam.cy + r_px)
    ra, dec = unit_to_radec(v @ sensor_from_icrs(sc.pointing))
    stars = pd.DataFrame({"tyc_id": [f"field {f:g}" for f in FIELDS_DEG], "ra_deg": ra,
                          "dec_deg": dec, "v_mag": np.full(len(ra), 4.0)})
    fm = render_lens(sc, stars, rays_per_star=args.rays_per_star)
    fa = render(sc, stars)
    from starbench.sim.mitsuba._glass import _detector_distance_mm

    det = _detector_distance_mm(sc)
    pitch = s.pixel_pitch_um * 1e-3
    fig, axes = plt.subplots(3, len(FIELDS_DEG), figsize=(12.5, 9.6), squeeze=False)
    lines = []
    for k, f in enumerate(FIELDS_DEG):
        xy = optiland_spot(s.lens, f, det)
        px = np.column_stack([cam.cx + xy[:, 0] / pitch, cam.cy + xy[:, 1] / pitch])
        rc = px.mean(axis=0)
        r_rms = math.sqrt(np.mean(np.sum((px - rc) ** 2, axis=1)))
        q = np.floor(px + 0.5).mean(axis=0)  # the rays' pixel image's centroid
        jc, ic = int(round(rc[0])), int(round(rc[1]))
        # every ray inside (the moments are the whole star's), at least HALF_BOX_PX each side
        hb = max(HALF_BOX_PX, int(np.ceil(np.abs(px - [jc, ic]).max())) + 2)
        box = ((ic - hb, ic + hb + 1), (jc - hb, jc + hb + 1))
        ext = (jc - hb - 0.5, jc + hb + 0.5, ic + hb + 0.5, ic - hb - 0.5)
        ax = axes[0, k]
        ax.plot(px[:, 0], px[:, 1], ",", color="C0", alpha=0.5)
        for e in np.arange(-hb, hb + 1) + 0.5:
            ax.axvline(jc + e, color="0.85", lw=0.4, zorder=0)
            ax.axhline(ic + e, color="0.85", lw=0.4, zorder=0)
        ax.plot(*rc, "+", color="C3", ms=10)
        ax.set_xlim(ext[0], ext[1])
        ax.set_ylim(ext[2], ext[3])
        ax.set_aspect("equal")
        ax.set_title(f"{f:g}°: optiland spot, {len(px)} rays\nRMS {r_rms:.3f} px "
                     f"(+: centroid)", fontsize=9)
        for row, (name, fr) in enumerate((("Mitsuba", fm), ("atlas (analytic)", fa)), start=1):
            x, y, rms = _moments(fr.clean_e, box)
            a = axes[row, k]
            a.imshow(fr.clean_e[box[0][0]:box[0][1], box[1][0]:box[1][1]], extent=ext,
                     cmap="magma", interpolation="nearest",
                     norm=matplotlib.colors.PowerNorm(0.35))  # the faint wings visible
            a.plot(x, y, "+", color="c", ms=10)
            a.set_title(f"{name}: centroid − rays' pixel image\n({x - q[0]:+.4f}, "
                        f"{y - q[1]:+.4f}) px, RMS {rms / r_rms - 1:+.2%}", fontsize=9)
            lines.append(f"{f:5.1f} deg {name:17s} dx {x - q[0]:+.4f} dy {y - q[1]:+.4f} px, "
                         f"RMS {rms:.4f} vs rays {r_rms:.4f} px ({rms / r_rms - 1:+.2%})")
        for a in axes[:, k]:
            a.tick_params(labelsize=7)
    mc = fm.meta["mitsuba"]["mc_error_px"]
    fig.suptitle(f"star1000_lens ({s.lens.name}), {WAVELENGTH_NM:g} nm, {s.defocus_um:g} µm "
                 f"behind best focus, 15 µm pixels; Mitsuba {fm.meta['mitsuba']['variant']}, "
                 f"{fm.meta['mitsuba']['rays_per_star']} rays × {fm.meta['mitsuba']['replicas']}"
                 f" (MC error max {mc['max']:.4f} px)", fontsize=10)
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=100)
    print("\n".join(lines))
    print(f"Mitsuba MC error {mc}; {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

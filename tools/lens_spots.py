"""Spot diagrams of a shipped lens across the field: ``eval/figures/lens_spots.png``.

Each panel is one field angle of the frame's diagonal (0 deg to the 11.3 deg corner) at best
focus and 80 um behind it, traced by starbench's sequential tracer (sim/optics/_raytrace.py) at 550
nm;
points are relative to the chief ray, in pixels (15 um), with the RMS radius and the relative
illumination in the title. tests/test_lens.py checks those numbers against optiland.

Run: ``.venv/bin/python tools/lens_spots.py [--lens double_gauss] [--out PATH]``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from starbench.scenes import load_lens  # noqa: E402
from starbench.sim import (  # noqa: E402
    beam_launch,
    chief_ray_launch,
    lens_summary,
    spot_on_plane,
    trace_rays,
)

PIXEL_MM = 0.015
FIELDS_DEG = (0.0, 4.0, 8.0, 11.3)
DEFOCUS_MM = (0.0, 0.080)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--lens", default="double_gauss")
    ap.add_argument("--out", default="eval/figures/lens_spots.png")
    args = ap.parse_args(argv)
    lens = load_lens(args.lens)
    wl = lens.design_wavelength_nm
    arr = ([s.curvature_per_mm for s in lens.surfaces], lens.vertex_z_mm(),
           [s.semi_diameter_mm for s in lens.surfaces], lens.indices(wl))
    fig, axes = plt.subplots(len(DEFOCUS_MM), len(FIELDS_DEG), figsize=(12, 6.4),
                             squeeze=False)
    for row, dz in enumerate(DEFOCUS_MM):
        summ = lens_summary(lens, fields_deg=FIELDS_DEG, defocus_mm=dz, rays_across=201)
        z_det = lens.vertex_z_mm()[-1] + summ.detector_distance_mm
        for col, ft in enumerate(summ.fields):
            o, d, _, _ = beam_launch(lens, ft.field_deg, wl, rays_across=61, overfill=1.5)
            p, dd, ok = trace_rays(*arr, o, d)
            xy = spot_on_plane(p[ok], dd[ok], z_det)
            c = chief_ray_launch(lens, ft.field_deg, wl)
            pc, dc, _ = trace_rays(*arr, c[None, :], d[:1], clip=False)
            chief = spot_on_plane(pc, dc, z_det)[0]
            rel = (xy - chief) / PIXEL_MM
            ax = axes[row, col]
            ax.plot(rel[:, 0], rel[:, 1], ",", color="C0")
            ax.plot((ft.centroid_x_mm - chief[0]) / PIXEL_MM,
                    (ft.centroid_y_mm - chief[1]) / PIXEL_MM, "+", color="C3", ms=10)
            lim = max(3.0, float(np.abs(rel).max()) * 1.05)
            ax.set_xlim(-lim, lim)
            ax.set_ylim(-lim, lim)
            ax.set_aspect("equal")
            rms_px = ft.rms_radius_mm / PIXEL_MM
            ax.set_title(f"{ft.field_deg:g}°, δ = {dz * 1e3:g} µm\nRMS {rms_px:.2f} px, "
                         f"RI {ft.relative_illumination:.3f}", fontsize=9)
            if row == len(DEFOCUS_MM) - 1:
                ax.set_xlabel("x − chief ray, px")
            if col == 0:
                ax.set_ylabel("y − chief ray, px")
    fig.suptitle(f"{lens.name} at {wl:g} nm, f = {summ.efl_mm:.3f} mm, "
                 f"f/{summ.f_number:.3f} (+: centroid); "
                 f"{lens.source.split(';')[0]}", fontsize=9)
    fig.tight_layout()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.out, dpi=110)
    print(args.out)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

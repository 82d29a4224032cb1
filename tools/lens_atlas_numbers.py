"""The PSF atlas's figures for docs/optics.md: build time, render times beside star1000's, and
static stars at 0, 4, 8, 11.3 deg against a direct trace (sim/optics/_raytrace.py's spot_rays).

    .venv/bin/python tools/lens_atlas_numbers.py [--cold]

``--cold`` builds the atlases in a fresh temporary table cache (the build time); otherwise
the user's cache is used. Timings: the median of 5 renders after a warm-up, one process.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import statistics
import tempfile
import time

import numpy as np


def _render_ms(scene, stars, n=5):
    from starbench.sim import render

    render(scene, stars)
    times = []
    for _ in range(n):
        t0 = time.perf_counter()
        render(scene, stars)
        times.append(1e3 * (time.perf_counter() - t0))
    return statistics.median(times)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cold", action="store_true")
    args = p.parse_args(argv)
    if args.cold:
        os.environ["STARBENCH_CACHE_DIR"] = tempfile.mkdtemp()
        from starbench.sim import _diskcache

        folder = _diskcache.table_cache_dir()
        os.environ.pop("STARBENCH_CACHE_DIR")  # the catalogue's cache stays the user's
        _diskcache.table_cache_dir = lambda: folder
    from starbench.scenes import load_scene
    from starbench.sim import field_stars
    from starbench.sim.renderers._lens_atlas import atlas_for

    for wl in (None, 550.0):
        sc = load_scene("star1000_lens", wavelength_nm=wl)
        t0 = time.perf_counter()
        a = atlas_for(sc.sensor)
        print(f"atlas {'5 bands' if wl is None else f'{wl:g} nm'}: {a.radii_px.size} nodes x "
              f"{a.wavelengths_nm.size} bands ({np.round(a.wavelengths_nm, 1).tolist()} nm), "
              f"built or read in {time.perf_counter() - t0:.2f} s")
    stars = field_stars(load_scene("star1000"))
    for omega in (0.0, 10.0):
        row = []
        for name, kw in (("star1000", {}), ("star1000_lens", {}),
                         ("star1000_lens 550 nm", {"wavelength_nm": 550.0})):
            sc = load_scene(name.split()[0], omega_deg_s=omega, axis="x", **kw)
            row.append(f"{name} {_render_ms(sc, stars):.1f} ms")
        print(f"{len(stars)} stars, {omega:g} deg/s about x: " + ", ".join(row))
    _accuracy()
    return 0


def _accuracy():
    import pandas as pd

    from starbench.catalog import unit_to_radec
    from starbench.scenes import load_scene, sensor_from_icrs
    from starbench.sim import camera_for, render, spot_rays
    from starbench.sim.renderers._lens_atlas import _detector_distance_mm

    sc = load_scene("star1000_lens", wavelength_nm=550.0, width_px=1100, height_px=1100)
    # stars placed at pinhole positions (the traced lens's distortion removed from the camera)
    s, cam = sc.sensor, dataclasses.replace(camera_for(sc), distortion=None)
    det = _detector_distance_mm(s.lens, s.defocus_um)
    worst = {}
    for field in (0.0, 4.0, 8.0, 11.3):
        for k, az in enumerate(np.linspace(0.0, 2 * math.pi, 8, endpoint=False) + 0.1):
            if field > 11:
                az = math.pi / 4 + k * math.pi / 2 + 0.01 * (k % 3 - 1)
            r = cam.focal_length_px * math.tan(math.radians(field))
            xy = np.array([cam.cx + r * math.cos(az), cam.cy + r * math.sin(az)])
            xy += np.array([0.137, -0.291]) * k / 7
            v = cam.unproject(xy[:1], xy[1:])
            ra, dec = unit_to_radec(v @ sensor_from_icrs(sc.pointing))
            stars = pd.DataFrame({"tyc_id": ["T"], "ra_deg": ra, "dec_deg": dec, "v_mag": [5.0]})
            img = render(sc, stars).clean_e.astype(np.float64)
            yy, xx = np.mgrid[:img.shape[0], :img.shape[1]]
            tot = img.sum()
            x, y = (img * xx).sum() / tot, (img * yy).sum() / tot
            m2 = (img * ((xx - x) ** 2 + (yy - y) ** 2)).sum() / tot
            d = xy - [cam.cx, cam.cy]
            rho = float(np.hypot(*d))
            er = d / rho if rho > 0 else np.array([1.0, 0.0])
            pts, area = spot_rays(s.lens, math.degrees(math.atan(rho / cam.focal_length_px)),
                                  550.0, detector_distance_mm=det)
            pts = pts / (s.pixel_pitch_um * 1e-3)
            p = np.array([cam.cx, cam.cy]) + np.outer(pts[:, 1], er) + np.outer(pts[:, 0],
                                                                                [-er[1], er[0]])
            c = p.mean(axis=0)
            rms = math.sqrt(np.mean(np.sum((p - c) ** 2, axis=1)))
            j, i = np.floor(p[:, 0] + 0.5), np.floor(p[:, 1] + 0.5)  # the rays' pixel image
            pc = np.array([j.mean(), i.mean()])
            pm2 = np.mean((j - pc[0]) ** 2 + (i - pc[1]) ** 2)
            e = s.electrons_for_mag(5.0) * len(pts) * area / (math.pi * (s.aperture_mm / 2) ** 2)
            w = worst.setdefault(field, np.zeros(5))
            w[:] = np.maximum(w, [math.hypot(x - pc[0], y - pc[1]), abs(math.sqrt(m2 / pm2) - 1),
                                  abs(tot / e - 1), math.hypot(*(pc - c)),
                                  abs(math.sqrt(pm2 - 1 / 6) / rms - 1)])
    for field, (dc, dr, df, bias, brms) in worst.items():
        print(f"{field:4.1f} deg, 8 static stars, 550 nm, vs the rays' pixel image: centroid <= "
              f"{dc:.4f} px, RMS radius within {100 * dr:.2f} %, flux within {100 * df:.3f} % "
              f"(that image vs the rays' centroid: {bias:.4f} px, RMS {100 * brms:.2f} %)")


if __name__ == "__main__":
    raise SystemExit(main())

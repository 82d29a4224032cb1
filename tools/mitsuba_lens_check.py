"""Mitsuba's rendered stars through the traced lens vs a sequential trace of the same lens.

Renders a static frame of ``star1000_lens`` with Mitsuba through the CLI (``starbench render
--renderer mitsuba --scene star1000_lens --omega 0 --noise none``; the scene traces at its
``wavelength_nm``), then checks each isolated star wholly in the frame against the
sequential numpy trace (``starbench.sim.spot_rays``, itself checked against optiland in
tests/test_lens.py) of the prescription this script reads from ``scenes/lenses/<name>.toml``
itself, on the detector plane that ``starbench scene info --json`` reports
(``detector_distance_mm``):

- the star's direction from its pinhole label (x_mid_px, y_mid_px: this scene has no
  Brown-Conrady distortion, so the label is f v / v_z exactly) -> field angle and azimuth;
- the reference: the traced spot (a lattice of 301 rays across the pupil) turned to the
  star's azimuth, binned into the frame's pixels (pixel centres at integers) as the renderer
  bins its rays, so both are compared as pixel images: centroid, RMS radius about it, flux;
- the reference flux: the star's electrons (``electrons_for_mag``: the on-axis light through
  the D = aperture_mm pupil) x the collecting area of the passing rays / (pi (D/2)^2).

Prints one row per star and the worst figures against the tolerances (centroid 0.01
px, RMS radius 1 %, flux (relative illumination) 0.5 %)::

    python tools/mitsuba_lens_check.py [--frame FRAME.exr] [--scene star1000_lens]
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import tempfile
import time
import tomllib
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CENTROID_TOL_PX = 0.01
RMS_RTOL = 0.01
FLUX_RTOL = 0.005
RAYS_ACROSS = 301
#: a star is isolated when no other star's reference spot comes within this of its own (px)
ISOLATION_GAP_PX = 4.0


def _starbench(*args: str) -> str:
    exe = Path(sys.executable).with_name("starbench")
    return subprocess.run([str(exe), *args], check=True, capture_output=True, text=True).stdout


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--scene", default="star1000_lens")
    p.add_argument("--frame", help="an already rendered FRAME.exr (default: render one)")
    args = p.parse_args(argv)

    from starbench.scenes import lens_from_dict, load_scene
    from starbench.sim import field_stars, read_frame, spot_rays

    info = json.loads(_starbench("scene", "info", "--scene", args.scene, "--json"))
    det_mm = float(info["detector_distance_mm"])
    lens_name = info["lens"]["name"]
    lens = lens_from_dict(tomllib.loads(
        (ROOT / "scenes" / "lenses" / f"{lens_name}.toml").read_text(encoding="utf-8")),
        name=lens_name)
    scene = load_scene(args.scene, omega_deg_s=0.0, mode="none")
    s = scene.sensor
    wl = s.wavelength_nm
    if wl is None:
        print("the scene traces the star's spectrum in bands; this check needs its "
              "wavelength_nm set", file=sys.stderr)
        return 2

    render_s = None
    if args.frame:
        exr = Path(args.frame)
        mc = None
    else:
        exr = Path(tempfile.mkdtemp(prefix="lens_check_")) / "lens.exr"
        t0 = time.perf_counter()
        out = json.loads(_starbench("render", "--renderer", "mitsuba", "--scene", args.scene,
                                    "--omega", "0", "--noise", "none", "--out", str(exr),
                                    "--json"))
        render_s = time.perf_counter() - t0
        mc = out.get("mc_error_px")
    frame, _ = read_frame(exr)
    img = frame.clean_e.astype(float)
    lab = frame.labels
    h_px, w_px = img.shape
    cx, cy = (w_px - 1) / 2.0, (h_px - 1) / 2.0
    pitch = s.pixel_pitch_um * 1e-3
    f_px = s.focal_length_px

    cat = field_stars(scene).drop_duplicates("tyc_id").set_index("tyc_id")
    rows = []
    for _, r in lab.iterrows():
        dx, dy = r.x_mid_px - cx, r.y_mid_px - cy
        if not (np.isfinite(dx) and np.isfinite(dy)):
            continue
        th = math.degrees(math.atan(math.hypot(dx, dy) / f_px))
        phi = math.atan2(dy, dx)
        xy, cell = spot_rays(lens, th, wl, detector_distance_mm=det_mm, rays_across=RAYS_ACROSS)
        if len(xy) == 0:
            continue
        a = phi - math.pi / 2.0  # the trace's field lies in the y-z plane, its image at +y
        x = cx + (math.cos(a) * xy[:, 0] - math.sin(a) * xy[:, 1]) / pitch
        y = cy + (math.sin(a) * xy[:, 0] + math.cos(a) * xy[:, 1]) / pitch
        j, i = np.floor(x + 0.5), np.floor(y + 0.5)
        reach = float(np.max(np.hypot(x - x.mean(), y - y.mean())))
        rows.append({"r": r, "th": th, "j": j, "i": i, "area": len(xy) * cell,
                     "c": (x.mean(), y.mean()), "reach": reach})
    table = []
    for k, row in enumerate(rows):
        r = row["r"]
        if r.in_frame_fraction < 0.999 or r.tyc_id not in cat.index:
            continue
        c, reach = np.array(row["c"]), row["reach"]
        if any(np.hypot(*(np.array(o["c"]) - c)) < reach + o["reach"] + ISOLATION_GAP_PX
               for m, o in enumerate(rows) if m != k):
            continue
        j0, j1 = int(row["j"].min()) - 2, int(row["j"].max()) + 2
        i0, i1 = int(row["i"].min()) - 2, int(row["i"].max()) + 2
        if j0 < 0 or i0 < 0 or j1 >= w_px or i1 >= h_px:
            continue
        win = img[i0:i1 + 1, j0:j1 + 1]
        yy, xx = np.mgrid[i0:i1 + 1, j0:j1 + 1]

        def moments(wgt, xs, ys):
            tot = wgt.sum()
            mx, my = (wgt * xs).sum() / tot, (wgt * ys).sum() / tot
            return tot, mx, my, math.sqrt((wgt * ((xs - mx) ** 2 + (ys - my) ** 2)).sum() / tot)

        f_m, x_m, y_m, rms_m = moments(win, xx, yy)
        _, x_r, y_r, rms_r = moments(np.ones(len(row["j"])), row["j"], row["i"])
        star = cat.loc[r.tyc_id]
        bv = float(star["bv_mag"]) if "bv_mag" in star and np.isfinite(star["bv_mag"]) else None
        from starbench.scenes._colour import BV_RANGE

        bv = None if bv is None else float(np.clip(bv, *BV_RANGE))
        e = float(s.electrons_for_mag(np.array([star["v_mag"]]),
                                      None if bv is None else np.array([bv]))[0])
        f_r = e * row["area"] / (math.pi * (s.aperture_mm / 2.0) ** 2)
        table.append((str(r.tyc_id), row["th"], x_r, y_r, x_m - x_r, y_m - y_r, rms_r,
                      100 * (rms_m / rms_r - 1), 100 * (f_m / f_r - 1)))

    print(f"{args.scene}: lens {lens_name} at {wl:g} nm, detector {det_mm:.6f} mm behind the "
          f"last vertex; frame {exr}")
    if render_s is not None:
        print(f"Mitsuba render (CLI, with start-up): {render_s:.1f} s; "
              f"render's MC error of the centroids (px): {mc}")
    print(f"{'star':>14} {'field':>6} {'x_ref':>9} {'y_ref':>9} {'dx px':>8} {'dy px':>8} "
          f"{'rms_ref':>7} {'drms %':>7} {'dflux %':>7}")
    for t in table:
        print(f"{t[0]:>14} {t[1]:6.2f} {t[2]:9.3f} {t[3]:9.3f} {t[4]:8.4f} {t[5]:8.4f} "
              f"{t[6]:7.3f} {t[7]:7.3f} {t[8]:7.3f}")
    if not table:
        print("no isolated star wholly in the frame")
        return 1
    dc = np.array([[t[4], t[5]] for t in table], float)
    drms = np.array([t[7] for t in table], float)
    dfl = np.array([t[8] for t in table], float)
    ok = (np.abs(dc).max() <= CENTROID_TOL_PX and np.abs(drms).max() <= 100 * RMS_RTOL
          and np.abs(dfl).max() <= 100 * FLUX_RTOL)
    print(f"{len(table)} isolated stars: max |d centroid| {np.abs(dc).max():.4f} px (rms "
          f"{math.sqrt((dc ** 2).mean()):.4f}; tolerance {CENTROID_TOL_PX}), max |d rms| "
          f"{np.abs(drms).max():.3f} % (tol {100 * RMS_RTOL:g} %), max |d flux| "
          f"{np.abs(dfl).max():.3f} % (tol {100 * FLUX_RTOL:g} %): {'PASS' if ok else 'FAIL'}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())

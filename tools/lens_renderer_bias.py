"""Which renderer carries a Mitsuba-vs-analytic difference on a lens scene (docs/optics.md,
"Mitsuba vs the atlas on the lens, raw").

    .venv/bin/python tools/lens_renderer_bias.py static   # crop: both vs a direct trace
    .venv/bin/python tools/lens_renderer_bias.py trail --omega 2   # atlas vs traced labels
    .venv/bin/python tools/lens_renderer_bias.py rays --omega 10   # atlas trails vs the rays

``static``: the isolated stars of a 256 x 256 px crop of star1000_lens (550 nm, V <= 8.5),
each renderer's window centroid against the rays' own pixel image traced directly
(``spot_rays``, 801 rays across). ``trail``: the brightest 100 stars at ``--omega`` deg/s
about x, the atlas's rendered centroid labels against the traced pixel-sampled labels of the
Mitsuba renderer (``traced_centroids``; 64 rays: the labels do not depend on the rays).
``rays``: six stars' trails through the atlas against the rays of the sequential trace at 400
instants, counted in the pixels they land in (``--coarse``: the 1 px cells).
"""

from __future__ import annotations

import argparse
import math

import numpy as np


def static(rays: int, replicas: int) -> None:
    from starbench.eval.cli._compare import _window_moments, lens_star_windows
    from starbench.scenes import load_scene
    from starbench.sim import field_stars, render, spot_rays
    from starbench.sim.mitsuba._glass import _detector_distance_mm, render_lens

    sc = load_scene("star1000_lens", width_px=256, height_px=256, mag_limit=8.5,
                    omega_deg_s=0.0, mode="none")
    stars = field_stars(sc).reset_index(drop=True)
    fa, wins = lens_star_windows(sc, stars)
    fm = render_lens(sc, stars, rays_per_star=rays, replicas=replicas)
    s = sc.sensor
    det = _detector_distance_mm(sc)
    pitch = s.pixel_pitch_um * 1e-3
    cx, cy = (s.width_px - 1) / 2.0, (s.height_px - 1) / 2.0
    da, dm = [], []
    for k, box, _ in wins:
        _, ax, ay = _window_moments(fa.clean_e, box)
        _, mx, my = _window_moments(fm.clean_e, box)
        lp = render(sc.replace(optics="psf"), stars.iloc[[k]]).labels.iloc[0]
        dx, dy = lp.x_mid_px - cx, lp.y_mid_px - cy
        th = math.degrees(math.atan(math.hypot(dx, dy) / s.focal_length_px))
        a = math.atan2(dy, dx) - math.pi / 2.0  # the trace's image at +y
        xy, _ = spot_rays(s.lens, th, float(s.wavelength_nm), detector_distance_mm=det,
                          rays_across=801)
        x = cx + (math.cos(a) * xy[:, 0] - math.sin(a) * xy[:, 1]) / pitch
        y = cy + (math.sin(a) * xy[:, 0] + math.cos(a) * xy[:, 1]) / pitch
        rx, ry = np.floor(x + 0.5).mean(), np.floor(y + 0.5).mean()
        da.append(math.hypot(ax - rx, ay - ry))
        dm.append(math.hypot(mx - rx, my - ry))
        print(f"{lp.tyc_id:>14} {th:5.2f} deg: analytic {da[-1]:.4f} px, Mitsuba "
              f"{dm[-1]:.4f} px from the rays' pixel image")
    print(f"{len(wins)} stars: analytic max {max(da):.4f} px (rms "
          f"{math.sqrt(np.mean(np.square(da))):.4f}), Mitsuba max {max(dm):.4f} px (rms "
          f"{math.sqrt(np.mean(np.square(dm))):.4f}; MC error {fm.meta['mitsuba']['mc_error_px']})")


def trail(omega: float) -> None:
    from starbench.scenes import load_scene
    from starbench.sim import field_stars, render
    from starbench.sim.mitsuba._glass import render_lens

    sc = load_scene("star1000_lens", omega_deg_s=omega, axis="x", mode="none")
    st = field_stars(sc).sort_values("v_mag").head(100).reset_index(drop=True)
    a = render(sc, st).labels.set_index("tyc_id")
    m = render_lens(sc, st, rays_per_star=64, replicas=1).labels.set_index("tyc_id")
    a = a[a.in_frame_fraction > 0.999]
    ids = [i for i in a.index if i in m.index]
    dx = (a.loc[ids].x_centroid_px - m.loc[ids].x_centroid_px).to_numpy()  # across (x axis)
    dy = (a.loc[ids].y_centroid_px - m.loc[ids].y_centroid_px).to_numpy()  # along
    print(f"{len(ids)} stars at {omega:g} deg/s about x, atlas - traced label: across max "
          f"{np.abs(dx).max():.4f} px (rms {math.sqrt((dx ** 2).mean()):.4f}, mean "
          f"{dx.mean():+.4f}), along max {np.abs(dy).max():.4f} px (rms "
          f"{math.sqrt((dy ** 2).mean()):.4f}, mean {dy.mean():+.4f})")


def rays(omega: float, axis: str, times: int, fine) -> None:
    """Six stars' trails through the atlas against the sequential trace's rays at ``times``
    instants over the exposure (each at its own field angle and azimuth, 161 rays across,
    weighted by the collecting area of its footprint) counted in the pixels they land in."""
    import pandas as pd

    from starbench.scenes import load_scene
    from starbench.sim import spot_rays
    from starbench.sim.renderers._lens_atlas import (
        _detector_distance_mm,
        collecting_area_mm2,
        render_lens,
    )
    from starbench.sim.tracks._exact_tracks import rotate_about, star_directions

    sc = load_scene("star1000_lens", omega_deg_s=omega, axis=axis, mode="none")
    s = sc.sensor
    det = _detector_distance_mm(s.lens, s.defocus_um)
    pitch = s.pixel_pitch_um * 1e-3
    cx, cy = (s.width_px - 1) / 2.0, (s.height_px - 1) / 2.0
    stars = pd.DataFrame({"tyc_id": list("abcdef"),
                          "ra_deg": [150.5, 151.6, 148.3, 153.0, 147.2, 150.0],
                          "dec_deg": [15.3, 16.2, 13.9, 17.5, 12.0, 15.02], "v_mag": [4.0] * 6})
    fr = render_lens(sc, stars, fine=fine)
    v0, ax, wmag = star_directions(sc, stars)
    worst = np.zeros(2)
    for k in range(len(stars)):
        acc = np.zeros(3)
        for t in (np.arange(times) + 0.5) / times * s.exposure_s:
            d = rotate_about(v0[k], ax, -wmag * t)
            d = d / np.linalg.norm(d)
            th = math.degrees(math.acos(min(1.0, d[2])))
            a = math.atan2(d[1], d[0]) - math.pi / 2.0  # the trace's image lies at +y
            xy, _ = spot_rays(s.lens, th, float(s.wavelength_nm), detector_distance_mm=det,
                              rays_across=161)
            x = cx + (math.cos(a) * xy[:, 0] - math.sin(a) * xy[:, 1]) / pitch
            y = cy + (math.sin(a) * xy[:, 0] + math.cos(a) * xy[:, 1]) / pitch
            acc += collecting_area_mm2(s.lens, th, float(s.wavelength_nm)) * np.array(
                [1.0, np.floor(x + 0.5).mean(), np.floor(y + 0.5).mean()])
        lab = fr.labels.iloc[k]
        dxy = np.array([lab.x_centroid_px - acc[1] / acc[0], lab.y_centroid_px - acc[2] / acc[0]])
        worst = np.maximum(worst, np.abs(dxy))
        print(f"{lab.tyc_id}: {lab.trail_length_px:6.1f} px trail, atlas - rays: dx {dxy[0]:+.4f}"
              f" dy {dxy[1]:+.4f} px")
    print(f"{omega:g} deg/s about {axis} ({'1 px cells' if fine is False else 'strips'}): "
          f"max |dx| {worst[0]:.4f}, |dy| {worst[1]:.4f} px")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="what", required=True)
    s = sub.add_parser("static")
    s.add_argument("--rays", type=int, default=1 << 15)
    s.add_argument("--replicas", type=int, default=4)
    t = sub.add_parser("trail")
    t.add_argument("--omega", type=float, default=2.0)
    r = sub.add_parser("rays")
    r.add_argument("--omega", type=float, default=10.0)
    r.add_argument("--axis", default="x")
    r.add_argument("--times", type=int, default=400)
    r.add_argument("--coarse", action="store_true", help="the 1 px cells (fine=False)")
    args = p.parse_args(argv)
    if args.what == "static":
        static(args.rays, args.replicas)
    elif args.what == "rays":
        rays(args.omega, args.axis, args.times, False if args.coarse else None)
    else:
        trail(args.omega)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Motion kernels with the camera's local PSF against the lens renderer (docs/optics.md): on
star1000_lens, stars rendered alone (noise-free, ``sim.render`` through the traced atlas) whose
mid-exposure position lies within ``PHASE`` px of a pixel centre, each compared with
``motion_psf`` at that pixel (anchor 'mid', the camera's distortion), its Gaussian
``psf_sigma_px`` or its ``PSFGrid``: the L2 residual of ``electrons x kernel`` over the
trail's. Usage: python tools/local_psf_kernel_numbers.py [OMEGA_DEG_S [AXIS [POINTINGS]]]"""

from __future__ import annotations

import sys
import time

import numpy as np

from starbench.processing import motion_psf
from starbench.scenes import load_scene
from starbench.sim import field_stars, render

#: the kernel's origin is a pixel centre: stars this close to one (px)
PHASE = 0.15
STARS_PER_POINTING = 4


def main(omega_deg_s: float = 10.0, axis: str = "x", pointings: int = 3) -> None:
    rows, times = [], {"gauss": [], "local": []}
    for j in range(pointings):
        scene = load_scene("star1000_lens").replace(
            omega_deg_s=omega_deg_s, axis=axis, ra_deg=40.0 + 37 * j, dec_deg=30.0 - 11 * j,
            roll_deg=13.0 * j)
        cam = scene.camera
        stars = field_stars(scene)
        lab = render(scene, stars, seed=0).labels
        xy = lab[["x_mid_px", "y_mid_px"]].to_numpy(float)
        frac = np.abs(xy - np.round(xy)).max(axis=1)
        inside = ((xy[:, 0] > 60) & (xy[:, 0] < cam.width_px - 60) & (xy[:, 1] > 100)
                  & (xy[:, 1] < cam.height_px - 100))
        pick = [i for i in np.argsort(-lab["electrons"].to_numpy())
                if inside[i] and frac[i] <= PHASE][:STARS_PER_POINTING]
        for i in pick:
            one = render(scene, stars[stars["tyc_id"] == lab["tyc_id"].iloc[i]], seed=0)
            img = np.asarray(one.clean_e, float)
            x, y = one.labels[["x_mid_px", "y_mid_px"]].to_numpy(float)[0]
            xi, yi = round(x), round(y)
            e = float(one.labels["electrons"].iloc[0])
            res = {}
            for name, kw in (("gauss", {"psf_sigma_px": float(cam.psf_sigma_px)}),
                             ("local", {"psf": cam.psf})):
                t = time.perf_counter()
                p = motion_psf(omega_rad_s=scene.rate.omega_rad_s, exposure_s=cam.exposure_s,
                               focal_length_px=cam.focal_length_px,
                               position_px=(float(xi), float(yi)),
                               principal_point_px=cam.principal_point_px, anchor="mid",
                               distortion=cam.distortion, **kw)
                times[name].append(time.perf_counter() - t)
                model = np.zeros_like(img)
                oy, ox = p.origin_rc
                kh, kw_ = p.kernel.shape
                model[yi - oy:yi - oy + kh, xi - ox:xi - ox + kw_] = p.kernel
                res[name] = np.linalg.norm(img - e * model) / np.linalg.norm(img)
            rho = float(np.hypot(x - cam.principal_point_px[0], y - cam.principal_point_px[1]))
            rows.append((rho, res["gauss"], res["local"]))
            print(f"({x:7.2f}, {y:7.2f}) rho {rho:4.0f} px, {e:8.0f} e-: residual Gaussian "
                  f"{res['gauss']:.4f}, local PSF {res['local']:.4f}")
    r = np.array(rows)
    print(f"{len(r)} stars: median residual Gaussian {np.median(r[:, 1]):.3f}, local "
          f"{np.median(r[:, 2]):.3f} (max {r[:, 2].max():.3f}); ratio median "
          f"{np.median(r[:, 1] / r[:, 2]):.2f}, min {(r[:, 1] / r[:, 2]).min():.2f}; kernel "
          f"ms median Gaussian {1e3 * np.median(times['gauss'][1:]):.0f}, local "
          f"{1e3 * np.median(times['local'][1:]):.0f}")


if __name__ == "__main__":
    args = sys.argv[1:]
    main(float(args[0]) if args else 10.0, args[1] if len(args) > 1 else "x",
         int(args[2]) if len(args) > 2 else 3)

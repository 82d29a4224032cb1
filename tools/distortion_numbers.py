"""The lens-distortion numbers of docs/optics.md: ``python tools/distortion_numbers.py`` (needs
Mitsuba's LLVM variant for the renderer comparison; DRJIT_LIBLLVM_PATH as in docs/development.md).

The strong test lens of tests/test_distortion.py (k1 = 0.8, k2 = -2, p1 = 2e-4, p2 = -3e-4 on
star1000; its helpers are repeated here, a tool does not import the tests): per-star Mitsuba
vs analytic centroids (falloff 'none', 256 particles per window pixel) and each star's shift
from its undistorted image; the static frame's pixel centroids against the distorted labels;
the attitude from the truth positions with the camera's undistortion and with a plain
pinhole.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from starbench.catalog import radec_to_unit, unit_to_radec
from starbench.processing import attitude_error_arcsec, solve_attitude
from starbench.scenes import attitude_at, load_scene, sensor_from_icrs
from starbench.sim import camera_for, field_stars, render

#: the strong test lens of tests/test_distortion.py
LENS = {"distortion_k1": 0.8, "distortion_k2": -2.0, "distortion_p1": 2e-4,
        "distortion_p2": -3e-4}


def stars_at_directions(scene, v, v_mag=5.0):
    ra, dec = unit_to_radec(v @ sensor_from_icrs(scene.pointing))
    return pd.DataFrame({"tyc_id": [f"T-{i}" for i in range(len(ra))], "ra_deg": ra,
                         "dec_deg": dec, "v_mag": np.full(len(ra), v_mag)})


def window_centroid(img, x, y, half=8):
    j0, i0 = int(round(x)) - half, int(round(y)) - half
    w = img[i0:i0 + 2 * half + 1, j0:j0 + 2 * half + 1].astype(np.float64)
    yy, xx = np.mgrid[i0:i0 + w.shape[0], j0:j0 + w.shape[1]]
    return (w * xx).sum() / w.sum(), (w * yy).sum() / w.sum()


def field_directions():
    """Directions towards the corners, edges and centre of star1000's field."""
    ang = np.array([[0.0, 0.0], [0.13, 0.13], [-0.13, 0.12], [0.125, -0.13], [-0.12, -0.125],
                    [0.0, 0.135], [0.135, 0.02], [-0.06, 0.09]])
    return Rotation.from_rotvec(np.column_stack([ang, np.zeros(len(ang))])).apply([0, 0, 1.0])


def moments(img):
    img = np.asarray(img, dtype=np.float64)
    ys, xs = np.nonzero(img)
    w = img[ys, xs]
    return float((w * xs).sum() / w.sum()), float((w * ys).sum() / w.sum())


def main() -> None:
    from starbench.sim.mitsuba import render_mitsuba

    for motion in ({}, {"omega_deg_s": 10.0, "axis": "x"}):
        for psf in ({}, {"psf_kind": "pillbox", "defocus_um": 80.0, "psf_sigma_px": 0.0}):
            sc = load_scene("star1000", **LENS, **motion, **psf)
            plain = load_scene("star1000", **motion, **psf)
            v = field_directions()[[1, 3, 6]]
            d, shift, mc = [], [], []
            for k in range(len(v)):
                one = stars_at_directions(sc, v[[k]])
                fa = render(sc, one)
                fm = render_mitsuba(sc, one, seed=k, falloff="none", samples_per_px=256)
                xa, ya = moments(fa.clean_e)
                xm, ym = moments(fm.clean_e)
                xp, yp = moments(render(plain, one).clean_e)
                d.append(math.hypot(xm - xa, ym - ya))
                shift.append(math.hypot(xa - xp, ya - yp))
                mc.append(fm.meta["mitsuba"]["mc_error_px"]["max"])
            print(f"mitsuba vs analytic {motion or 'static'} {sc.sensor.psf_kind}: max "
                  f"centroid diff {max(d):.4f} px (MC error <= {max(mc):.4f} px); distortion "
                  f"shift {', '.join(f'{x:.2f}' for x in shift)} px")
    sc = load_scene("star1000", **LENS)
    fr = render(sc, stars_at_directions(sc, field_directions()))
    lab = fr.labels
    c = [math.hypot(*np.subtract(window_centroid(fr.clean_e, x, y), (x, y)))
         for x, y in zip(lab.x_mid_px, lab.y_mid_px, strict=True)]
    print(f"static frame: pixel centroid - distorted label <= {max(c):.1e} px")
    frame = render(sc, field_stars(sc))
    lab = frame.labels[frame.labels.in_frame_fraction > 0.999]
    ref = radec_to_unit(lab.ra_deg.to_numpy(), lab.dec_deg.to_numpy())
    truth = attitude_at(sc.pointing, sc.motion, 0.0)
    x, y = lab.x_mid_px.to_numpy(), lab.y_mid_px.to_numpy()
    err = attitude_error_arcsec(solve_attitude(camera_for(sc).unproject(x, y), ref), truth)
    s = sc.sensor
    pin = np.column_stack([x - (s.width_px - 1) / 2, y - (s.height_px - 1) / 2,
                           np.full(len(x), s.focal_length_px)])
    pin /= np.linalg.norm(pin, axis=1, keepdims=True)
    err_pin = attitude_error_arcsec(solve_attitude(pin, ref), truth)
    print(f"attitude from {len(lab)} truth positions: undistorted {err['total_arcsec']:.1e} "
          f"arcsec, plain pinhole {err_pin['total_arcsec']:.2f} arcsec")


if __name__ == "__main__":
    main()

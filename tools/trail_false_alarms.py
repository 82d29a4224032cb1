"""False detections of the matched-filter trail detector on star-free frames of a scene.

The frame is the scene's sensor with no star (``clean_e = 0``): sky, dark current with its
fixed pattern and hot pixels, read noise, quantisation and cosmic rays drawn by
``starbench.sim.apply_noise``, dark-calibrated as ``process`` does, then searched by
``detect_trails`` with the scene's rate. Prints one JSON object: per rate x axis, the mean
false detections per frame, its Poisson standard error, those within 2 px of a hot or
cosmic-ray pixel and the stated rate (``FALSE_ALARMS_PER_FRAME``). ``--method trail_fit``
(or ``trail_matched``) runs the pipeline instead (``process``: its hot-pixel and cosmic-ray
masks and the fit's tests; the stated rate is then the default); ``--white`` the detector
on white Gaussian noise of known unit variance, the hypothesis the threshold is derived on.

    .venv/bin/python tools/trail_false_alarms.py --frames 100 --omega 5,10,20 --axis x,z
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import numpy as np


def false_alarms(scene_name: str, omega: float, axis: str, frames: int, seed: int,
                 false_alarms_per_frame: float | None = None, method: str | None = None,
                 white: bool = False) -> dict:
    from starbench.processing import (
        FALSE_ALARMS_PER_FRAME,
        Background,
        ProcessOptions,
        apply_calibration,
        background_mesh,
        detect_trails,
        motion_blur_for,
        process,
    )
    from starbench.scenes import load_scene
    from starbench.sim import apply_noise, calibration_for

    sc = load_scene(scene_name, omega_deg_s=omega, axis=axis)
    s = sc.sensor
    clean = np.zeros((s.height_px, s.width_px))
    fa = FALSE_ALARMS_PER_FRAME if false_alarms_per_frame is None else false_alarms_per_frame
    blur = motion_blur_for(sc.camera, sc.rate, anchor="mid")
    counts, on_defect, ms = [], [], []
    for i in range(frames):
        rng = np.random.default_rng(np.random.SeedSequence([seed, i, 7]))
        if white:  # the threshold's own hypothesis: white Gaussian noise, variance known
            img = rng.standard_normal(clean.shape).astype(np.float32)
            bkg = Background(level=np.zeros_like(img), rms=np.ones_like(img), global_rms=1.0)
            t = time.perf_counter()
            det = detect_trails(img, blur, psf_sigma_px=float(sc.camera.psf_sigma_px),
                                background=bkg, false_alarms_per_frame=fa)
            ms.append(1e3 * (time.perf_counter() - t))
            counts.append(len(det))
            on_defect.append(0)
            continue
        raw, defects = apply_noise(clean, sc, rng, defects=True)
        t = time.perf_counter()
        if method is None:  # the detector alone on the calibrated frame
            img = np.asarray(apply_calibration(raw, calibration_for(sc)), np.float32)
            bkg = background_mesh(img)
            det = detect_trails(img, blur, psf_sigma_px=float(sc.camera.psf_sigma_px),
                                background=bkg, false_alarms_per_frame=fa)
        else:  # the pipeline: hot-pixel and cosmic-ray masks, the fit's tests
            det = process(raw, sc.camera, sc.rate, method=method, noise=calibration_for(sc),
                          options=ProcessOptions(gain_e_per_dn=float(sc.gain_e_per_dn))
                          ).detections
        ms.append(1e3 * (time.perf_counter() - t))
        counts.append(len(det))
        on_defect.append(_near_defects(det, defects, clean.shape))
    n = float(np.sum(counts))
    return {"omega_deg_s": omega, "axis": axis, "frames": frames,
            "method": "white_noise" if white else (method or "detect_trails"),
            "stated_per_frame": fa,
            "false_per_frame": n / frames, "poisson_se": math.sqrt(max(n, 1.0)) / frames,
            "on_defect_per_frame": float(np.sum(on_defect)) / frames,
            "median_ms": float(np.median(ms))}


def _near_defects(det, defects, shape, radius_px: int = 2) -> int:
    """Detections within ``radius_px`` of a hot or cosmic-ray pixel (the scorer's rule)."""
    if len(det) == 0 or defects is None or len(defects) == 0:
        return 0
    mask = np.zeros(shape, bool)
    mask[defects["row"].to_numpy(), defects["col"].to_numpy()] = True
    n = 0
    for x, y in det[["x_px", "y_px"]].to_numpy(float):
        i, j = int(round(y)), int(round(x))
        n += bool(mask[max(i - radius_px, 0):i + radius_px + 1,
                       max(j - radius_px, 0):j + radius_px + 1].any())
    return n


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", default="star1000")
    p.add_argument("--omega", default="5,10,20", help="rates, deg/s")
    p.add_argument("--axis", default="x,z")
    p.add_argument("--frames", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--false-alarms", type=float, default=None,
                   help="the stated rate to test (default FALSE_ALARMS_PER_FRAME)")
    p.add_argument("--method", default=None, choices=("trail_matched", "trail_fit"),
                   help="run the pipeline's method (masks, fit) instead of the detector alone")
    p.add_argument("--white", action="store_true",
                   help="white Gaussian noise of known unit variance (the threshold's own "
                        "hypothesis) instead of the scene's sensor noise")
    a = p.parse_args(argv)
    if a.white and a.method:
        p.error("--white tests the detector alone: leave --method out")
    pts = []
    for w in (float(v) for v in a.omega.split(",")):
        for ax in a.axis.split(","):
            pts.append(false_alarms(a.scene, w, ax, a.frames, a.seed, a.false_alarms,
                                    a.method, a.white))
            print(json.dumps(pts[-1]), file=sys.stderr)
    print(json.dumps({"points": pts}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

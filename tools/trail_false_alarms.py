"""False detections of the matched-filter trail detector on star-free frames of a scene.

The frame is the scene's sensor with no star (``clean_e = 0``): sky, dark current with its
fixed pattern and hot pixels, read noise, quantisation and cosmic rays drawn by
``starbench.sim.apply_noise``, dark-calibrated as ``process`` does, then searched by
``detect_trails`` with the scene's rate. Prints one JSON object: per rate x axis, the mean
false detections per frame, its Poisson standard error and the stated rate
(``FALSE_ALARMS_PER_FRAME``).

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
                 false_alarms_per_frame: float | None = None) -> dict:
    from starbench.processing import (
        FALSE_ALARMS_PER_FRAME,
        apply_calibration,
        background_mesh,
        detect_trails,
        motion_blur_for,
    )
    from starbench.scenes import load_scene
    from starbench.sim import apply_noise, calibration_for

    sc = load_scene(scene_name, omega_deg_s=omega, axis=axis)
    s = sc.sensor
    clean = np.zeros((s.height_px, s.width_px))
    fa = FALSE_ALARMS_PER_FRAME if false_alarms_per_frame is None else false_alarms_per_frame
    blur = motion_blur_for(sc.camera, sc.rate, anchor="mid")
    counts, ms = [], []
    for i in range(frames):
        rng = np.random.default_rng(np.random.SeedSequence([seed, i, 7]))
        img = apply_calibration(apply_noise(clean, sc, rng), calibration_for(sc))
        img = np.asarray(img, np.float32)
        t = time.perf_counter()
        bkg = background_mesh(img)
        det = detect_trails(img, blur, psf_sigma_px=float(sc.camera.psf_sigma_px),
                            background=bkg, false_alarms_per_frame=fa)
        ms.append(1e3 * (time.perf_counter() - t))
        counts.append(len(det))
    n = float(np.sum(counts))
    return {"omega_deg_s": omega, "axis": axis, "frames": frames, "stated_per_frame": fa,
            "false_per_frame": n / frames, "poisson_se": math.sqrt(max(n, 1.0)) / frames,
            "median_ms": float(np.median(ms))}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scene", default="star1000")
    p.add_argument("--omega", default="5,10,20", help="rates, deg/s")
    p.add_argument("--axis", default="x,z")
    p.add_argument("--frames", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--false-alarms", type=float, default=None,
                   help="the stated rate to test (default FALSE_ALARMS_PER_FRAME)")
    a = p.parse_args(argv)
    pts = []
    for w in (float(v) for v in a.omega.split(",")):
        for ax in a.axis.split(","):
            pts.append(false_alarms(a.scene, w, ax, a.frames, a.seed, a.false_alarms))
            print(json.dumps(pts[-1]), file=sys.stderr)
    print(json.dumps({"points": pts}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

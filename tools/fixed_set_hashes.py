"""sha256 of the frames and detections of a fixed set of scenes, for refactors that must change
nothing: ``python tools/fixed_set_hashes.py > hashes.json`` before and after, then diff.

The set: the default scene at 0, 2 and 10 deg/s (about x and z), the paper's noise mode, and the
rolling-shutter scene; every frame processed with none, adaptthr, wiener and auto. Hashed: the
clean frame (e-), the noisy frame (DN), the label table, and each method's detections and image.
tests/test_fixed_hashes.py checks the committed tests/data/fixed_set_hashes.json against it.
"""

from __future__ import annotations

import hashlib
import json
import sys

import numpy as np

CASES = (
    ("star1000", {"omega_deg_s": 0.0}),
    ("star1000", {"omega_deg_s": 2.0, "axis": "x"}),
    ("star1000", {"omega_deg_s": 10.0, "axis": "z"}),
    ("star1000", {"omega_deg_s": 10.0, "axis": "x", "mode": "paper"}),
    ("star1000_rolling", {"omega_deg_s": 10.0, "axis": "x"}),
)
METHODS = ("none", "adaptthr", "wiener", "auto")
SEED = 7


def _h(a) -> str:
    if hasattr(a, "columns"):  # a DataFrame: its column names and values (pandas' row hash)
        import pandas as pd

        body = pd.util.hash_pandas_object(a.reset_index(drop=True), index=False).to_numpy()
        return hashlib.sha256(",".join(map(str, a.columns)).encode() + body.tobytes()).hexdigest()
    return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()


def fixed_set_hashes() -> dict:
    from starbench.processing import process
    from starbench.scenes import load_scene
    from starbench.sim import apply_noise, calibration_for, field_stars, render

    out = {}
    for name, over in CASES:
        scene = load_scene(name, **over)
        frame = render(scene, field_stars(scene))
        noisy = apply_noise(frame.clean_e, scene, np.random.default_rng(SEED))
        key = name + ":" + ",".join(f"{k}={v}" for k, v in over.items())
        rec = {"clean_e": _h(frame.clean_e), "noisy_dn": _h(noisy), "labels": _h(frame.labels)}
        for m in METHODS:
            res = process(noisy, scene.camera, scene.rate, method=m, noise=calibration_for(scene))
            rec[f"{m}/detections"] = _h(res.detections)
            rec[f"{m}/image"] = _h(res.image)
        out[key] = rec
    return out


if __name__ == "__main__":
    json.dump(fixed_set_hashes(), sys.stdout, indent=1, sort_keys=True)
    sys.stdout.write("\n")

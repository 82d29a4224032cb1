"""The fixed-set reference: what a fixed set of scenes renders and what each processing method
finds in it, stored as values that tests/test_fixed_reference.py compares with named tolerances.

The set: the default scene at 0, 2 and 10 deg/s (about x and z), the paper's noise mode, and the
rolling-shutter scene; every frame processed with none, adaptthr, wiener and auto. Stored per
case: the field query's catalogue rows (exact), the label table, the clean frame (e-), the noisy
frame (DN) and, per method, the detection table and the processed image. Images are stored as
their row and column sums (float64, so any pixel that moves shows in one row and one column) and
the 9 x 9 stamps around the label positions; the noisy frame's DN sums are integers.

Regenerate after a change that moves a number on purpose, and say why in the commit::

    .venv/bin/python tools/fixed_set_reference.py tests/data/fixed_set_reference.npz
"""

from __future__ import annotations

import sys
from pathlib import Path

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
#: half-size of the stamps stored around each label position (px)
STAMP_HALF_PX = 4
#: the catalogue columns kept (the field query's rows, compared exactly)
CATALOG_COLUMNS = ("ra_deg", "dec_deg", "v_mag", "bv_mag")
LABEL_COLUMNS = ("electrons", "x_start_px", "y_start_px", "x_mid_px", "y_mid_px", "x_end_px",
                 "y_end_px", "x_centroid_px", "y_centroid_px", "peak_e", "t_first_s", "t_last_s")
DETECTION_COLUMNS = ("x_px", "y_px", "flux", "peak", "snr", "area_px")


def case_key(name: str, over: dict) -> str:
    return name + ":" + ",".join(f"{k}={v}" for k, v in over.items())


def stamp_centres(labels) -> np.ndarray:
    """(n, 2) integer (row, col) centres of the stamps: the labels' mid-exposure pixels."""
    x = np.rint(labels["x_mid_px"].to_numpy()).astype(np.int64)
    y = np.rint(labels["y_mid_px"].to_numpy()).astype(np.int64)
    return np.stack([y, x], axis=1)


def image_summary(image: np.ndarray, centres: np.ndarray) -> dict:
    """Row sums, column sums and stamps (zero outside the frame) of one image."""
    img = np.asarray(image, dtype=np.float64)
    h = STAMP_HALF_PX
    padded = np.pad(img, h)
    stamps = np.zeros((len(centres), 2 * h + 1, 2 * h + 1))
    for i, (r, c) in enumerate(centres):
        if 0 <= r < img.shape[0] and 0 <= c < img.shape[1]:
            stamps[i] = padded[r:r + 2 * h + 1, c:c + 2 * h + 1]
    return {"rows": img.sum(axis=1), "cols": img.sum(axis=0), "stamps": stamps,
            "peak": np.array(float(np.max(np.abs(img))))}


def compute() -> dict[str, np.ndarray]:
    """The fixed set's outputs as a flat ``{"case/what": array}`` mapping."""
    from starbench.processing import process
    from starbench.scenes import load_scene
    from starbench.sim import apply_noise, calibration_for, field_stars, render

    out: dict[str, np.ndarray] = {}
    for name, over in CASES:
        scene = load_scene(name, **over)
        stars = field_stars(scene)
        frame = render(scene, stars)
        noisy = apply_noise(frame.clean_e, scene, np.random.default_rng(SEED))
        key = case_key(name, over)
        centres = stamp_centres(frame.labels)
        out[f"{key}/catalog/tyc_id"] = stars["tyc_id"].to_numpy(dtype=str)
        for c in CATALOG_COLUMNS:
            out[f"{key}/catalog/{c}"] = stars[c].to_numpy(dtype=np.float64)
        out[f"{key}/labels/tyc_id"] = frame.labels["tyc_id"].to_numpy(dtype=str)
        for c in LABEL_COLUMNS:
            out[f"{key}/labels/{c}"] = frame.labels[c].to_numpy(dtype=np.float64)
        out[f"{key}/stamp_centres"] = centres
        for what, img in (("clean_e", frame.clean_e), ("noisy_dn", noisy)):
            for part, arr in image_summary(img, centres).items():
                out[f"{key}/{what}/{part}"] = arr
        for m in METHODS:
            res = process(noisy, scene.camera, scene.rate, method=m,
                          noise=calibration_for(scene))
            det = res.detections
            for c in DETECTION_COLUMNS:
                out[f"{key}/{m}/detections/{c}"] = det[c].to_numpy(dtype=np.float64)
            for part, arr in image_summary(res.image, centres).items():
                out[f"{key}/{m}/image/{part}"] = arr
    return out


def write(path) -> None:
    np.savez_compressed(path, **compute())


def load(path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit("usage: fixed_set_reference.py OUT.npz")
    write(Path(sys.argv[1]))

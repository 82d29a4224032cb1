"""Score ``starbench solve`` on a dataset's frames written as image files (docs/measurements.md).

Each frame of ``DATASET`` (``starbench dataset generate --frames 20 --attitudes random --seed 0
[--sweep omega=10 --axis x] --out DATASET``) is written as a PNG in one of the variants below
and solved in-process by the ``solve`` command's own function
(:func:`starbench.eval.cli._solve.solve_file`, ``--fov-deg 16``), then compared with the
frame's true mid-exposure attitude: **wrong** when the boresight is more than
:data:`WRONG_CROSS_ARCSEC` or the roll more than :data:`WRONG_ROLL_DEG` off (a misidentified
pattern is off by degrees), **solved** otherwise.

Variants: ``u8`` (DN 255/1023 in 8 bits), ``u16`` (DN as uint16), ``u16full`` (DN 65535/1023),
``u16flip`` (left-right mirrored: solved is wrong at the default parity).

Run::

    .venv/bin/python tools/solve_check.py out/ds0 u8
    .venv/bin/python tools/solve_check.py out/ds_x10 u16 --omega-deg-s 10,0,0 --exposure-s 0.2
    .venv/bin/python tools/solve_check.py out/ds_x10 u16 --exposure-s 0.2      # blind
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import tempfile
from pathlib import Path

import numpy as np

#: a solution farther than this across the boresight is wrong (eval identify: 300" = 5 px)
WRONG_CROSS_ARCSEC = 300.0
#: ... or farther than this in roll
WRONG_ROLL_DEG = 1.0
VARIANTS = ("u8", "u16", "u16full", "u16flip")


def _variant(noisy, name):
    if name == "u8":
        return np.clip(np.round(noisy * 255 / 1023), 0, 255).astype(np.uint8)
    if name == "u16full":
        return np.clip(np.round(noisy * 65535 / 1023), 0, 65535).astype(np.uint16)
    img = np.clip(np.round(noisy), 0, 65535).astype(np.uint16)
    return img[:, ::-1] if name == "u16flip" else img


def score(dataset, variant: str, **solve_kw) -> dict:
    import imageio.v3 as iio
    from scipy.spatial.transform import Rotation

    from starbench.eval.cli._solve import solve_file
    from starbench.processing import attitude_error_arcsec
    from starbench.scenes import Pointing
    from starbench.scenes._attitude import sensor_from_icrs
    from starbench.sim import read_frame

    if variant not in VARIANTS:
        msg = f"variant only takes values from: {sorted(VARIANTS)}, got {variant!r}"
        raise ValueError(msg)
    counts = {"solved": 0, "wrong": 0, "none": 0}
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for p in sorted(Path(dataset, "frames").glob("*.exr")):
            frame, noisy = read_frame(p)
            truth = Rotation.from_quat(frame.meta["q_icrs_from_sensor_mid"]).as_matrix().T
            f = Path(tmp) / "frame.png"
            iio.imwrite(f, _variant(noisy, variant))
            r = solve_file(f, fov_deg=16.0, **solve_kw)
            row = {"frame": p.stem, "status": r["status"], "total_ms": r["total_ms"]}
            if r["status"] == "solved":
                est = sensor_from_icrs(Pointing(ra_deg=r["ra_deg"], dec_deg=r["dec_deg"],
                                                roll_deg=r["roll_deg"]))
                e = attitude_error_arcsec(est, truth)
                ok = (e["cross_boresight_arcsec"] <= WRONG_CROSS_ARCSEC
                      and e["roll_arcsec"] <= 3600.0 * WRONG_ROLL_DEG)
                counts["solved" if ok else "wrong"] += 1
                row.update(cross_arcsec=e["cross_boresight_arcsec"],
                           roll_arcsec=e["roll_arcsec"], rate=r.get("rate"))
            else:
                counts["none"] += 1
                row["reason"] = r["reason"]
            rows.append(row)
    return {"dataset": str(dataset), "variant": variant, **counts,
            "median_ms": float(np.median([x["total_ms"] for x in rows])) if rows else math.nan,
            "frames": rows}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("variant", choices=VARIANTS)
    ap.add_argument("--omega-deg-s", default=None, help="WX,WY,WZ (deg/s)")
    ap.add_argument("--exposure-s", type=float, default=None)
    ap.add_argument("--json", action="store_true", help="every frame's row too")
    a = ap.parse_args(argv)
    from starbench.eval.cli._solve import parse_omega

    omega = None if a.omega_deg_s is None else parse_omega(a.omega_deg_s)
    res = score(a.dataset, a.variant, omega_deg_s=omega, exposure_s=a.exposure_s)
    if a.json:
        print(json.dumps(res, default=str))
    else:
        print({k: v for k, v in res.items() if k != "frames"})
    return 0


if __name__ == "__main__":
    sys.exit(main())

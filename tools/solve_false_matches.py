"""False matches of ``starbench solve`` on star-free frames, and the calibration of the
false-match probability it states.

Frames (all 1024 x 1024, the ``star1000`` sensor's field of view, 16 deg):

- ``noise``: the star1000 sensor with no stars (``mag_limit = -1.5``: the catalogue has none),
  its physical noise and defects drawn per frame (dark signal, DSNU, hot pixels, cosmic rays,
  read noise, quantisation: :func:`starbench.eval._frame.make_frame`);
- ``dots``: that noise plus 20-80 Gaussian "stars" (sigma 1 px) at uniformly random places with
  random fluxes: point sources with no catalogue pattern, the hard case for a pattern matcher;
- ``mirrored``: real frames of the dataset recipe flipped left-right (parity +1 is the
  default, so a match is wrong).

Each frame is solved in-process by :func:`starbench.processing.identification._star_id.solve_image`
with
the options ``starbench solve`` uses (parity +1, blind re-try on, exposure 0.2 s). Reported:
frames solved (every one is a false match), and the calibration of the verification's bound:
on frames where no attitude is right, the smallest false-match probability any candidate
reached, ``p_min``, should satisfy ``P(p_min <= p) <= p`` (the bound is a Bonferroni/binomial
upper bound, so conservative); the empirical fractions at p = 1e-3, 1e-2, 0.1 are printed
beside p.

Run: ``.venv/bin/python tools/solve_false_matches.py --noise 1000 --dots 200 --mirrored 20``
(about 2 min on a 2-core machine). ``--json`` prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time

import numpy as np


def _frames(kind: str, n: int, seed: int):
    from starbench.eval._frame import make_frame
    from starbench.eval._identify import random_pointing
    from starbench.scenes import load_scene

    base = load_scene("star1000")
    if kind == "mirrored":
        for i in range(n):
            ra, dec, roll = random_pointing(seed, i)
            draw = make_frame(base.replace(ra_deg=ra, dec_deg=dec, roll_deg=roll), (seed, i, 0))
            yield np.ascontiguousarray(draw.noisy_dn[:, ::-1]).astype(np.uint16)
        return
    empty = base.replace(mag_limit=-1.5)
    rng = np.random.default_rng(seed)
    frame = None
    h, w = base.sensor.height_px, base.sensor.width_px
    yy, xx = np.mgrid[-6:7, -6:7]
    for i in range(n):
        draw = make_frame(empty, (seed, i, 7), frame=frame)
        frame = draw.frame
        img = draw.noisy_dn.astype(np.float64)
        if kind == "dots":
            for _ in range(int(rng.integers(20, 81))):
                x, y = rng.uniform(8, w - 8), rng.uniform(8, h - 8)
                amp = 10 ** rng.uniform(1.3, 3.0)
                ix, iy = int(round(x)), int(round(y))
                img[iy - 6:iy + 7, ix - 6:ix + 7] += amp * np.exp(
                    -((xx + ix - x) ** 2 + (yy + iy - y) ** 2) / 2.0)
            img = np.minimum(img, 1023.0)
        yield np.round(img).astype(np.uint16)


def run(n_noise: int, n_dots: int, n_mirrored: int, seed: int = 0) -> dict:
    from starbench.eval.bench._solve import _db
    from starbench.processing.identification._star_id import solve_image

    db = _db((1024, 1024))
    f_px = 512.0 / math.tan(math.radians(8.0))
    out: dict = {"frames": {}, "solved": {}, "p_min_fraction": {}, "median_ms": {}}
    pmins = []
    for kind, n in (("noise", n_noise), ("dots", n_dots), ("mirrored", n_mirrored)):
        solved, ms = 0, []
        for img in _frames(kind, n, seed):
            t0 = time.perf_counter()
            idn, _ = solve_image(img, db, focal_length_px=f_px, exposure_s=0.2, blind=True)
            ms.append(1e3 * (time.perf_counter() - t0))
            solved += idn.status == "solved"
            pmins.append(float(idn.info.get("min_false_match_probability", 1.0)))
        out["frames"][kind] = n
        out["solved"][kind] = int(solved)
        out["median_ms"][kind] = round(float(np.median(ms)), 2) if ms else None
    p = np.asarray(pmins)
    for level in (1e-6, 1e-3, 1e-2, 1e-1):
        out["p_min_fraction"][f"{level:g}"] = float(np.mean(p <= level)) if p.size else None
    out["frames_total"] = int(p.size)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--noise", type=int, default=1000)
    ap.add_argument("--dots", type=int, default=200)
    ap.add_argument("--mirrored", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    res = run(a.noise, a.dots, a.mirrored, a.seed)
    if a.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k}: {v}")
    return 0 if sum(res["solved"].values()) == 0 else 1


if __name__ == "__main__":
    sys.exit(main())

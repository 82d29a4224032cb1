"""Monte Carlo check of the trailed-star Cramér-Rao bound: ``python tools/trail_crlb_mc.py
[--n 1000] [--snr 10,30,100] [--length 5,30,127]``.

For each SNR (the oracle matched-filter SNR on the background noise) x trail length (px) x
rate knowledge (``known``: position, flux, background fitted; ``free``: the velocity too),
``n`` synthetic star1000-noise trails are fitted by maximum likelihood started at the truth
(:mod:`starbench.eval._trail_mc`); the table gives the RMS of error / bound along and across
the trail at mid-exposure and at the exposure start (1.00 for an efficient estimator; its
standard error is ~1 / sqrt(2 n) = 0.022 at n = 1000), the width of the along-trail errors'
core (``core``: 1.4826 x the median |error / bound|), the median bounds and the fits that
failed. One line per point as it finishes, then the table as JSON on the last line.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from starbench.eval._trail_mc import mc_point


def _floats(s: str) -> list[float]:
    return [float(v) for v in s.split(",") if v]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--snr", type=_floats, default=[10.0, 30.0, 100.0])
    ap.add_argument("--length", type=_floats, default=[5.0, 30.0, 127.0])
    ap.add_argument("--rates", default="known,free")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    rows = []
    print(f"{'SNR':>5} {'L px':>6} {'rate':>5} {'along':>6} {'across':>6} {'st.al':>6} "
          f"{'st.ac':>6} {'core':>5} {'bnd al':>8} {'bnd ac':>8} {'fail':>4} {'s':>5}")
    for snr in a.snr:
        for length in a.length:
            for rate in a.rates.split(","):
                t0 = time.perf_counter()
                r = mc_point(snr, length, a.n, free=rate == "free", seed=a.seed)
                r["seconds"] = round(time.perf_counter() - t0, 1)
                rows.append(r)
                print(f"{snr:5.0f} {length:6.0f} {rate:>5} {r['ratio_along']:6.3f} "
                      f"{r['ratio_across']:6.3f} {r['ratio_start_along']:6.3f} "
                      f"{r['ratio_start_across']:6.3f} {r['core_along']:5.2f} "
                      f"{r['bound_along_px']:8.4f} "
                      f"{r['bound_across_px']:8.4f} {r['failed']:4d} {r['seconds']:5.0f}",
                      flush=True)
    print(json.dumps({"points": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())

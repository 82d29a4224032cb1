"""Table 3's frame against the oracle detection limit: found / oracle-detectable per method.

The frame of ``starbench eval paper table3`` (``star1000``, 10 deg/s about z, noise seed 0,
dark-calibrated), processed by each method and scored by the one scorer over every rendered
star wholly in the frame. Prints one JSON object: per method ``found_oracle``,
``oracle_detectable``, ``found_over_oracle``, ``oracle_ideal`` (an ideal detector's
expected count), ``found_over_ideal``, ``false``, the database stars found, and the
oracle-detectable stars missed (their oracle SNR, trail length and nearest rendered star).
``trail_fit`` is scored after identification and the catalogue-guided recovery
(``starbench.processing.recover_stars``, as ``eval limit`` scores it); its ``blind`` entry
is ``process``' detections alone, ``recover`` the recovery's counts.

    .venv/bin/python tools/table3_oracle.py --methods trail_fit,trail_matched,wiener
"""

from __future__ import annotations

import argparse
import json

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--methods", default="trail_fit,trail_matched,wiener")
    ap.add_argument("--omega-deg-s", type=float, default=10.0)
    ap.add_argument("--axis", default="z")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()

    from starbench.catalog import star_index_for
    from starbench.eval import make_frame, score
    from starbench.eval._identify import db_for_scene, identify_result, recover_result
    from starbench.eval._limit import RESIDUAL_TRAILS
    from starbench.eval._score import SCORED_FRACTION
    from starbench.eval._trail_bound import labels_with_oracle
    from starbench.processing import ProcessOptions, prepare_frame, process
    from starbench.scenes import load_scene
    from starbench.sim import calibration_for

    sc = load_scene("star1000", omega_deg_s=args.omega_deg_s, axis=args.axis)
    draw = make_frame(sc, args.seed)
    labels_with_oracle(sc, draw.frame.labels)
    prep = prepare_frame(draw.noisy_dn, noise=calibration_for(sc))
    db, index = db_for_scene(sc), star_index_for(None)
    nz = sc.noise
    opts = ProcessOptions(gain_e_per_dn=float(sc.gain_e_per_dn),
                          prnu_frac=float(sc.sensor.prnu_frac)
                          if nz.mode == "physical" and nz.prnu else 0.0,
                          residual_trails=RESIDUAL_TRAILS)  # as eval limit's trail fit
    out = {}
    for m in args.methods.split(","):
        res = process(draw.noisy_dn, sc.camera, sc.rate, method=m, prepared=prep,
                      options=opts)
        blind = None
        if m == "trail_fit":  # the trail fit's stars after identification (recover_stars)
            blind = score(res, draw, sc)
            _, idn = identify_result(sc, draw.frame, draw.noisy_dn, db, res, prepared=prep,
                                     return_identification=True)
            res = recover_result(sc, res, idn, index)
        s = score(res, draw, sc)
        st = s.stars
        lab = draw.frame.labels
        in_db = lab["in_database"].to_numpy(bool) if "in_database" in lab else None
        found = st["found"].to_numpy(bool) & st["in_frame"].to_numpy(bool)
        row = {k: s[k] for k in ("found_oracle", "oracle_detectable", "oracle_blended",
                                 "found_over_oracle", "oracle_ideal", "found_over_ideal",
                                 "false")}
        if blind is not None:
            row["blind"] = {k: blind[k] for k in ("found_oracle", "found_over_oracle",
                                                  "false")}
            row["recover"] = {k: v for k, v in res.info["recover"].items()
                              if k in ("n_tested", "threshold_sigma", "n_recovered",
                                       "n_unexplained_dropped", "confirmed")}
        if in_db is not None:
            scored_db = in_db & st["in_frame"].to_numpy(bool)
            row["database_found"] = int((found & scored_db).sum())
            row["database_in_frame"] = int(scored_db.sum())
        # the scorer's oracle set: wholly in the frame, oracle-detectable, not blended
        whole = lab["in_frame_fraction"].to_numpy() >= SCORED_FRACTION
        xy = lab[["x_mid_px", "y_mid_px"]].to_numpy(float)
        e = lab["electrons"].to_numpy(float)
        # less the blended (the scorer's own per-star flag)
        odet = lab["oracle_detectable"].to_numpy(bool) & whole & ~st["blended"].to_numpy(bool)
        found_all = st["found"].to_numpy(bool)
        miss = np.flatnonzero(odet & ~found_all)
        row["missed"] = []
        for k in miss:
            d = np.hypot(*(xy - xy[k]).T)
            d[k] = np.inf
            j = int(np.argmin(d))
            row["missed"].append({
                "v_mag": round(float(lab["v_mag"].iloc[k]), 2),
                "oracle_snr": round(float(lab["oracle_snr"].iloc[k]), 1),
                "x_mid_px": round(float(xy[k, 0]), 1), "y_mid_px": round(float(xy[k, 1]), 1),
                "trail_length_px": round(float(lab["trail_length_px"].iloc[k]), 1),
                "nearest_px": round(float(d[j]), 1),
                "nearest_flux_ratio": round(float(e[j] / e[k]), 2),
                "in_database": bool(in_db[k]) if in_db is not None else None})
        out[m] = row
    print(json.dumps(out))


if __name__ == "__main__":
    main()

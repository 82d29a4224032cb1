"""The paper's Table 3 regenerated: blurred vs restored centroids of one frame at 10 deg/s.

One frame of the scene (default ``star1000``, its default *physical* noise) is rendered at
``omega`` about ``axis``, processed twice with :func:`starbench.processing.process`:
``method="none"`` (the blurred frame, detected as it is) and ``method="wiener"`` (restored
per star window with the local Eq. 12 PSF, Eq. 13), and each result is matched to the truth.

Conventions: the one scorer's (:func:`starbench.eval.score`, eval/_score.py): stars wholly in
the frame are scored; each method's detections are matched one-to-one within 3 px to the truth
at the instant the method estimates (exposure start for the restored frame, mid-exposure for the
blurred one); errors are reported against *both* instants for both methods, side by side (the
paper's Table 3 scores the blurred frame against the exposure start, which adds half the trail),
as the mean of |dx| + |dy| and as distributions (median, RMS, 95th percentile, fraction lost or
beyond 1 px); the attitude (Wahba/SVD on the matched stars) against the truth at each method's
anchor and at both instants.

Choices that set the counts (documented in ``processing._process`` and ``_restore``):
the restored-frame detection threshold (6 sigma of each window's propagated noise), the
candidate pass (6 sigma, 2 px Gaussian, >= 10 px), and the Wiener constant rule (per window,
Eq. 13's a = noise / signal power of the window). They are set from the false detections
of noise-only frames and one sweep at the default seed, not tuned to the paper's table.
"""

from __future__ import annotations

import numpy as np

from starbench.eval._score import BRIGHT_V_MAG, MATCH_RADIUS_PX, SCORED_FRACTION, score

__all__ = ["BRIGHT_V_MAG", "MATCH_RADIUS_PX", "SCORED_FRACTION", "table3", "format_table3"]


def _render(scene, seed: int):
    from starbench.eval._frame import make_frame

    draw = make_frame(scene, int(seed))
    return draw.frame, draw.noisy_dn


def _id_metrics(sc, frame, res, noisy) -> dict:
    from starbench.eval._identify import sweep_metrics

    m = sweep_metrics(sc, frame, res, noisy)
    return {k: (None if isinstance(v, float) and not np.isfinite(v) else
                (round(v, 3) if isinstance(v, float) else v)) for k, v in m.items()}


def table3(*, omega_deg_s: float = 10.0, axis="z", seed: int = 0, scene: str = "star1000",
           restore_method: str = "wiener", sink=None, calibration: str | None = None) -> dict:
    """Regenerate Table 3 for one frame (module notes); returns the ``--json`` object.

    Parameters
    ----------
    omega_deg_s : float
        Angular rate in deg/s.
    axis : str
        Rotation axis ('x', 'y', 'z' or 'X,Y,Z'); 'z' = roll, the paper's Sec. 4.1.
    seed : int
        Seed of the noise draw (``numpy.random.SeedSequence(seed)``).
    scene : str
        Scene name or TOML path; its noise settings are used as they are.
    restore_method : {'wiener', 'richardson_lucy'}
    sink : RerunSink, optional
        If given (``--rerun``), the frame, truth and both detection sets are logged to it.
    calibration : {'dark', 'dark+flat', 'none'}, optional
        Frame calibration before processing (``processing.process``; default 'dark' in
        physical mode).

    Returns
    -------
    dict
        ``{"stars": [...], "summary": {...}, "conditions": {...}}`` (see the issue's keys).
    """
    from starbench.processing import prepare_frame, process
    from starbench.scenes import load_scene
    from starbench.sim import calibration_for

    sc = load_scene(scene, omega_deg_s=float(omega_deg_s), axis=axis)
    frame, noisy = _render(sc, seed)
    labels = frame.labels
    prep = prepare_frame(noisy, noise=calibration_for(sc, calibration))
    blurred = process(noisy, sc.camera, sc.rate, method="none", prepared=prep)
    restored = process(noisy, sc.camera, sc.rate, method=restore_method, prepared=prep)
    score_b, score_r = score(blurred, frame, sc), score(restored, frame, sc)
    sb, sr = score_b.metrics, score_r.metrics
    xy_b = score_b.stars[["x_px", "y_px"]].to_numpy()
    xy_r = score_r.stars[["x_px", "y_px"]].to_numpy()
    if sink is not None:
        sink.log_frame(
            timeline={"omega_deg_s": float(omega_deg_s), "frame": 0},
            images={"clean": frame.clean_e / sc.gain_e_per_dn, "noisy": noisy,
                    f"restored/{restored.method}": restored.image},
            truth=labels,
            detections={"blurred": blurred.detections,
                        f"restored/{restored.method}": restored.detections},
            truth_anchor={"blurred": "centroid", f"restored/{restored.method}": "start"},
            metrics={"blurred/lost": float(sb["lost"]), "restored/lost": float(sr["lost"]),
                     "blurred/false": float(sb["false"]), "restored/false": float(sr["false"])})

    def num(v):
        return None if not np.isfinite(v) else round(float(v), 4)

    stars = []
    for k in np.flatnonzero(score_b.stars["in_frame"].to_numpy()):
        row = labels.iloc[k]
        stars.append({
            "tyc_id": str(row["tyc_id"]), "v_mag": round(float(row["v_mag"]), 3),
            "ideal_x_px": round(float(row["x_start_px"]), 4),
            "ideal_y_px": round(float(row["y_start_px"]), 4),
            "mid_x_px": round(float(row["x_mid_px"]), 4),
            "mid_y_px": round(float(row["y_mid_px"]), 4),
            "blurred_x_px": num(xy_b[k, 0]), "blurred_y_px": num(xy_b[k, 1]),
            "restored_x_px": num(xy_r[k, 0]), "restored_y_px": num(xy_r[k, 1]),
            "trail_length_px": round(float(row["trail_length_px"]), 3),
            "peak_snr": round(float(row["peak_snr"]), 3),
        })

    def att(m, key="attitude_err_arcsec"):
        return num(m[key]) if np.isfinite(m[key]) else None

    def dist(m, who):
        return {f"{who}_{k}": num(m[k]) for k in m if k.startswith(("err_start_", "err_mid_"))}

    def attitude(m):
        if not np.isfinite(m["attitude_err_arcsec"]):
            return None
        return {"total_arcsec": m["attitude_err_arcsec"],
                "cross_boresight_arcsec": m["attitude_cross_arcsec"],
                "roll_arcsec": m["attitude_roll_arcsec"]}

    n = sb["n_truth"]
    summary = {
        # the paper's convention: mean |dx| + |dy| against the exposure start
        "blurred_mean_err_px": num(sb["err_start_mean_px"]),
        "restored_mean_err_px": num(sr["err_start_mean_px"]),
        "blurred_lost": sb["lost"], "restored_lost": sr["lost"],
        "blurred_false": sb["false"], "restored_false": sr["false"],
        "attitude_err_arcsec_blurred": att(sb), "attitude_err_arcsec_restored": att(sr),
        # against mid-exposure, for both methods
        "blurred_mean_err_mid_px": num(sb["err_mid_mean_px"]),
        "restored_mean_err_mid_px": num(sr["err_mid_mean_px"]),
        "attitude_err_arcsec_blurred_vs_start": att(sb, "attitude_err_start_arcsec"),
        "attitude_err_arcsec_restored_vs_mid": att(sr, "attitude_err_mid_arcsec"),
        # the error distributions at both instants (eval/_score.py)
        **dist(sb, "blurred"), **dist(sr, "restored"),
        "n_stars": n, "n_stars_v_le_6": sb["n_bright"],
        "blurred_lost_v_le_6": sb["lost_bright"], "restored_lost_v_le_6": sr["lost_bright"],
        "false_limit": max(5, int(np.floor(0.1 * n))),
        "attitude_blurred": attitude(sb), "attitude_restored": attitude(sr),
        # lost-in-space identification from each method's detections alone (eval/_identify.py)
        "identification_blurred": _id_metrics(sc, frame, blurred, noisy),
        "identification_restored": _id_metrics(sc, frame, restored, noisy),
    }
    conditions = {
        "scene": sc.name, "omega_deg_s": float(omega_deg_s), "axis": sc.motion.axis_name,
        "seed": int(seed), "noise": sc.noise.mode, "restore_method": restored.method,
        "calibration": blurred.info["calibration"],
        "detect_threshold_sigma": blurred.info["threshold_sigma"],
        "restored_threshold_sigma": restored.info["threshold_sigma"],
        "n_windows": restored.info.get("n_windows"),
        "median_wiener_balance": restored.info.get("median_balance"),
        "match_radius_px": MATCH_RADIUS_PX, "scorer": "starbench.eval.score",
        "truth_anchor": {"blurred": blurred.truth_anchor, "restored": restored.truth_anchor},
        "timings_ms": {"blurred": blurred.timings_ms, "restored": restored.timings_ms},
    }
    return {"stars": stars, "summary": summary, "conditions": conditions}


def _fmt(v) -> str:
    return "-" if v is None else f"{v:.3f}"


def format_table3(res: dict) -> str:
    """A plain-text table in the paper's Table 3 layout (each star's ideal, blurred and restored
    centroid, "Fail" where a method lost it), with the summary under it: mean, median and
    95th-percentile errors against the exposure start and mid-exposure, lost and false stars,
    and the attitude errors.

    Parameters
    ----------
    res : dict
        The result of :func:`table3`: ``stars`` (rows with ``tyc_id``, ``v_mag`` and the
        ``ideal_``, ``blurred_``, ``restored_`` ``x_px``/``y_px``), ``summary`` and
        ``conditions``.

    Returns
    -------
    str
        The table and summary, one line each, positions and errors in px.
    """

    def pair(x, y):
        return "Fail" if x is None else f"({x:9.4f}, {y:9.4f})"

    lines = [f"{'#':>3} {'tyc_id':>12} {'V':>5}  {'ideal (start)':>22}  {'blurred':>22}  "
             f"{'restored':>22}"]
    for i, s in enumerate(res["stars"], 1):
        lines.append(f"{i:>3} {s['tyc_id']:>12} {s['v_mag']:5.2f}  "
                     f"{pair(s['ideal_x_px'], s['ideal_y_px']):>22}  "
                     f"{pair(s['blurred_x_px'], s['blurred_y_px']):>22}  "
                     f"{pair(s['restored_x_px'], s['restored_y_px']):>22}")
    sm, c = res["summary"], res["conditions"]
    lines += [
        "",
        f"{c['scene']}, omega {c['omega_deg_s']} deg/s about {c['axis']}, noise {c['noise']}, "
        f"seed {c['seed']}; {sm['n_stars']} stars wholly in frame ({sm['n_stars_v_le_6']} "
        f"with V <= 6)",
        "mean |dx|+|dy|      vs exposure start   vs mid-exposure",
        f"  blurred           {_fmt(sm['blurred_mean_err_px']):>10} px   "
        f"{_fmt(sm['blurred_mean_err_mid_px']):>10} px",
        f"  restored          {_fmt(sm['restored_mean_err_px']):>10} px   "
        f"{_fmt(sm['restored_mean_err_mid_px']):>10} px",
        f"median / 95th pct distance: blurred {_fmt(sm['blurred_err_start_median_px'])} / "
        f"{_fmt(sm['blurred_err_start_p95_px'])} px (start), "
        f"{_fmt(sm['blurred_err_mid_median_px'])} / {_fmt(sm['blurred_err_mid_p95_px'])} px "
        f"(mid); restored {_fmt(sm['restored_err_start_median_px'])} / "
        f"{_fmt(sm['restored_err_start_p95_px'])} px (start), "
        f"{_fmt(sm['restored_err_mid_median_px'])} / {_fmt(sm['restored_err_mid_p95_px'])} px "
        f"(mid)",
        f"lost: blurred {sm['blurred_lost']}, restored {sm['restored_lost']} (V <= 6: "
        f"{sm['blurred_lost_v_le_6']} vs {sm['restored_lost_v_le_6']}); false: blurred "
        f"{sm['blurred_false']}, restored {sm['restored_false']}",
        f"attitude error: blurred {sm['attitude_err_arcsec_blurred']} arcsec (vs mid), "
        f"restored {sm['attitude_err_arcsec_restored']} arcsec (vs start)",
    ]
    return "\n".join(lines)

"""The paper's Table 3 regenerated: blurred vs restored centroids of one frame at 10 deg/s.

One frame of the scene (default ``star1000``, its default *physical* noise) is rendered at
``omega`` about ``axis``, processed twice with :func:`starbench.processing.process`:
``method="none"`` (the blurred frame, detected as it is) and ``method="wiener"`` (restored
per star window with the local Eq. 12 PSF, Eq. 13), and each result is matched to the truth.

Conventions (stated in the output too)
--------------------------------------
- Scored stars: rendered stars whose whole trail lies in the frame (``in_frame_fraction``
  > 0.999). A detection matched to a star cut by the frame edge is neither scored nor false.
- Matching: each method's detections are matched one-to-one, within ``MATCH_RADIUS_PX``, to
  the truth position that the method estimates (``ProcessResult.truth_anchor``): the exposure
  start for restored frames, mid-exposure for blurred trails. A star is "lost" when nothing
  matches it; a detection is "false" when it matches no rendered star.
- Errors: ``mean |dx| + |dy|`` over found scored stars against the exposure-*start* position
  (the paper's Table 3 convention, keys ``*_mean_err_px``), and against the mid-exposure
  position (``*_mean_err_mid_px``): a blurred trail's light centre sits near mid-exposure, so
  against the start it carries half the trail.
- Attitude: Wahba/SVD (:func:`starbench.processing.solve_attitude`) on every matched star,
  body vectors ``camera_for(scene).unproject`` of the centroids, reference vectors from the
  catalogue RA/Dec; the error is against the truth attitude at the method's anchor time
  (start for restored, mid for blurred; ``scenes.attitude_at``), and for the blurred frame
  also against the start attitude (``attitude_err_arcsec_blurred_vs_start``).

Choices that set the counts (documented in ``processing._process`` and ``_restore``):
the restored-frame detection threshold (6 sigma of each window's propagated noise), the
candidate pass (6 sigma, 2 px Gaussian, >= 10 px), and the Wiener constant rule (per window,
Eq. 13's a = noise / signal power of the window). They were set from the false detections
of noise-only frames and one sweep at the default seed, reported with the results; they were
not tuned to the paper's table.
"""

from __future__ import annotations

import numpy as np

__all__ = ["MATCH_RADIUS_PX", "SCORED_FRACTION", "table3", "format_table3", "frame_scores"]

#: one-to-one matching radius (px): a restored star's error is ~1 px at worst, a blurred
#: trail's light centre is within ~1 px of its mid-exposure point
MATCH_RADIUS_PX = 3.0
#: a star is scored when at least this fraction of its trail is in the frame
SCORED_FRACTION = 0.999
#: the issue's bright subset for "lost" counts
BRIGHT_V_MAG = 6.0


def _unit_radec(ra_deg, dec_deg) -> np.ndarray:
    ra, dec = np.radians(ra_deg), np.radians(dec_deg)
    return np.stack([np.cos(dec) * np.cos(ra), np.cos(dec) * np.sin(ra), np.sin(dec)], axis=1)


def frame_scores(result, labels, scene, *, radius_px: float = MATCH_RADIUS_PX) -> dict:
    """Score one :class:`~starbench.processing.ProcessResult` against a frame's labels.

    Returns a dict with the per-star ``x``/``y`` (NaN where lost), ``found`` mask, ``scored``
    mask, ``lost``, ``lost_bright``, ``false``, ``mean_err_px`` (vs start),
    ``mean_err_mid_px`` (vs mid), ``attitude`` (dict from ``attitude_error_arcsec``, or None
    with fewer than 3 matched stars) and ``attitude_vs_start``.
    """
    from starbench.processing import attitude_error_arcsec, solve_attitude
    from starbench.scenes import attitude_at
    from starbench.sim import camera_for

    from ._match import match_stars

    anchor = result.truth_anchor
    truth = labels[[f"x_{anchor}_px", f"y_{anchor}_px"]].to_numpy(float)
    det = result.detections[["x_px", "y_px"]].to_numpy(float)
    m = match_stars(truth, det, radius_px=radius_px)
    found = m.table["found"].to_numpy()
    idx = m.table["detected_index"].to_numpy()
    xy = np.full((len(labels), 2), np.nan)
    xy[found] = det[idx[found]]
    scored = (labels["in_frame_fraction"] > SCORED_FRACTION).to_numpy()
    bright = scored & (labels["v_mag"] <= BRIGHT_V_MAG).to_numpy()
    ok = found & scored
    start = labels[["x_start_px", "y_start_px"]].to_numpy(float)
    mid = labels[["x_mid_px", "y_mid_px"]].to_numpy(float)
    err_start = np.abs(xy - start).sum(axis=1)
    err_mid = np.abs(xy - mid).sum(axis=1)
    att = att_start = None
    if found.sum() >= 3:
        from starbench.processing._rolling import (
            detection_times_s,
            directions_at,
            reference_time_s,
        )

        cam = camera_for(scene)
        body = cam.unproject(xy[found, 0], xy[found, 1])
        ref = _unit_radec(labels["ra_deg"].to_numpy()[found], labels["dec_deg"].to_numpy()[found])
        # a rolling-shutter result: each detection timed by its row, carried to mid-frame
        readout = (result.info or {}).get("readout", "global")
        t_anchor = reference_time_s(scene, readout=readout, anchor=anchor)
        if readout == "rolling":  # with the rate the processing was given
            w = np.asarray((result.info or {}).get("omega_rad_s", scene.motion.omega_rad_s),
                           dtype=float)
            body = directions_at(body, w, detection_times_s(scene, xy[found, 1], anchor),
                                 t_anchor)
        sol = solve_attitude(body, ref)
        att = attitude_error_arcsec(sol, attitude_at(scene.pointing, scene.motion, t_anchor))
        att_start = attitude_error_arcsec(sol, attitude_at(scene.pointing, scene.motion, 0.0))
    nan = float("nan")
    return {
        "xy": xy, "found": found, "scored": scored,
        "n_scored": int(scored.sum()), "n_bright": int(bright.sum()),
        "lost": int((~found & scored).sum()), "lost_bright": int((~found & bright).sum()),
        "false": int(m.n_false),
        "mean_err_px": float(err_start[ok].mean()) if ok.any() else nan,
        "mean_err_mid_px": float(err_mid[ok].mean()) if ok.any() else nan,
        "attitude": att, "attitude_vs_start": att_start,
    }


def _render(scene, seed: int):
    from starbench.sim import apply_noise, field_stars, render

    ss = np.random.SeedSequence(int(seed))
    frame = render(scene, field_stars(scene), seed=int(seed))
    noisy = apply_noise(frame.clean_e, scene, np.random.default_rng(ss))
    return frame, noisy


def _id_metrics(sc, frame, res, noisy) -> dict:
    from ._identify import sweep_metrics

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
    from starbench.processing import process
    from starbench.scenes import load_scene

    sc = load_scene(scene, omega_deg_s=float(omega_deg_s), axis=axis)
    frame, noisy = _render(sc, seed)
    labels = frame.labels
    shared: dict = {}
    blurred = process(noisy, sc, method="none", calibration=calibration, shared=shared)
    restored = process(noisy, sc, method=restore_method, calibration=calibration,
                       shared=shared)
    sb = frame_scores(blurred, labels, sc)
    sr = frame_scores(restored, labels, sc)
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
    for k in np.flatnonzero(sb["scored"]):
        row = labels.iloc[k]
        stars.append({
            "tyc_id": str(row["tyc_id"]), "v_mag": round(float(row["v_mag"]), 3),
            "ideal_x_px": round(float(row["x_start_px"]), 4),
            "ideal_y_px": round(float(row["y_start_px"]), 4),
            "mid_x_px": round(float(row["x_mid_px"]), 4),
            "mid_y_px": round(float(row["y_mid_px"]), 4),
            "blurred_x_px": num(sb["xy"][k, 0]), "blurred_y_px": num(sb["xy"][k, 1]),
            "restored_x_px": num(sr["xy"][k, 0]), "restored_y_px": num(sr["xy"][k, 1]),
            "trail_length_px": round(float(row["trail_length_px"]), 3),
            "peak_snr": round(float(row["peak_snr"]), 3),
        })

    def att(s, key="attitude"):
        return None if s[key] is None else round(s[key]["total_arcsec"], 3)

    n = sb["n_scored"]
    summary = {
        "blurred_mean_err_px": num(sb["mean_err_px"]),
        "restored_mean_err_px": num(sr["mean_err_px"]),
        "blurred_lost": sb["lost"], "restored_lost": sr["lost"],
        "blurred_false": sb["false"], "restored_false": sr["false"],
        "attitude_err_arcsec_blurred": att(sb), "attitude_err_arcsec_restored": att(sr),
        # mid-exposure figures and the extra counts
        "blurred_mean_err_mid_px": num(sb["mean_err_mid_px"]),
        "restored_mean_err_mid_px": num(sr["mean_err_mid_px"]),
        "attitude_err_arcsec_blurred_vs_start": att(sb, "attitude_vs_start"),
        "n_stars": n, "n_stars_v_le_6": sb["n_bright"],
        "blurred_lost_v_le_6": sb["lost_bright"], "restored_lost_v_le_6": sr["lost_bright"],
        "false_limit": max(5, int(np.floor(0.1 * n))),
        "attitude_blurred": sb["attitude"], "attitude_restored": sr["attitude"],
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
        "match_radius_px": MATCH_RADIUS_PX,
        "truth_anchor": {"blurred": blurred.truth_anchor, "restored": restored.truth_anchor},
        "timings_ms": {"blurred": blurred.timings_ms, "restored": restored.timings_ms},
    }
    return {"stars": stars, "summary": summary, "conditions": conditions}


def format_table3(res: dict) -> str:
    """A plain-text table in the paper's Table 3 layout, with the summary under it."""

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
        f"mean |dx|+|dy| vs exposure start: blurred {sm['blurred_mean_err_px']} px, restored "
        f"{sm['restored_mean_err_px']} px (vs mid-exposure: blurred "
        f"{sm['blurred_mean_err_mid_px']} px)",
        f"lost: blurred {sm['blurred_lost']}, restored {sm['restored_lost']} (V <= 6: "
        f"{sm['blurred_lost_v_le_6']} vs {sm['restored_lost_v_le_6']}); false: blurred "
        f"{sm['blurred_false']}, restored {sm['restored_false']}",
        f"attitude error: blurred {sm['attitude_err_arcsec_blurred']} arcsec (vs mid), "
        f"restored {sm['attitude_err_arcsec_restored']} arcsec (vs start)",
    ]
    return "\n".join(lines)

"""``starbench eval limit``: each method against the physical limit, per rate x axis.

One point per rate x axis x method; every point's frames are the ones ``eval identify
--attitudes random`` draws (frame i: a pointing uniform on SO(3) from
``SeedSequence([seed, i, 1])``, the scene rendered, its noise from ``SeedSequence([seed, i,
0])`` through the one frame recipe, :func:`starbench.eval.make_frame`; the gyro's reading, when
the scene has one, from ``SeedSequence([seed, i, 3])``), so every rate, axis and method sees
the same sky. Each method processes the raw frame from scratch (dark-calibrated by
``process`` with the scene's master dark); its result is scored once by the one scorer
(:func:`starbench.eval.score`) and identified once as ``eval identify`` does
(:func:`starbench.eval._identify.identify_result`).

The point's keys (``frames`` frames pooled):

- ``found_over_oracle``: found oracle-detectable stars over oracle-detectable stars (the
  scorer's counts summed over the frames); ``found_over_ideal``: the same found stars over
  what an ideal detector at the oracle's threshold u would find of them, sum Phi(s_i - u)
  over the oracle-detectable stars (s_i their oracle SNR: the scorer's ``oracle_ideal``
  summed over the frames; 1 is the ideal, and ``found_over_oracle`` of the ideal itself is
  ``oracle_ideal / oracle_detectable``, below 1); ``false_per_frame``: the scorer's false
  detections, mean per frame, and ``false_on_defect_per_frame`` those of them within 2 px
  of a hot pixel or a cosmic-ray hit.
- ``centroid_rms_over_crlb_along``, ``centroid_rms_over_crlb_across``: over the matched stars
  whose trail lies in the frame (``in_frame_fraction`` >= 0.999) with an oracle SNR >=
  :data:`SNR_HIGH`, a finite bound and no other rendered star within the scorer's
  ``BLEND_RADIUS_PX`` at the anchor instant (``in_blend``: the scorer takes such a pair for
  one source and matches its detection to the brighter, while each star's bound is that of
  the star alone; a pair 1 px apart puts the one source's light centre ~0.5 px off either
  star),

  .. math:: \\sqrt{\\tfrac1N \\sum_i (e_{\\parallel,i} / \\sigma_{\\parallel,i})^2}, \\quad
            \\sqrt{\\tfrac1N \\sum_i (e_{\\perp,i} / \\sigma_{\\perp,i})^2},

  where ``e`` is the detection minus the truth at the method's truth instant (the scorer's
  anchor: mid-exposure for blurred, denoised and ``trail_matched`` detections, the exposure
  start for restored frames), split along and across the trail's tangent at that instant
  (:func:`~starbench.eval._trail_bound.trail_directions`), and ``sigma`` the star's bound at
  that instant (``crlb_along_px`` / ``crlb_across_px`` at mid-exposure,
  ``crlb_along_start_px`` / ``crlb_across_start_px`` at the start; the rate known as the
  processing knows it: :func:`~starbench.eval._trail_bound.star_bounds`). The positions are
  the method's own (``process``' detections, before identification's refit).
  ``..._snr5_20``: the same for oracle SNR in [:data:`SNR_LOW`, :data:`SNR_HIGH`) (only the
  oracle-detectable ones carry a bound); ``..._blend``: the blend members left out, oracle
  SNR >= :data:`SNR_HIGH`, against their own truth and bound; ``n_centroid``,
  ``n_centroid_snr5_20``, ``n_centroid_blend``: the star counts. NaN with no such star.
- ``attitude_rms_over_crlb``: RMS over the correctly identified frames of the
  identification's total attitude error over the RMS of the frames' attitude bound
  (:func:`~starbench.eval._trail_bound.attitude_bound` of the identified stars at the
  centroids' instant, as ``eval identify`` reports it); ``..._cross``, ``..._roll``: the
  cross-boresight and roll components.
- ``id_correct``, ``id_wrong``: fractions of the frames identified correctly / wrongly under
  ``eval identify``'s rule (within 60 arcsec cross-boresight and 300 arcsec roll, or 5 sigma
  of the attitude bound where larger, and at most half the identified stars wrong).
- The processing is given the sensor's conversion gain and its PRNU
  (``ProcessOptions.gain_e_per_dn``, ``prnu_frac``: the trail fit's weights for the star's
  own shot noise and gain non-uniformity; the other methods ignore them) and its saturation
  level (``saturation_dn``, the raw DN the bound censors at: the trail fit gives those
  pixels no weight).
- ``trail_fit``'s stars are those after identification
  (:func:`starbench.processing.recover_stars`: the guide catalogue's stars missed by the
  blind detector recovered by a forced test at their predicted trails, and the faint
  trails no catalogue star explains dropped, with the embedded catalogue, complete to
  ``GUIDE_DEPTH_V_MAG``), so its ``found_over_oracle``, ``found_over_ideal``,
  ``false_per_frame`` and centroid ratios are of those; ``found_over_oracle_blind`` and
  ``false_per_frame_blind`` are of ``process``' detections alone (the lost-in-space
  detector; for the other methods the same as the headline keys),
  ``recovered_per_frame``, ``unexplained_dropped_per_frame`` the mean counts a frame. The
  oracle's threshold stays the blind detector's (the labels' ``oracle_threshold``).
- ``median_ms``: the median over the frames of the processing (calibration, detection,
  centroiding) plus identification (and the compact stars' refit) and the recovery
  (``median_recover_ms`` that alone) wall time (ms), on
  however many threads the machine gives; each method runs once untimed first (imports,
  compiled kernels).
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np
import pandas as pd

__all__ = ["LIMIT_AXES", "MAX_FRAMES", "MAX_OMEGA_DEG_S", "MAX_OMEGA_VALUES",
           "RESIDUAL_TRAILS", "SNR_HIGH", "SNR_LOW", "check_limit_options", "limit_points",
           "parse_list"]

log = logging.getLogger("starbench")

#: the rotation axes a point takes (the sensor's)
LIMIT_AXES = ("x", "y", "z")
#: the largest rate a point takes (deg/s): a trail of ~2 * 10^3 px on the star1000
MAX_OMEGA_DEG_S = 60.0
#: the most rates one run takes
MAX_OMEGA_VALUES = 100
#: the most frames a point takes
MAX_FRAMES = 10_000
#: centroid ratios are over stars with oracle SNR >= SNR_HIGH; SNR_LOW .. SNR_HIGH apart
SNR_HIGH = 20.0
#: the trail fit's own residual-trail search (ProcessOptions.residual_trails): off, the
#: catalogue-guided recovery after identification tests and fits the catalogue's stars
#: beside each trail (20 frames each of 1, 2, 10 deg/s about x and z: found / oracle and
#: false per frame the same with it and without, centroid and attitude ratios within their
#: frame-to-frame scatter)
RESIDUAL_TRAILS = False
SNR_LOW = 5.0
#: methods of the issue not implemented yet, with why
PLANNED_METHODS: dict[str, str] = {}


def parse_list(text: str) -> list[str]:
    """Split a comma-separated option: ``"1, 2,5"`` -> ['1', '2', '5'].

    Parameters
    ----------
    text : str
        The option's text.

    Returns
    -------
    list of str
        The stripped items, empty ones dropped.
    """
    return [t.strip() for t in str(text).split(",") if t.strip()]


def _methods_rule() -> str:
    from starbench.processing import PROCESS_METHODS

    return ", ".join(sorted(PROCESS_METHODS))


def check_limit_options(*, omega_deg_s, axes, frames, methods) -> tuple:
    """Validate an ``eval limit`` run's options.

    Parameters
    ----------
    omega_deg_s : sequence
        1 .. :data:`MAX_OMEGA_VALUES` rates, deg/s, each within 0 .. :data:`MAX_OMEGA_DEG_S`.
    axes : sequence of str
        One or more of :data:`LIMIT_AXES` (the sensor's axes).
    frames : int
        Frames per point, 1 .. :data:`MAX_FRAMES`.
    methods : sequence of str
        Processing methods, from ``starbench.processing.PROCESS_METHODS``.

    Returns
    -------
    omegas : list of float
        The rates, deg/s.
    axes : list of str
    frames : int
    methods : list of str

    Raises
    ------
    ValueError
        An option out of its rule; the message names the parameter, the rule, the unit and
        the value.
    """
    from starbench.processing import PROCESS_METHODS

    om = list(omega_deg_s)
    if not 1 <= len(om) <= MAX_OMEGA_VALUES:
        msg = (f"omega_deg_s must hold 1 .. {MAX_OMEGA_VALUES} rates (deg/s), got {len(om)} "
               f"values")
        raise ValueError(msg)
    vals = []
    for v in om:
        try:
            f = float(v)
        except (TypeError, ValueError):
            msg = f"omega_deg_s must be numbers in deg/s, got {v!r}"
            raise ValueError(msg) from None
        if not (math.isfinite(f) and 0.0 <= f <= MAX_OMEGA_DEG_S):
            msg = (f"omega_deg_s must be finite within 0 <= omega <= {MAX_OMEGA_DEG_S:g} "
                   f"deg/s, got {v!r}")
            raise ValueError(msg)
        vals.append(f)
    ax = list(axes)
    if not ax or any(a not in LIMIT_AXES for a in ax):
        bad = next((a for a in ax if a not in LIMIT_AXES), "")
        msg = (f"axis must be one or more of {', '.join(LIMIT_AXES)} (the sensor's axes), "
               f"got {bad!r}")
        raise ValueError(msg)
    if isinstance(frames, bool) or int(frames) != frames or not 1 <= frames <= MAX_FRAMES:
        msg = f"frames must be a whole number within 1 .. {MAX_FRAMES}, got {frames!r}"
        raise ValueError(msg)
    me = list(methods)
    if not me:
        msg = f"methods must name at least one method of: {_methods_rule()}"
        raise ValueError(msg)
    for m in me:
        if m in PLANNED_METHODS:
            msg = (f"methods: {m!r}: {PLANNED_METHODS[m]}; methods must be from: "
                   f"{_methods_rule()}")
            raise ValueError(msg)
        if m not in PROCESS_METHODS:
            msg = f"methods must be from: {_methods_rule()}; got {m!r}"
            raise ValueError(msg)
    return vals, ax, int(frames), me


def _prnu(scene) -> float:
    """The PRNU left in a dark-calibrated frame of ``scene`` (0 when its noise has none)."""
    nz = scene.noise
    return float(scene.sensor.prnu_frac) if nz.mode == "physical" and nz.prnu else 0.0


def _rms(v) -> float:
    v = np.asarray(v, float)
    v = v[np.isfinite(v)]
    return float(np.sqrt(np.mean(v ** 2))) if v.size else float("nan")


def centroid_ratios(scene, labels: pd.DataFrame, stars: pd.DataFrame, anchor: str) -> dict:
    """Per matched star: oracle SNR and (error along / bound along, error across / bound
    across) at the method's truth instant ``anchor`` (module notes).

    Only stars found, wholly in the frame (``in_frame_fraction`` >= 0.999) and with finite,
    positive bounds count; ``blend`` marks the members of blended pairs (the scorer's
    ``in_blend``), which the point's headline ratios leave out (module notes).

    Parameters
    ----------
    scene : Scene
        The frame's scene (the trails' directions).
    labels : DataFrame
        The frame's labels with the ``BOUND_COLUMNS`` of ``eval._trail_bound``.
    stars : DataFrame
        The scorer's per-star table (``Score.stars``), row for row with ``labels``.
    anchor : str
        The method's truth instant: ``"start"`` or the mid-exposure one.

    Returns
    -------
    dict of ndarray
        ``snr`` (oracle SNR), ``along`` and ``across`` (error / CRLB, dimensionless),
        ``blend`` (bool), one entry per counted star.
    """
    from starbench.eval._trail_bound import trail_directions

    suffix = "_start" if anchor == "start" else ""
    ok = (stars["found"].to_numpy(bool)
          & (labels["in_frame_fraction"].to_numpy(float) >= 0.999))
    d = trail_directions(scene, labels, instant=anchor)
    ex = stars["x_px"].to_numpy(float) - stars["truth_x_px"].to_numpy(float)
    ey = stars["y_px"].to_numpy(float) - stars["truth_y_px"].to_numpy(float)
    along = ex * d[:, 0] + ey * d[:, 1]
    across = -ex * d[:, 1] + ey * d[:, 0]
    sa = labels[f"crlb_along{suffix}_px"].to_numpy(float)
    sc = labels[f"crlb_across{suffix}_px"].to_numpy(float)
    ok &= np.isfinite(sa) & np.isfinite(sc) & (sa > 0) & (sc > 0)
    blend = (stars["in_blend"].to_numpy(bool) if "in_blend" in stars
             else np.zeros(len(stars), bool))
    return {"snr": labels["oracle_snr"].to_numpy(float)[ok], "along": (along / sa)[ok],
            "across": (across / sc)[ok], "blend": blend[ok]}


def _point(rows: list[dict], ratios: list[dict]) -> dict:
    t = pd.DataFrame(rows)
    snr = np.concatenate([r["snr"] for r in ratios]) if ratios else np.zeros(0)
    al = np.concatenate([r["along"] for r in ratios]) if ratios else np.zeros(0)
    ac = np.concatenate([r["across"] for r in ratios]) if ratios else np.zeros(0)
    bl = (np.concatenate([r["blend"] for r in ratios]) if ratios else np.zeros(0, bool))
    hi = (snr >= SNR_HIGH) & ~bl
    lo = (snr >= SNR_LOW) & (snr < SNR_HIGH) & ~bl
    hb = (snr >= SNR_HIGH) & bl
    ok = t[t["status"] == "correct"]
    n = len(t)
    odet = int(t["oracle_detectable"].sum())
    nan = float("nan")
    ideal = float(t["oracle_ideal"].sum()) if "oracle_ideal" in t else nan

    def col(name):  # a column the rows may leave out (NaN then)
        return t[name] if name in t else pd.Series(np.full(n, np.nan))

    def att(err, bound):
        return _rms(ok[err]) / _rms(ok[bound]) if len(ok) else float("nan")

    return {
        "found_over_oracle": float(t["found_oracle"].sum() / odet) if odet > 0
        else float("nan"),
        "found_over_ideal": float(t["found_oracle"].sum() / ideal) if ideal > 0 else nan,
        "false_per_frame": float(t["false"].mean()),
        "false_on_defect_per_frame": float(t["false_on_defect"].mean())
        if "false_on_defect" in t else nan,
        "centroid_rms_over_crlb_along": _rms(al[hi]),
        "centroid_rms_over_crlb_across": _rms(ac[hi]),
        "centroid_rms_over_crlb_along_snr5_20": _rms(al[lo]),
        "centroid_rms_over_crlb_across_snr5_20": _rms(ac[lo]),
        "centroid_rms_over_crlb_along_blend": _rms(al[hb]),
        "centroid_rms_over_crlb_across_blend": _rms(ac[hb]),
        "n_centroid": int(hi.sum()), "n_centroid_snr5_20": int(lo.sum()),
        "n_centroid_blend": int(hb.sum()),
        "attitude_rms_over_crlb": att("attitude_err_arcsec", "crlb_total_arcsec"),
        "attitude_rms_over_crlb_cross": att("attitude_cross_arcsec", "crlb_cross_arcsec"),
        "attitude_rms_over_crlb_roll": att("attitude_roll_arcsec", "crlb_roll_arcsec"),
        "id_correct": float((t["status"] == "correct").sum() / n),
        "id_wrong": float((t["status"] == "wrong").sum() / n),
        "found_over_oracle_blind": float(col("found_oracle_blind").sum() / odet) if odet > 0
        else float("nan"),
        "false_per_frame_blind": float(col("false_blind").mean()),
        "recovered_per_frame": float(col("n_recovered").mean()),
        "unexplained_dropped_per_frame": float(col("n_unexplained_dropped").mean()),
        "median_ms": float(np.median(t["ms"])),
        "median_recover_ms": float(np.median(col("recover_ms"))),
        "oracle_detectable": odet,
        "oracle_ideal": ideal,
    }


def limit_points(scene, *, omega_deg_s, axes, frames: int, methods, seed: int = 0,
                 catalog=None, progress: bool = True) -> list[dict]:
    """The points of ``eval limit`` (module notes for every key).

    Parameters
    ----------
    scene : starbench.scenes.Scene
        The base scene (its pointing and rate are replaced per frame and point).
    omega_deg_s : sequence of float
        Rates (deg/s), each within 0 .. :data:`MAX_OMEGA_DEG_S`.
    axes : sequence of {'x', 'y', 'z'}
        The rotation axes (the sensor's).
    frames : int
        Frames per point, 1 .. :data:`MAX_FRAMES`.
    methods : sequence of str
        Processing methods (:data:`starbench.processing.PROCESS_METHODS`).
    seed : int
        Names the frames (module notes).
    catalog : optional
        Catalogue source (the scene's default).
    progress : bool
        A tqdm bar on stderr.

    Returns
    -------
    list of dict
        One per rate x axis x method, in that order.
    """
    from tqdm.auto import tqdm

    from starbench.catalog import star_index_for
    from starbench.eval._frame import make_frame
    from starbench.eval._identify import (
        db_for_scene,
        identify_result,
        random_pointing,
        recover_result,
    )
    from starbench.eval._score import score
    from starbench.eval._trail_bound import calibrated_noise_dn, labels_with_bounds
    from starbench.processing import ProcessOptions, process
    from starbench.sim import calibration_for, field_stars, processing_rate, render

    omegas, axes, frames, methods = check_limit_options(omega_deg_s=omega_deg_s, axes=axes,
                                                        frames=frames, methods=methods)
    index = star_index_for(catalog)
    db = db_for_scene(scene, catalog=catalog)
    points = []
    warm = False
    bar = tqdm(total=len(omegas) * len(axes) * frames, desc="limit", unit="frame",
               disable=not progress, leave=False)
    for w in omegas:
        for a in axes:
            base = scene.replace(omega_deg_s=float(w), axis=a)
            rows = {m: [] for m in methods}
            ratios = {m: [] for m in methods}
            for i in range(frames):
                ra, dec, roll = random_pointing(seed, i)
                sc = base.replace(ra_deg=ra, dec_deg=dec, roll_deg=roll)
                frame = render(sc, field_stars(sc, index=index), seed=seed)
                draw = make_frame(sc, (seed, i, 0), frame=frame)
                labels_with_bounds(sc, frame.labels)
                # the sensor's conversion gain and PRNU (no master flat): the trail fit's
                # star shot noise and gain non-uniformity (the others ignore them)
                # and the raw level the bound censors at (the fit drops the same pixels)
                # the trail fit's residual-trail search is left to the recovery that
                # follows it (recover_result: the catalogue's stars beside each trail)
                opts = ProcessOptions(gain_e_per_dn=float(sc.gain_e_per_dn),
                                      prnu_frac=_prnu(sc),
                                      saturation_dn=calibrated_noise_dn(sc)["saturation"],
                                      residual_trails=RESIDUAL_TRAILS)
                if not warm:  # imports and compiled kernels load outside the timing
                    for m in methods:
                        process(draw.noisy_dn, sc.camera, sc.rate, method=m,
                                noise=calibration_for(sc), options=opts)
                    warm = True
                for m in methods:
                    gyro = np.random.default_rng(np.random.SeedSequence([seed, i, 3]))
                    t0 = time.perf_counter()
                    rate, _ = processing_rate(sc, gyro)
                    res = process(draw.noisy_dn, sc.camera, rate, method=m,
                                  noise=calibration_for(sc), options=opts)
                    process_ms = 1e3 * (time.perf_counter() - t0)
                    blind = score(res, draw, sc)
                    idr, idn = identify_result(sc, frame, draw.noisy_dn, db, res,
                                               return_identification=True)
                    t1 = time.perf_counter()
                    # the trail fit's stars after identification: the guide catalogue's
                    # recovered, the unexplained faint ones dropped (recover_stars)
                    res = recover_result(sc, res, idn, index, catalog=catalog)
                    recover_ms = 1e3 * (time.perf_counter() - t1)
                    sco = score(res, draw, sc) if res.method == "trail_fit" else blind
                    rec = (res.info or {}).get("recover", {})
                    rows[m].append({**idr, "ms": process_ms + idr["solve_ms"] + recover_ms,
                                    "recover_ms": recover_ms,
                                    "found_oracle": sco["found_oracle"],
                                    "oracle_detectable": sco["oracle_detectable"],
                                    "oracle_ideal": sco["oracle_ideal"],
                                    "false": sco["false"],
                                    "false_on_defect": sco["false_on_defect"],
                                    "found_oracle_blind": blind["found_oracle"],
                                    "false_blind": blind["false"],
                                    "n_recovered": rec.get("n_recovered", 0),
                                    "n_unexplained_dropped": rec.get(
                                        "n_unexplained_dropped", 0),
                                    "truth_anchor": res.truth_anchor})
                    ratios[m].append(centroid_ratios(sc, frame.labels, sco.stars,
                                                     res.truth_anchor))
                bar.update(1)
            for m in methods:
                points.append({"omega_deg_s": float(w), "axis": a, "method": m,
                               "frames": frames, **_point(rows[m], ratios[m]),
                               "truth_anchor": rows[m][0]["truth_anchor"]})
    bar.close()
    return points

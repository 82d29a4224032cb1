"""The one scorer: :func:`score` judges a processed frame against its truth labels.

Every number starbench reports about centroids, lost and false stars, attitude and PSNR comes
from here (sweeps, Table 3, Fig. 10, the rolling study, datasets, ``view`` and the benches), with
conventions that flatter no method:

- **Truth instants, named.** A detection is matched one-to-one to the truth position at the
  instant its method estimates (within ``radius_px`` across the star's trail and within
  ``max(radius_px, TRAIL_GATE_FRACTION x trail length)`` along it, :func:`match_stars`: a
  detection on a trail's light is that trail's, wherever along it; how far off it is, is
  the error columns' business; a second detection of one trail is false;
  ``ProcessResult.truth_anchor``: the exposure *start* for restored frames, Eq. 12's
  kernel runs from 0 to l; *mid*-exposure for blurred or denoised trails, whose light
  centre sits there). The errors of the matched stars
  are then reported against **both** instants for every method (``err_start_*`` and
  ``err_mid_*``), and ``centroid_err_px`` is the one at the method's own anchor (named in
  ``truth_anchor``). Scoring a blurred frame against the exposure start adds half the trail to
  its error; the paper's Table 3 does that, so both are shown side by side.
- **Scored stars**: rendered stars of the database (``in_database``: the sky is rendered
  fainter, ``starbench.sim.SKY_DEPTH_MAG``) whose whole trail lies in the frame
  (``in_frame_fraction`` >= :data:`SCORED_FRACTION`). A detection matched to a star cut by
  the frame edge or fainter than the database is neither scored nor false (``n_fainter``,
  ``found_fainter`` count the latter). A star is *lost* when nothing matches it; a detection
  is *false* when it matches no rendered star.
- **Errors as distributions.** ``err_*_mean_px`` is the mean of |dx| + |dy| over found scored
  stars (the paper's Table 3 measure); ``err_*_median_px``, ``err_*_rms_px`` and
  ``err_*_p95_px`` are of the Euclidean distance; ``err_*_over_1px`` is the fraction of *all*
  scored stars that are lost or off by more than 1 px, so large errors cannot hide as lost +
  false.
- **One PSNR reference per frame for every method**: ``psnr_db`` against the noiseless frame
  as the sensor records it (the blurred clean frame in DN, bias included in physical mode,
  clipped to the ADC range: :func:`clean_dn`), and ``psnr_static_db`` against the noiseless
  frame of every star at its exposure-start position holding its trail's light when it is
  given (``static_dn``; eval/_reference.py: the omega = 0 frame on a global shutter, each
  star where its own rows opened on a rolling one) — both for every method, restored or not.
- **Attitude**: Wahba/SVD on every matched star (body vectors from the camera model,
  reference vectors from the catalogue); against the true attitude at the method's anchor
  time (``attitude_*``) and at both instants (``attitude_err_start_arcsec``,
  ``attitude_err_mid_arcsec``). A rolling-shutter result times each detection by its row and
  carries it to mid-frame (processing/attitude/_rolling_shutter.py) with the rate the processing was
  given
  (``info['omega_rad_s']``) before solving; it is then compared with the truth at mid-frame.
- **Against the physical limit**: ``oracle_detectable`` counts the scored stars whose own
  noiseless trail, matched-filtered on the frame's calibrated noise, reaches the threshold
  of the trail detector's stated false-alarm rate (eval/_trail_bound.py; the labels' column,
  computed here when missing unless ``oracle=False``), less the *blended* ones (a brighter
  rendered star within :data:`BLEND_RADIUS_PX` at the anchor instant: one source to any
  detector, counted once, ``oracle_blended``; a detection there goes to the brighter
  first); ``found_over_oracle`` = found
  oracle-detectable stars / ``oracle_detectable`` and ``false_per_frame`` (the frame's
  false detections), for every method; over every rendered star in the frame, of the
  database or fainter. An ideal detector at the oracle's threshold u finds a star of
  noiseless SNR s with probability Phi(s - u) (its statistic is N(s, 1)), so it expects
  ``oracle_ideal`` = sum Phi(s_i - u_i) of the oracle-detectable stars, and
  ``found_over_ideal`` = found oracle-detectable / ``oracle_ideal`` is the method against
  that detector (1 at the ideal; labels without ``oracle_threshold``: NaN).
- The same rule for every method; no detection is filtered here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from starbench.eval._match import match_stars
from starbench.eval._metrics import psnr

__all__ = ["BLEND_RADIUS_PX", "BRIGHT_V_MAG", "INSTANTS", "MATCH_RADIUS_PX", "SCORED_FRACTION",
           "Score", "TRAIL_GATE_FRACTION", "clean_dn", "score"]

#: one-to-one matching radius (px): a restored star's error is ~1 px at worst, a blurred
#: trail's light centre is within ~1 px of its mid-exposure point
MATCH_RADIUS_PX = 3.0
#: the half-length of the matching box along a trail, as a fraction of the trail's length: a
#: detection anywhere on the trail's light (its mid-exposure point +- half the trail) is its
TRAIL_GATE_FRACTION = 0.5
#: a star within this (px) of a brighter rendered star at the anchor instant is blended with
#: it: the two are one source (the optical PSF's 2 sigma on the star1000), so the oracle
#: counts only the brighter (Tycho holds pairs 0.1-1 px apart on this sensor's 15" pixels)
BLEND_RADIUS_PX = 2.0
#: a star is scored when at least this fraction of its flux lands in the frame
SCORED_FRACTION = 0.999
#: the bright subset whose lost count Table 3 reports
BRIGHT_V_MAG = 6.0
#: the truth instants every error is reported at
INSTANTS = ("start", "mid")


@dataclass(frozen=True)
class Score:
    """What :func:`score` returns; ``score_result[key]`` reads ``metrics[key]``.

    Attributes
    ----------
    metrics : dict
        One flat dict of numbers and names: the row a sweep writes.
    stars : DataFrame
        One row per rendered star (its label and how it was matched; ``blended``: a
        brighter star within :data:`BLEND_RADIUS_PX` at the anchor instant, ``in_blend``:
        any other star there, either member of a blended pair).
    matched : ndarray of bool, shape (n_detections,)
        Per detection: True when it matched a rendered star.
    """

    metrics: dict
    stars: pd.DataFrame
    matched: np.ndarray

    def __getitem__(self, key):
        return self.metrics[key]


def clean_dn(clean_e: np.ndarray, scene) -> np.ndarray:
    """The noiseless frame in DN: what the sensor would read without noise.

    Parameters
    ----------
    clean_e : ndarray
        The clean signal, e-.
    scene : Scene
        Its gain, bias (added in physical noise mode, none in the paper's black-background
        mode) and ADC range.

    Returns
    -------
    ndarray, float32
        clean_e / gain + bias, DN, clipped to [0, adc_max_dn].
    """
    s = scene.sensor
    bias = s.bias_dn if scene.noise.mode == "physical" else 0.0
    return np.clip(clean_e / scene.gain_e_per_dn + bias, 0.0, s.adc_max_dn).astype(np.float32)


def _false_on_defects(dxy, found_det, defects, shape, radius_px: float = 2.0) -> int:
    """False detections within ``radius_px`` of a defect pixel (hot pixel or cosmic-ray hit;
    ``apply_noise(..., defects=True)``)."""
    if defects is None or len(defects) == 0 or len(dxy) == 0:
        return 0
    mask = np.zeros(shape, bool)
    mask[defects["row"].to_numpy(), defects["col"].to_numpy()] = True
    r = int(np.ceil(radius_px))
    n = 0
    for x, y in dxy[~found_det]:
        i, j = int(round(y)), int(round(x))
        if mask[max(i - r, 0):i + r + 1, max(j - r, 0):j + r + 1].any():
            n += 1
    return n


def _blend_pairs(xy) -> np.ndarray:
    """Index pairs (k, 2) of stars within :data:`BLEND_RADIUS_PX` of each other; a star
    without a position at this instant (its track leaves the camera's distortion table)
    blends with none."""
    from scipy.spatial import cKDTree

    ok = np.flatnonzero(np.all(np.isfinite(xy), axis=1))
    if len(ok) < 2:
        return np.zeros((0, 2), int)
    return ok[cKDTree(xy[ok]).query_pairs(BLEND_RADIUS_PX, output_type="ndarray")]


def _in_blend(xy) -> np.ndarray:
    """Per star: another rendered star lies within :data:`BLEND_RADIUS_PX` of it (either
    member of a blended pair)."""
    out = np.zeros(len(xy), bool)
    out[_blend_pairs(xy).ravel()] = True
    return out


def _blended(xy, electrons) -> np.ndarray:
    """Per star: a brighter star (more electrons; ties: the lower index) lies within
    :data:`BLEND_RADIUS_PX` of it."""
    out = np.zeros(len(xy), bool)
    for i, j in _blend_pairs(xy):
        if (electrons[j], -j) > (electrons[i], -i):
            out[i] = True
        else:
            out[j] = True
    return out


def _distribution(prefix: str, abs_sum, dist, n_scored: int) -> dict:
    nan = float("nan")
    n = dist.size
    return {
        f"{prefix}_mean_px": float(abs_sum.mean()) if n else nan,
        f"{prefix}_median_px": float(np.median(dist)) if n else nan,
        f"{prefix}_rms_px": float(np.sqrt(np.mean(dist ** 2))) if n else nan,
        f"{prefix}_p95_px": float(np.percentile(dist, 95)) if n else nan,
        # lost stars count as beyond 1 px
        f"{prefix}_over_1px": float((n_scored - int((dist <= 1.0).sum())) / n_scored)
        if n_scored else nan,
    }


def _attitude(scene, xy_found, labels_found, *, readout: str, anchor: str,
              omega_rad_s=None) -> dict:
    """Attitude errors of the solution from the matched detections (module notes); a rolling
    result's detections are carried to mid-frame with the rate the processing was given
    (``omega_rad_s``, rad/s: the truth or a gyro's reading; default the scene's)."""
    from starbench.catalog import radec_to_unit
    from starbench.processing import (
        attitude_error_arcsec,
        detection_times_s,
        directions_at,
        reference_time_s,
        solve_attitude,
    )
    from starbench.scenes import attitude_at

    nan = float("nan")
    out = {"attitude_err_arcsec": nan, "attitude_cross_arcsec": nan,
           "attitude_roll_arcsec": nan, "attitude_err_start_arcsec": nan,
           "attitude_err_mid_arcsec": nan}
    if len(xy_found) < 3:
        return out
    cam = scene.camera
    body = cam.unproject(xy_found[:, 0], xy_found[:, 1])
    ref = radec_to_unit(labels_found["ra_deg"].to_numpy(), labels_found["dec_deg"].to_numpy())
    t_ref = reference_time_s(cam, readout=readout, anchor=anchor)
    if readout == "rolling":
        w = scene.motion.omega_rad_s if omega_rad_s is None else np.asarray(omega_rad_s, float)
        body = directions_at(body, w, detection_times_s(cam, xy_found[:, 1], anchor), t_ref)
    try:
        sol = solve_attitude(body, ref)
    except ValueError:
        return out
    e = attitude_error_arcsec(sol, attitude_at(scene.pointing, scene.motion, t_ref))
    out.update(attitude_err_arcsec=e["total_arcsec"],
               attitude_cross_arcsec=e["cross_boresight_arcsec"],
               attitude_roll_arcsec=e["roll_arcsec"])
    if readout == "rolling":  # one solution, at mid-frame, whatever the anchor
        out.update(attitude_err_start_arcsec=e["total_arcsec"],
                   attitude_err_mid_arcsec=e["total_arcsec"])
        return out
    for inst in INSTANTS:
        t = reference_time_s(cam, readout=readout, anchor=inst)
        out[f"attitude_err_{inst}_arcsec"] = attitude_error_arcsec(
            sol, attitude_at(scene.pointing, scene.motion, t))["total_arcsec"]
    return out


def score(result, frame, scene, *, radius_px: float = MATCH_RADIUS_PX, static_dn=None,
          clean_ref_dn=None, defects=None, oracle: bool = True) -> Score:
    """Score one processed frame against the truth (module notes for every convention).

    Parameters
    ----------
    result : starbench.processing.ProcessResult
        What ``process`` returned (detections, image, the truth anchor its centroids
        estimate, the read-out it assumed in ``info['readout']``).
    frame : starbench.sim.Frame or FrameDraw
        The rendered frame (its ``labels`` and ``clean_e``), or :func:`make_frame`'s result
        (its ``defects`` are then used unless given).
    scene : starbench.scenes.Scene
        The scene the frame was rendered from (the truth, not what processing was told).
    radius_px : float
        One-to-one matching radius (px).
    static_dn : array_like, optional
        The noiseless static frame in DN (``clean_dn`` of the scene rendered at omega = 0) for
        ``psnr_static_db``; NaN without it.
    clean_ref_dn : array_like, optional
        ``clean_dn(frame.clean_e, scene)`` when the caller has it already (several methods
        scored on one frame); computed here otherwise.
    defects : pandas.DataFrame, optional
        Hot pixels and cosmic-ray hits (``apply_noise(..., defects=True)``) for
        ``false_on_defect``.
    oracle : bool
        Compute the labels' ``oracle_detectable`` when they lack it (module notes; ~5 ms a
        star); False: ``found_over_oracle`` is NaN unless the labels carry it.

    Returns
    -------
    Score
        ``metrics`` and per-star ``stars``.
    """
    if hasattr(frame, "frame"):  # a FrameDraw
        defects = frame.defects if defects is None else defects
        frame = frame.frame
    if not (np.isfinite(radius_px) and radius_px > 0):
        msg = f"radius_px must be a finite number > 0 px, got {radius_px!r}"
        raise ValueError(msg)
    lab = frame.labels
    anchor = result.truth_anchor
    if anchor not in INSTANTS:
        msg = f"result.truth_anchor must be one of {list(INSTANTS)}, got {anchor!r}"
        raise ValueError(msg)
    truth = {inst: lab[[f"x_{inst}_px", f"y_{inst}_px"]].to_numpy(float) for inst in INSTANTS}
    det = result.detections
    dxy = det[["x_px", "y_px"]].to_numpy(float) if len(det) else np.zeros((0, 2))
    from starbench.eval._trail_bound import trail_directions

    # brightness: the star's electrons (labels without them: the catalogue magnitude)
    bright_e = (lab["electrons"].to_numpy(float) if "electrons" in lab
                else -lab["v_mag"].to_numpy(float))
    blended = _blended(truth[anchor], bright_e)
    m = match_stars(truth[anchor], dxy, radius_px=radius_px,
                    along_px=TRAIL_GATE_FRACTION * lab["trail_length_px"].to_numpy(float),
                    direction=trail_directions(scene, lab, instant=anchor),
                    rank=blended.astype(int))
    table = m.table
    found = table["found"].to_numpy()
    idx = table["detected_index"].to_numpy()
    xy = np.full((len(lab), 2), np.nan)
    xy[found] = dxy[idx[found]]
    in_frame = lab["in_frame_fraction"].to_numpy() >= SCORED_FRACTION
    in_db = lab["in_database"].to_numpy(bool) if "in_database" in lab else np.ones(len(lab),
                                                                                  bool)
    scored = in_frame & in_db
    bright = scored & (lab["v_mag"].to_numpy() <= BRIGHT_V_MAG)
    ok = found & scored
    n_scored = int(scored.sum())
    errs = {}
    per_star = {}
    for inst in INSTANTS:
        d = xy - truth[inst]
        abs_sum = np.abs(d).sum(axis=1)
        dist = np.hypot(d[:, 0], d[:, 1])
        per_star[f"err_{inst}_px"] = abs_sum
        errs.update(_distribution(f"err_{inst}", abs_sum[ok], dist[ok], n_scored))
    found_det = np.zeros(len(dxy), bool)
    found_det[idx[found]] = True
    if oracle and "oracle_detectable" not in lab:
        from starbench.eval._trail_bound import labels_with_oracle

        labels_with_oracle(scene, lab)
    if "oracle_detectable" in lab:
        odet = in_frame & lab["oracle_detectable"].to_numpy(bool)
        n_blend = int((odet & blended).sum())
        odet &= ~blended
        if "oracle_threshold" in lab:  # Phi(s - u): an ideal detector's chance (notes)
            from scipy.special import ndtr

            s_u = (lab["oracle_snr"].to_numpy(float)
                   - lab["oracle_threshold"].to_numpy(float))[odet]
            ideal = float(ndtr(s_u).sum())
        else:
            ideal = float("nan")
        oracle_m = {"oracle_detectable": int(odet.sum()), "oracle_blended": n_blend,
                    "found_oracle": int((odet & found).sum()),
                    "found_over_oracle": float((odet & found).sum() / odet.sum())
                    if odet.any() else float("nan"),
                    "oracle_ideal": ideal,
                    "found_over_ideal": float((odet & found).sum() / ideal)
                    if ideal > 0 else float("nan")}
    else:
        oracle_m = {"oracle_detectable": -1, "oracle_blended": -1, "found_oracle": -1,
                    "found_over_oracle": float("nan"), "oracle_ideal": float("nan"),
                    "found_over_ideal": float("nan")}

    adc = float(scene.sensor.adc_max_dn)
    image = np.clip(result.image, 0, adc)
    nan = float("nan")
    metrics = {
        "truth_anchor": anchor,
        "method_used": result.method,
        "psnr_db": float(psnr(clean_dn(frame.clean_e, scene) if clean_ref_dn is None
                              else clean_ref_dn, image, data_range=adc)),
        "psnr_static_db": float(psnr(static_dn, image, data_range=adc))
        if static_dn is not None else nan,
        "centroid_err_px": errs[f"err_{anchor}_mean_px"],
        "rms_px": errs[f"err_{anchor}_rms_px"],
        **errs,
        "n_truth": n_scored,
        "found": int(ok.sum()),
        "lost": int((scored & ~found).sum()),
        "n_bright": int(bright.sum()),
        "lost_bright": int((bright & ~found).sum()),
        "false": int(m.n_false),
        "false_per_frame": float(m.n_false),
        **oracle_m,
        "n_fainter": int((in_frame & ~in_db).sum()),
        "found_fainter": int((in_frame & ~in_db & found).sum()),
        "false_on_defect": _false_on_defects(dxy, found_det, defects, frame.clean_e.shape),
        **_attitude(scene, xy[found], lab[found],
                    readout=(result.info or {}).get("readout", "global"), anchor=anchor,
                    omega_rad_s=(result.info or {}).get("omega_rad_s")),
    }
    stars = pd.DataFrame({
        "tyc_id": lab["tyc_id"].to_numpy(), "v_mag": lab["v_mag"].to_numpy(),
        "in_frame": scored, "truth_x_px": truth[anchor][:, 0], "truth_y_px": truth[anchor][:, 1],
        "found": found, "x_px": xy[:, 0], "y_px": xy[:, 1],
        "dx_px": table["dx_px"].to_numpy(), "dy_px": table["dy_px"].to_numpy(),
        "abs_sum_px": table["abs_sum_px"].to_numpy(),
        **per_star,
        "peak_snr": lab["peak_snr"].to_numpy(),
        "trail_length_px": lab["trail_length_px"].to_numpy(),
        "in_database": in_db,
        "blended": blended, "in_blend": _in_blend(truth[anchor]),
        **({"oracle_snr": lab["oracle_snr"].to_numpy(),
            "oracle_detectable": lab["oracle_detectable"].to_numpy(bool)}
           if "oracle_detectable" in lab else {}),
    })
    return Score(metrics=metrics, stars=stars, matched=found_det)

"""``starbench eval identify``: lost-in-space identification scored against the truth.

Each frame is the dataset recipe (``starbench dataset generate --attitudes random``): a
pointing drawn uniformly on SO(3) from ``SeedSequence([seed, i, 1])``, the scene rendered, noise
from ``SeedSequence([seed, i, 0])``; then the frame is processed (``process(method)``), the
detections alone are identified against the scene's pattern database
(:func:`starbench.processing.identify`) and the attitude is solved from the identified stars.

Scoring (truth is used only here):

- ``misidentified``: identified detections whose catalogue star is not one of the truth stars
  within ``TRUTH_RADIUS_PX`` + half the longest trail of them (a trail's light centre can sit
  anywhere along its visible part), or that are no star at all.
- ``status``: ``none`` when the solver returns no match; ``wrong`` when more than half of the
  identified stars are misidentified or the attitude is off the truth at the instant the
  centroids estimate (exposure start for restored frames, mid-exposure otherwise; on a
  rolling-shutter frame processed rolling-aware, mid-frame, the detections carried there by
  their row times first) by more than :data:`CORRECT_CROSS_ARCSEC` cross-boresight or
  :data:`CORRECT_ROLL_ARCSEC` in roll, each limit raised to :data:`CORRECT_BOUND_SIGMAS` x
  the frame's attitude bound where that is larger (:func:`correct_limits_arcsec`; both are
  stated in the output); ``correct`` otherwise. ``accurate``: correct and within
  :data:`CORRECT_ARCSEC` in all (an attitude-accuracy flag, reported as ``accurate_rate``).
- ``attitude_crlb``: the Cramér-Rao bound of the attitude from the identified stars, each
  star's position covariance being the bound of its own pixel-integrated trail on the
  dark-calibrated frame at the centroids' instant (:mod:`starbench.eval._trail_bound`: the
  frame's PSF and track, shot + dark + sky + read + quantisation noise and the master dark's
  own, no fixed dark pattern; flux and background unknown, the rate known as the processing
  knows it; a static star's is the Gaussian PSF fit's bound), mapped through the camera to
  the rotation angles (:func:`starbench.processing.centroids._trail_crlb.attitude_crlb_px`).
- ``crlb_ratio`` = max(RMS cross-boresight error / RMS of its bound, RMS roll error / RMS of its
  bound) over the correctly identified frames.

Compact stars (trails shorter than :data:`COMPACT_TRAIL_PX`) are re-centroided after
identification by the maximum-likelihood PSF fit on the dark-calibrated frame (the master
dark subtracted, as ``process`` does; :func:`starbench.processing.identification._star_id.refine`),
the
attitude then solved by Wahba's problem weighted by each star's estimated centroid variance.
The trail fit's stars ('trail_fit') keep their fitted mid-exposure positions, identified
with Wahba weights from their covariance, the attitude then refined with each star's full
position covariance (:func:`starbench.processing.refine_attitude_cov`). Other trails and
restored stars keep their detections' centroids, with equal weights, except the
matched-filter trail detector's
('trail_matched', the default above the dynamic range), weighted by its own error scale and
identified with wider pattern tolerances (:data:`TRAIL_ID_TOLERANCES`).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from functools import lru_cache

import numpy as np
import pandas as pd

__all__ = ["cov_px", "covariance_attitude", "identify_eval", "identify_frame", "identify_result",
           "db_for_scene",
           "CORRECT_ARCSEC", "CORRECT_BOUND_SIGMAS",
           "CORRECT_CROSS_ARCSEC", "CORRECT_ROLL_ARCSEC", "FOV_MARGIN", "correct_limits_arcsec",
           "summarise_identify"]

log = logging.getLogger("starbench")

#: a correct identification whose attitude is within this of the truth is also "accurate"
#: (5 px at the star1000's 56.6 arcsec/px)
CORRECT_ARCSEC = 300.0
#: an attitude farther than these from the truth (cross-boresight, roll) is a wrong
#: identification whatever the star labels say: ~1 px across the star1000's field (56.6
#: arcsec/px) and 300 arcsec about the boresight (a 1 px shift at 6 px from the corner ...
#: 300 arcsec moves a star 512 px off axis by 0.7 px); a misidentified pattern is off by
#: degrees
CORRECT_CROSS_ARCSEC = 60.0
CORRECT_ROLL_ARCSEC = 300.0
#: ... unless the frame's attitude bound is so loose that these are under this many of its
#: sigmas: then the limit is that many sigmas
CORRECT_BOUND_SIGMAS = 5.0
#: the default database serves the scene's field of view within +-5 %
FOV_MARGIN = 0.05
#: a detection is the truth star it lies within this distance of (scoring only)
TRUTH_RADIUS_PX = 3.0
#: trails shorter than this are fitted as compact stars (Gaussian) after identification
COMPACT_TRAIL_PX = 1.5
#: lost-in-space tolerances for the matched-filter trail detector's positions (method
#: 'trail_matched'): along the trail its maxima wander by ~2 L / SNR^2 px with a heavy tail
#: (processing/detection/_trail_detect.py); of the 20 brightest detections per frame 20 % are > 4 px
#: off
#: at 10 deg/s about x (2 % at 5 deg/s; 8 frames each), against <~0.3 px for static stars, so
#: the pattern ratios and the pattern fit get twice the static tolerances (RATIO_TOL 0.005,
#: PATTERN_TOL_PX 4); the verification radius and its false-match test stay as they are
TRAIL_ID_TOLERANCES = {"ratio_tol": 0.01, "pattern_tol_px": 8.0}


def _sigma_px(det: pd.DataFrame, scene, method_used: str, compact: bool):
    """Per-detection centroid sigma for the Wahba weights: the static-star bound at the
    measured flux for compact stars, the trail detector's own error scale
    (:func:`~starbench.processing.detection._trail_detect.position_sigma_px`) for its detections,
    else
    None (equal weights)."""
    if method_used == "trail_fit" and len(det) and not compact and "sigma_px" in det:
        return det["sigma_px"].to_numpy(float)
    if method_used == "trail_matched" and len(det) and not compact:
        from starbench.processing import position_sigma_px

        return position_sigma_px(det["snr"].to_numpy(float),
                                 det["trail_length_px"].to_numpy(float),
                                 scene.sensor.psf_sigma_px)
    if compact:
        return star_sigma_px(det["flux"].to_numpy(float), scene)
    return None


def cov_px(det: pd.DataFrame, method_used: str, compact: bool = False):
    """The trail fit's position covariances (n, 2, 2) (px^2; ``cov_xx, cov_xy, cov_yy``) for
    :func:`~starbench.processing.identify`'s error-ellipse gates, or None (other methods, or
    compact stars, whose circles are right)."""
    cols = ["cov_xx", "cov_xy", "cov_xy", "cov_yy"]
    if method_used != "trail_fit" or compact or not len(det) or not all(c in det for c in cols):
        return None
    return det[cols].to_numpy(float).reshape(-1, 2, 2)


def id_options(method_used: str) -> dict:
    """Extra :func:`~starbench.processing.identification._star_id.identify` options for a method's
    detections (:data:`TRAIL_ID_TOLERANCES` for 'trail_matched', none otherwise)."""
    return dict(TRAIL_ID_TOLERANCES) if method_used in ("trail_matched", "trail_fit") else {}


def db_for_scene(scene, *, catalog=None, fov_margin: float = FOV_MARGIN, timing=None):
    """The pattern database for a scene: its field of view +- ``fov_margin``, its mag limit."""
    s = scene.sensor
    lo = min(s.derived_fov_deg, s.derived_fov_y_deg) * (1.0 - fov_margin)
    hi = max(s.derived_fov_deg, s.derived_fov_y_deg) * (1.0 + fov_margin)
    return _db(catalog, round(lo, 6), round(hi, 6), float(scene.mag_limit), timing)


@lru_cache(maxsize=4)
def _db_cached(catalog, lo, hi, mag):
    from starbench.catalog import load_pattern_db

    return load_pattern_db(catalog, fov_min_deg=lo, fov_max_deg=hi, mag_limit=mag)


def _db(catalog, lo, hi, mag, timing):
    t0 = time.perf_counter()
    db = _db_cached(catalog, lo, hi, mag)
    if timing is not None:
        timing["db_load_s"] = time.perf_counter() - t0
    return db


def random_pointing(seed: int, i: int) -> tuple[float, float, float]:
    """(ra, dec, roll) of frame i: uniform on SO(3) from SeedSequence([seed, i, 1]) (the
    dataset recipe)."""
    from scipy.spatial.transform import Rotation

    from starbench.scenes import pointing_from_rotation

    rng = np.random.default_rng(np.random.SeedSequence([seed, i, 1]))
    return pointing_from_rotation(Rotation.random(random_state=rng).as_matrix())


def default_method(scene) -> str:
    """'none' within the sensor's dynamic range (Table 1: 2 deg/s), 'trail_matched' (the
    matched-filter trail detector, :mod:`starbench.processing.detection._trail_detect`) above: it
    identifies 2-3.5x the stars that restoration and detection ('wiener') do at 5-10 deg/s
    about x (docs/identification.md)."""
    rate = abs(scene.motion.omega_deg_s)
    return "none" if rate <= scene.sensor.dynamic_range_deg_s else "trail_matched"


def correct_limits_arcsec(bound: dict | None = None) -> tuple[float, float]:
    """(cross-boresight, roll) limits (arcsec) of a correct attitude: the larger of
    :data:`CORRECT_CROSS_ARCSEC` / :data:`CORRECT_ROLL_ARCSEC` and
    :data:`CORRECT_BOUND_SIGMAS` x the frame's attitude bound (its ``crlb_cross_arcsec``,
    ``crlb_roll_arcsec``; NaN or missing: the fixed limits)."""
    b = bound or {}
    cr = float(b.get("crlb_cross_arcsec", float("nan")))
    ro = float(b.get("crlb_roll_arcsec", float("nan")))
    return (max(CORRECT_CROSS_ARCSEC, CORRECT_BOUND_SIGMAS * cr) if math.isfinite(cr)
            else CORRECT_CROSS_ARCSEC,
            max(CORRECT_ROLL_ARCSEC, CORRECT_BOUND_SIGMAS * ro) if math.isfinite(ro)
            else CORRECT_ROLL_ARCSEC)


def noise_model_dn(scene) -> dict:
    """The pixel noise model of the dark-calibrated frame in DN (``process`` subtracts the
    master dark and adds the bias back), for the PSF fit and its bound
    (:mod:`starbench.processing.centroids._psffit`): signal-independent variance ``var0`` (read
    noise,
    dark and sky shot noise, quantisation, the master dark's own noise and the fixed dark
    pattern it leaves: :func:`starbench.eval._trail_bound.calibrated_noise_dn`), ``gain``,
    ``prnu``, ``saturation`` and the mean background ``background`` (bias + sky)."""
    from starbench.eval._trail_bound import calibrated_noise_dn

    s = scene.sensor
    nm = calibrated_noise_dn(scene)
    bias = s.bias_dn if scene.noise.mode == "physical" else 0.0
    return {"var0": nm["var0"], "gain": nm["gain"] or _gain(s), "prnu": nm["prnu"],
            "saturation": float(s.adc_max_dn) - 0.5,
            "background": bias + s.sky_background_e_s * s.exposure_s / _gain(s)}


def calibrated_frame(noisy, scene) -> np.ndarray:
    """The frame as ``process`` calibrates it by default: the master dark subtracted and the
    bias added back in physical mode (:func:`starbench.processing.calibrate`); as it is
    otherwise."""
    from starbench.processing import apply_calibration
    from starbench.sim import calibration_for

    return np.asarray(apply_calibration(np.asarray(noisy), calibration_for(scene)))


def bound_px(flux_dn, x, y, scene, *, background_dn=None) -> np.ndarray:
    """Per-star centroid CRLB (px, per axis: sqrt of the mean of the x and y variances) from
    the Fisher information of the pixel-integrated Gaussian with the scene's noise model,
    flux and background estimated jointly."""
    from starbench.processing import gaussian_fisher

    nm = noise_model_dn(scene)
    bg = nm["background"] if background_dn is None else background_dn
    fisher = gaussian_fisher(np.maximum(np.asarray(flux_dn, float), 1e-3), x, y, bg,
                             sigma_px=scene.sensor.psf_sigma_px, var0=nm["var0"],
                             gain=nm["gain"], prnu=nm["prnu"], saturation=nm["saturation"])
    from starbench.processing import sigma_from_fisher

    return sigma_from_fisher(fisher)


def star_sigma_px(flux_dn, scene) -> np.ndarray:
    """Estimated centroid sigma of detections from their measured flux (for Wahba weights):
    the bound of a star of that flux at a pixel centre; sensible for compact stars, a
    relative weight for trails."""
    f = np.maximum(np.abs(np.asarray(flux_dn, dtype=float)), 1e-3)
    z = np.zeros_like(f)
    return bound_px(f, z + 8.0, z + 8.0, scene)


def _attitude_bound(labels: pd.DataFrame, scene, anchor: str) -> dict:
    """The attitude bound of the identified stars' label rows at the centroids' instant
    (the trail bound: module notes)."""
    from starbench.eval._trail_bound import BOUND_COLUMNS, attitude_bound, star_bounds

    lab = labels.reset_index(drop=True)
    if not all(c in lab for c in BOUND_COLUMNS):
        b = star_bounds(scene, lab, all_bounds=True)
        lab = pd.concat([lab.drop(columns=[c for c in BOUND_COLUMNS if c in lab]), b], axis=1)
    return attitude_bound(scene, lab, instant="start" if anchor == "start" else "mid")


def score_frame(scene, frame, res, idn, *, anchor: str, det: pd.DataFrame) -> dict:
    """Status, misidentifications, attitude error and bound of one identified frame."""
    from scipy.spatial import cKDTree

    from starbench.processing import attitude_error_arcsec, reference_time_s
    from starbench.scenes import attitude_at

    # the instant the solution refers to: mid-frame for a rolling-aware result (its
    # detections were carried there, _rolling_xy), else the centroids' own instant
    t = reference_time_s(scene.camera, readout=(res.info or {}).get("readout", "global"),
                         anchor=anchor)
    truth = attitude_at(scene.pointing, scene.motion, t)
    row = {"status": "none", "mode": idn.mode, "n_identified": idn.n_identified,
           "misidentified": 0, "false_match_probability": idn.false_match_probability,
           "attitude_err_arcsec": np.nan, "attitude_cross_arcsec": np.nan,
           "attitude_roll_arcsec": np.nan, "crlb_cross_arcsec": np.nan,
           "crlb_roll_arcsec": np.nan, "crlb_total_arcsec": np.nan,
           "fov_est_deg": np.nan, "parity": idn.parity, "accurate": False}
    row["correct_cross_arcsec"], row["correct_roll_arcsec"] = correct_limits_arcsec()
    if idn.status != "solved":
        return row
    e = attitude_error_arcsec(idn.matrix, truth)
    row.update(attitude_err_arcsec=e["total_arcsec"], attitude_cross_arcsec=e[
        "cross_boresight_arcsec"], attitude_roll_arcsec=e["roll_arcsec"],
        fov_est_deg=math.degrees(2 * math.atan(scene.sensor.width_px / 2 /
                                               idn.focal_length_px)))
    lab = frame.labels
    cols = ["x_start_px", "y_start_px"] if anchor == "start" else ["x_centroid_px",
                                                                    "y_centroid_px"]
    txy = lab[cols].to_numpy(float)
    dxy = det[["x_px", "y_px"]].to_numpy(float)[idn.detection_index]
    # correct: the identified star is one of the truth stars within TRUTH_RADIUS_PX (an
    # unresolved double is correctly either component)
    # (a star without a truth position there, its track beyond the distortion table: none)
    fin = np.flatnonzero(np.all(np.isfinite(txy), axis=1))
    near = [fin[lst].tolist() for lst in cKDTree(txy[fin]).query_ball_point(
        dxy, TRUTH_RADIUS_PX + 0.5 * _trail_px(scene))]
    ids = lab["tyc_id"].to_numpy().astype(str)
    got = idn.tyc_id.astype(str)
    j = np.full(len(dxy), -1)
    for k, lst in enumerate(near):
        hit = [m for m in lst if ids[m] == got[k]]
        if hit:
            j[k] = hit[0]
    wrong_star = j < 0
    row["misidentified"] = int(wrong_star.sum())
    ok = ~wrong_star
    if idn.used is not None:  # the bound of the stars the attitude was solved from
        ok &= idn.used
    row["n_used"] = int(ok.sum())
    if ok.sum() >= 3:
        cr = _attitude_bound(lab.iloc[j[ok]], scene, anchor)
        row.update(crlb_cross_arcsec=cr["cross_boresight_arcsec"],
                   crlb_roll_arcsec=cr["roll_arcsec"], crlb_total_arcsec=cr["total_arcsec"])
    lim_cross, lim_roll = correct_limits_arcsec(row)
    row["correct_cross_arcsec"], row["correct_roll_arcsec"] = lim_cross, lim_roll
    off = (e["cross_boresight_arcsec"] > lim_cross) or (e["roll_arcsec"] > lim_roll)
    row["status"] = "wrong" if off or wrong_star.sum() > 0.5 * len(dxy) else "correct"
    row["accurate"] = bool(row["status"] == "correct" and e["total_arcsec"] <= CORRECT_ARCSEC)
    return row


def _rolling_xy(scene, res, xy_px: np.ndarray) -> tuple[np.ndarray, object]:
    """(positions to identify from, body_fn for the refit). A rolling-aware result's
    detections are timed by their rows and carried to mid-frame with the rate the processing
    was given (:func:`starbench.processing.attitude._rolling_shutter.xy_at_reference`), so
    identification
    and Wahba see one snapshot at the reference instant. A lens distortion is removed
    (the positions are the ideal pinhole's, ``undistorted_xy``; the refit's directions come
    from the camera's ``unproject``). Otherwise unchanged and None."""
    from starbench.processing import body_at_reference, undistorted_xy, xy_at_reference

    info = res.info or {}
    cam = scene.camera
    if info.get("readout", "global") != "rolling" or cam.readout != "rolling":
        if not cam.is_distorted:
            return xy_px, None

        def body_lens(x, y, f_px):
            return dataclasses.replace(cam, focal_length_px=float(f_px)).unproject(x, y)

        return undistorted_xy(cam, xy_px), body_lens
    w = np.asarray(info.get("omega_rad_s", scene.motion.omega_rad_s), dtype=float)
    anchor = res.truth_anchor

    def body_fn(x, y, f_px):
        return body_at_reference(cam, x, y, anchor=anchor, omega_rad_s=w,
                                 focal_length_px=f_px)

    return xy_at_reference(cam, xy_px, anchor=anchor, omega_rad_s=w), body_fn


def _refit(image, scene, det, idn, db, body_fn=None, psf=None, raw=None):
    """ML Gaussian re-centroiding (with ``psf``, the camera's local PSF: its fit, light
    centroids) of the identified compact stars on the dark-calibrated frame ``image`` with its
    noise model (:func:`noise_model_dn`), then Wahba's problem weighted by each star's bound
    at its fitted flux
    (:func:`starbench.processing.identification._star_id.refine`). Returns (Identification, (k, 2)
    px). ``raw``: the frame before calibration, whose clipped pixels (at the noise model's
    ``saturation``, a raw level) are raised to that level in ``image`` so that the fit drops
    them: the master dark puts a clipped pixel's calibrated value its own dark level (~15 DN
    on the star1000) below it, where the fit would take it as measured."""
    from starbench.processing import refine

    nm = noise_model_dn(scene)
    if raw is not None and nm["saturation"] is not None:
        clipped = np.asarray(raw) >= nm["saturation"]
        if clipped.any():
            image = np.array(image, dtype=float)
            image[clipped] = np.maximum(image[clipped], nm["saturation"])
    return refine(image, det[["x_px", "y_px"]].to_numpy(float), idn, db,
                  psf_sigma_px=scene.sensor.psf_sigma_px, var0=nm["var0"], gain=nm["gain"],
                  prnu=nm["prnu"], saturation=nm["saturation"], body_fn=body_fn, psf=psf)


def identify_frame(scene, frame, noisy, db, *, method: str, fov_max_error: float = 0.0,
                   false_fraction: float = 0.0, drop_fraction: float = 0.0, rng=None,
                   refit: bool = True, prepared=None, gyro_rng=None) -> dict:
    """Process, identify and score one frame; returns one metrics row. The processing is
    given the scene's rate source ([gyro] keys: the truth or the gyro's reading, drawn with
    ``gyro_rng``)."""
    from starbench.processing import process
    from starbench.sim import calibration_for, processing_rate

    t0 = time.perf_counter()
    rate, _ = processing_rate(scene, gyro_rng)
    res = process(noisy, scene.camera, rate, method=method,
                  noise=calibration_for(scene) if prepared is None else None, prepared=prepared)
    process_ms = 1e3 * (time.perf_counter() - t0)
    row = identify_result(scene, frame, noisy, db, res, fov_max_error=fov_max_error,
                          false_fraction=false_fraction, drop_fraction=drop_fraction, rng=rng,
                          refit=refit, prepared=prepared)
    row["process_ms"] = process_ms
    return row


def identify_result(scene, frame, noisy, db, res, *, fov_max_error: float = 0.0,
                    false_fraction: float = 0.0, drop_fraction: float = 0.0, rng=None,
                    refit: bool = True, prepared=None, return_identification: bool = False):
    """Identify and score one processed frame (``res``: :func:`~starbench.processing.process`
    of ``noisy``); the metrics row of :func:`identify_frame` without ``process_ms``
    (``solve_ms``: identification and the compact stars' refit); with
    ``return_identification``, (row, Identification)."""
    from starbench.processing import identify

    det = res.detections.reset_index(drop=True)
    rng = np.random.default_rng(rng)
    det = perturb_detections(det, scene, false_fraction=false_fraction,
                             drop_fraction=drop_fraction, rng=rng)
    s = scene.sensor
    f_nom = s.focal_length_px
    if fov_max_error > 0:  # the solver is told a focal length off by up to the error
        f_nom *= 1.0 + rng.uniform(-fov_max_error, fov_max_error)
    # the fit models the raw frame's static PSF and noise: short trails only (a restored
    # frame's noise is amplified and correlated, so its detections are kept as they are,
    # with equal weights and a robust residual scale)
    compact = _trail_px(scene) < COMPACT_TRAIL_PX
    t2 = time.perf_counter()
    xy_id, body_fn = _rolling_xy(scene, res, det[["x_px", "y_px"]].to_numpy(float))
    idn = identify(xy_id, det["flux"].to_numpy(float), db,
                   width_px=s.width_px, height_px=s.height_px, focal_length_px=f_nom,
                   fov_max_error=fov_max_error,
                   sigma_px=_sigma_px(det, scene, res.method, compact),
                   cov_px=cov_px(det, res.method, compact), **id_options(res.method))
    xy = None
    if idn.status == "solved" and refit and compact:
        cal = prepared.image if prepared is not None else calibrated_frame(noisy, scene)
        # the processing's static centroids fitted the camera's local PSF: the refit too
        psf = scene.camera.psf if (res.info or {}).get("centroid") == "psf_fit" else None
        idn, xy = _refit(cal, scene, det, idn, db, body_fn, psf, raw=noisy)
    elif idn.status == "solved" and res.method == "trail_fit" and not compact:
        idn = covariance_attitude(idn, det, xy_id, db, s.width_px, s.height_px)
    t3 = time.perf_counter()
    if xy is not None:
        det = det.copy()
        det.loc[det.index[idn.detection_index], "x_px"] = xy[:, 0]
        det.loc[det.index[idn.detection_index], "y_px"] = xy[:, 1]
    row = score_frame(scene, frame, res, idn, anchor=res.truth_anchor, det=det)
    row.update(method_used=res.method, n_detections=int(len(det)),
               n_truth=int(((frame.labels["in_frame_fraction"] >= 0.999)
                            & frame.labels.get("in_database", True)).sum()),
               solve_ms=1e3 * (t3 - t2), identify_ms=idn.solve_ms)
    return (row, idn) if return_identification else row


#: the V magnitude to which the embedded catalogue is complete: it holds every Tycho-2 star of
#: VT < 9.0 (catalog/_load.py), and V = VT - 0.090 (BT - VT) (ESA 1997, The Hipparcos and
#: Tycho Catalogues, Vol. 1, Sect. 1.3, Appendix 4) is below 8.8 for BT - VT < 2.2
GUIDE_DEPTH_V_MAG = 8.8
#: the guide catalogue's cone reaches this far beyond the frame's half-diagonal and the
#: exposure's turn (deg): the trails' and the PSF's reach
GUIDE_MARGIN_DEG = 0.05


def guide_stars(scene, idn, index) -> pd.DataFrame:
    """The guide catalogue of an identified frame: every star of ``index`` (a
    ``StarIndex``) in the cone about the identified boresight that can reach the frame,
    positions at the scene's epoch."""
    s = scene.sensor
    bore = np.asarray(idn.matrix, float).T @ np.array([0.0, 0.0, 1.0])
    ra = math.degrees(math.atan2(bore[1], bore[0])) % 360.0
    dec = math.degrees(math.asin(max(-1.0, min(1.0, float(bore[2])))))
    half_diag = math.degrees(math.atan(math.hypot(s.width_px, s.height_px) / 2.0
                                       / float(idn.focal_length_px)))
    turn = abs(scene.motion.omega_deg_s) * s.readout_span_s
    return index.query(ra, dec, radius_deg=half_diag + turn + GUIDE_MARGIN_DEG,
                       epoch=scene.pointing.epoch_yr)


def recover_result(scene, res, idn, index, *, catalog=None):
    """``res`` after the catalogue-guided recovery and confirmation
    (:func:`starbench.processing.recover_stars`) with the guide stars of ``index``
    (:func:`guide_stars`; complete to :data:`GUIDE_DEPTH_V_MAG` for the embedded catalogue,
    ``catalog`` None); ``res`` itself for a method other than ``trail_fit`` or a frame not
    identified."""
    from starbench.processing import recover_stars

    if res.method != "trail_fit" or idn is None or idn.status != "solved":
        return res
    g = guide_stars(scene, idn, index)
    return recover_stars(res, scene.camera, idn, g,
                         guide_depth_mag=GUIDE_DEPTH_V_MAG if catalog is None else None)


def covariance_attitude(idn, det: pd.DataFrame, xy_id, db, width_px: int, height_px: int):
    """The trail fit's attitude: Wahba's solution refined with each identified star's full
    position covariance (``cov_xx``, ``cov_xy``, ``cov_yy``;
    :func:`starbench.processing.refine_attitude_cov`) over the stars it was solved from."""
    from starbench.processing import refine_attitude_cov

    if idn.parity != 1 or idn.matrix is None:
        return idn
    used = np.ones(len(idn.detection_index), bool) if idn.used is None else idn.used
    k = idn.detection_index[used]
    if len(k) < 3:
        return idn
    c = det[["cov_xx", "cov_xy", "cov_xy", "cov_yy"]].to_numpy(float)[k].reshape(-1, 2, 2)
    if not np.all(np.isfinite(c)):
        return idn
    pp = ((width_px - 1) / 2.0, (height_px - 1) / 2.0)  # identify's principal point
    mat, _ = refine_attitude_cov(idn.matrix, np.asarray(xy_id)[k], c,
                                 db.star_xyz[idn.star_index[used]],
                                 focal_length_px=idn.focal_length_px, principal_point_px=pp)
    return dataclasses.replace(idn, matrix=mat)


def _gain(sensor) -> float:
    """e-/DN of a sensor (the derived conversion gain where the scene has one)."""
    g = getattr(sensor, "conversion_gain_e_per_dn", None)
    return float(g if g is not None else sensor.gain_e_per_dn)


def _trail_px(scene) -> float:
    """Longest trail in the frame (px): cross-boresight rate times the focal length plus the
    roll rate times the distance of the frame corner from the principal point."""
    w = np.asarray(scene.motion.omega_rad_s, dtype=float)
    s = scene.sensor
    corner = math.hypot(s.width_px / 2.0, s.height_px / 2.0)
    return float((np.hypot(w[0], w[1]) * s.focal_length_px + abs(w[2]) * corner)
                 * s.exposure_s)


def perturb_detections(det: pd.DataFrame, scene, *, false_fraction: float,
                       drop_fraction: float, rng) -> pd.DataFrame:
    """Drop a fraction of the detections, then add false ones so that they make up
    ``false_fraction`` of the list (uniform positions, fluxes drawn from the real ones)."""
    for name, v in (("false_fraction", false_fraction), ("drop_fraction", drop_fraction)):
        if not (0.0 <= v < 1.0):
            msg = f"{name} must be within 0 <= {name} < 1, got {v!r}"
            raise ValueError(msg)
    if drop_fraction > 0 and len(det):
        keep = rng.random(len(det)) >= drop_fraction
        det = det[keep].reset_index(drop=True)
    if false_fraction > 0 and len(det):
        n_false = int(round(false_fraction / (1.0 - false_fraction) * len(det)))
        s = scene.sensor
        fake = det.sample(n=n_false, replace=True, random_state=rng).reset_index(drop=True)
        fake["x_px"] = rng.uniform(0, s.width_px - 1, n_false)
        fake["y_px"] = rng.uniform(0, s.height_px - 1, n_false)
        fake["x"], fake["y"] = fake["x_px"], fake["y_px"]
        det = pd.concat([det, fake], ignore_index=True)
        det = det.sort_values("flux", ascending=False, ignore_index=True)
    return det


def identify_eval(*, frames: int = 500, attitudes: str = "random", omega_deg_s: float = 0.0,
                  axis: str | None = None, method: str | None = None, seed: int = 0,
                  scene: str = "star1000", catalog=None, fov_max_error: float = 0.0,
                  false_fraction: float = 0.0, drop_fraction: float = 0.0,
                  progress: bool = True) -> tuple[dict, pd.DataFrame]:
    """Run the identification bench; returns (summary, one row per frame)."""
    from tqdm.auto import tqdm

    from starbench.catalog import star_index_for
    from starbench.eval._frame import make_frame
    from starbench.scenes import load_scene
    from starbench.sim import field_stars, render

    if attitudes not in ("fixed", "random"):
        msg = f"attitudes must be one of ['fixed', 'random'], got {attitudes!r}"
        raise ValueError(msg)
    if int(frames) != frames or frames < 1:
        msg = f"frames must be a whole number >= 1, got {frames!r}"
        raise ValueError(msg)
    base = load_scene(scene)
    base = base.replace(omega_deg_s=float(omega_deg_s), **({"axis": axis} if axis else {}))
    timing: dict = {}
    db = db_for_scene(base, catalog=catalog, timing=timing)
    index = star_index_for(catalog)
    rows = []
    for i in tqdm(range(int(frames)), desc="identify", unit="frame", disable=not progress,
                  leave=False):
        sc = base
        if attitudes == "random":
            ra, dec, roll = random_pointing(seed, i)
            sc = base.replace(ra_deg=ra, dec_deg=dec, roll_deg=roll)
        frame = render(sc, field_stars(sc, index=index), seed=seed)
        noisy = make_frame(sc, (seed, i, 0), frame=frame).noisy_dn
        m = method or default_method(sc)
        row = identify_frame(sc, frame, noisy, db, method=m, fov_max_error=fov_max_error,
                             false_fraction=false_fraction, drop_fraction=drop_fraction,
                             rng=np.random.default_rng(np.random.SeedSequence([seed, i, 2])),
                             gyro_rng=np.random.default_rng(np.random.SeedSequence([seed, i, 3])))
        rows.append({"frame": i, "ra_deg": sc.pointing.ra_deg, "dec_deg": sc.pointing.dec_deg,
                     "roll_deg": sc.pointing.roll_deg, "omega_deg_s": float(omega_deg_s),
                     "axis": sc.motion.axis_name, "method": m, **row})
    table = pd.DataFrame(rows)
    summary = summarise_identify(table)
    summary.update(frames=int(frames), omega_deg_s=float(omega_deg_s),
                   axis=base.motion.axis_name, method=method or "default (none <= dynamic "
                   "range < trail_matched)", seed=seed, scene=scene, attitudes=attitudes,
                   fov_max_error=fov_max_error, false_fraction=false_fraction,
                   drop_fraction=drop_fraction, db_patterns=int(db.meta["patterns"]),
                   db_load_s=round(timing.get("db_load_s", float("nan")), 3),
                   accurate_arcsec=CORRECT_ARCSEC,
                   correct_rule=(f"correct: <= {CORRECT_CROSS_ARCSEC:g} arcsec cross-boresight "
                                 f"and <= {CORRECT_ROLL_ARCSEC:g} arcsec roll from the truth, or "
                                 f"{CORRECT_BOUND_SIGMAS:g} x the frame's attitude bound where "
                                 "larger, and at most half the identified stars wrong"),
                   correct_cross_arcsec=CORRECT_CROSS_ARCSEC,
                   correct_roll_arcsec=CORRECT_ROLL_ARCSEC,
                   correct_bound_sigmas=CORRECT_BOUND_SIGMAS)
    return summary, table


def summarise_identify(table: pd.DataFrame) -> dict:
    """The ``--json`` object of ``eval identify`` from its per-frame rows."""
    n = max(len(table), 1)
    st = table["status"] if len(table) else pd.Series(dtype=str)
    ok = table[st == "correct"] if len(table) else table

    def rms(v):
        v = np.asarray(v, dtype=float)
        v = v[np.isfinite(v)]
        return float(np.sqrt(np.mean(v**2))) if v.size else float("nan")

    ratio_cross = rms(ok["attitude_cross_arcsec"]) / rms(ok["crlb_cross_arcsec"]) if len(
        ok) else float("nan")
    ratio_roll = rms(ok["attitude_roll_arcsec"]) / rms(ok["crlb_roll_arcsec"]) if len(
        ok) else float("nan")

    def med(c):
        return float(np.nanmedian(ok[c])) if len(ok) else float("nan")

    return {
        "correct_rate": float((st == "correct").sum() / n),
        "wrong_rate": float((st == "wrong").sum() / n),
        "none_rate": float((st == "none").sum() / n),
        "accurate_rate": float(table["accurate"].fillna(False).astype(bool).sum() / n)
        if "accurate" in table else 0.0,
        "n_correct": int((st == "correct").sum()), "n_wrong": int((st == "wrong").sum()),
        "n_none": int((st == "none").sum()),
        "misidentified_stars": int(table["misidentified"].sum()) if len(table) else 0,
        "median_solve_ms": float(np.median(table["solve_ms"])) if len(table) else float("nan"),
        "p95_solve_ms": float(np.percentile(table["solve_ms"], 95)) if len(table) else float(
            "nan"),
        "median_identified": med("n_identified"),
        "attitude_err_arcsec_median": med("attitude_err_arcsec"),
        "attitude_cross_arcsec_median": med("attitude_cross_arcsec"),
        "attitude_roll_arcsec_median": med("attitude_roll_arcsec"),
        "crlb_ratio": float(max(ratio_cross, ratio_roll)),
        "crlb_ratio_cross": float(ratio_cross), "crlb_ratio_roll": float(ratio_roll),
        "rms_cross_arcsec": rms(ok["attitude_cross_arcsec"]) if len(ok) else float("nan"),
        "rms_roll_arcsec": rms(ok["attitude_roll_arcsec"]) if len(ok) else float("nan"),
        "rms_crlb_cross_arcsec": rms(ok["crlb_cross_arcsec"]) if len(ok) else float("nan"),
        "rms_crlb_roll_arcsec": rms(ok["crlb_roll_arcsec"]) if len(ok) else float("nan"),
    }


#: sweeps skip identification for fields so small that the database would hold more pattern
#: stars than this (a 5 deg field: ~50,000; the star1000's 16 deg: ~2,600)
MAX_SWEEP_PATTERN_STARS = 20_000


def db_feasible(scene) -> bool:
    """Whether the scene's pattern database is small enough to build inside a sweep: the
    whole sky (41,253 deg^2) over the square of the pattern-star separation."""
    from starbench.catalog import PATTERN_STARS_PER_FOV

    s = scene.sensor
    fov = min(s.derived_fov_deg, s.derived_fov_y_deg) * (1.0 - FOV_MARGIN)
    sep = fov / math.sqrt(PATTERN_STARS_PER_FOV)
    return 41_253.0 / sep**2 <= MAX_SWEEP_PATTERN_STARS


def sweep_metrics(scene, frame, res, noisy, *, catalog=None) -> dict:
    """Identification metrics of one processed frame for the sweep runner (``eval run``):
    the detections alone identified against the scene's pattern database (the static-frame
    PSF refit only for compact stars), scored as in ``eval identify``.

    Keys: ``id_status`` (correct / wrong / none), ``identified`` (1.0 when correct, else 0.0:
    its mean is the identification rate), ``n_identified``, ``id_attitude_err_arcsec``,
    ``id_attitude_cross_arcsec``, ``id_attitude_roll_arcsec``, ``id_bound_ratio`` (full-angle
    error over the full-angle bound), ``solve_ms``. Fields too small for a database of a
    sweep's size (:func:`db_feasible`) give ``id_status = 'skipped'`` and NaN.
    """
    from starbench.processing import identify

    if not db_feasible(scene):
        return {"id_status": "skipped", "identified": float("nan"), "n_identified": 0,
                "id_attitude_err_arcsec": float("nan"),
                "id_attitude_cross_arcsec": float("nan"),
                "id_attitude_roll_arcsec": float("nan"), "id_bound_ratio": float("nan"),
                "solve_ms": float("nan")}
    db = db_for_scene(scene, catalog=catalog)
    det = res.detections.reset_index(drop=True)
    s = scene.sensor
    compact = _trail_px(scene) < COMPACT_TRAIL_PX
    t0 = time.perf_counter()
    xy_id, body_fn = _rolling_xy(scene, res, det[["x_px", "y_px"]].to_numpy(float))
    if len(det):
        idn = identify(xy_id, det["flux"].to_numpy(float), db,
                       width_px=s.width_px, height_px=s.height_px,
                       focal_length_px=s.focal_length_px,
                       sigma_px=_sigma_px(det, scene, res.method, compact),
                       cov_px=cov_px(det, res.method, compact), **id_options(res.method))
    else:
        idn = identify(np.zeros((0, 2)), np.zeros(0), db, width_px=s.width_px,
                       height_px=s.height_px, focal_length_px=s.focal_length_px)
    if idn.status == "solved" and compact and res.truth_anchor == "mid":
        idn, xy = _refit(calibrated_frame(noisy, scene), scene, det, idn, db, body_fn,
                         raw=noisy)
        det = det.copy()
        det.loc[det.index[idn.detection_index], "x_px"] = xy[:, 0]
        det.loc[det.index[idn.detection_index], "y_px"] = xy[:, 1]
    solve_ms = 1e3 * (time.perf_counter() - t0)
    row = score_frame(scene, frame, res, idn, anchor=res.truth_anchor, det=det)
    return {"id_status": row["status"], "identified": float(row["status"] == "correct"),
            "n_identified": int(row["n_identified"]),
            "id_attitude_err_arcsec": row["attitude_err_arcsec"],
            "id_attitude_cross_arcsec": row["attitude_cross_arcsec"],
            "id_attitude_roll_arcsec": row["attitude_roll_arcsec"],
            "id_bound_ratio": row["attitude_err_arcsec"] / row["crlb_total_arcsec"]
            if np.isfinite(row["crlb_total_arcsec"]) else float("nan"),
            "solve_ms": solve_ms}

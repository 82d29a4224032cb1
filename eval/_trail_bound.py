"""Per-star Cramér-Rao bounds and oracle detectability of a frame's (trailed) stars.

The scene side of :mod:`starbench.processing.centroids._trail_crlb`: each star's exact track (the
camera's projection and distortion, the rotation axis and rate, a rolling shutter's row
windows) sampled in time, its Jacobian with respect to the position at a reference instant
and the three rate components (central differences), and the calibrated noise of the frame
(:func:`calibrated_noise_dn`). :func:`star_bounds` gives, per star,

- ``crlb_along_px``, ``crlb_across_px``: the bound of the mid-exposure position along and
  across the trail, the rate known as the processing knows it (exactly for
  ``omega_source = 'truth'``; the gyro's error as a prior otherwise, :func:`gyro_rate_cov`),
  flux and background unknown; ``crlb_along_start_px``, ``crlb_across_start_px`` the same at
  the exposure start (a rolling-shutter star: its own window's start and middle);
- ``crlb_along_free_px``, ``crlb_across_free_px``: mid-exposure, the rate unknown too
  (marginalised: the Schur complement);
- ``crlb_{start,mid}_{xx,xy,yy}_px2``: the position covariances (rate as the processing
  knows it) for the attitude bound (:func:`attitude_bound`);
- ``oracle_snr``: the matched-filter SNR of the star's own noiseless trail on the frame's
  calibrated background noise, and ``oracle_detectable``: ``oracle_snr`` at or above the
  threshold that the trail detector's stated false-alarm rate
  (:data:`~starbench.processing.detection._trail_detect.FALSE_ALARMS_PER_FRAME` over the frame)
  implies for that template (:func:`~starbench.processing.detection._trail_detect.
  threshold_for_false_alarms`), that threshold ``oracle_threshold`` (sigma): an ideal
  detector at it finds the star with probability ``Phi(oracle_snr - oracle_threshold)``.

The bound treats each star alone (no neighbour's light, no hot pixel, no cosmic ray) and each
star's gyro prior as its own. The gyro's error is common to the frame's stars, so
:func:`attitude_bound`, which combines the per-star covariances as independent, is exact for
``omega_source = 'truth'`` and an approximation with a gyro (a joint Fisher matrix of the
attitude, the rate and every star's flux and background is the frame-level bound a joint
trail fit would reach).
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

__all__ = ["BOUND_COLUMNS", "attitude_bound", "calibrated_noise_dn", "gyro_rate_cov",
           "labels_with_bounds", "labels_with_oracle", "star_bounds", "star_fisher",
           "star_track", "trail_directions"]

#: the columns :func:`star_bounds` adds to a frame's labels
BOUND_COLUMNS = ("crlb_along_px", "crlb_across_px", "crlb_along_start_px",
                 "crlb_across_start_px", "crlb_along_free_px", "crlb_across_free_px",
                 "crlb_start_xx_px2", "crlb_start_xy_px2", "crlb_start_yy_px2",
                 "crlb_mid_xx_px2", "crlb_mid_xy_px2", "crlb_mid_yy_px2", "oracle_snr",
                 "oracle_threshold", "oracle_detectable")
#: central-difference steps of the track Jacobian: position (px) and rate (rad/s; at the
#: star1000's f = 3643 px and T = 0.2 s a step moves the track end by 4e-4 px)
FD_STEP_PX = 1e-3
FD_STEP_RAD_S = 1e-6
#: largest focal-plane step between the model's time samples (px): as the renderer samples a
#: Gaussian PSF (0.5 sigma of the star1000's 1 px; ripple ~exp(-2 pi^2 sigma^2 / step^2))
TIME_STEP_PX = 0.5
#: the model's samples reach this many row times beyond a rolling-shutter star's window (its
#: PSF's rows open before and close after the row under the track)
ROLLING_MARGIN_ROWS = 8.0
#: with a local PSF grid (``Camera.psf``) the trail is the track convolved with the grid's PSF
#: (:func:`~starbench.processing.local_psf_trail`, the kernel ``motion_psf(psf=...)`` builds)
#: and its derivatives are central differences of that kernel with the track moved by at most
#: this much (px) per parameter. The kernel interpolates the PSF linearly on a 0.25 px
#: lattice, so a step well inside one cell: on Gaussian stamps (sigma 0.7, 1 px) 0.01 px
#: gives the erf bound within 0.3-0.9 % (median), 0.05 px 0.5-1.6 %, 0.25 px 1.4-3.4 %; on
#: star1000_lens's traced grid 0.01 px is within 1.5 % (along) / 0.1 % (across) of 0.002 px
GRID_FD_STEP_PX = 0.01
#: the grid path's largest step between time samples (px): motion_psf's 16 per px
GRID_TIME_STEP_PX = 1.0 / 16.0


def calibrated_noise_dn(scene, *, master_dark_frames: int | None = None) -> dict:
    """The pixel noise of the dark-calibrated frame in DN: ``var0`` (signal-independent:
    read, dark and sky shot noise and quantisation of the frame, the master dark's own
    temporal noise — 1/N of a dark exposure's, divided by the square of its scaling to the
    frame — and the fixed dark pattern the master dark leaves, ``dsnu_residual_var``),
    ``gain`` (e-/DN, the star's shot noise; None without), ``prnu``, ``saturation`` (DN, the
    raw level) and the raw mean ``background`` (bias + dark + sky, DN). Paper mode:
    ``sigma_dn``^2, no shot noise; mode 'none': NaN."""
    from starbench.sim import MASTER_DARK_FRAMES, dark_scale, noise_sigma_e

    s, nz = scene.sensor, scene.noise
    g = float(scene.gain_e_per_dn)
    n = MASTER_DARK_FRAMES if master_dark_frames is None else int(master_dark_frames)
    if nz.mode == "paper":
        return {"var0": float(nz.sigma_dn) ** 2, "gain": None, "prnu": 0.0,
                "saturation": float(s.adc_max_dn) - 0.5, "background": 0.0,
                "dsnu_residual_var": 0.0}
    if nz.mode == "none":
        return {"var0": float("nan"), "gain": None, "prnu": 0.0, "saturation": None,
                "background": 0.0, "dsnu_residual_var": 0.0}
    t = s.exposure_s
    t_cal = nz.dark_cal_exposure_s or t
    k = 2.0 ** (nz.dark_cal_delta_c / s.dark_doubling_c)
    r = dark_scale(nz.dark_cal_delta_c, t_cal, t, s.dark_doubling_c)
    frame_var = float(noise_sigma_e(scene, 0.0, dsnu=False)) ** 2
    # a dark exposure's temporal variance (no sky), averaged over n, scaled to the frame
    dark_var = ((s.read_noise_e ** 2 if nz.read else 0.0)
                + (s.dark_current_e_s * k * t_cal if nz.dark else 0.0)
                + (g ** 2 / 12.0 if nz.quantize else 0.0))
    master_var = dark_var / n / (r ** 2 if nz.dark_cal_scaled else 1.0)
    pattern_e = s.dsnu_e_s * t if (nz.dark and nz.dsnu) else 0.0
    resid = 0.0 if nz.dark_cal_scaled else (pattern_e * (1.0 - r)) ** 2
    return {"var0": (frame_var + master_var + resid) / g ** 2,
            "gain": g if nz.shot else None,
            "prnu": float(s.prnu_frac) if nz.prnu else 0.0,
            "saturation": float(s.adc_max_dn) - 0.5,
            "background": s.bias_dn + (s.dark_current_e_s + s.sky_background_e_s) * t / g,
            "dsnu_residual_var": resid / g ** 2}


def gyro_rate_cov(scene) -> np.ndarray | None:
    """Covariance (3, 3, rad^2/s^2) of the rate the processing is given: None (known exactly)
    for ``omega_source = 'truth'``; for the gyro, per axis its white noise^2 + bias^2 / 3 (a
    bias of fixed magnitude in a random direction) + (misalignment x |omega|)^2 / 3."""
    gy = scene.gyro
    if gy.omega_source != "gyro":
        return None
    w = float(np.linalg.norm(scene.motion.omega_rad_s))
    var = (math.radians(gy.gyro_noise_deg_s) ** 2 + math.radians(gy.gyro_bias_deg_s) ** 2 / 3
           + (math.radians(gy.gyro_misalignment_deg) * w) ** 2 / 3)
    return np.eye(3) * max(var, 1e-30)


def _positions(cam, x_ref, y_ref, omega, dt):
    """Track (x, y) at times ``dt`` after the reference of stars at (x_ref, y_ref) there
    (scalars or (k,) arrays: then (k, n) arrays): v(t) = R(-omega dt) v_ref (Rodrigues)."""
    from starbench.sim import rotate_about

    xr = np.atleast_1d(np.asarray(x_ref, float))
    yr = np.atleast_1d(np.asarray(y_ref, float))
    v = cam.unproject(xr, yr)
    w = np.asarray(omega, float)
    wmag = float(np.linalg.norm(w))
    axis = w / wmag if wmag > 0 else np.array([0.0, 0.0, 1.0])
    t = np.broadcast_to(np.asarray(dt, float)[None, :], (v.shape[0], np.size(dt)))
    x, y = cam.project(rotate_about(v[:, None, :], axis, -wmag * t))
    return (x[0], y[0]) if np.ndim(x_ref) == 0 else (x, y)


def star_track(cam, x_ref: float, y_ref: float, t_ref_s: float, omega_rad_s, times_s):
    """The exact track of a star at (x_ref, y_ref) at ``t_ref_s`` sampled at ``times_s`` and
    its Jacobian (n, 2, 5) with respect to (x_ref, y_ref, omega_x, omega_y, omega_z)
    (central differences, :data:`FD_STEP_PX`, :data:`FD_STEP_RAD_S`)."""
    w = np.asarray(omega_rad_s, float)
    dt = np.asarray(times_s, float) - float(t_ref_s)
    x, y = _positions(cam, x_ref, y_ref, w, dt)
    jac = np.empty((dt.size, 2, 5))
    h = FD_STEP_PX
    xs, ys = _positions(cam, float(x_ref) + np.array([h, -h, 0.0, 0.0]),
                        float(y_ref) + np.array([0.0, 0.0, h, -h]), w, dt)
    jac[:, 0, 0], jac[:, 1, 0] = (xs[0] - xs[1]) / (2 * h), (ys[0] - ys[1]) / (2 * h)
    jac[:, 0, 1], jac[:, 1, 1] = (xs[2] - xs[3]) / (2 * h), (ys[2] - ys[3]) / (2 * h)
    h = FD_STEP_RAD_S
    for a in range(3):
        e = np.zeros(3)
        e[a] = h
        xp, yp = _positions(cam, x_ref, y_ref, w + e, dt)
        xm, ym = _positions(cam, x_ref, y_ref, w - e, dt)
        jac[:, 0, 2 + a] = (xp - xm) / (2 * h)
        jac[:, 1, 2 + a] = (yp - ym) / (2 * h)
    return x, y, jac


def _window_times(cam, x0, y0, t0, t1, omega, step_px=TIME_STEP_PX):
    """Time samples (midpoints) over [t0, t1] at most ``step_px`` apart along the track of
    the star at (x0, y0) at its exposure start (its length from 3 points, padded 2 %)."""
    xe, ye = _positions(cam, x0, y0, omega, np.array([0.0, 0.5 * (t1 - t0), t1 - t0]))
    length = float(np.hypot(np.diff(xe), np.diff(ye)).sum())
    n = max(1, math.ceil(1.02 * length / step_px))
    return t0 + (np.arange(n) + 0.5) / n * (t1 - t0)


def _grid_model(x, y, jac, psf, share, shape, step_px=None):
    """The unit-flux trail of track samples (x, y) (equal weights summing to ``share``)
    through the local PSF grid ``psf`` on the frame's pixels (clipped to ``shape``), and its
    derivatives (central differences: parameter a moves the track by ``jac[:, :, a] h_a``,
    ``h_a`` such that no sample moves more than ``step_px``)."""
    from starbench.processing import TrailModel, local_psf_trail

    step_px = GRID_FD_STEP_PX if step_px is None else float(step_px)
    runs = [local_psf_trail(x, y, psf)]
    steps = []
    for a in range(0 if jac is None else jac.shape[2]):
        big = float(np.max(np.abs(jac[:, :, a])))
        h = step_px / big if big > 0 else 0.0
        steps.append(h)
        if h > 0:
            runs += [local_psf_trail(x + h * jac[:, 0, a], y + h * jac[:, 1, a], psf),
                     local_psf_trail(x - h * jac[:, 0, a], y - h * jac[:, 1, a], psf)]
    r0 = max(min(r[1] for r in runs), 0)
    c0 = max(min(r[2] for r in runs), 0)
    r1 = min(max(r[1] + r[0].shape[0] for r in runs), shape[0])
    c1 = min(max(r[2] + r[0].shape[1] for r in runs), shape[1])

    def placed(run):
        k, kr, kc = run
        out = np.zeros((r1 - r0, c1 - c0))
        a0, b0 = max(kr, r0), max(kc, c0)
        a1, b1 = min(kr + k.shape[0], r1), min(kc + k.shape[1], c1)
        if a1 > a0 and b1 > b0:
            out[a0 - r0:a1 - r0, b0 - c0:b1 - c0] = k[a0 - kr:a1 - kr, b0 - kc:b1 - kc]
        return share * out

    g = placed(runs[0])
    dg, j = [], 1
    for h in steps:
        if h > 0:
            dg.append((placed(runs[j]) - placed(runs[j + 1])) / (2.0 * h))
            j += 2
        else:
            dg.append(np.zeros_like(g))
    dg = np.stack(dg) if dg else np.zeros((0,) + g.shape)
    return TrailModel(g, dg, np.arange(r0, r1), np.arange(c0, c1))


def star_fisher(scene, row, *, instant: str = "mid", noise=None, cam=None,
                fisher: bool = True, psf=None):
    """(Fisher (7, 7) of (x, y, omega_x, omega_y, omega_z, F, B) of one label row's star at
    ``instant`` ('start' or 'mid' of its exposure window), the unit-flux model
    (:class:`~starbench.processing.centroids._trail_crlb.TrailModel`), its flux F in DN, the track's
    direction (unit 2-vector, along the trail at the instant)). NaN-free only for a star in
    the frame. ``fisher=False``: the model alone (no Jacobian; Fisher None). ``psf``: a
    ``PSFGrid`` in place of the Gaussian ``psf_sigma_px`` (:func:`_grid_model`; a global
    shutter only: the grid's kernel has no row gate)."""
    from starbench.processing import pixel_fisher, trail_model, trail_window
    from starbench.sim import camera_for

    s = scene.sensor
    cam = camera_for(scene) if cam is None else cam
    nm = calibrated_noise_dn(scene) if noise is None else noise
    omega = np.asarray(scene.motion.omega_rad_s, float)
    T = s.exposure_s
    t_first = float(row["t_first_s"])
    t_last = float(row["t_last_s"])
    span = t_last - t_first
    t_ref = t_first if instant == "start" else t_first + 0.5 * span
    xr = float(row[f"x_{instant}_px"])
    yr = float(row[f"y_{instant}_px"])
    rolling = s.readout == "rolling"
    if psf is not None and rolling:
        msg = "a local PSF grid (psf) takes a global shutter: its kernel has no row gate"
        raise ValueError(msg)
    lo, hi = t_first, t_last
    if rolling:  # the PSF's rows open before / close after the track's own row
        m = ROLLING_MARGIN_ROWS * abs(s.row_time_rate_s_px) * max(s.psf_sigma_px, 1.0)
        lo, hi = max(t_first - m, 0.0), min(t_last + m, s.readout_span_s)
    times = _window_times(cam, float(row["x_start_px"]), float(row["y_start_px"]), lo, hi,
                          omega, TIME_STEP_PX if psf is None else GRID_TIME_STEP_PX)
    if fisher:
        x, y, jac = star_track(cam, xr, yr, t_ref, omega, times)
    else:
        x, y = _positions(cam, xr, yr, omega, times - t_ref)
        jac = None
    dt = (hi - lo) / times.size
    if psf is not None:
        model = _grid_model(x, y, jac, psf, (hi - lo) / T, (s.height_px, s.width_px))
    else:
        rows, cols = trail_window(x, y, psf_sigma_px=s.psf_sigma_px,
                                  shape=(s.height_px, s.width_px))
        weights = np.full(times.size, dt / T)
        gate = None
        if rolling:
            r0 = s.row_start_s(rows)
            gate = ((times[None, :] >= r0[:, None]) & (times[None, :] < r0[:, None] + T))
        model = trail_model(x, y, psf_sigma_px=s.psf_sigma_px, rows=rows, cols=cols,
                            weights=weights, jac=jac, row_open=gate)
    # the star's signal per exposure T (a rolling star's label holds its window's share)
    flux_dn = float(row["electrons"]) * (T / span if span > 0 else 1.0) / scene.gain_e_per_dn
    if not fisher:
        return None, model, flux_dn, None
    info = pixel_fisher(model, flux_dn, nm["background"], var0=nm["var0"], gain=nm["gain"],
                        prnu=nm["prnu"], saturation=nm["saturation"])
    k = int(np.clip(np.argmin(np.abs(times - t_ref)), 1, max(times.size - 2, 1)))
    v = (np.array([x[k + 1] - x[k - 1], y[k + 1] - y[k - 1]]) if times.size >= 3
         else np.zeros(2))
    nv = float(np.hypot(v[0], v[1]))
    direction = v / nv if nv > 0 else np.array([1.0, 0.0])
    return info, model, flux_dn, direction


def trail_directions(scene, labels: pd.DataFrame, *, instant: str = "mid") -> np.ndarray:
    """(n, 2) unit vectors along each label row's trail at ``instant`` ('start' or 'mid'):
    the tangent of its exact track there (the camera's projection and distortion, the
    scene's rate; central difference over +-1 ms), the direction :func:`star_bounds`' along
    and across refer to; (1, 0) for a star at rest (omega = 0), as there."""
    from starbench.sim import camera_for

    n = len(labels)
    out = np.tile([1.0, 0.0], (n, 1))
    omega = np.asarray(scene.motion.omega_rad_s, float)
    if n == 0 or not np.linalg.norm(omega) > 0:
        return out
    x, y = _positions(camera_for(scene), labels[f"x_{instant}_px"].to_numpy(float),
                      labels[f"y_{instant}_px"].to_numpy(float), omega,
                      np.array([-1e-3, 1e-3]))
    v = np.stack([x[:, 1] - x[:, 0], y[:, 1] - y[:, 0]], axis=1)
    nv = np.hypot(v[:, 0], v[:, 1])
    ok = np.isfinite(nv) & (nv > 0)
    out[ok] = v[ok] / nv[ok, None]
    return out


def _along_across(cov, d):
    e = np.array([-d[1], d[0]])
    return math.sqrt(max(d @ cov @ d, 0.0)), math.sqrt(max(e @ cov @ e, 0.0))


def star_bounds(scene, labels: pd.DataFrame, *, all_bounds: bool = False,
                oracle_only: bool = False, psf="camera") -> pd.DataFrame:
    """The :data:`BOUND_COLUMNS` of each label row (module notes); NaN for stars whose trail
    is not wholly in the frame (``in_frame_fraction`` < 0.999) and for noise mode 'none'.
    The ``crlb_*`` columns are computed for the oracle-detectable stars only (the others
    NaN) unless ``all_bounds``; with ``oracle_only`` none are (``oracle_snr`` and
    ``oracle_detectable`` alone: 10x faster). ``psf``: the optical PSF of the model,
    'camera' (the camera's ``PSFGrid`` where it carries one on a global shutter, else the
    Gaussian ``psf_sigma_px``), None (the Gaussian) or a ``PSFGrid``."""
    from starbench.processing import (
        FALSE_ALARMS_PER_FRAME,
        marginal_covariance,
        matched_filter_snr,
        threshold_for_false_alarms,
    )
    from starbench.sim import camera_for

    s = scene.sensor
    n = len(labels)
    out = {c: np.full(n, np.nan) for c in BOUND_COLUMNS}
    out["oracle_detectable"] = np.zeros(n, bool)
    nm = calibrated_noise_dn(scene)
    if n == 0 or not math.isfinite(nm["var0"]):
        return pd.DataFrame(out, index=labels.index)
    cam = camera_for(scene)
    if isinstance(psf, str) and psf == "camera":
        psf = cam.psf if s.readout != "rolling" else None
    prior_w = gyro_rate_cov(scene)
    prior = np.zeros((7, 7))
    known = prior_w is None
    if not known:
        prior[2:5, 2:5] = np.linalg.inv(prior_w)
    area = float(s.width_px * s.height_px)
    thresholds: dict = {}
    for i, (_, row) in enumerate(labels.iterrows()):
        if not (row["in_frame_fraction"] >= 0.999 and row["electrons"] > 0):
            continue
        _, model, flux, _ = star_fisher(scene, row, noise=nm, cam=cam, fisher=False,
                                        psf=psf)
        snr = matched_filter_snr(model, flux, var0=nm["var0"])
        key = model.g.shape  # the threshold depends on the template's gradients, weakly
        if key not in thresholds:
            thresholds[key] = threshold_for_false_alarms(FALSE_ALARMS_PER_FRAME, area,
                                                         model.g)
        out["oracle_snr"][i] = snr
        out["oracle_threshold"][i] = thresholds[key]
        out["oracle_detectable"][i] = detectable = snr >= thresholds[key]
        if oracle_only or not (detectable or all_bounds):
            continue
        for inst in ("start", "mid"):
            fisher, model, flux, d = star_fisher(scene, row, instant=inst, noise=nm, cam=cam,
                                                 psf=psf)
            if known:  # the rate's columns dropped: position, F, B
                sub = fisher[np.ix_([0, 1, 5, 6], [0, 1, 5, 6])]
                cov = marginal_covariance(sub, [0, 1])
            else:
                cov = marginal_covariance(fisher, [0, 1], prior=prior)
            along, across = _along_across(cov, d)
            suffix = "" if inst == "mid" else "_start"
            out[f"crlb_along{suffix}_px"][i] = along
            out[f"crlb_across{suffix}_px"][i] = across
            out[f"crlb_{inst}_xx_px2"][i] = cov[0, 0]
            out[f"crlb_{inst}_xy_px2"][i] = cov[0, 1]
            out[f"crlb_{inst}_yy_px2"][i] = cov[1, 1]
        free = marginal_covariance(fisher, [0, 1])
        out["crlb_along_free_px"][i], out["crlb_across_free_px"][i] = _along_across(free, d)
    return pd.DataFrame(out, index=labels.index)


def labels_with_bounds(scene, labels: pd.DataFrame) -> pd.DataFrame:
    """``labels`` with the :data:`BOUND_COLUMNS` (:func:`star_bounds`), added in place the
    first time (a frame's labels then carry them for every later scorer and writer)."""
    if all(c in labels for c in BOUND_COLUMNS):
        return labels
    b = star_bounds(scene, labels)
    for c in BOUND_COLUMNS:
        labels[c] = b[c].to_numpy()
    return labels


def labels_with_oracle(scene, labels: pd.DataFrame) -> pd.DataFrame:
    """``labels`` with ``oracle_snr``, ``oracle_threshold`` and ``oracle_detectable``
    (:func:`star_bounds` with ``oracle_only``), added in place the first time."""
    if all(c in labels for c in ("oracle_detectable", "oracle_snr", "oracle_threshold")):
        return labels
    b = star_bounds(scene, labels, oracle_only=True)
    labels["oracle_snr"] = b["oracle_snr"].to_numpy()
    labels["oracle_threshold"] = b["oracle_threshold"].to_numpy()
    labels["oracle_detectable"] = b["oracle_detectable"].to_numpy()
    return labels


def attitude_bound(scene, labels: pd.DataFrame, *, instant: str = "mid") -> dict:
    """The attitude bound (arcsec: ``cross_boresight_arcsec``, ``roll_arcsec``,
    ``total_arcsec``) from the stars of ``labels`` with their ``crlb_{instant}_*`` position
    covariances (:func:`star_bounds`; :func:`~starbench.processing.centroids._trail_crlb.
    attitude_crlb_px`). A small rotation phi of the sensor turns a fixed star's sensor-frame
    direction by ``dv = -phi x v``; the pixel Jacobian ``dp/dphi`` is taken by central
    differences of the camera's projection (its distortion included). NaN with fewer than 3
    stars."""
    from starbench.processing import attitude_crlb_px
    from starbench.sim import camera_for

    nan = {"cross_boresight_arcsec": float("nan"), "roll_arcsec": float("nan"),
           "total_arcsec": float("nan")}
    c = np.stack([labels[f"crlb_{instant}_xx_px2"], labels[f"crlb_{instant}_xy_px2"],
                  labels[f"crlb_{instant}_xy_px2"], labels[f"crlb_{instant}_yy_px2"]],
                 axis=1).reshape(-1, 2, 2) if len(labels) else np.zeros((0, 2, 2))
    ok = np.all(np.isfinite(c.reshape(len(c), -1)), axis=1)
    if ok.sum() < 3:
        return nan
    cam = camera_for(scene)
    x = labels[f"x_{instant}_px"].to_numpy(float)[ok]
    y = labels[f"y_{instant}_px"].to_numpy(float)[ok]
    v = cam.unproject(x, y)
    h = 1e-6
    jac = np.empty((len(x), 2, 3))
    for a in range(3):
        e = np.zeros(3)
        e[a] = h
        # a sensor rotation phi sends a fixed star's direction to v - phi x v
        xp, yp = cam.project(v - np.cross(e, v))
        xm, ym = cam.project(v + np.cross(e, v))
        jac[:, 0, a] = (xp - xm) / (2 * h)
        jac[:, 1, a] = (yp - ym) / (2 * h)
    try:
        return attitude_crlb_px(jac, c[ok])
    except np.linalg.LinAlgError:
        return nan

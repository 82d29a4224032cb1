"""Forced matched-filter tests of trails at predicted positions, and their fit:
:func:`guided_trails` (the catalogue-guided recovery of
:func:`starbench.processing.recover_stars`).

STATUS: usable

A blind detector tests every position of the frame, so its threshold u is set by some 10^6
trials; once the attitude is known, a catalogue star's trail is predicted to a fraction of a
pixel (the attitude's error, 0.02 px or better on the star1000), and testing it is one
trial. For each predicted trail (its mid-exposure position, the rate's track through the
camera: the model of :mod:`~starbench.processing.centroids._trail_fit`, unit flux ``g``) the
statistic is the
likelihood-ratio test of a trail of unknown flux and unknown constant background on the
frame less the fitted models of the stars already found (``m``):

    z = sum w g' (d - m) / sqrt(sum w g'^2),   g' = g - sum w g / sum w,   w = 1 / var,

over the trail's box (the track grown by the fit's PSF reach and :data:`RING_PX`), ``var``
the background mesh's variance plus the found stars' shot noise and gain non-uniformity at
their model. Subtracting the weighted mean of ``g`` profiles the background out, so ``z`` ~
N(0, 1) exactly where no star is (Gaussian pixels of known variance), and ~ N(s, 1) on a
star whose noiseless matched-filter SNR (with the background free) is s. Trails with ``z``
at or above the threshold (and those marked ``forced``: in a reported trail's blend) are
then fitted (:func:`~starbench.processing.centroids._trail_fit.fit_trails`, the rate held)
on the frame less the other found stars' models and the light of the neighbours known but
not fitted (a catalogue's stars below any threshold, at their predicted flux), from the
predicted position; the found trails that overlap a recovered one are fitted with it. A
found trail whose matched filter sees :data:`NEIGHBOUR_REFIT_SIGMA` or more of that light
takes a Gauss-Newton step from its fit on the frame less it
(:func:`~starbench.processing.centroids._trail_fit.gauss_newton_trails`; refitted instead
where the step would exceed its 0.5 px): the undetected neighbours that pull a blind fit
across its trail. A recovered fit
that fails, moves farther than :data:`MAX_SHIFT_SIGMAS` of its own covariance (plus
:data:`MAX_SHIFT_FLOOR_PX`) from the prediction, or whose F / sigma falls more than
:data:`FIT_SNR_SLACK_SIGMA` below the threshold is not reported.
"""

from __future__ import annotations

import math

import numba
import numpy as np
import pandas as pd

from ._trail_fit import (
    INIT_MARGIN_LENGTH,
    INIT_MARGIN_PX,
    add_trail_models,
    fit_trails,
    forced_trail_z,
    gauss_newton_trails,
    trail_box,
    trail_boxes,
    unit_trail_box,
)

__all__ = ["FIT_SNR_SLACK_SIGMA", "LIGHT_STEP_SIGMA", "MAX_SHIFT_FLOOR_PX", "MAX_SHIFT_SIGMAS",
           "NEIGHBOUR_REFIT_SIGMA", "RING_PX",
           "found_model", "guided_trails", "model_variance", "trail_template_z"]

#: the forced test's box reaches this far (px) beyond the trail's model box: the constant
#: background it profiles out is measured mostly there, so the test keeps most of the
#: star's SNR (a 127 px trail at sigma 1 px: ~0.97 of it, against 0.84 in the model box alone)
RING_PX = 16.0
#: a found trail is refitted when its matched filter sees the neighbours' light at this
#: many sigma (|z| of that light alone)
NEIGHBOUR_REFIT_SIGMA = 0.1
#: the known-but-unfitted light (catalogue stars at their predicted flux, itself off by up
#: to x1.5 with the star's colour) is drawn with time samples this many PSF sigmas apart:
#: a 1.4 % ripple along the trail, at half the cost of the fit's step
LIGHT_STEP_SIGMA = 2.0
#: a recovered trail's fitted F / sigma may fall this far below the test's threshold (the
#: free fit's statistic and the forced one differ by the position's freedom and the
#: background's, ~1 sigma)
FIT_SNR_SLACK_SIGMA = 1.0
#: a recovered trail's fit may move from its predicted position by this many sigma of its
#: fitted covariance (Mahalanobis) ...
MAX_SHIFT_SIGMAS = 5.0
#: ... plus this floor (px): the prediction's own error (the attitude's, <= 0.02 px) is far
#: below; the floor keeps a well-measured bright trail from failing on a sub-pixel offset
MAX_SHIFT_FLOOR_PX = 1.0


def found_model(shape, camera, blur, detections: pd.DataFrame) -> np.ndarray:
    """The model image (DN, background excluded) of fitted trails: sum of ``flux`` times the
    unit trail at each row's ``x_px, y_px`` (mid-exposure) with the rate of ``blur``.

    Parameters
    ----------
    shape : tuple of int
        The frame's (H, W).
    camera : starbench.scenes.Camera
        Projection, distortion, ``psf_sigma_px``.
    blur : MotionBlur
        The rate and exposure (:func:`~starbench.processing.motion_blur_for`).
    detections : pandas.DataFrame
        ``x_px``, ``y_px``, ``flux`` (DN); rows with a non-finite or non-positive one are
        left out.

    Returns
    -------
    ndarray, float64 (H, W)
    """
    out = np.zeros(shape)
    if len(detections) == 0:
        return out
    return add_trail_models(out, camera, blur, detections["x_px"].to_numpy(float),
                            detections["y_px"].to_numpy(float),
                            detections["flux"].to_numpy(float))


@numba.njit(cache=True, nogil=True)
def _variance_kernel(rms, model, inv_gain, prnu, sat, has_sat, out, img, has_img,
                     resid):  # pragma: no cover
    """``out = rms^2 + max(model, 0) inv_gain + (prnu model)^2`` (``rms^2`` in the rms's
    own dtype: float32 for a mesh), inf where ``sat``, and with ``has_img`` ``resid = img -
    model`` (float64): one pass (:func:`model_variance`)."""
    h, w = out.shape
    for r in range(h):
        for c in range(w):
            m = model[r, c]
            if has_img:
                resid[r, c] = np.float64(img[r, c]) - m
            if has_sat and sat[r, c]:
                out[r, c] = np.inf
                continue
            s = float(rms[r, c])
            out[r, c] = s * s + max(m, 0.0) * inv_gain + (prnu * m) ** 2


def model_variance(background, model, gain_e_per_dn=None, prnu_frac=0.0,
                   saturated=None, image=None):
    """Pixel variances (DN^2) of a frame holding the stars' light ``model`` (DN): the
    background mesh's ``rms``^2 plus their shot noise ``model / gain`` and gain
    non-uniformity ``(prnu model)^2`` (the fit's noise model, _trail_fit's notes), in one
    compiled pass.

    Parameters
    ----------
    background : Background
        The mesh (its ``rms``).
    model : ndarray (H, W)
        The stars' light (DN).
    gain_e_per_dn : float, optional
        Conversion gain; None: no shot-noise term.
    prnu_frac : float
        rms gain non-uniformity; 0: none.
    saturated : ndarray of bool (H, W), optional
        Clipped pixels: ``inf`` there (no weight).
    image : ndarray (H, W), optional
        The frame (DN): its residual ``image - model`` is returned too, from the same pass.

    Returns
    -------
    ndarray, float64 (H, W)
        The variances; with ``image``, (variances, residual), both float64.
    """
    out = np.empty(np.shape(model))
    has = saturated is not None
    has_img = image is not None
    resid = np.empty(np.shape(model)) if has_img else _NO_RESID
    _variance_kernel(np.ascontiguousarray(background.rms),
                     np.ascontiguousarray(model, np.float64),
                     1.0 / float(gain_e_per_dn) if gain_e_per_dn else 0.0,
                     float(prnu_frac),
                     np.asarray(saturated, np.bool_) if has else np.zeros((1, 1), np.bool_),
                     has, out, np.ascontiguousarray(image) if has_img else _NO_RESID,
                     has_img, resid)
    return (out, resid) if has_img else out


_NO_RESID = np.zeros((1, 1))


def trail_template_z(image, var, camera, blur, x_px, y_px) -> tuple[np.ndarray, np.ndarray]:
    """The forced test of a trail at each predicted position (module notes).

    Parameters
    ----------
    image : ndarray (H, W)
        The frame less the found stars' models (DN; its background left in).
    var : ndarray (H, W)
        Pixel variances (DN^2; ``inf``: no weight).
    camera : starbench.scenes.Camera
    blur : MotionBlur
    x_px, y_px : array_like (n,)
        Predicted mid-exposure positions.

    Returns
    -------
    z : ndarray (n,)
        The test statistic (sigma); NaN where the trail's box holds no weighted pixel.
    flux : ndarray (n,)
        The least-squares flux at that position (DN; background profiled out).
    """
    img = np.asarray(image)
    if blur.line_time_s <= 0:  # all at once
        return forced_trail_z(img, var, camera, blur, x_px, y_px, RING_PX)
    z = np.full(len(x_px), np.nan)
    flux = np.full(len(x_px), np.nan)
    for k, (x, y) in enumerate(zip(np.asarray(x_px, float), np.asarray(y_px, float),
                                   strict=True)):
        (y0, y1, x0, x1), g = unit_trail_box(camera, blur, x, y, img.shape, RING_PX)
        w = 1.0 / var[y0:y1 + 1, x0:x1 + 1]
        sw = float(w.sum())
        if not sw > 0:
            continue
        gp = g - float((w * g).sum()) / sw  # the background profiled out
        d = img[y0:y1 + 1, x0:x1 + 1]
        den = float((w * gp * gp).sum())
        if not den > 0:
            continue
        num = float((w * gp * d).sum())
        z[k] = num / math.sqrt(den)
        flux[k] = num / den
    return z, flux


def _boxes(camera, blur, x, y, shape) -> np.ndarray:
    """(n, 4) fit boxes of the trails at (x, y) (:func:`trail_boxes`; one by one on a
    rolling shutter)."""
    if blur.line_time_s <= 0:
        return trail_boxes(camera, blur, x, y, shape)
    return np.array([trail_box(camera, blur, a, b, shape) for a, b in zip(x, y, strict=True)],
                    int).reshape(-1, 4)


def _overlap_any(a, b) -> np.ndarray:
    """Per box of ``a`` (n, 4): it overlaps some box of ``b`` (inclusive (y0, y1, x0, x1))."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros(len(a), bool)
    return np.any((b[None, :, 0] <= a[:, None, 1]) & (a[:, None, 0] <= b[None, :, 1])
                  & (b[None, :, 2] <= a[:, None, 3]) & (a[:, None, 2] <= b[None, :, 3]),
                  axis=1)


def guided_trails(image, camera, blur, detections: pd.DataFrame, candidates: pd.DataFrame,
                  *, background, threshold_sigma: float, gain_e_per_dn: float | None = None,
                  prnu_frac: float = 0.0, saturated=None, neighbours=None,
                  refit_sigma: float = NEIGHBOUR_REFIT_SIGMA):
    """Test each candidate trail at its predicted position, and fit those at the threshold
    together with the found trails that overlap them or that the neighbours' light reaches
    (module notes).

    Parameters
    ----------
    image : ndarray (H, W)
        The calibrated frame (DN).
    camera : starbench.scenes.Camera
    blur : MotionBlur
        The rate (the trail fit's refined one) and exposure.
    detections : pandas.DataFrame
        The stars found (``x_px``, ``y_px`` mid-exposure, ``flux``, ``trail_length_px``,
        ``fit_snr`` or ``snr``): their models are taken out first.
    candidates : pandas.DataFrame
        ``x_mid_px``, ``y_mid_px``: predicted mid-exposure positions, and optionally
        ``predicted_flux`` (DN: those below the threshold then join the neighbours) and
        ``forced`` (True: fitted whatever the test says, a star whose light a reported
        trail's fit took with its own); every other column is carried to the rows reported
        (may be empty).
    background : Background
        The frame's background mesh (its ``rms``: the pixel noise; hot pixels at a huge rms).
    threshold_sigma : float
        The test's threshold (sigma).
    gain_e_per_dn : float, optional
        For the stars' own shot noise; None: none.
    prnu_frac : float
        rms gain non-uniformity left in the frame.
    saturated : ndarray of bool (H, W), optional
        Clipped pixels: no weight.
    neighbours : pandas.DataFrame, optional
        Stars neither found nor candidates whose light is known (``x_px``, ``y_px``,
        ``flux``: a catalogue's predictions): taken out of the frame for the fit, and a found
        trail whose matched filter sees ``refit_sigma`` or more of it is refitted.
    refit_sigma : float
        That share (sigma, the light's own matched-filter statistic).

    Returns
    -------
    recovered : pandas.DataFrame
        The fitted trails at the threshold (the columns of
        :func:`~starbench.processing.centroids._trail_fit.fit_trails`, the candidate's own,
        and ``guided_z``, ``guided_flux``); none when no candidate passes.
    z : ndarray (n_candidates,)
        Each candidate's statistic (sigma).
    joint : pandas.DataFrame
        The refitted rows of the found stars (those whose trails overlap a recovered one or
        that the neighbours' light reaches), indexed by their row in ``detections``: the
        fit's columns at the held rate.
    """
    img = np.asarray(image)
    det = detections.reset_index(drop=True)
    sat = (np.asarray(saturated, bool) if saturated is not None and np.any(saturated)
           else None)
    model = found_model(img.shape, camera, blur, det)
    var, resid = model_variance(background, model, gain_e_per_dn, prnu_frac, sat, image=img)
    del model
    cand = candidates.reset_index(drop=True)
    if len(cand):
        z, flux = trail_template_z(resid, var, camera, blur,
                                   cand["x_mid_px"].to_numpy(float),
                                   cand["y_mid_px"].to_numpy(float))
    else:
        z, flux = np.zeros(0), np.zeros(0)
    del resid
    forced = (cand["forced"].to_numpy(bool) if "forced" in cand
              else np.zeros(len(cand), bool))
    keep = np.flatnonzero((np.nan_to_num(z, nan=-np.inf) >= float(threshold_sigma)) | forced)
    acc = cand.iloc[keep].reset_index(drop=True)
    acc = acc.assign(x_pred_px=acc["x_mid_px"], y_pred_px=acc["y_mid_px"],
                     flux=np.maximum(flux[keep], 1e-3), snr=z[keep], trail_length_px=np.nan)
    xy = det[["x_px", "y_px"]].to_numpy(float)
    fd = det["flux"].to_numpy(float)
    live = np.flatnonzero(np.all(np.isfinite(xy), axis=1) & np.isfinite(fd) & (fd > 0))
    boxes_det = _boxes(camera, blur, xy[live, 0], xy[live, 1], img.shape)
    boxes_acc = _boxes(camera, blur, acc["x_mid_px"].to_numpy(float),
                       acc["y_mid_px"].to_numpy(float), img.shape)
    # the light known but not fitted: the neighbours' and the candidates' below the
    # threshold (at their predicted flux), of those whose trails reach a box fitted
    light = np.zeros(img.shape)
    has_light = False
    src = []
    if neighbours is not None and len(neighbours):
        src.append((neighbours["x_px"].to_numpy(float), neighbours["y_px"].to_numpy(float),
                    neighbours["flux"].to_numpy(float)))
    if "predicted_flux" in cand and len(cand) > keep.size:
        rest = cand.drop(index=keep)
        src.append((rest["x_mid_px"].to_numpy(float), rest["y_mid_px"].to_numpy(float),
                    rest["predicted_flux"].to_numpy(float)))
    # the boxes that read it: the forced test's (RING_PX beyond the fit's), the fit's
    # first pass (its window prolonged along the track)
    grow = math.ceil(max(RING_PX, INIT_MARGIN_PX + INIT_MARGIN_LENGTH * float(np.nanmax(
        np.r_[0.0, np.hypot(*(boxes_det[:, [3, 1]] - boxes_det[:, [2, 0]]).T)]))))
    fitted = np.concatenate([boxes_det, boxes_acc]) + np.array([-grow, grow, -grow, grow])
    for lx, ly, lf in src:
        near = _overlap_any(_boxes(camera, blur, lx, ly, img.shape), fitted)
        if near.any():
            add_trail_models(light, camera, blur, lx[near], ly[near], lf[near],
                             step_sigma=LIGHT_STEP_SIGMA)
            has_light = True
    # the found stars refitted with the accepted ones: those whose trails overlap one (a
    # blind fit of two trails on one line, 7 px apart along and 1 px across, took both
    # stars' light); those the light reaches are stepped (Gauss-Newton) from their fit
    over = np.zeros(len(det), bool)
    over[live] = _overlap_any(boxes_det, boxes_acc)
    reached = np.zeros(len(det), bool)
    if has_light and live.size:
        zl, _ = trail_template_z(light, var, camera, blur, xy[live, 0], xy[live, 1])
        reached[live] = np.nan_to_num(np.abs(zl), nan=0.0) >= float(refit_sigma)
    step = np.flatnonzero(reached & ~over)
    if keep.size == 0 and not over.any() and step.size == 0:
        return pd.DataFrame(), z, pd.DataFrame()
    free = over.copy()
    free[step] = True
    # the others' light and shot noise: the frame less it is what the free stars see
    add_trail_models(light, camera, blur, xy[~free, 0], xy[~free, 1], fd[~free])
    var2, base = model_variance(background, light, gain_e_per_dn, prnu_frac, sat, image=img)
    upd_step = pd.DataFrame()
    if step.size:
        jo = np.flatnonzero(over)
        add_trail_models(base, camera, blur, xy[jo, 0], xy[jo, 1], fd[jo], scale=-1.0)
        upd_step = gauss_newton_trails(base, camera, blur, det.iloc[step], variance=var2,
                                       gain_e_per_dn=gain_e_per_dn, prnu_frac=prnu_frac)
        add_trail_models(base, camera, blur, xy[jo, 0], xy[jo, 1], fd[jo])
        good = upd_step["gn_ok"].to_numpy(bool)
        over[step[~good]] = True  # a large step asks for the fit
        upd_step = upd_step[good]
        add_trail_models(base, camera, blur, upd_step["x_px"].to_numpy(float),
                         upd_step["y_px"].to_numpy(float), upd_step["flux"].to_numpy(float),
                         scale=-1.0)
    joint = np.flatnonzero(over)
    if keep.size == 0 and joint.size == 0:
        return pd.DataFrame(), z, upd_step.drop(columns=["gn_ok", "gn_step_px"])
    jd = det.iloc[joint]
    start = pd.concat([_fit_starts(jd), acc], ignore_index=True)
    # the other stars' shot noise is in var2: the fit adds only its own stars'
    tf = fit_trails(base, camera, blur, start, background=background, omega_sigma_rad_s=0.0,
                    gain_e_per_dn=gain_e_per_dn, prnu_frac=prnu_frac, refine_rate=False,
                    prune_snr=None, residual_snr=None, saturated=None, width_test=False,
                    width_scores=False, pixel_variance=var2)  # var2: inf where saturated
    nj = joint.size
    upd = tf.detections.iloc[:nj].copy()
    upd.index = joint
    if len(upd_step):
        upd = pd.concat([upd, upd_step.drop(columns=["gn_ok", "gn_step_px"])]).sort_index()
    out = tf.detections.iloc[nj:].reset_index(drop=True)
    if len(out) == 0:
        return pd.DataFrame(), z, upd
    out["guided_z"] = z[keep]
    out["guided_flux"] = flux[keep]
    dx = out["x_px"].to_numpy(float) - out["x_pred_px"].to_numpy(float)
    dy = out["y_px"].to_numpy(float) - out["y_pred_px"].to_numpy(float)
    cxx, cxy, cyy = (out[c].to_numpy(float) for c in ("cov_xx", "cov_xy", "cov_yy"))
    dt = cxx * cyy - cxy * cxy
    with np.errstate(divide="ignore", invalid="ignore"):
        m2 = (cyy * dx * dx - 2 * cxy * dx * dy + cxx * dy * dy) / dt
    near = np.hypot(dx, dy) <= MAX_SHIFT_FLOOR_PX
    # the free fit must bear the test out (its F / sigma within FIT_SNR_SLACK_SIGMA of the
    # threshold): one that left for other light, or found none, is not this star
    fs = np.nan_to_num(out["fit_snr"].to_numpy(float), nan=-np.inf)
    ok = (out["fit_ok"].to_numpy(bool) & (out["flux"].to_numpy(float) > 0)
          & (fs >= float(threshold_sigma) - FIT_SNR_SLACK_SIGMA)
          & (near | (np.nan_to_num(m2, nan=np.inf) <= MAX_SHIFT_SIGMAS ** 2)))
    upd = _refit_partners(upd, tf.detections, nj, ok, jd, base, light, camera, blur,
                          background=background, gain_e_per_dn=gain_e_per_dn,
                          prnu_frac=prnu_frac, saturated=sat)
    return out[ok].reset_index(drop=True), z, upd


def _fit_starts(rows: pd.DataFrame) -> pd.DataFrame:
    """The trail fit's start table for reported trails: their fitted mid-exposure
    positions, flux, SNR (``fit_snr``, else ``snr``) and length."""
    snr = rows["fit_snr"] if "fit_snr" in rows else rows["snr"]
    return pd.DataFrame({
        "x_mid_px": rows["x_px"].to_numpy(float), "y_mid_px": rows["y_px"].to_numpy(float),
        "flux": rows["flux"].to_numpy(float), "snr": snr.to_numpy(float),
        "trail_length_px": rows["trail_length_px"].to_numpy(float)})


def _refit_partners(upd, fitted, nj, ok, jd, base, light, camera, blur, *, background,
                    gain_e_per_dn, prnu_frac, saturated):
    """``upd`` with the reported trails fitted together with a candidate that was then not
    kept (``ok`` False: a forced blend member whose free fit left for its partner's light,
    a fit that failed) refitted without it: that candidate's light is the catalogue's
    prediction (``predicted_flux`` at ``x_pred_px, y_pred_px``), as for any unfitted
    catalogue star, and the group's kept candidates are held at their fits. The joint fit's
    values for those trails split a light that is not there (a V 4.0 star at SNR 33 with a
    V 6.2 one 4 px along its trail and 1.5 px across: 10 sigma across in the joint fit, the
    pair's fluxes degenerate). Without the predictions (``predicted_flux`` absent) those
    trails keep their blind fits (no row in ``upd``)."""
    grp = fitted["group"].to_numpy()
    cand = fitted.iloc[nj:]
    bad = np.intersect1d(grp[nj:][~ok], grp[:nj])
    if bad.size == 0:
        return upd
    redo = np.flatnonzero(np.isin(grp[:nj], bad))  # rows of jd (the joint fit's first nj)
    rows = jd.index.to_numpy(int)[redo]  # their rows in the detections, upd's index
    if "predicted_flux" not in cand:
        return upd.drop(index=rows)
    in_bad = np.isin(grp[nj:], bad)
    rej, kept = in_bad & ~ok, in_bad & ok
    extra = np.zeros(base.shape)
    add_trail_models(extra, camera, blur, cand["x_pred_px"].to_numpy(float)[rej],
                     cand["y_pred_px"].to_numpy(float)[rej],
                     cand["predicted_flux"].to_numpy(float)[rej])
    add_trail_models(extra, camera, blur, cand["x_px"].to_numpy(float)[kept],
                     cand["y_px"].to_numpy(float)[kept], cand["flux"].to_numpy(float)[kept])
    var3 = model_variance(background, light + extra, gain_e_per_dn, prnu_frac, saturated)
    tf = fit_trails(base - extra, camera, blur, _fit_starts(jd.iloc[redo]),
                    background=background, omega_sigma_rad_s=0.0,
                    gain_e_per_dn=gain_e_per_dn, prnu_frac=prnu_frac, refine_rate=False,
                    prune_snr=None, residual_snr=None, saturated=None,
                    width_test=False, width_scores=False, pixel_variance=var3)
    new = tf.detections.copy()
    new.index = rows
    return pd.concat([upd.drop(index=rows), new]).sort_index()

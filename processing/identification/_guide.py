"""Catalogue-guided recovery and confirmation of a trail fit's stars after identification:
:func:`recover_stars`.

STATUS: usable

A lost-in-space detector has to test every position of the frame, and its threshold u (the
trail detector's: :data:`~starbench.processing.detection._trail_detect.FALSE_ALARMS_PER_FRAME`
false alarms over the frame's ~10^6 pixels) finds a star of noiseless SNR s with probability
Phi(s - u): half of those at s = u are lost. Once the frame is identified, the attitude and
the trail fit's rate predict where each star of a deeper guide catalogue lies, to 0.02 px or
better on the star1000 (10 deg/s frames, against the truth), and a star there is one test,
not 10^6. This step

1. projects the guide catalogue's stars (ICRS directions, V magnitudes) with the
   identified attitude through the camera (its distortion included) to their mid-exposure
   positions, and their trails with the fit's rate;
2. leaves out those the fit already reports: one star a reported trail, brightest first,
   each taking the nearest trail not yet taken within :data:`FOUND_RADIUS_PX`, or
   :data:`FOUND_SIGMAS` of its fitted covariance, or on the star's track within half its
   length (:func:`_explained`); a star whose trails brighter ones took is in a blend and,
   predicted at the blind threshold u or above, is fitted whatever its test says (step 5;
   a fainter one's light is better taken out at its predicted flux than fitted free beside
   a bright trail). Candidates within :data:`MERGE_PX` of a brighter
   one are not tested (one source to the optics; their light is still modelled);
3. keeps the candidates whose predicted SNR (the identified stars' median flux per
   10^(-0.4 V), the background rms, the trail length) reaches :data:`MIN_PREDICTED_SNR`, and
   tests each with the forced matched filter of
   :func:`~starbench.processing.centroids._trail_recover.guided_trails` at the threshold
   that :data:`GUIDE_FALSE_ALARMS_PER_FRAME` implies over that many tests:
   ``u_g = Phi^-1(1 - r / n)`` (one-sided: each statistic is N(0, 1) without a star);
4. with a guide catalogue complete to ``guide_depth_mag``, drops a reported trail that no
   guide star explains (none within :data:`EXPLAIN_PX` across its track and half its
   length along it) when its fitted F / sigma is below ``u +``
   :data:`CONFIRM_MARGIN_SIGMA`, provided no star fainter than the catalogue could reach the
   detector's threshold on this frame (the predicted SNR at ``guide_depth_mag`` on the
   frame's shortest trail at least :data:`DEPTH_MARGIN_SIGMA` below u). Such a trail is
   noise or a sensor defect: the sky holds no star there that the sensor could see. A
   brighter unexplained source (a planet, a satellite) is kept;
5. fits the candidates at ``u_g`` and reports them (``recovered`` True, ``tyc_id``,
   ``v_mag``), together with the reported trails that overlap them and those whose matched
   filter sees the light of the unreported catalogue stars (predicted at the zero point's
   flux, from :data:`NEIGHBOUR_MIN_SNR`) at
   :data:`~starbench.processing.centroids._trail_recover.NEIGHBOUR_REFIT_SIGMA` or more,
   that light taken out of the frame: the overlapping ones take the joint fit's position
   and flux, the others a Gauss-Newton step from their own fit (module
   :mod:`~starbench.processing.centroids._trail_recover`).

On the star1000 (40-930 tests a frame at r = 0.05, the frame's rate and sky) the guided
threshold is u_g = 3.0-3.9 against the blind u of 4.7-5.3. Rolling-shutter frames (each
star's own window) and mirrored solutions are returned unchanged (``info['recover']`` says
why).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pandas as pd
from scipy.special import ndtri

__all__ = ["CONFIRM_MARGIN_SIGMA", "DEPTH_MARGIN_SIGMA", "FOUND_RADIUS_PX", "FOUND_SIGMAS",
           "GUIDE_COLUMNS", "GUIDE_FALSE_ALARMS_PER_FRAME", "MERGE_PX", "MIN_PREDICTED_SNR",
           "recover_stars"]

#: the columns :func:`recover_stars` reads of its guide catalogue
GUIDE_COLUMNS = ("ra_deg", "dec_deg", "v_mag", "tyc_id")
#: false alarms a frame the guided tests may add (their threshold, module notes)
GUIDE_FALSE_ALARMS_PER_FRAME = 0.05
#: candidates predicted (catalogue V, the frame's zero point) below this SNR are not tested
#: (their light joins the neighbours' at the predicted flux): a star's flux per 10^(-0.4 V)
#: scatters by its colour (B - V) by ~x1.5 about the median, and every oracle-detectable
#: star among those tested on 15-20 frames at 2 and 10 deg/s about z, 10 about x and 20
#: about y was predicted at >= 3.06 (>= 0.58 of the blind threshold); from 2, the tests
#: of 2-3 fitted 23-30 % more trails a frame, each a star of SNR ~3
MIN_PREDICTED_SNR = 3.0
#: a candidate is the star of a reported trail within this of its position (px; the
#: scorer's blend radius: the optical PSF's 2 sigma on the star1000) ...
FOUND_RADIUS_PX = 2.0
#: ... or within this many sigma of the trail's fitted position covariance
FOUND_SIGMAS = 3.0
#: candidates closer than this (px) at mid-exposure are one source: the brightest is tested
MERGE_PX = 2.0
#: an unexplained trail is kept when its F / sigma reaches u + this (module notes, step 5)
CONFIRM_MARGIN_SIGMA = 3.0
#: the guide catalogue confirms (step 5) only when a static star at its depth would reach at
#: most u - this on the frame
DEPTH_MARGIN_SIGMA = 2.0
#: the unreported catalogue stars predicted below this SNR are left out of that light (a
#: neighbour's pull on a trail scales with its flux; the catalogue holds ~10^3 fainter stars
#: a frame, each a model to draw)
NEIGHBOUR_MIN_SNR = 0.3
#: a reported trail is explained by a guide star within this across its track (px) and
#: within max(this, half its trail) along it
EXPLAIN_PX = 3.0


def _guide_vectors(guide: pd.DataFrame) -> np.ndarray:
    ra = np.radians(guide["ra_deg"].to_numpy(float))
    dec = np.radians(guide["dec_deg"].to_numpy(float))
    return np.column_stack([np.cos(dec) * np.cos(ra), np.cos(dec) * np.sin(ra), np.sin(dec)])


def _tracks(camera, blur, x, y):
    """(x0, y0, x1, y1): the exposure's start and end of the trails through (x, y) at
    mid-exposure (the camera's projection, the blur's rate)."""
    from ..centroids._trail_fit import trail_track

    T = float(blur.exposure_s)
    xs, ys = trail_track(camera, x, y, 0.5 * T, np.asarray(blur.omega_rad_s, float),
                         np.array([0.0, T]))
    return xs[:, 0], ys[:, 0], xs[:, 1], ys[:, 1]


def _on_track(px, py, d, half_len, qx, qy, across_px, along_px) -> list:
    """For each point p (with its track's direction ``d`` and half-length): the indices of
    the points q within ``across_px`` across its track and max(``along_px``, half-length)
    along it (ascending)."""
    from scipy.spatial import cKDTree

    n = len(px)
    if len(qx) == 0 or n == 0:
        return [np.zeros(0, int) for _ in range(n)]
    half_len = np.asarray(half_len, float)
    lim = np.maximum(along_px, half_len)
    # every (p, q) pair within the largest reach at once, then each p's own gate
    pairs = cKDTree(np.column_stack([px, py])).sparse_distance_matrix(
        cKDTree(np.column_stack([qx, qy])), float(np.hypot(lim.max(), across_px)),
        output_type="ndarray")
    i, j = pairs["i"].astype(int), pairs["j"].astype(int)
    ex, ey = qx[j] - px[i], qy[j] - py[i]
    al = np.abs(ex * d[i, 0] + ey * d[i, 1])
    ac = np.abs(-ex * d[i, 1] + ey * d[i, 0])
    keep = (ac <= across_px) & (al <= lim[i])
    i, j = i[keep], j[keep]
    order = np.lexsort((j, i))
    i, j = i[order], j[order]
    return np.split(j, np.searchsorted(i, np.arange(1, n)))


def _gate_hits(px, py, d, half_len, qx, qy, across_px, along_px):
    """For each point p: whether any q lies on its track (:func:`_on_track`)."""
    return np.array([k.size > 0 for k in _on_track(px, py, d, half_len, qx, qy, across_px,
                                                    along_px)], bool)


def _near(gx, gy, det: pd.DataFrame) -> list:
    """Per reported trail: the guide stars within :data:`FOUND_RADIUS_PX` of its position or
    :data:`FOUND_SIGMAS` of its fitted covariance (its error along a faint long trail
    reaches several px)."""
    from scipy.spatial import cKDTree

    if len(det) == 0 or len(gx) == 0:
        return [np.zeros(0, int) for _ in range(len(det))]
    xy = det[["x_px", "y_px"]].to_numpy(float)
    c = (det[["cov_xx", "cov_xy", "cov_yy"]].to_numpy(float) if "cov_xx" in det
         else np.zeros((len(det), 3)))
    c = np.nan_to_num(c, nan=0.0)
    reach = np.maximum(FOUND_RADIUS_PX, FOUND_SIGMAS * np.sqrt(np.maximum(c[:, 0], c[:, 2])))
    tree = cKDTree(np.column_stack([gx, gy]))
    out = []
    for j, lst in enumerate(tree.query_ball_point(xy, reach)):
        lst = np.asarray(sorted(lst), int)
        ex, ey = gx[lst] - xy[j, 0], gy[lst] - xy[j, 1]
        a, b, e = c[j]
        dt = a * e - b * b
        near = np.hypot(ex, ey) <= FOUND_RADIUS_PX
        if dt > 0:
            near |= (e * ex * ex - 2 * b * ex * ey + a * ey * ey) / dt <= FOUND_SIGMAS ** 2
        out.append(lst[near])
    return out


def _explained(gx, gy, d, half, vmag, det: pd.DataFrame):
    """(found, blend) per guide star. A guide star and a reported trail go together when the
    trail is near the star (:func:`_near`) or on its track (within :data:`FOUND_RADIUS_PX`
    across and half its length along: a blind fit of a trail the frame's edge cuts can sit
    tens of px along from its star). One star a trail, brightest star first, each taking the
    nearest trail not yet taken: that star is found. A star whose trails were all taken by
    brighter ones is in a blend: the blind fit took its light with theirs (two stars 4.6 px
    apart at 1 deg/s were reported as one trail, between them)."""
    found = np.zeros(len(gx), bool)
    blend = np.zeros(len(gx), bool)
    if len(det) == 0 or len(gx) == 0:
        return found, blend
    qx, qy = det["x_px"].to_numpy(float), det["y_px"].to_numpy(float)
    trails = [set(on.tolist()) for on in _on_track(gx, gy, d, half, qx, qy, FOUND_RADIUS_PX,
                                                    FOUND_RADIUS_PX)]
    for j, nr in enumerate(_near(gx, gy, det)):
        for i in nr:
            trails[i].add(j)
    taken = np.zeros(len(det), bool)
    for i in np.argsort(vmag, kind="stable"):
        if not trails[i]:
            continue
        free = [j for j in trails[i] if not taken[j]]
        if not free:
            blend[i] = True
            continue
        j = min(free, key=lambda t: (math.hypot(qx[t] - gx[i], qy[t] - gy[i]), t))
        taken[j] = True
        found[i] = True
    return found, blend


def _merged(gx, gy, vmag) -> np.ndarray:
    """Per guide star: within :data:`MERGE_PX` of a brighter one not itself merged (one
    source to the optics: the brightest is tested), taken brightest first."""
    from scipy.spatial import cKDTree

    merged = np.zeros(len(gx), bool)
    if len(gx) < 2:
        return merged
    pairs = cKDTree(np.column_stack([gx, gy])).query_pairs(MERGE_PX, output_type="ndarray")
    if len(pairs) == 0:
        return merged
    near: dict[int, list[int]] = {}
    for a, b in pairs:
        near.setdefault(int(a), []).append(int(b))
        near.setdefault(int(b), []).append(int(a))
    for i in sorted(near, key=lambda k: (vmag[k], k)):  # argsort's stable order
        if merged[i]:
            continue
        for j in near[i]:
            if vmag[j] >= vmag[i]:
                merged[j] = True
    return merged


def _apply_joint(det, upd, state):
    """(det, n): the reported trails refitted with an overlapping recovered one, or stepped
    (Gauss-Newton) with the unreported neighbours' light taken out, take that position and
    flux; a refit's covariance too when the rate was known (with a gyro's rate the first
    fit's, which marginalised the rate, is kept; a step gives none)."""
    if len(upd) == 0:
        return det, 0
    upd = upd[upd["fit_ok"].to_numpy(bool)]
    rows = upd.index.to_numpy(int)
    cols = ["x_px", "y_px", "x", "y", "x_mid_px", "y_mid_px", "x_start_px", "y_start_px",
            "flux", "background"]
    if not float(state.get("omega_sigma_rad_s", 0.0)) > 0:
        cols += ["cov_xx", "cov_xy", "cov_yy", "cov_start_xx", "cov_start_xy",
                 "cov_start_yy", "sigma_px", "fit_snr"]
    new = {}
    for c in cols:  # a Gauss-Newton row holds no covariance: its own is kept (NaN there)
        if c in det and c in upd:
            v = det[c].to_numpy(float).copy()
            u = upd[c].to_numpy(float)
            has = np.isfinite(u)
            v[rows[has]] = u[has]
            new[c] = v
    return det.assign(**new), int(rows.size)


def _directions(x0, y0, x1, y1):
    d = np.column_stack([x1 - x0, y1 - y0])
    n = np.hypot(d[:, 0], d[:, 1])
    d = np.where(n[:, None] > 1e-9, d / np.maximum(n, 1e-300)[:, None], [1.0, 0.0])
    return d, 0.5 * n


def recover_stars(result, camera, identification, guide: pd.DataFrame, *,
                  guide_depth_mag: float | None = None,
                  false_alarms_per_frame: float = GUIDE_FALSE_ALARMS_PER_FRAME,
                  confirm: bool = True, refit_neighbours: bool = True):
    """The trail fit's stars after identification: the guide catalogue's stars it missed,
    recovered by a forced test at their predicted trails, and (with a complete catalogue) the
    faint trails no star explains dropped (module notes).

    Parameters
    ----------
    result : ProcessResult
        :func:`~starbench.processing.process` with ``method="trail_fit"``.
    camera : starbench.scenes.Camera
        The camera the frame was processed with.
    identification : Identification
        The frame's solved identification (:func:`~starbench.processing.identify`): its
        ``matrix`` (sensor from ICRS, at the centroids' instant: mid-exposure),
        ``focal_length_px``, ``detection_index`` and ``tyc_id``.
    guide : pandas.DataFrame
        The guide catalogue around the field: ``ra_deg``, ``dec_deg`` (ICRS, at the
        frame's epoch), ``v_mag``, ``tyc_id`` (``StarIndex.query``).
    guide_depth_mag : float, optional
        The magnitude to which ``guide`` is complete (V); None: no trail is dropped.
    false_alarms_per_frame : float
        The guided tests' false-alarm budget (> 0, a frame).
    confirm : bool
        Drop the unexplained faint trails (step 4) when the depth allows.
    refit_neighbours : bool
        Take the unreported catalogue stars' light out and step the reported trails it
        reaches (step 5); False: only the trails overlapping a recovered one are refitted.

    Returns
    -------
    ProcessResult
        ``result`` with the recovered rows appended (``recovered`` True; the blind rows
        False) and the unexplained ones dropped; ``info['recover']``: the counts
        (``n_candidates``, ``n_tested``, ``threshold_sigma``, ``n_recovered``, ``n_refit``,
        ``n_unexplained_dropped``, ``zero_point_dn``, ``confirmed``, ``depth_snr``) or why
        it did not run (``skipped``).

    Raises
    ------
    ValueError
        A method other than ``trail_fit``, ``false_alarms_per_frame`` not > 0, a guide
        without :data:`GUIDE_COLUMNS`, or a non-finite ``guide_depth_mag``.
    """
    from ..centroids._trail_recover import guided_trails

    if result.method != "trail_fit":
        msg = f"recover_stars needs a method='trail_fit' result, got method={result.method!r}"
        raise ValueError(msg)
    r = float(false_alarms_per_frame)
    if not (math.isfinite(r) and r > 0):
        msg = f"false_alarms_per_frame must be finite and > 0 (a frame), got {r!r}"
        raise ValueError(msg)
    missing = [c for c in GUIDE_COLUMNS if c not in guide]
    if missing:
        msg = (f"guide must have the columns {list(GUIDE_COLUMNS)} (ICRS degrees at the "
               f"frame's epoch, V mag, Tycho id), got it without {missing}")
        raise ValueError(msg)
    if guide_depth_mag is not None and not math.isfinite(float(guide_depth_mag)):
        msg = f"guide_depth_mag must be a finite V magnitude or None, got {guide_depth_mag!r}"
        raise ValueError(msg)
    det = result.detections.reset_index(drop=True).copy()
    det["recovered"] = False
    info = dict(result.info or {})
    state = result.fit_state
    idn = identification

    def done(why, out=det, **kw):
        info["recover"] = {"skipped": why, **kw} if why else kw
        return dataclasses.replace(result, detections=out, info=info)

    if state is None:
        return done("no trail fit state (no star found)")
    if idn is None or idn.status != "solved" or idn.matrix is None:
        return done("not identified")
    if idn.parity != 1:
        return done("mirrored solution")
    blur = state["blur"]
    if blur.line_time_s > 0:
        return done("rolling shutter")
    cam = dataclasses.replace(camera, focal_length_px=float(idn.focal_length_px))
    h, w = result.image.shape
    b = _guide_vectors(guide) @ np.asarray(idn.matrix, float).T
    gx, gy = cam.project(b)
    inside = (np.isfinite(gx) & np.isfinite(gy) & (gx >= -0.5) & (gx <= w - 0.5)
              & (gy >= -0.5) & (gy <= h - 0.5))
    gx, gy = gx[inside], gy[inside]
    vmag = guide["v_mag"].to_numpy(float)[inside]
    g_tyc = guide["tyc_id"].to_numpy(dtype=object)[inside]
    # the frame's zero point: the identified stars' fitted flux per 10^(-0.4 V)
    ids: dict[str, int] = {}
    for i, t in enumerate(g_tyc):
        ids.setdefault(str(t), i)
    k = np.asarray(idn.detection_index, int)
    tyc = np.asarray(idn.tyc_id).astype(str)
    have = np.array([t in ids for t in tyc], bool)
    f_id = det["flux"].to_numpy(float)[k[have]]
    v_id = vmag[np.array([ids[t] for t in tyc[have]], int)]
    good = np.isfinite(f_id) & (f_id > 0) & np.isfinite(v_id)
    if good.sum() < 3:
        return done("fewer than 3 identified stars with a flux and a magnitude")
    zp = float(np.median(f_id[good] * 10.0 ** (0.4 * v_id[good])))
    x0, y0, x1, y1 = _tracks(cam, blur, gx, gy)
    d, half = _directions(x0, y0, x1, y1)
    psf = float(cam.psf_sigma_px)
    # the frame's pixel noise: the background mesh's median rms (its cells', before any
    # hot pixel is set aside)
    rms = float(state["background"].global_rms)
    if not (math.isfinite(rms) and rms > 0):
        r_map = np.asarray(state["background"].rms)[::4, ::4]
        rms = float(np.median(r_map[r_map < 1e5]))
    # a static Gaussian's sum g^2 = 1 / (4 pi sigma^2), a long trail's ~1 / (2 sqrt(pi)
    # sigma L): the predicted SNR F sqrt(sum g^2) / rms, both ends joined
    norm = 1.0 / np.sqrt(2.0 * math.sqrt(math.pi) * psf * (2.0 * half + 2.0 * math.sqrt(
        math.pi) * psf))
    s_pred = zp * 10.0 ** (-0.4 * vmag) * norm / rms
    dx, dy = det["x_px"].to_numpy(float), det["y_px"].to_numpy(float)
    fin = np.isfinite(dx) & np.isfinite(dy)
    found, blend = _explained(gx, gy, d, half, vmag, det[fin])
    merged = _merged(gx, gy, vmag)
    test = (~found) & (~merged) & (s_pred >= MIN_PREDICTED_SNR)
    n_test = int(test.sum())
    u = float(state["threshold_sigma"])
    counts = {"n_candidates": int(len(gx)), "n_tested": n_test, "zero_point_dn": zp,
              "threshold_sigma": float("nan"), "n_recovered": 0, "n_refit": 0,
              "n_unexplained_dropped": 0, "confirmed": False}
    # step 4: the faint trails no guide star explains
    # the brightest a star at the depth can be on this frame: its shortest trail's
    best_norm = float(norm.max()) if len(norm) else 1.0 / (2.0 * math.sqrt(math.pi) * psf)
    depth_snr = (zp * 10.0 ** (-0.4 * float(guide_depth_mag)) * best_norm / rms
                 if guide_depth_mag is not None else np.inf)
    counts["depth_snr"] = float(depth_snr)
    if confirm and depth_snr <= u - DEPTH_MARGIN_SIGMA and len(det):
        counts["confirmed"] = True
        explained = np.zeros(len(det), bool)
        if fin.any():
            ex0, ey0, ex1, ey1 = _tracks(cam, blur, dx[fin], dy[fin])
            dd, dh = _directions(ex0, ey0, ex1, ey1)
            explained[fin] = _gate_hits(dx[fin], dy[fin], dd, dh, gx, gy, EXPLAIN_PX,
                                        EXPLAIN_PX)
        fs = det["fit_snr"].to_numpy(float) if "fit_snr" in det else det["snr"].to_numpy(
            float)
        drop = fin & ~explained & (np.nan_to_num(fs, nan=-np.inf) < u + CONFIRM_MARGIN_SIGMA)
        counts["n_unexplained_dropped"] = int(drop.sum())
        det = det[~drop].reset_index(drop=True)
    # step 5: the candidates at u_g fitted, with the reported trails they overlap and
    # those the unreported catalogue stars' light (at the zero point's flux) reaches
    flux_pred = zp * 10.0 ** (-0.4 * vmag)
    u_g = float(-ndtri(r / n_test)) if n_test else np.inf
    counts["threshold_sigma"] = u_g if n_test else float("nan")
    cand = pd.DataFrame({"x_mid_px": gx[test], "y_mid_px": gy[test],
                         "tyc_id": g_tyc[test], "v_mag": vmag[test],
                         "predicted_snr": s_pred[test], "predicted_flux": flux_pred[test],
                         "forced": blend[test] & (s_pred[test] >= u)})
    # the merged stars' light is real light too (beside a brighter star, found or tested)
    nb = ~found & ~test & (s_pred >= NEIGHBOUR_MIN_SNR)
    if not refit_neighbours:  # no neighbours' light: the candidates' own left out too
        nb[:] = False
        cand = cand.drop(columns="predicted_flux")
    rec = pd.DataFrame()
    if len(det) and (n_test or nb.any()):
        rec, _, upd = guided_trails(
            result.image, cam, blur, det, cand, background=state["background"],
            threshold_sigma=u_g, gain_e_per_dn=state["gain_e_per_dn"],
            prnu_frac=state["prnu_frac"], saturated=state["saturated"],
            neighbours=pd.DataFrame({"x_px": gx[nb], "y_px": gy[nb], "flux": flux_pred[nb]}))
        counts["n_recovered"] = int(len(rec))
        det, counts["n_refit"] = _apply_joint(det, upd, state)
    if len(rec):
        rec["recovered"] = True
        rec["group"] = -1
        det = pd.concat([det, rec[[c for c in rec.columns if c in det.columns or c in (
            "tyc_id", "v_mag", "guided_z", "predicted_snr")]]], ignore_index=True)
    return done(None, det, **counts)

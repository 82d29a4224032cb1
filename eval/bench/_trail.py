"""``starbench bench trail``: one blurred frame from pixels to attitude with the trail fit.

The frames are the dataset recipe's (``--attitudes random --seed 0`` frame 0 of ``star1000``,
physical noise) at each rate about each axis. Per frame, medians over ``repeats`` calls after
one untimed warm-up (compiled kernels, FFT plans, the pattern database):

- ``detect_ms``: ``process(method="trail_matched")`` (calibration, background, the
  matched-filter detector);
- ``trail_fit_ms``: ``process(method="trail_fit")`` (the same plus the fit, its residual-trail
  search left to the recovery as ``eval limit`` runs it: ``ProcessOptions.residual_trails``),
  and ``fit_ms`` its ``timings_ms['fit']``;
- ``identify_ms``: lost-in-space identification of the fitted positions and the attitude
  refined with their covariances (what ``eval identify`` runs for ``trail_fit``, without
  the scoring);
- ``recover_ms``: the catalogue-guided recovery after identification (the guide stars'
  query about the identified boresight, their forced tests and fits, the confirmation:
  :func:`starbench.eval._identify.recover_result`, what ``eval limit`` scores ``trail_fit``
  after), ``n_recovered`` its count, and ``total_with_recover_ms`` = ``total_ms +
  recover_ms`` with ``total_with_recover_over_fft``;
- ``total_ms`` = ``trail_fit_ms + identify_ms``; ``fft_ms``: one FFT correlation of the frame
  (``scipy.fft.rfft2`` of the 1024^2 float32 frame, times a fixed spectrum, ``irfft2``),
  timed interleaved with the rest so that a slow moment of the machine hits both, and
  ``total_over_fft`` their ratio (the number to compare across machines).

The process is pinned to one CPU core first (``os.sched_setaffinity``, where the platform has
it: every thread of numpy's BLAS and scipy then shares that core), so the figures are
single-core ones; ``cores`` says whether the pinning took. The issue's targets (issue 27:
<= 150 ms at 10 deg/s, <= 200 ms at 20 deg/s, detection included) are in ``target_ms``.
"""

from __future__ import annotations

import os
import statistics
import time

import numpy as np

__all__ = ["TARGET_MS", "bench_trail"]

#: issue 27's targets for detection + trail_fit + identification + attitude (ms, 1 core)
TARGET_MS = {10.0: 150.0, 20.0: 200.0}


def _pin_one_core() -> int | None:
    """Pin this process to one of its CPUs; the number of CPUs it may use after (None where
    the platform cannot say)."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    cpus = sorted(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpus[-1]})
    return len(os.sched_getaffinity(0))


def bench_trail(*, omegas=(10.0, 20.0), axes=("x", "z"), repeats: int = 5,
                pin: bool = True) -> dict:
    """The figures of the module notes, one point per rate x axis.

    Parameters
    ----------
    omegas : sequence of float
        Rotation rates, deg/s.
    axes : sequence of str
        Rotation axes.
    repeats : int
        Timed calls per figure (>= 1; medians).
    pin : bool
        Pin the process to one CPU first.

    Returns
    -------
    dict
        ``points`` (per rate x axis: ``detect_ms``, ``trail_fit_ms``, ``fit_ms``,
        ``identify_ms``, ``total_ms``, ``recover_ms``, ``total_with_recover_ms``,
        ``fft_ms``, their ratios to the FFT floor, counts,
        ``identified`` and ``target_ms``), ``repeats``, ``cores`` and ``frame_px``.

    Raises
    ------
    ValueError
        ``repeats`` < 1.
    """
    import scipy.fft as sfft

    from starbench.catalog import star_index_for
    from starbench.eval._frame import make_frame
    from starbench.eval._identify import (
        cov_px,
        covariance_attitude,
        db_for_scene,
        id_options,
        random_pointing,
        recover_result,
    )
    from starbench.eval._limit import RESIDUAL_TRAILS
    from starbench.processing import ProcessOptions, identify, process
    from starbench.scenes import load_scene
    from starbench.sim import calibration_for

    if int(repeats) < 1:
        msg = f"--repeats must be >= 1 (calls per figure), got {repeats}"
        raise ValueError(msg)
    cores = _pin_one_core() if pin else None
    ra, dec, roll = random_pointing(0, 0)
    base = load_scene("star1000").replace(ra_deg=ra, dec_deg=dec, roll_deg=roll)
    db = db_for_scene(base)
    index = star_index_for(None)
    points = []
    for w in omegas:
        for a in axes:
            sc = base.replace(omega_deg_s=float(w), axis=a)
            draw = make_frame(sc, (0, 0, 0))
            noisy, cam, rate, noise = draw.noisy_dn, sc.camera, sc.rate, calibration_for(sc)
            s = sc.sensor
            # as eval limit runs it: the residual-trail search left to the recovery
            opts = ProcessOptions(gain_e_per_dn=float(sc.gain_e_per_dn),
                                  residual_trails=RESIDUAL_TRAILS)
            frame32 = np.asarray(noisy, np.float32)
            spec = sfft.rfft2(np.roll(np.eye(1, frame32.size, 0).reshape(frame32.shape), 3))

            def fft_corr(x=frame32, k=spec):
                return sfft.irfft2(sfft.rfft2(x) * k, s=x.shape)

            def detect(noisy=noisy, cam=cam, rate=rate, noise=noise):
                return process(noisy, cam, rate, method="trail_matched", noise=noise)

            def fit(noisy=noisy, cam=cam, rate=rate, noise=noise, opts=opts):
                return process(noisy, cam, rate, method="trail_fit", noise=noise,
                               options=opts)

            def ident(res, s=s):
                det = res.detections.reset_index(drop=True)
                xy = det[["x_px", "y_px"]].to_numpy(float)
                idn = identify(xy, det["flux"].to_numpy(float), db, width_px=s.width_px,
                               height_px=s.height_px, focal_length_px=s.focal_length_px,
                               sigma_px=det["sigma_px"].to_numpy(float),
                               cov_px=cov_px(det, "trail_fit"), **id_options("trail_fit"))
                if idn.status == "solved":
                    idn = covariance_attitude(idn, det, xy, db, s.width_px, s.height_px)
                return idn

            res = fit()  # warm-up: kernels, plans, caches
            recover_result(sc, res, ident(res), index)
            detect()
            fft_corr()
            t = {"fft": [], "detect": [], "trail_fit": [], "fit": [], "identify": [],
                 "recover": []}
            rec = res
            idn = None
            for _ in range(int(repeats)):
                for name, fn in (("fft", fft_corr), ("detect", detect), ("trail_fit", fit)):
                    t0 = time.perf_counter()
                    out = fn()
                    t[name].append(1e3 * (time.perf_counter() - t0))
                    if name == "trail_fit":
                        res = out
                        t["fit"].append(res.timings_ms.get("fit", 0.0))
                t0 = time.perf_counter()
                idn = ident(res)
                t["identify"].append(1e3 * (time.perf_counter() - t0))
                t0 = time.perf_counter()
                rec = recover_result(sc, res, idn, index)
                t["recover"].append(1e3 * (time.perf_counter() - t0))
            med = {k: statistics.median(v) for k, v in t.items()}
            total = med["trail_fit"] + med["identify"]
            with_rec = total + med["recover"]
            points.append({
                "omega_deg_s": float(w), "axis": a,
                "detect_ms": round(med["detect"], 2), "trail_fit_ms": round(med["trail_fit"], 2),
                "fit_ms": round(med["fit"], 2), "identify_ms": round(med["identify"], 2),
                "total_ms": round(total, 2), "fft_ms": round(med["fft"], 3),
                "total_over_fft": round(total / med["fft"], 2),
                "fit_over_fft": round(med["fit"] / med["fft"], 2),
                "recover_ms": round(med["recover"], 2),
                "total_with_recover_ms": round(with_rec, 2),
                "total_with_recover_over_fft": round(with_rec / med["fft"], 2),
                "n_recovered": int((rec.info or {}).get("recover", {}).get("n_recovered", 0)),
                "n_detections": int(len(res.detections)),
                "n_pruned": int(res.info.get("n_pruned", 0)),
                "identified": bool(idn is not None and idn.status == "solved"),
                "target_ms": TARGET_MS.get(float(w))})
    return {"points": points, "repeats": int(repeats), "cores": cores,
            "frame_px": [int(base.sensor.width_px), int(base.sensor.height_px)]}

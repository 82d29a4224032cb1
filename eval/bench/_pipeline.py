"""``starbench bench pipeline``: per-stage median times for one full frame."""

from __future__ import annotations

import numpy as np

from starbench.eval.bench._timing import median_ms
from starbench.scenes import load_scene
from starbench.sim import apply_noise, field_stars, render

__all__ = ["bench_pipeline"]


_median_ms = median_ms


def bench_pipeline(*, scene: str = "star1000", omega_deg_s: float = 10.0, axis: str = "z",
                   repeats: int = 5, seed: int = 0) -> dict:
    """Render, noise, dark calibration (physical mode; the master dark is built before the
    timing, once per sensor), denoise (adaptthr), detect + centroid, restore (wiener with the
    local motion PSF, including its own detection in the restored windows), and score, each
    timed on the same full frame of the default scene.

    The stages are what one frame costs in ``starbench eval run``; a frame takes either the
    denoising or the restoration branch, but both are timed and counted in the total.

    Parameters
    ----------
    scene : str
        Shipped scene name.
    omega_deg_s : float
        Rotation rate, deg/s.
    axis : str
        Rotation axis (``x``, ``y``, ``z`` or a vector, as ``load_scene`` takes it).
    repeats : int
        Timed calls per stage (medians).
    seed : int
        Seed of the frame's noise.

    Returns
    -------
    dict
        ``stages_ms`` (median ms per stage), ``total_ms``, ``omega_deg_s``, ``axis``,
        ``stars`` (rendered), ``repeats`` and ``process_timings_ms`` (``process``'s own
        split, wiener and none).
    """
    from starbench.eval._score import clean_dn, score
    from starbench.processing import calibrate, denoise, prepare_frame, process
    from starbench.sim import calibration_for, master_dark

    sc = load_scene(scene, omega_deg_s=omega_deg_s, axis=axis)
    stars = field_stars(sc)
    rng = np.random.default_rng(seed)
    t_render, frame = _median_ms(lambda: render(sc, stars), repeats)
    t_noise, noisy = _median_ms(lambda: apply_noise(frame.clean_e, sc, rng), repeats)
    t_cal, cal = 0.0, noisy
    if sc.noise.mode == "physical":
        dark = master_dark(sc)
        t_cal, cal = _median_ms(lambda: calibrate(noisy, dark=dark,
                                                  pedestal_dn=sc.sensor.bias_dn), repeats)
    t_denoise, _ = _median_ms(lambda: denoise(cal, "adaptthr"), repeats)
    # The frame's shared steps (calibration, background, the plain detection pass: what 'none'
    # detects and the restore branch's second candidate pass) once; then 'none' only
    # centroids, and the restore branch adds the candidate pass, the window restoration and
    # the detection inside the windows.
    noise = calibration_for(sc)
    cam, rate = sc.camera, sc.rate
    t_prep, prep = _median_ms(lambda: prepare_frame(noisy, noise=noise), repeats)
    t_none, blurred = _median_ms(lambda: process(noisy, cam, rate, method="none",
                                                 prepared=prep), repeats)
    t_wiener, restored = _median_ms(lambda: process(noisy, cam, rate, method="wiener",
                                                    prepared=prep), repeats)
    t_detect = max(t_prep - t_cal, 0.0) + t_none  # calibration is its own stage
    t_restore = t_wiener
    static = render(sc.replace(omega_deg_s=0.0), stars)
    static_dn = clean_dn(static.clean_e, sc)
    t_score, _ = _median_ms(lambda: score(restored, frame, sc, static_dn=static_dn), repeats)
    stages = {"render": t_render, "noise": t_noise, "calibrate": t_cal, "denoise": t_denoise,
              "restore": t_restore, "detect": t_detect, "score": t_score}
    return {"stages_ms": {k: round(v, 3) for k, v in stages.items()},
            "total_ms": round(sum(stages.values()), 3), "omega_deg_s": omega_deg_s,
            "axis": axis, "stars": int(len(frame.labels)), "repeats": repeats,
            "process_timings_ms": {"wiener": restored.timings_ms, "none": blurred.timings_ms}}

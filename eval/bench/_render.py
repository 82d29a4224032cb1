"""``starbench bench render``: the analytic renderer and the noise model, against a plain
numpy reference timed in the same run."""

from __future__ import annotations

import math

import numpy as np

from starbench.eval.bench._timing import median_ms
from starbench.scenes import load_scene
from starbench.sim import apply_noise, camera_for, field_stars, render, track_px

__all__ = ["BENCH_LENS_RAYS_PER_STAR", "BENCH_LENS_REPLICAS", "bench_render", "reference_splat"]

#: rays per star per replica of the lens bench, twice the renderer's default 2^15
BENCH_LENS_RAYS_PER_STAR = 2 ** 16
#: replicas of the lens bench, each its own scramble: at 8 (the renderer's default) the
#: per-star centroid MC error at 10 deg/s was 0.0030 px rms with its largest star at 0.00503
#: px, over the 0.005 px target; the error falls as 1/sqrt(replicas), so 12 leave ~20 % margin
BENCH_LENS_REPLICAS = 12


def _median_ms(fn, repeats: int) -> float:
    """Median wall time in ms (see :func:`starbench.eval.bench._timing.median_ms`)."""
    return median_ms(fn, repeats)[0]


def _result(render_ms, static_ms, noise_ms, ref_ms, base, stars, frame, omega_deg_s, axis,
            repeats) -> dict:
    """The ``--json`` object shared by both renderers."""
    return {
        "render_ms": round(render_ms, 3),
        "static_render_ms": round(static_ms, 3),
        "noise_ms": round(noise_ms, 3),
        "noise_mode": base.noise.mode,
        "reference_ms": round(ref_ms, 3),
        "ratio": round(render_ms / ref_ms, 4),
        "stars": int(len(stars)),
        "omega_deg_s": omega_deg_s,
        "axis": axis,
        "median_trail_length_px": round(float(frame.labels.trail_length_px.median()), 3),
        "frame_px": [base.sensor.height_px, base.sensor.width_px],
        "repeats": repeats,
    }


def reference_splat(scene, stars, *, step_px: float = 0.5) -> np.ndarray:
    """The plain way: a Gaussian stamp sampled at pixel centres, splatted with numpy once
    per time step along each star's track (same time steps as the renderer).

    Parameters
    ----------
    scene : Scene
        The scene (sensor, attitude, motion).
    stars : DataFrame
        The stars to render (catalogue rows).
    step_px : float
        Largest focal-plane step between time samples, px.

    Returns
    -------
    ndarray, 2-D
        The clean frame, e-.
    """
    from starbench.scenes import sensor_from_icrs

    s = scene.sensor
    cam = camera_for(scene)
    img = np.zeros((s.height_px, s.width_px), dtype=np.float32)
    u = np.stack([np.cos(np.radians(stars.dec_deg)) * np.cos(np.radians(stars.ra_deg)),
                  np.cos(np.radians(stars.dec_deg)) * np.sin(np.radians(stars.ra_deg)),
                  np.sin(np.radians(stars.dec_deg))], axis=-1)
    v0 = u @ sensor_from_icrs(scene.pointing).T
    e = s.electrons_for_mag(stars.v_mag.to_numpy())
    length = math.radians(abs(scene.motion.omega_deg_s)) * s.exposure_s * cam.focal_length_px
    n = max(1, int(math.ceil(length / step_px)))
    t = (np.arange(n) + 0.5) / n * s.exposure_s
    xs, ys = track_px(cam, v0, scene.motion.omega_rad_s, t)
    r = int(math.ceil(5 * s.psf_sigma_px))
    off = np.arange(-r, r + 1)
    for i in range(len(stars)):
        w = e[i] / n
        for x, y in zip(xs[i], ys[i], strict=True):
            jc, ic = int(round(x)), int(round(y))
            if not (r <= jc < s.width_px - r and r <= ic < s.height_px - r):
                continue
            gx = np.exp(-0.5 * ((jc + off - x) / s.psf_sigma_px) ** 2)
            gy = np.exp(-0.5 * ((ic + off - y) / s.psf_sigma_px) ** 2)
            stamp = np.outer(gy, gx)
            img[ic - r:ic + r + 1, jc - r:jc + r + 1] += (w / stamp.sum()) * stamp
    return img


def bench_render(*, scene: str = "star1000", n_stars: int = 100, omega_deg_s: float = 10.0,
                 axis: str = "x", repeats: int = 11, seed: int = 0,
                 renderer: str = "analytic") -> dict:
    """Median times (ms) of the renderer (trailed and static), the noise model and the
    reference, on the scene's field with its ``n_stars`` brightest stars in the frame.

    ``renderer='mitsuba'``: the Mitsuba renderer (warm kernels: the warm-up call compiles or
    loads them); its reference is rendering K whole sub-frames, K = the trailed plan's
    largest number of time samples per star, timed as one whole-frame pass times K.

    Parameters
    ----------
    scene : str
        Shipped scene name.
    n_stars : int
        The brightest stars whose whole trail stays in the frame.
    omega_deg_s : float
        Rotation rate of the trailed frame, deg/s.
    axis : str
        Rotation axis.
    repeats : int
        Timed calls per figure (medians).
    seed : int
        Seed of the noise.
    renderer : {'analytic', 'mitsuba'}
        The renderer timed.

    Returns
    -------
    dict
        ``render_ms``, ``static_render_ms``, ``noise_ms``, ``reference_ms`` (ms), ``ratio``
        (render / reference), ``stars``, ``omega_deg_s``, ``axis`` and the renderer's own
        keys.
    """
    base = load_scene(scene)
    trailed = base.replace(omega_deg_s=omega_deg_s, axis=axis, mag_limit=9.0)
    static = trailed.replace(omega_deg_s=0.0)
    stars = field_stars(static.replace(mag_limit=9.0))
    # The brightest n_stars whose whole trail stays inside the frame.
    frame = render(trailed, stars)
    inside = frame.labels[frame.labels.in_frame_fraction > 0.999]
    stars = stars[stars.tyc_id.isin(inside.tyc_id)].head(n_stars).reset_index(drop=True)
    frame = render(trailed, stars)
    if renderer == "mitsuba" and base.sensor.optics != "psf":
        return _bench_mitsuba_lens(scene, trailed, stars, frame, repeats=repeats, seed=seed,
                                   omega_deg_s=omega_deg_s, axis=axis)
    if renderer == "mitsuba":
        return _bench_mitsuba(base, trailed, static, stars, frame, repeats=repeats, seed=seed,
                              omega_deg_s=omega_deg_s, axis=axis)
    rng = np.random.default_rng(seed)
    render_ms = _median_ms(lambda: render(trailed, stars), repeats)
    static_ms = _median_ms(lambda: render(static, stars), repeats)
    noise_ms = _median_ms(lambda: apply_noise(frame.clean_e, base, rng), repeats)
    if base.sensor.optics != "psf":
        # a traced lens (its PSF atlas): beside the same stars through the scene's psf_kind
        psf = trailed.replace(optics="psf")
        render(psf, stars)
        ref_ms = _median_ms(lambda: render(psf, stars), repeats)
        return {**_result(render_ms, static_ms, noise_ms, ref_ms, base, stars, frame,
                          omega_deg_s, axis, repeats),
                "optics": base.sensor.optics, "reference": f"optics='psf' ({base.sensor.psf_kind}"
                f" PSF), same stars", "atlas": frame.meta.get("optics")}
    ref_ms = _median_ms(lambda: reference_splat(trailed, stars), max(3, repeats // 3))
    return _result(render_ms, static_ms, noise_ms, ref_ms, base, stars, frame,
                   omega_deg_s, axis, repeats)


def _bench_mitsuba(base, trailed, static, stars, frame, *, repeats, seed, omega_deg_s, axis):
    """Mitsuba (warm: the first call compiles or loads the kernels); its reference is the
    analytic renderer on the same stars, timed in the same run."""
    from starbench.sim.mitsuba import render_mitsuba

    rng = np.random.default_rng(seed)
    frame_m = render_mitsuba(trailed, stars)
    static_m = render_mitsuba(static, stars)
    render_ms = _median_ms(lambda: render_mitsuba(trailed, stars), repeats)
    static_ms = _median_ms(lambda: render_mitsuba(static, stars), repeats)
    noise_ms = _median_ms(lambda: apply_noise(frame_m.clean_e, base, rng), repeats)
    ref_ms = _median_ms(lambda: render(trailed, stars), max(3, repeats))
    meta = frame_m.meta["mitsuba"]
    return {
        **_result(render_ms, static_ms, noise_ms, ref_ms, base, stars, frame,
                  omega_deg_s, axis, repeats),
        "renderer": "mitsuba",
        "variant": meta["variant"],
        "integrator": meta["integrator"],
        "reference": "analytic renderer, same stars",
        "particles": meta["particles"],
        "windows": meta["windows"],
        "mc_error_px": meta["mc_error_px"],
        "static_mc_error_px": static_m.meta["mitsuba"]["mc_error_px"],
    }


def _bench_mitsuba_lens(scene_name, trailed, stars, frame, *, repeats, seed, omega_deg_s,
                        axis):
    """A lens scene through Mitsuba's glass (``sim.mitsuba._glass``): the trailed frame
    ``repeats`` times (each ~2-4 min on 2 CPU cores: no static frame, no noise timing) at
    :data:`BENCH_LENS_RAYS_PER_STAR` rays x :data:`BENCH_LENS_REPLICAS` replicas per
    star, after a one-star warm-up that builds the glass scene and compiles the kernels;
    beside it the analytic renderer through the PSF atlas on the same stars (atlas cached by
    the warm-up). ``mc_error_px_*``: the per-star centroid MC error of the frame, the
    standard error of the mean of its replicas (each its own scrambled Sobol points)."""
    import time

    from starbench.sim.mitsuba import render_lens

    render_lens(trailed.replace(omega_deg_s=0.0), stars.head(1), seed=seed)  # warm-up
    times, frame_m = [], None
    for r in range(max(1, repeats)):
        t0 = time.perf_counter()
        frame_m = render_lens(trailed, stars, seed=seed + r,
                              rays_per_star=BENCH_LENS_RAYS_PER_STAR,
                              replicas=BENCH_LENS_REPLICAS)
        times.append(time.perf_counter() - t0)
    mitsuba_s = float(np.median(times))
    render(trailed, stars)
    analytic_s = _median_ms(lambda: render(trailed, stars), max(3, repeats)) / 1e3
    meta = frame_m.meta["mitsuba"]
    mc = meta["mc_error_px"] or {}
    s = trailed.sensor
    return {
        "scene": scene_name, "renderer": "mitsuba", "optics": s.optics,
        "variant": meta["variant"], "integrator": meta["integrator"],
        "mitsuba_s": round(mitsuba_s, 3), "mitsuba_runs_s": [round(t, 3) for t in times],
        "analytic_s": round(analytic_s, 5), "ratio": round(mitsuba_s / analytic_s, 1),
        "reference": "analytic renderer through the PSF atlas, same stars",
        "mc_error_px_rms": mc.get("rms"), "mc_error_px_max": mc.get("max"),
        "mc_error_stars": mc.get("stars"),
        "rays_per_star": meta["rays_per_star"], "replicas": meta["replicas"],
        "rays": meta["rays"], "wavelengths_nm": meta["wavelengths_nm"],
        "stars": int(len(stars)), "omega_deg_s": omega_deg_s, "axis": axis,
        "median_trail_length_px": round(float(frame.labels.trail_length_px.median()), 3),
        "frame_px": [s.height_px, s.width_px], "repeats": max(1, repeats),
    }

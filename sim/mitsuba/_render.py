"""``render_mitsuba``: the Mitsuba 3 renderer behind ``render(..., renderer="mitsuba")``."""

from __future__ import annotations

import logging
import time

import numpy as np
import pandas as pd

from starbench.scenes import Scene

from ..labels._frame_meta import frame_meta
from ..labels._labels import LABEL_COLUMNS, peak_pixels, pixel_sampled_centroid
from ..radiometry._noise_sigma import peak_snr
from ..renderers._analytic import Frame, render_analytic
from ..renderers._field import camera_for, field_stars, psf_model, star_colours
from ..tracks._exact_tracks import distortion_array, rolling_windows, rotate_about, star_directions
from ._lens import render_atlas
from ._variant import load_mitsuba
from ._windows import group_owners, plan_atlas

log = logging.getLogger("starbench")

__all__ = ["render_mitsuba", "FALLOFFS", "SAMPLES_PER_PX", "REPLICAS"]

FALLOFFS = ("cos4", "none")
#: particles per window pixel and replica (the sampler's sample count per film pixel); the
#: MC error this gives is measured and reported (``meta['mitsuba']['mc_error_px']``)
SAMPLES_PER_PX = 64
#: independent renders (seeds) averaged into the frame; their spread gives the MC error
REPLICAS = 2
_SUPPORTED_PSF = ("gaussian", "pillbox", "gauss_pillbox")
# Labels: the exact track sampled at this many midpoint times for the cos(theta) weights.
_LABEL_TIMES = 1025


def render_mitsuba(
    scene: Scene,
    stars: pd.DataFrame | None = None,
    *,
    catalog=None,
    seed: int | None = None,
    variant: str | None = None,
    falloff: str = "cos4",
    samples_per_px: int = SAMPLES_PER_PX,
    replicas: int = REPLICAS,
) -> Frame:
    """Render the clean frame (e-) and labels of ``scene`` with Mitsuba 3's particle tracer
    through the ``starbench_thinlens`` sensor (``_lens``).

    Parameters
    ----------
    scene
        The scene; ``psf_kind`` ``'pillbox'`` (the thin lens' blur of ``defocus_um``),
        ``'gauss_pillbox'`` (that blur and the detector-side Gaussian of ``psf_sigma_px``:
        charge diffusion / residual aberration, a displacement of each particle) or
        ``'gaussian'`` (in focus, the Gaussian alone).
    stars
        Catalogue rows (``tyc_id, ra_deg, dec_deg, v_mag``); default: ``field_stars``.
    catalog
        Catalogue file or folder for ``field_stars``.
    seed
        Seed of the low-discrepancy sampler (replica r uses seed + r); None: 0.
    variant
        Mitsuba variant; default ``$STARBENCH_MITSUBA_VARIANT`` or automatic.
    falloff
        ``'cos4'`` (default): the physical camera: a point source off axis by theta
        collects cos(theta) of the on-axis light (the pupil seen obliquely; the cos^4 of an
        extended source's irradiance, integrated over its cos^-3 larger image).
        ``'none'``: every star delivers ``electrons_for_mag``, as the analytic renderer.
    samples_per_px
        Particles per window pixel per replica (Mitsuba's ``multijitter`` sampler: each
        pixel's group of samples is stratified in time, pupil point and Gaussian offset).
    replicas
        Independent renders averaged; with >= 2 the Monte Carlo error of each star's
        centroid is estimated from their spread (``meta['mitsuba']['mc_error_px']``).

    Returns
    -------
    Frame
        ``clean_e`` float32 (H, W) in e-, ``labels`` with the analytic renderer's columns,
        ``meta`` with ``renderer='mitsuba'`` and the sampling figures.
    """
    if falloff not in FALLOFFS:
        msg = f"falloff must be one of {sorted(FALLOFFS)}, got {falloff!r}"
        raise ValueError(msg)
    if isinstance(samples_per_px, bool) or not float(samples_per_px).is_integer() \
            or samples_per_px < 4:
        msg = f"samples_per_px must be a whole number >= 4, got {samples_per_px!r}"
        raise ValueError(msg)
    spp = int(samples_per_px)
    if int(replicas) != replicas or replicas < 1:
        msg = f"replicas must be a whole number >= 1, got {replicas!r}"
        raise ValueError(msg)
    if scene.sensor.optics != "psf":  # a traced lens: its glass in the Mitsuba scene (_glass)
        from ._glass import LENS_REPLICAS, render_lens

        if falloff != "cos4":
            msg = (f"falloff must be 'cos4' for optics={scene.sensor.optics!r} (the lens's "
                   f"obliquity and vignetting are traced), got {falloff!r}")
            raise ValueError(msg)
        return render_lens(scene, stars, catalog=catalog, seed=seed, variant=variant,
                           replicas=LENS_REPLICAS if replicas == REPLICAS else replicas)
    s = scene.sensor
    if s.psf_kind not in _SUPPORTED_PSF:
        msg = (f"renderer='mitsuba' needs psf_kind in {sorted(_SUPPORTED_PSF)} (the lens makes "
               f"the disk; a tabulated PSF has no lens), got {s.psf_kind!r}")
        raise ValueError(msg)
    _, _, name = load_mitsuba(variant)
    if name.startswith("scalar"):
        msg = (f"renderer='mitsuba' needs a vectorised Mitsuba variant (llvm_ad_mono, or "
               f"cuda_ad_mono with a GPU): the Python sensor runs once per wavefront; got "
               f"{name!r} (install libllvm19 for llvm_ad_mono)")
        raise ImportError(msg)
    if stars is None:
        stars = field_stars(scene, catalog=catalog)
    stars = stars.reset_index(drop=True)
    seed0 = 0 if seed is None else int(seed)

    t0 = time.perf_counter()
    blur_px = s.pillbox_radius_px if s.psf_kind in ("pillbox", "gauss_pillbox") else 0.0
    sigma = s.psf_sigma_px if s.psf_kind in ("gaussian", "gauss_pillbox") else 0.0
    # Box-Muller offsets reach sqrt(-2 ln 2^-24) sigma = 5.8 sigma at most (float32 samples)
    reach = blur_px + 6.0 * sigma
    span = s.readout_span_s  # T for a global shutter
    atlas = plan_atlas(scene, stars, reach_px=reach, oversample=1, span_s=span)
    image = np.zeros((s.height_px, s.width_px))
    deposited = np.zeros(len(stars))
    centroids = np.full((max(1, int(replicas)), len(stars), 2), np.nan)
    n_particles = 0
    if atlas.n:
        owner, groups = group_owners(atlas)
        v0, axis, wmag = star_directions(scene, stars)
        electrons = s.electrons_for_mag(stars["v_mag"].to_numpy(), star_colours(stars),
                                        colour=scene.noise.mode != "paper")
        cam = camera_for(scene)
        t0_s, dt_s = _time_spans(scene, cam, v0[atlas.star], axis, wmag, reach, span)
        for r in range(int(replicas)):
            fine = render_atlas(
                variant=name, atlas=atlas, owner=owner, groups=groups, v0=v0[atlas.star],
                electrons_e=np.asarray(electrons, float)[atlas.star],
                falloff_cos=falloff == "cos4", focal_length_px=s.focal_length_px, cx=cam.cx,
                cy=cam.cy, blur_radius_px=blur_px, sigma_px=sigma, axis=axis,
                omega_rad_s=wmag, exposure_s=s.exposure_s, span_s=span,
                row_rate_s_px=s.row_time_rate_s_px, first_row=s.first_row, t0_s=t0_s,
                dt_s=dt_s, spp=spp,
                seed=seed0 * 7919 + r, distortion=tuple(distortion_array(cam)))
            n_particles += atlas.width * atlas.height * spp
            img_r, dep_r, cen_r = _paste(fine, atlas, s.width_px, s.height_px, len(stars))
            image += img_r / replicas
            deposited += dep_r / replicas
            centroids[r] = cen_r
    # the wall-clock time goes to the log, not the frame: a seed's frame is the same bytes
    log.debug("mitsuba: %d windows rendered in %.3f s", atlas.n, time.perf_counter() - t0)
    labels = _labels(scene, stars, image, deposited, physical=falloff == "cos4")
    mc = _mc_error(centroids) if replicas >= 2 else None
    meta = frame_meta(scene, seed=seed, renderer="mitsuba")
    meta["mitsuba"] = {
        "variant": name, "integrator": "ptracer", "sensor": "starbench_thinlens",
        "falloff": falloff, "samples_per_px": spp, "replicas": int(replicas),
        "particles": int(n_particles), "windows": atlas.n,
        "atlas_px": [atlas.height, atlas.width],
        "blur_radius_px": float(blur_px), "detector_sigma_px": float(sigma),
        "mc_error_px": mc,
    }
    return Frame(image.astype(np.float32), labels, meta)


def _time_spans(scene, cam, v0, axis, wmag, reach_px, span_s):
    """Each star's sampled time span (t0, dt): [0, T] for a global shutter; rolling: from
    when the first row within ``reach_px`` + 1 of its centre opens to when the last closes
    (the analytic renderer's ``rolling_windows``, within the read-out)."""
    s = scene.sensor
    n = len(v0)
    if s.readout == "global":
        return np.zeros(n), np.full(n, s.exposure_s)
    margin = abs(s.row_time_rate_s_px) * (reach_px + 1.0)
    win = rolling_windows(scene, cam, v0, axis, wmag, [-margin, s.exposure_s + margin])
    lo = np.clip(np.nan_to_num(win[:, 0], nan=0.0), 0.0, span_s)
    hi = np.clip(np.nan_to_num(win[:, 1], nan=span_s), lo, span_s)
    return lo, hi - lo


def _paste(atlas_img, atlas, width_px, height_px, n_stars):
    """Each window out of the atlas into the frame where it overlaps it. Returns (frame,
    e- in frame per star, per-star centroid (x, y) of its in-frame part, NaN for stars with
    less than half their light in the frame: a sliver's centroid error says little)."""
    img = np.zeros((height_px, width_px))
    dep = np.zeros(n_stars)
    cen = np.full((n_stars, 2), np.nan)
    for n in range(atlas.n):
        k = atlas.star[n]
        tile = atlas_img[atlas.ay[n]:atlas.ay[n] + int(atlas.h[n]),
                         atlas.ax[n]:atlas.ax[n] + int(atlas.w[n])]
        j0, i0 = int(atlas.j0[n]), int(atlas.i0[n])
        a0, b0 = max(0, -j0), max(0, -i0)
        a1 = min(tile.shape[1], width_px - j0)
        b1 = min(tile.shape[0], height_px - i0)
        if a1 > a0 and b1 > b0:
            part = tile[b0:b1, a0:a1]
            img[i0 + b0:i0 + b1, j0 + a0:j0 + a1] += part
            tot = part.sum()
            dep[k] += tot
            if tot > 0.5 * tile.sum():  # the centroid of what the frame shows of the star
                cen[k] = ((part.sum(axis=0) @ np.arange(a0, a1)) / tot + j0,
                          (part.sum(axis=1) @ np.arange(b0, b1)) / tot + i0)
    return img, dep, cen


def _mc_error(centroids: np.ndarray) -> dict:
    """Monte Carlo error of the averaged frame's per-star centroids (px): the standard error
    of the mean over the replicas, |std(replica centroids)| / sqrt(R), max and rms over the
    stars with at least half their light in the frame (their in-frame part)."""
    ok = np.all(np.isfinite(centroids), axis=(0, 2))
    if not ok.any():
        return {"max": None, "rms": None, "stars": 0}
    c = centroids[:, ok, :]
    r = c.shape[0]
    se = np.sqrt(c.var(axis=0, ddof=1).sum(axis=1) / r)
    return {"max": float(se.max()), "rms": float(np.sqrt((se ** 2).mean())),
            "stars": int(ok.sum())}


def _labels(scene, stars, image, deposited, *, physical: bool) -> pd.DataFrame:
    """The analytic renderer's labels (ids, positions, trail, exposure window) with this
    renderer's light: with the cos falloff, electrons = E <cos theta(t)> over the star's
    window and (global shutter) the centroid weighted by cos theta(t) along the exact track
    (``_LABEL_TIMES`` midpoint times); in-frame fraction and peak from the Mitsuba frame."""
    n = len(stars)
    base = render_analytic(scene, stars).labels
    idx = _row_index(base, stars)
    full = pd.DataFrame(np.nan, index=range(n), columns=LABEL_COLUMNS)
    full = full.astype({"tyc_id": object})
    full.loc[idx, LABEL_COLUMNS] = base[LABEL_COLUMNS].to_numpy()
    full["tyc_id"] = stars["tyc_id"].to_numpy()
    for col in ("ra_deg", "dec_deg", "v_mag"):
        full[col] = stars[col].to_numpy(dtype=float)
    s = scene.sensor
    cam = camera_for(scene)
    v0, axis, wmag = star_directions(scene, stars)
    # each star's exposure window: [0, T], or rolling [t_first, t_last] (the row under it)
    t_a = np.nan_to_num(full["t_first_s"].to_numpy(dtype=float), nan=0.0)
    t_b = np.nan_to_num(full["t_last_s"].to_numpy(dtype=float), nan=s.exposure_s)
    u = (np.arange(_LABEL_TIMES) + 0.5) / _LABEL_TIMES
    t = t_a[:, None] + (t_b - t_a)[:, None] * u[None, :]
    vt = rotate_about(v0[:, None, :], axis, -wmag * t)
    vt = vt / np.linalg.norm(vt, axis=-1, keepdims=True)
    x, y = cam.project(vt)
    e = s.electrons_for_mag(stars["v_mag"].to_numpy(), star_colours(stars),
                            colour=scene.noise.mode != "paper")
    # e- over each star's window (E (t_last - t_first) / T for a rolling read-out)
    e_win = np.asarray(e, float) * (t_b - t_a) / s.exposure_s
    if physical:
        w = np.clip(vt[..., 2], 0.0, None)  # cos(theta(t)): the pupil's obliquity
        sw = w.sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            full["electrons"] = e_win * sw / _LABEL_TIMES
            if s.readout == "global":  # rolling: the analytic light centre of the gated track
                # as the pixel image shows it: each time sample's pixel-sampled PSF centroid
                # (the analytic labels' rule, sim/labels/_labels.py), weighted by cos theta(t)
                psf = psf_model(scene)
                xs, ys = x, y
                if psf is not None:
                    c = psf.cdf
                    xs = pixel_sampled_centroid(x.ravel(), c[-1, :], psf.oversample,
                                                psf.centre_px, psf.radius_px).reshape(x.shape)
                    ys = pixel_sampled_centroid(y.ravel(), c[:, -1], psf.oversample,
                                                psf.centre_px, psf.radius_px).reshape(y.shape)
                full["x_centroid_px"] = np.nansum(w * xs, axis=1) / sw
                full["y_centroid_px"] = np.nansum(w * ys, axis=1) / sw
    else:
        full["electrons"] = e_win
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(full["electrons"] > 0, deposited / full["electrons"].to_numpy(), 0.0)
    full["in_frame_fraction"] = frac
    star_idx = np.repeat(np.arange(n), _LABEL_TIMES)
    peak = peak_pixels(image, x.ravel(), y.ravel(), star_idx, n)
    full["peak_e"] = peak
    full["peak_snr"] = peak_snr(scene, peak)
    for col in LABEL_COLUMNS[1:]:
        full[col] = full[col].astype(float)
    keep = frac > 0
    return full.loc[keep].reset_index(drop=True)


def _row_index(base: pd.DataFrame, stars: pd.DataFrame) -> np.ndarray:
    """Positions in ``stars`` of the analytic labels' rows (it keeps stars in order, dropping
    those with nothing in the frame)."""
    key_s = list(zip(stars["tyc_id"], stars["ra_deg"], stars["dec_deg"], strict=True))
    pos = {}
    for i, k in enumerate(key_s):
        pos.setdefault(k, []).append(i)
    out = []
    for k in zip(base["tyc_id"], base["ra_deg"], base["dec_deg"], strict=True):
        out.append(pos[k].pop(0))
    return np.asarray(out, dtype=np.int64)

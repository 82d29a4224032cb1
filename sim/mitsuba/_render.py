"""``render_mitsuba``: the Mitsuba 3 renderer behind ``render(..., renderer="mitsuba")``."""

from __future__ import annotations

import logging
import time

import numpy as np
import pandas as pd

from starbench.scenes import Scene

from .._render import (
    LABEL_COLUMNS,
    Frame,
    camera_for,
    field_stars,
    frame_meta,
    peak_pixels,
    peak_snr,
    render_analytic,
)
from ._backend import render_tiles
from ._plan import PUPIL_SPACING_SIGMA, TIME_STEP_SIGMA, plan_tiles
from ._variant import load_mitsuba

log = logging.getLogger("starbench")

__all__ = ["render_mitsuba", "FALLOFFS", "FILM_SUBSAMPLES"]

FALLOFFS = ("cos4", "none")
# Film points per pixel along each axis (4 x 4 per pixel): the pixel integral of a sigma = 1
# Gaussian by the midpoint rule on 0.25 px cells is within h^2/24 |g''|/g ~ 0.3 % of the exact
# one at the peak pixel; frame sums and centroids are exact to exp(-2 pi^2 sigma^2 / h^2).
FILM_SUBSAMPLES = 4
_SUPPORTED_PSF = ("gauss_pillbox", "gaussian")


def render_mitsuba(
    scene: Scene,
    stars: pd.DataFrame | None = None,
    *,
    catalog=None,
    seed: int | None = None,
    variant: str | None = None,
    falloff: str = "cos4",
    film_subsamples: int = FILM_SUBSAMPLES,
    time_step_sigma: float = TIME_STEP_SIGMA,
    pupil_spacing_sigma: float = PUPIL_SPACING_SIGMA,
) -> Frame:
    """Render the clean frame (e-) and labels of ``scene`` with Mitsuba 3.

    Parameters
    ----------
    scene
        The scene; ``psf_kind`` must be ``'gaussian'`` or ``'gauss_pillbox'`` (the thin-lens
        defocus disk of ``defocus_um`` combined with the Gaussian of ``psf_sigma_px``).
    stars
        Catalogue rows (``tyc_id, ra_deg, dec_deg, v_mag``); default: ``field_stars``.
    catalog
        Catalogue file or folder for ``field_stars``.
    seed
        Recorded in the metadata (the render is deterministic: no random numbers are drawn).
    variant
        Mitsuba variant; default ``$STARBENCH_MITSUBA_VARIANT`` or automatic (``llvm_ad_mono``
        with LLVM 19, else ``scalar_rgb``).
    falloff
        ``'cos4'`` (default): the physical camera's irradiance falloff, cos^4 of the field
        angle per pixel, so a star off axis by theta collects cos(theta) of the on-axis
        electrons (the pupil seen obliquely). ``'none'``: every star delivers
        ``electrons_for_mag`` wherever it is, as the analytic renderer assumes.
    film_subsamples
        Film points per pixel along each axis (a regular grid of cell centres).
    time_step_sigma, pupil_spacing_sigma
        Quadrature of the exposure and the pupil, in units of sigma (see ``plan_tiles``).

    Returns
    -------
    Frame
        ``clean_e`` float32 (H, W) in e-, ``labels`` with the analytic renderer's columns,
        ``meta`` with ``renderer='mitsuba'``, the variant, falloff and sample counts.

    Notes
    -----
    Labels reuse the analytic renderer's computation where the physics is the same: ids,
    positions, start/mid/end, trail length, and with ``falloff='none'`` also ``electrons`` and
    the flux-weighted centroid (the time average of the track). With ``'cos4'`` the electrons
    are the time average of E cos(theta(t)) and the centroid is weighted by cos(theta(t)) over
    this renderer's samples. ``in_frame_fraction``, ``peak_e`` and ``peak_snr`` come from the
    Mitsuba frame.
    """
    if falloff not in FALLOFFS:
        msg = f"falloff must be one of {sorted(FALLOFFS)}, got {falloff!r}"
        raise ValueError(msg)
    if int(film_subsamples) != film_subsamples or film_subsamples < 1:
        msg = f"film_subsamples must be a whole number >= 1, got {film_subsamples!r}"
        raise ValueError(msg)
    s = scene.sensor
    if s.readout != "global":
        msg = (f"renderer='mitsuba' renders a global shutter only, got readout={s.readout!r}; "
               "use renderer='analytic' for rolling read-out")
        raise ValueError(msg)
    if s.psf_kind not in _SUPPORTED_PSF:
        msg = (f"renderer='mitsuba' needs psf_kind in {sorted(_SUPPORTED_PSF)} (a star's image "
               f"needs the Gaussian spread), got {s.psf_kind!r}")
        raise ValueError(msg)
    _, _, name = load_mitsuba(variant)
    if stars is None:
        stars = field_stars(scene, catalog=catalog)
    stars = stars.reset_index(drop=True)
    t0 = time.perf_counter()
    plan = plan_tiles(scene, stars, time_step_sigma=time_step_sigma,
                      pupil_spacing_sigma=pupil_spacing_sigma)
    physical = falloff == "cos4"
    image, deposited = render_tiles(
        plan, width_px=s.width_px, height_px=s.height_px, focal_length_px=s.focal_length_px,
        n_sub=int(film_subsamples), physical_falloff=physical, variant=name,
        n_stars=len(stars))
    render_s = time.perf_counter() - t0
    labels = _labels(scene, stars, plan, image, deposited, physical=physical)
    meta = frame_meta(scene, seed=seed, renderer="mitsuba")
    meta["mitsuba"] = {
        "variant": name, "falloff": falloff, "film_subsamples": int(film_subsamples),
        "time_step_sigma": float(time_step_sigma),
        "pupil_spacing_sigma": float(pupil_spacing_sigma),
        "pupil_radius_px": float(plan.pupil_radius_px), "tiles": plan.n_tiles,
        "tile_px": plan.side_px, "samples": int(plan.n_tiles * plan.side_px ** 2
                                               * film_subsamples ** 2),
        "render_s": round(render_s, 4),
    }
    return Frame(image, labels, meta)


def _labels(scene, stars, plan, image, deposited, *, physical: bool) -> pd.DataFrame:
    n = len(stars)
    # Geometry (and, without falloff, electrons and centroid): the analytic renderer's labels.
    base = render_analytic(scene, stars).labels
    idx = _row_index(base, stars)
    full = pd.DataFrame(np.nan, index=range(n), columns=LABEL_COLUMNS)
    full = full.astype({"tyc_id": object})
    full.loc[idx, LABEL_COLUMNS] = base[LABEL_COLUMNS].to_numpy()
    full["tyc_id"] = stars["tyc_id"].to_numpy()
    for col in ("ra_deg", "dec_deg", "v_mag"):
        full[col] = stars[col].to_numpy(dtype=float)
    cam = camera_for(scene)
    if physical:
        xf = (plan.all_x_px - cam.cx) / cam.focal_length_px
        yf = (plan.all_y_px - cam.cy) / cam.focal_length_px
        # Each sample's share of the star's light: its quadrature weight x cos(theta).
        w = plan.sample_weight / np.sqrt(1.0 + xf * xf + yf * yf)
        sw = np.bincount(plan.all_star, weights=w, minlength=n)
        with np.errstate(invalid="ignore", divide="ignore"):
            full["electrons"] = plan.electrons * sw
            full["x_centroid_px"] = np.bincount(plan.all_star, weights=w * plan.all_x_px,
                                                minlength=n) / sw
            full["y_centroid_px"] = np.bincount(plan.all_star, weights=w * plan.all_y_px,
                                                minlength=n) / sw
    else:
        full["electrons"] = plan.electrons
    with np.errstate(invalid="ignore", divide="ignore"):
        frac = np.where(full["electrons"] > 0, deposited / full["electrons"].to_numpy(), 0.0)
    full["in_frame_fraction"] = frac
    # Peak: the largest pixel under the sample centres and the midpoints between consecutive
    # ones (the analytic renderer looks under its samples, spaced <= 0.5 sigma).
    same = plan.star[1:] == plan.star[:-1]
    xs = np.concatenate([plan.cx_px, 0.5 * (plan.cx_px[1:] + plan.cx_px[:-1])[same]])
    ys = np.concatenate([plan.cy_px, 0.5 * (plan.cy_px[1:] + plan.cy_px[:-1])[same]])
    peak = peak_pixels(image, xs, ys, np.concatenate([plan.star, plan.star[1:][same]]), n)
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

"""``starbench eval compare-renderers``: the Mitsuba renderer against the analytic one.

For each case (static, roll about the boresight, cross-boresight turn) the same stars are
rendered one at a time by both renderers, and each star's flux (frame sum, e-) and
flux-weighted centroid (px) are measured from the two images. Mitsuba's physical cos^4
falloff, which the analytic model omits, is accounted for by dividing its image by
cos(theta) of each pixel's field angle (what remains is the pinhole's cos^3 x 1/cos^3 = 1).
Mitsuba's estimate is Monte Carlo: ``mc_error_px`` is the largest standard error of a
compared star's Mitsuba centroid (from the spread of its independent replicas). Each star is
rendered alone with ``samples_per_px`` (default 256, 4x the frame default: one star's
render is cheap, and a trail cut by the frame edge needs the deeper stratification).

A lens scene (``optics = "lens:<name>"``) is compared raw, nothing divided out: both
renderers take the star's light, obliquity and vignetting from the same trace (Mitsuba
through the glass, the analytic renderer through the PSF atlas). The whole field is rendered
once by each (:func:`compare_lens_case`), and each isolated star wholly in the frame is
measured in a window around its light in both frames.
"""

from __future__ import annotations

import logging
import math
import time
from typing import TYPE_CHECKING

from starbench.eval.cli._argtypes import count, finite

if TYPE_CHECKING:  # heavy imports live in the functions: building the parser stays light
    import numpy as np

log = logging.getLogger("starbench")

__all__ = ["register", "compare_renderers", "CASES"]

# name -> (omega_deg_s factor, axis): omega = factor x --omega.
CASES = {"static": (0.0, "z"), "roll_z": (1.0, "z"), "cross_x": (1.0, "x")}
#: particles per window pixel and replica of the per-star Mitsuba renders
COMPARE_SAMPLES_PER_PX = 256
# Stars with at least this fraction of their light in the frame are compared (both renderers
# cut a star at the frame edge the same way, but a sliver's relative flux says little).
MIN_IN_FRAME = 0.5
#: the Mitsuba variants the renderer runs on (its Python sensor needs a wavefront)
VECTOR_VARIANTS = ("cuda_ad_mono", "llvm_ad_mono")


def _moments(img: np.ndarray) -> tuple[float, float, float]:
    import numpy as np

    img = np.asarray(img, dtype=np.float64)
    tot = img.sum()
    ys, xs = np.nonzero(img)
    w = img[ys, xs]
    return tot, float((w * xs).sum() / tot), float((w * ys).sum() / tot)


def _cos_theta(scene) -> np.ndarray:
    import numpy as np

    s = scene.sensor
    if s.has_distortion:  # each pixel's direction through the lens' distortion
        from starbench.sim import camera_for

        yy, xx = np.mgrid[:s.height_px, :s.width_px]
        return camera_for(scene).unproject(xx, yy)[..., 2]
    f = s.focal_length_px
    x = (np.arange(s.width_px) - (s.width_px - 1) / 2.0) / f
    y = (np.arange(s.height_px) - (s.height_px - 1) / 2.0) / f
    return 1.0 / np.sqrt(1.0 + x[None, :] ** 2 + y[:, None] ** 2)


def compare_case(scene, stars, *, falloff: str = "cos4", variant: str | None = None,
                 samples_per_px: int = COMPARE_SAMPLES_PER_PX) -> dict:
    """Per-star flux and centroid differences, Mitsuba vs analytic, for one scene."""
    import numpy as np

    from starbench.sim import render
    from starbench.sim.mitsuba import render_mitsuba

    cos = _cos_theta(scene) if falloff == "cos4" else None
    rows = []
    mc = []
    t_m = 0.0
    for i in range(len(stars)):
        one = stars.iloc[[i]].reset_index(drop=True)
        fa = render(scene, one)
        if len(fa.labels) == 0 or fa.labels.in_frame_fraction.iloc[0] < MIN_IN_FRAME:
            continue
        t0 = time.perf_counter()
        fm = render_mitsuba(scene, one, falloff=falloff, variant=variant,
                            samples_per_px=samples_per_px, seed=i)
        t_m += time.perf_counter() - t0
        err = (fm.meta["mitsuba"].get("mc_error_px") or {}).get("max")
        if err is not None:
            mc.append(err)
        img_m = fm.clean_e.astype(np.float64)
        raw_m = img_m.sum()
        if cos is not None:
            img_m = img_m / cos
        fa_tot, ax, ay = _moments(fa.clean_e)
        fm_tot, mx, my = _moments(img_m)
        lab = fa.labels.iloc[0]
        along = np.array([lab.x_end_px - lab.x_start_px, lab.y_end_px - lab.y_start_px])
        n = np.hypot(*along)
        u = along / n if n > 1e-9 else np.array([1.0, 0.0])
        d = np.array([mx - ax, my - ay])
        rows.append({"whole": bool(lab.in_frame_fraction > 0.999), "d_px": float(np.hypot(*d)),
                     "along_px": float(abs(d @ u)),
                     "across_px": float(abs(d[0] * -u[1] + d[1] * u[0])),
                     "flux_frac": float(fm_tot / fa_tot - 1.0),
                     "raw_flux_ratio": float(raw_m / fa_tot),
                     "label_e_ratio": float(fm.labels.electrons.iloc[0] / lab.electrons)})
    if not rows:
        return {"stars": 0}
    d = np.array([r["d_px"] for r in rows])
    out = {
        "stars": len(rows),
        "max_centroid_diff_px": float(d.max()),
        "rms_centroid_diff_px": float(math.sqrt((d ** 2).mean())),
        "max_along_diff_px": max(r["along_px"] for r in rows),
        "max_across_diff_px": max(r["across_px"] for r in rows),
        "max_flux_diff_frac": max(abs(r["flux_frac"]) for r in rows),
        "mitsuba_s_per_star": t_m / len(rows),
        "mc_error_px": max(mc) if mc else None,
    }
    # The same for the stars wholly in the frame (no edge cuts through their light).
    whole = [r for r in rows if r["whole"]]
    out["whole_stars"] = len(whole)
    if whole:
        out["max_centroid_diff_whole_px"] = max(r["d_px"] for r in whole)
        out["max_flux_diff_whole_frac"] = max(abs(r["flux_frac"]) for r in whole)
    if falloff == "cos4":
        # The falloff itself: the raw Mitsuba flux over the analytic one is the star's
        # time-averaged cos(theta) (its label electrons over E); report the worst mismatch.
        out["max_falloff_mismatch_frac"] = max(
            abs(r["raw_flux_ratio"] / r["label_e_ratio"] - 1.0) for r in rows)
        out["min_falloff_ratio"] = min(r["raw_flux_ratio"] for r in rows)
    return out


#: lens scenes: a star is isolated when no other star's window comes within this (px)
LENS_ISOLATION_GAP_PX = 4
#: lens scenes: the window is the star's analytic support grown by this (px; MC rays stray)
LENS_WINDOW_MARGIN_PX = 2


def _window_moments(img, box) -> tuple[float, float, float]:
    import numpy as np

    i0, i1, j0, j1 = box
    win = np.asarray(img[i0:i1 + 1, j0:j1 + 1], dtype=np.float64)
    tot = win.sum()
    yy, xx = np.mgrid[i0:i1 + 1, j0:j1 + 1]
    return tot, float((win * xx).sum() / tot), float((win * yy).sum() / tot)


def lens_star_windows(scene, stars, *, gap_px: int = LENS_ISOLATION_GAP_PX,
                      margin_px: int = LENS_WINDOW_MARGIN_PX):
    """The analytic frame of ``stars`` and, per isolated star wholly in the frame, its row in
    ``stars`` with its window ``(i0, i1, j0, j1)`` (inclusive): the bounding box of the
    pixels its analytic image lights, grown by ``margin_px``; isolated when no other star's
    box comes within ``gap_px``, whole when the box lies inside the frame and the label's
    ``in_frame_fraction`` > 0.999."""
    import numpy as np

    from starbench.sim import render

    s = scene.sensor
    frame = render(scene, stars)
    boxes = []
    for k in range(len(stars)):
        one = render(scene, stars.iloc[[k]].reset_index(drop=True))
        if len(one.labels) == 0:
            boxes.append(None)
            continue
        ii, jj = np.nonzero(one.clean_e > 0)
        if len(ii) == 0:
            boxes.append(None)
            continue
        whole = bool(one.labels.in_frame_fraction.iloc[0] > 0.999)
        boxes.append((int(ii.min()) - margin_px, int(ii.max()) + margin_px,
                      int(jj.min()) - margin_px, int(jj.max()) + margin_px, whole,
                      one.labels.iloc[0]))
    out = []
    for k, b in enumerate(boxes):
        if b is None or not b[4]:
            continue
        i0, i1, j0, j1 = b[:4]
        if i0 < 0 or j0 < 0 or i1 >= s.height_px or j1 >= s.width_px:
            continue
        if any(o is not None and m != k and o[0] - gap_px <= i1 and i0 <= o[1] + gap_px
               and o[2] - gap_px <= j1 and j0 <= o[3] + gap_px
               for m, o in enumerate(boxes)):
            continue
        out.append((k, (i0, i1, j0, j1), b[5]))
    return frame, out


def compare_lens_case(scene, stars, *, variant: str | None = None,
                      rays_per_star: int | None = None, replicas: int | None = None,
                      seed: int = 0) -> dict:
    """Per-star raw flux and centroid differences, Mitsuba vs analytic, for a lens scene:
    each renders the whole field once; each isolated star wholly in the frame is measured in
    its window (:func:`lens_star_windows`) in both frames, nothing divided out."""
    import numpy as np

    from starbench.sim.mitsuba import LENS_REPLICAS, RAYS_PER_STAR, render_lens

    stars = stars.reset_index(drop=True)
    fa, wins = lens_star_windows(scene, stars)
    if not wins:
        return {"stars": 0}
    t0 = time.perf_counter()
    fm = render_lens(scene, stars, variant=variant, seed=seed,
                     rays_per_star=RAYS_PER_STAR if rays_per_star is None else rays_per_star,
                     replicas=LENS_REPLICAS if replicas is None else replicas)
    t_m = time.perf_counter() - t0
    rows = []
    for k, box, lab in wins:
        fa_tot, ax, ay = _window_moments(fa.clean_e, box)
        fm_tot, mx, my = _window_moments(fm.clean_e, box)
        along = np.array([lab.x_end_px - lab.x_start_px, lab.y_end_px - lab.y_start_px])
        n = np.hypot(*along)
        u = along / n if n > 1e-9 else np.array([1.0, 0.0])
        d = np.array([mx - ax, my - ay])
        rows.append({"star": k, "tyc_id": str(lab.tyc_id), "x_px": ax, "y_px": ay,
                     "dx_px": float(d[0]), "dy_px": float(d[1]), "d_px": float(np.hypot(*d)),
                     "along_px": float(d @ u), "across_px": float(d[0] * -u[1] + d[1] * u[0]),
                     "flux_frac": float(fm_tot / fa_tot - 1.0),
                     "window_px": [box[1] - box[0] + 1, box[3] - box[2] + 1]})
    d = np.array([r["d_px"] for r in rows])
    fl = np.array([r["flux_frac"] for r in rows])
    mc = fm.meta["mitsuba"].get("mc_error_px") or {}
    return {
        "stars": len(rows), "whole_stars": len(rows),
        "max_centroid_diff_px": float(d.max()),
        "rms_centroid_diff_px": float(math.sqrt((d ** 2).mean())),
        "mean_dx_px": float(np.mean([r["dx_px"] for r in rows])),
        "mean_dy_px": float(np.mean([r["dy_px"] for r in rows])),
        "max_along_diff_px": max(abs(r["along_px"]) for r in rows),
        "max_across_diff_px": max(abs(r["across_px"]) for r in rows),
        "mean_across_diff_px": float(np.mean([r["across_px"] for r in rows])),
        "max_flux_diff_frac": float(np.abs(fl).max()),
        "mean_flux_diff_frac": float(fl.mean()),
        "max_centroid_diff_whole_px": float(d.max()),
        "max_flux_diff_whole_frac": float(np.abs(fl).max()),
        "mitsuba_s": round(t_m, 2), "mitsuba_s_per_star": t_m / len(rows),
        "mc_error_px": mc.get("max"), "mc_error_px_rms": mc.get("rms"),
        "rays_per_star": fm.meta["mitsuba"]["rays_per_star"],
        "replicas": fm.meta["mitsuba"]["replicas"], "variant": fm.meta["mitsuba"]["variant"],
        "per_star": rows,
    }


def compare_renderers(*, scene: str = "star1000", omega_deg_s: float = 10.0,
                      cases=tuple(CASES), falloff: str = "cos4", variant: str | None = None,
                      max_stars: int | None = None,
                      samples_per_px: int = COMPARE_SAMPLES_PER_PX,
                      rays_per_star: int | None = None, replicas: int | None = None,
                      **overrides) -> dict:
    """Compare the Mitsuba renderer with the analytic one, star by star, for each named case.

    Each case sets the rate (a multiple of ``omega_deg_s``) and axis of the scene. A PSF scene
    renders every star alone in both (:func:`compare_case`; with ``falloff="cos4"``
    Mitsuba's frame is divided by each pixel's cos(theta) before the moments are compared);
    a lens scene renders the whole field once in both and compares isolated stars raw
    (:func:`compare_lens_case`). Only stars with at least half their light in the frame
    count; it is an error when no case has one.

    Parameters
    ----------
    scene : str
        Scene name or TOML path.
    omega_deg_s : float
        Angular rate of the moving cases, deg/s (each case's factor times this).
    cases : iterable of str
        Names among :data:`CASES` (``static``, ``roll_z``, ``cross_x``).
    falloff : {"cos4", "none"}
        Mitsuba's illumination falloff (a lens scene: always ``traced``, from its trace).
    variant : str, optional
        Mitsuba variant (``cuda_ad_mono`` or ``llvm_ad_mono``); None chooses one.
    max_stars : int, optional
        Compare only the brightest this many stars of the field (>= 1); None: all.
    samples_per_px : int
        Mitsuba particles per window pixel and replica (PSF scenes).
    rays_per_star, replicas : int, optional
        Rays per star and independent replicas of the lens scene's trace (None: the
        renderer's defaults).
    **overrides
        Scene fields passed to ``load_scene`` (``width_px``, ``mag_limit`` ...).

    Returns
    -------
    dict
        ``scene``, ``falloff``, ``frame_px`` (height, width), ``mc_error_px`` (the largest
        Monte-Carlo centroid error of the Mitsuba renders, px, or None) and ``cases``: one dict
        per case with ``name``, ``omega_deg_s``, ``axis``, ``stars`` and the largest and RMS
        centroid differences (px; along and across the trail), flux differences (fractions)
        and Mitsuba's time per star (s). PSF scenes add ``samples_per_px``; lens scenes
        ``optics``, ``wavelength_nm`` and ``raw``.

    Raises
    ------
    ValueError
        An unknown case, a ``max_stars`` that is not a whole number >= 1, or no star to
        compare in any case.
    """
    from starbench.scenes import load_scene
    from starbench.sim import field_stars

    unknown = sorted(set(cases) - set(CASES))
    if unknown:
        msg = f"cases must be among {sorted(CASES)}, got {unknown}"
        raise ValueError(msg)
    if max_stars is not None and (int(max_stars) != max_stars or max_stars < 1):
        msg = f"max_stars must be a whole number >= 1, got {max_stars!r}"
        raise ValueError(msg)
    base = load_scene(scene, **overrides)
    lens = base.sensor.optics != "psf"
    if lens:
        falloff = "traced"  # raw: obliquity and vignetting from the same trace in both
    # Before any Mitsuba render: some case must have a star to compare (a comparison of 0
    # stars is no comparison, and must not exit 0); a case without one is reported as such.
    from starbench.sim import render

    plan, empty = [], []
    for name in cases:
        factor, axis = CASES[name]
        sc = base.replace(omega_deg_s=factor * omega_deg_s, axis=axis)
        stars = field_stars(sc)
        if max_stars is not None:
            stars = stars.sort_values("v_mag").head(max_stars)
        lab = render(sc, stars).labels if len(stars) else None
        if lab is None or not (lab.in_frame_fraction >= MIN_IN_FRAME).any():
            empty.append(name)
        plan.append((name, sc, stars))
    if len(empty) == len(plan):
        limit = "" if max_stars is None else f", --max-stars {max_stars}"
        msg = (f"compare-renderers: no star has >= {MIN_IN_FRAME:.0%} of its light in the "
               f"{base.sensor.width_px} x {base.sensor.height_px} px frame in any case "
               f"({', '.join(empty)}; mag_limit {base.mag_limit}{limit}): nothing to compare; "
               f"use a larger frame or a fainter --mag-limit")
        raise ValueError(msg)
    for name in empty:
        log.warning("compare-renderers case %s: no star with >= %.0f%% of its light in the "
                    "frame; that case compares none", name, 100 * MIN_IN_FRAME)
    out = []
    for name, sc, stars in plan:
        axis = CASES[name][1]
        t0 = time.perf_counter()
        if lens:
            res = compare_lens_case(sc, stars, variant=variant, rays_per_star=rays_per_star,
                                    replicas=replicas)
        else:
            res = compare_case(sc, stars, falloff=falloff, variant=variant,
                               samples_per_px=samples_per_px)
        log.info("compare-renderers %s: %s (%.1f s)", name, res, time.perf_counter() - t0)
        out.append({"name": name, "omega_deg_s": sc.motion.omega_deg_s, "axis": axis, **res})
    errs = [c["mc_error_px"] for c in out if c.get("mc_error_px") is not None]
    return {"scene": scene, "falloff": falloff, "frame_px": [base.sensor.height_px,
                                                             base.sensor.width_px],
            "mc_error_px": max(errs) if errs else None,
            **({"optics": base.sensor.optics, "wavelength_nm": base.sensor.wavelength_nm,
                "raw": True} if lens else {"samples_per_px": samples_per_px}),
            "cases": out}


def _cmd(args) -> int:
    from starbench.eval._errors import UsageError
    from starbench.eval.cli._json import emit_json
    from starbench.sim.mitsuba import VARIANT_ENV, choose_variant

    try:
        variant = choose_variant(args.variant)
    except ValueError as exc:
        raise UsageError(f"{VARIANT_ENV}: {exc}") from None
    if variant not in VECTOR_VARIANTS:
        where = "--variant" if args.variant else VARIANT_ENV
        raise UsageError(f"{where} must be one of {sorted(VECTOR_VARIANTS)} (the renderer's "
                         f"Python sensor needs a vectorised variant), got {variant!r}")

    over = {}
    for key in ("width_px", "height_px", "mag_limit", "psf_kind", "defocus_um",
                "psf_sigma_px"):
        v = getattr(args, key)
        if v is not None:
            over[key] = v
    res = compare_renderers(scene=args.scene, omega_deg_s=args.omega, cases=args.cases,
                            falloff=args.falloff, variant=args.variant,
                            max_stars=args.max_stars, samples_per_px=args.samples_per_px,
                            rays_per_star=args.rays_per_star, replicas=args.replicas, **over)
    if args.json:
        emit_json(res)
    else:
        for c in res["cases"]:
            if c.get("stars", 0) == 0:
                print(f"{c['name']:>8}: no star wholly enough in the frame")
                continue
            print(f"{c['name']:>8}: {c['stars']} stars, centroid max "
                  f"{c['max_centroid_diff_px']:.2e}"
                  f" px (rms {c['rms_centroid_diff_px']:.2e}; along "
                  f"{c['max_along_diff_px']:.2e}, across {c['max_across_diff_px']:.2e}), flux max "
                  f"{c['max_flux_diff_frac']:.2e}; MC error {c['mc_error_px']:.1e} px")
            for r in c.get("per_star", []):
                print(f"{'':>10}{r['tyc_id']:>14} ({r['x_px']:7.1f}, {r['y_px']:7.1f}) "
                      f"dx {r['dx_px']:+.4f} dy {r['dy_px']:+.4f} px, "
                      f"flux {100 * r['flux_frac']:+.3f} %")
    return 0


def register(esub) -> None:
    """Add ``starbench eval compare-renderers`` (Mitsuba against the analytic renderer,
    case by case) and its options.

    Parameters
    ----------
    esub : argparse._SubParsersAction
        The sub-commands of ``starbench eval``.
    """
    p = esub.add_parser("compare-renderers",
                        help="Mitsuba vs analytic renderer: per-star centroid and flux diffs")
    p.add_argument("--scene", default="star1000")
    p.add_argument("--omega", type=finite("--omega"), default=10.0,
                   help="angular rate of moving cases, deg/s")
    p.add_argument("--cases", nargs="+", default=list(CASES), choices=list(CASES))
    p.add_argument("--falloff", choices=["cos4", "none"], default="cos4",
                   help="Mitsuba falloff (cos4 is accounted for before comparing)")
    p.add_argument("--variant", choices=sorted(VECTOR_VARIANTS),
                   help="Mitsuba variant (default: $STARBENCH_MITSUBA_VARIANT or automatic)")
    p.add_argument("--width-px", type=count("--width-px", minimum=8),
                   help="reduced frame width (default: the scene's)")
    p.add_argument("--height-px", type=count("--height-px", minimum=8))
    p.add_argument("--mag-limit", type=finite("--mag-limit"))
    p.add_argument("--psf-kind", choices=["gaussian", "gauss_pillbox", "pillbox"])
    p.add_argument("--defocus-um", type=finite("--defocus-um"))
    p.add_argument("--psf-sigma-px", type=finite("--psf-sigma-px"))
    p.add_argument("--max-stars", type=count("--max-stars"),
                   help="compare only the brightest N stars (N >= 1)")
    p.add_argument("--samples-per-px", type=count("--samples-per-px", minimum=4),
                   default=COMPARE_SAMPLES_PER_PX,
                   help="Mitsuba particles per window pixel and replica (default 256)")
    p.add_argument("--rays-per-star", type=count("--rays-per-star", minimum=64),
                   help="lens scenes: Mitsuba rays per star and replica (a power of two; "
                        "default the renderer's 2^15)")
    p.add_argument("--replicas", type=count("--replicas", minimum=1),
                   help="lens scenes: Mitsuba replicas (default the renderer's 8)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd)

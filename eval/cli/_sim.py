"""CLI: ``starbench render`` and ``starbench bench ...``."""

from __future__ import annotations

import logging
import os
from pathlib import Path
from typing import TYPE_CHECKING

from starbench.eval._errors import UsageError
from starbench.eval.cli._argtypes import count, finite, seed

if TYPE_CHECKING:  # heavy imports live in the functions: building the parser stays light
    import numpy as np

log = logging.getLogger("starbench")

__all__ = ["add_render", "add_bench", "scene_from_args", "write_preview"]


def scene_from_args(args):
    """The scene named by ``--scene`` with the command line's overrides applied.

    Each override given (attitude, rate and axis, noise mode and sigma, magnitude limit,
    exposure, read-out, lens distortion; then defocus and PSF sigma, which also choose the PSF
    kind) replaces the scene's value; options left out keep it. A ``--sigma-dn`` outside the
    paper noise mode changes nothing and is warned about.

    Parameters
    ----------
    args : argparse.Namespace
        The parsed options: ``scene`` (name or TOML path) and any of ``ra``, ``dec``,
        ``roll`` (deg), ``omega`` (deg/s), ``axis``, ``noise``, ``sigma_dn`` (DN),
        ``mag_limit``, ``exposure_s``, ``readout``, ``line_time_us``, ``readout_direction``,
        ``distortion_k1`` .. ``distortion_p2``, ``defocus_um``, ``psf_sigma_px``; a missing
        or None attribute leaves the scene's value.

    Returns
    -------
    starbench.scenes.Scene
        The loaded scene with the overrides.
    """
    from starbench.scenes import load_scene

    over = {}
    for key, name in (("ra", "ra_deg"), ("dec", "dec_deg"), ("roll", "roll_deg"),
                      ("omega", "omega_deg_s"), ("axis", "axis"), ("noise", "mode"),
                      ("sigma_dn", "sigma_dn"), ("mag_limit", "mag_limit"),
                      ("exposure_s", "exposure_s"), ("readout", "readout"),
                      ("line_time_us", "line_time_us"),
                      ("readout_direction", "readout_direction"),
                      ("distortion_k1", "distortion_k1"), ("distortion_k2", "distortion_k2"),
                      ("distortion_p1", "distortion_p1"), ("distortion_p2", "distortion_p2")):
        v = getattr(args, key, None)
        if v is not None:
            over[name] = v
    scene = load_scene(args.scene, **over)
    scene = _with_psf_overrides(scene, getattr(args, "defocus_um", None),
                                getattr(args, "psf_sigma_px", None))
    if over.get("sigma_dn") is not None and scene.noise.mode != "paper":
        log.warning("--sigma-dn sets the paper noise mode's Gaussian sigma; this scene's noise "
                    "mode is %r, where it changes nothing (add --noise paper)", scene.noise.mode)
    return scene


def _with_psf_overrides(scene, defocus_um, psf_sigma_px):
    """--defocus-um / --psf-sigma-px: set them and the PSF kind they make (a tabulated PSF
    stays one; a diffraction PSF stays one: ``airy_pillbox`` with defocus, ``airy`` without,
    the Gaussian added when sigma > 0): defocus > 0 gives the thin lens' disk, with a Gaussian
    (``gauss_pillbox``) when sigma > 0 or alone (``pillbox``) when sigma = 0; no defocus
    gives ``gaussian``."""
    if defocus_um is None and psf_sigma_px is None:
        return scene
    s = scene.sensor
    d = s.defocus_um if defocus_um is None else defocus_um
    sig = s.psf_sigma_px if psf_sigma_px is None else psf_sigma_px
    kind = s.psf_kind
    if kind in ("airy", "airy_pillbox"):  # diffraction stays on: the disk is added or removed
        kind = "airy_pillbox" if d != 0 else "airy"
    elif kind != "table":
        kind = ("gauss_pillbox" if sig > 0 else "pillbox") if d != 0 else "gaussian"
    return scene.replace(defocus_um=d, psf_sigma_px=sig, psf_kind=kind)


def write_preview(path, image: np.ndarray, *, title: str | None = None) -> Path:
    """Write a PNG preview of a frame with an asinh stretch.

    The median is taken as the background and the robust (MAD) noise sigma as the stretch's
    scale, ``asinh((image - median) / (2 sigma))``, so faint stars near the noise and bright
    trails are visible in one picture; the top 0.03 % saturates.

    Parameters
    ----------
    path : str or pathlib.Path
        The image file to write (folder created; written atomically).
    image : numpy.ndarray
        The frame, 2-D, DN (any real dtype).
    title : str, optional
        Title printed above the image.

    Returns
    -------
    pathlib.Path
        ``path`` as written.
    """
    import matplotlib
    import numpy as np

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    img = np.asarray(image, dtype=np.float64)
    lo = float(np.median(img))
    noise = max(1.4826 * float(np.median(np.abs(img - lo))), 1e-9)  # robust sigma (MAD)
    stretched = np.arcsinh(np.clip(img - lo, 0, None) / (2.0 * noise))
    vmax = max(float(np.percentile(stretched, 99.97)), 1e-9)
    fig, ax = plt.subplots(figsize=(7, 7 * img.shape[0] / img.shape[1]), dpi=110)
    ax.imshow(stretched, cmap="gray", origin="upper", interpolation="antialiased", vmin=0,
              vmax=vmax)
    ax.set_xlabel("x (column) [px]")
    ax.set_ylabel("y (row) [px]")
    if title:
        ax.set_title(title, fontsize=9)
    from starbench.eval.viz._plotting import save_figure

    return save_figure(fig, path)


def _cmd_render(args) -> int:

    from starbench.eval._frame import make_frame
    from starbench.eval.cli._json import emit_json
    from starbench.eval.viz._rerun import open_sink
    from starbench.sim import (
        check_frame_siblings,
        check_output_paths,
        labels_path,
        render,
        write_frame,
    )

    out = Path(args.out)
    fits = out.suffix.lower() in (".fits", ".fit", ".fts")
    if out.suffix.lower() != ".exr" and not fits:
        raise UsageError(f"--out must name a FRAME.exr or FRAME.fits file, got {args.out!r}")
    # every file this command writes, checked before anything is computed or written
    defects_path = out.with_suffix(".defects.parquet")
    check_output_paths(out, labels_path(out), defects_path, option="--out")
    check_frame_siblings(out, ".defects.parquet", option="--out")  # never a user's file
    if args.preview:
        check_output_paths(args.preview, option="--preview")
    scene = scene_from_args(args)
    sink = open_sink(getattr(args, "rerun", None), "starbench-render")  # fails fast w/o rerun
    try:
        frame = render(scene, renderer=args.renderer, catalog=args.catalog, seed=args.seed)
        draw = make_frame(scene, args.seed, frame=frame)  # the one frame recipe
        noisy, defects = draw.noisy_dn, draw.defects
        # which bright pixels are defects (hot pixels, cosmic-ray hits), to attribute false
        # detections: FRAME.defects.parquet, one row per pixel (row, col, kind, charge_e);
        # written with the frame in one step (all renamed into place together)
        if fits:  # the noisy frame with its true WCS (sim/io/_fits.py), labels and defects beside
            from starbench.sim import write_fits_frame

            exr, parquet = write_fits_frame(out, frame, noisy, scene,
                                            extra_meta={"seed": args.seed})
            tmp = defects_path.with_name(f".{defects_path.name}.starbench-tmp.{os.getpid()}")
            defects.to_parquet(tmp, index=False)
            os.replace(tmp, defects_path)
        else:
            exr, parquet = write_frame(out, frame, noisy, extra_meta={"seed": args.seed},
                                       extra_tables={".defects.parquet": defects})
        if sink is not None:
            sink.log_frame(timeline={"frame": 0, "omega_deg_s": float(scene.motion.omega_deg_s)},
                           images={"clean": frame.clean_e, "noisy": noisy}, truth=frame.labels)
    finally:
        if sink is not None:
            sink.close()
    if args.preview:
        m = scene.motion
        write_preview(args.preview, noisy, title=(
            f"{scene.name}: RA {scene.pointing.ra_deg} Dec {scene.pointing.dec_deg} roll "
            f"{scene.pointing.roll_deg} deg, omega {m.omega_deg_s} deg/s about {m.axis_name}, "
            f"noise {scene.noise.mode}"))
    lab = frame.labels
    summary = {
        "out": str(exr), "labels": str(parquet), "stars": int(len(lab)),
        "stars_fully_in_frame": int((lab.in_frame_fraction > 0.999).sum()),
        "omega_deg_s": scene.motion.omega_deg_s, "axis": scene.motion.axis_name,
        "median_trail_length_px": float(lab.trail_length_px.median()) if len(lab) else 0.0,
        "readout": scene.sensor.readout, "line_time_us": scene.sensor.line_time_us
        if scene.sensor.readout == "rolling" else 0.0,
        "noise": scene.noise.mode, "seed": args.seed,
        "noisy_mean_dn": float(noisy.mean()), "clean_total_e": float(frame.clean_e.sum()),
        "defects": str(defects_path), "hot_pixels": int((defects["kind"] == "hot").sum()),
        "cosmic_ray_pixels": int((defects["kind"] == "cosmic").sum()),
    }
    if "mitsuba" in frame.meta:  # Monte Carlo: the star centroids' error (px)
        summary["mc_error_px"] = frame.meta["mitsuba"]["mc_error_px"]
    if args.json:
        emit_json(summary)
    else:
        print(f"wrote {exr} and {parquet.name}: {summary['stars']} stars "
              f"({summary['stars_fully_in_frame']} wholly in frame), omega "
              f"{summary['omega_deg_s']} deg/s about {summary['axis']}, median trail "
              f"{summary['median_trail_length_px']:.1f} px, noise {summary['noise']}, "
              f"seed {args.seed}")
    return 0


def add_render(sub) -> None:
    """Add ``starbench render`` (one frame to EXR or FITS with its labels) and its options.

    Parameters
    ----------
    sub : argparse._SubParsersAction
        The ``starbench`` parser's sub-commands.
    """
    from starbench.eval.viz._rerun_mode import add_rerun_argument
    from starbench.sim import RENDERERS

    p = sub.add_parser("render", help="render one frame to EXR + labels Parquet")
    p.add_argument("--scene", default="star1000", help="scene name or TOML path")
    p.add_argument("--catalog", help="catalogue file or folder")
    p.add_argument("--ra", type=finite("--ra"), help="boresight RA, deg")
    p.add_argument("--dec", type=finite("--dec"), help="boresight Dec, deg")
    p.add_argument("--roll", type=finite("--roll"), help="roll, deg")
    p.add_argument("--omega", type=finite("--omega"), help="angular rate, deg/s")
    p.add_argument("--axis", help="x | y | z | X,Y,Z (sensor frame)")
    p.add_argument("--defocus-um", type=finite("--defocus-um"),
                   help="detector offset behind focus, um (> 0: the thin lens' blur disk; "
                        "psf_kind becomes gauss_pillbox, or pillbox with --psf-sigma-px 0)")
    p.add_argument("--psf-sigma-px", type=finite("--psf-sigma-px"),
                   help="Gaussian PSF sigma, px (0: none, with --defocus-um > 0)")
    p.add_argument("--noise", choices=["physical", "paper", "none"])
    p.add_argument("--sigma-dn", type=finite("--sigma-dn"), help="paper-mode noise sigma, DN")
    p.add_argument("--mag-limit", type=finite("--mag-limit"))
    p.add_argument("--exposure-s", type=finite("--exposure-s"))
    p.add_argument("--readout", choices=["global", "rolling"],
                   help="sensor read-out (default: the scene's; star1000: global)")
    p.add_argument("--line-time-us", type=finite("--line-time-us"),
                   help="rolling read-out: row-to-row delay, us (STAR1000: 88)")
    p.add_argument("--readout-direction", choices=["down", "up"],
                   help="rolling read-out: row 0 first (down) or last (up)")
    for c, what in (("k1", "radial r^2"), ("k2", "radial r^4"), ("p1", "tangential"),
                    ("p2", "tangential")):
        p.add_argument(f"--distortion-{c}", type=finite(f"--distortion-{c}"),
                       help=f"Brown-Conrady lens distortion {c} ({what}; dimensionless, on "
                            "normalised image coordinates; default the scene's, 0)")
    p.add_argument("--seed", type=seed, default=0)
    p.add_argument("--renderer", choices=list(RENDERERS), default="analytic")
    p.add_argument("--out", required=True,
                   help="FRAME.exr (labels go to FRAME.parquet), or FRAME.fits: the noisy "
                        "frame with its true WCS")
    p.add_argument("--preview", help="also write a PNG preview of the noisy frame")
    add_rerun_argument(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_render)


def _lens_info(scene) -> dict:
    """``lens`` (first-order data of ``optics = "lens:<name>"`` at its design wavelength) and
    ``detector_distance_mm`` (last vertex to the detector: best focus + ``defocus_um``)."""
    lens = scene.sensor.lens
    if lens is None:
        return {}
    from starbench.sim import lens_summary

    t = lens_summary(lens, fields_deg=(), defocus_mm=scene.sensor.defocus_um * 1e-3)
    return {"lens": {"name": lens.name, "wavelength_nm": t.wavelength_nm, "efl_mm": t.efl_mm,
                     "bfd_mm": t.bfd_mm, "best_focus_mm": t.best_focus_mm,
                     "entrance_pupil_diameter_mm": t.entrance_pupil_diameter_mm,
                     "f_number": t.f_number, "source": lens.source},
            "detector_distance_mm": t.detector_distance_mm}


def _cmd_scene_info(args) -> int:
    from starbench.eval.cli._json import emit_json
    from starbench.sim import radiometry_summary

    scene = scene_from_args(args)
    res = radiometry_summary(scene)
    res.update(_lens_info(scene))
    if args.json:
        emit_json(res)
    else:
        for k, v in res.items():
            print(f"{k:>24}: {v}")
    return 0


def add_scene(sub) -> None:
    p = sub.add_parser("scene", help="scene facts: field of view, radiometry, peak SNR")
    ssub = p.add_subparsers(dest="scene_cmd", required=True)
    i = ssub.add_parser("info", help="derived field of view, e- and peak SNR at the mag limit")
    i.add_argument("--scene", default="star1000", help="scene name or TOML path")
    i.add_argument("--noise", choices=["physical", "paper", "none"])
    i.add_argument("--sigma-dn", type=finite("--sigma-dn"), help="paper-mode noise sigma, DN")
    i.add_argument("--mag-limit", type=finite("--mag-limit"))
    i.add_argument("--exposure-s", type=finite("--exposure-s"))
    i.add_argument("--json", action="store_true")
    i.set_defaults(func=_cmd_scene_info)


# --------------------------------------------------------------------------- bench
def _cmd_bench_render(args) -> int:
    from starbench.eval.bench._render import bench_render
    from starbench.eval.cli._json import emit_json
    from starbench.scenes import load_scene

    repeats = args.repeats
    if repeats is None:
        repeats = 3 if args.renderer == "mitsuba" else 11
        if args.renderer == "mitsuba" and load_scene(args.scene).sensor.optics != "psf":
            repeats = 1  # a lens frame through the glass: ~100 s each on this CPU
    res = bench_render(scene=args.scene, repeats=repeats, renderer=args.renderer)
    if args.json:
        emit_json(res)
    elif "mitsuba_s" in res:
        print(f"mitsuba ({res['variant']}) through {res['optics']}, {res['stars']} stars, "
              f"{res['median_trail_length_px']:.1f} px trails: {res['mitsuba_s']:.1f} s; "
              f"analytic (atlas) {1e3 * res['analytic_s']:.1f} ms; ratio {res['ratio']:.0f}; "
              f"centroid MC error rms {res['mc_error_px_rms']:.4f} px, max "
              f"{res['mc_error_px_max']:.4f} px")
    else:
        print(f"{args.renderer} renderer, {res['stars']} stars, "
              f"{res['median_trail_length_px']:.1f} px "
              f"trails: {res['render_ms']:.2f} ms (static {res['static_render_ms']:.2f} ms); "
              f"noise ({res['noise_mode']}) {res['noise_ms']:.2f} ms per "
              f"{res['frame_px'][0]}x{res['frame_px'][1]} frame; "
              f"{res.get('reference', 'numpy reference')} {res['reference_ms']:.1f} ms; ratio "
              f"{res['ratio']:.4f}")
    return 0


def _cmd_bench_denoise(args) -> int:
    from starbench.eval.bench._denoise import bench_denoise
    from starbench.eval.cli._json import emit_json

    res = bench_denoise(repeats=args.repeats)
    if args.json:
        emit_json(res)
    else:
        for k, v in res["methods_ms"].items():
            print(f"{k:>10}: {v:8.2f} ms")
        print(f"pywt round trip {res['pywt_roundtrip_ms']:.2f} ms, skimage BayesShrink "
              f"{res['skimage_bayes_ms']:.2f} ms, "
              f"adaptthr/pywt {res['ratio_adaptthr_vs_pywt']:.3f}")
    return 0


def _simple_bench(name):
    def run(args) -> int:
        from starbench.eval.bench._processing import bench_detect, bench_restore
        from starbench.eval.cli._json import emit_json

        res = {"restore": bench_restore, "detect": bench_detect}[name](repeats=args.repeats)
        if args.json:
            emit_json(res)
        else:
            print(", ".join(f"{k} {v}" for k, v in res.items()))
        return 0

    return run


def _cmd_bench_pipeline(args) -> int:
    from starbench.eval.bench._pipeline import bench_pipeline
    from starbench.eval.cli._json import emit_json

    res = bench_pipeline(scene=args.scene, repeats=args.repeats)
    if args.json:
        emit_json(res)
    else:
        print(", ".join(f"{k} {v:.1f} ms" for k, v in res["stages_ms"].items())
              + f"; total {res['total_ms']:.1f} ms")
    return 0


def _cmd_bench_trail(args) -> int:
    from starbench.eval._errors import UsageError
    from starbench.eval.bench._trail import bench_trail
    from starbench.eval.cli._json import emit_json

    try:
        omegas = [float(v) for v in args.omega.split(",") if v.strip()]
    except ValueError:
        raise UsageError(f"--omega must be a comma-separated list of rates in deg/s, got "
                         f"{args.omega!r}") from None
    if not omegas or any(not (0.0 < w <= 60.0) for w in omegas):
        raise UsageError(f"--omega must hold rates within 0 < omega <= 60 deg/s, got "
                         f"{args.omega!r}")
    axes = [a.strip() for a in args.axis.split(",") if a.strip()]
    if not axes or any(a not in ("x", "y", "z") for a in axes):
        raise UsageError(f"--axis must be one or more of x, y, z, got {args.axis!r}")
    res = bench_trail(omegas=omegas, axes=axes, repeats=args.repeats)
    if args.json:
        emit_json(res)
    else:
        for p in res["points"]:
            print(f"{p['omega_deg_s']:g} deg/s about {p['axis']}: detect {p['detect_ms']:.1f} "
                  f"ms, trail_fit {p['trail_fit_ms']:.1f} ms (fit {p['fit_ms']:.1f}), identify "
                  f"{p['identify_ms']:.1f} ms; total {p['total_ms']:.1f} ms = "
                  f"{p['total_over_fft']} x one FFT correlation ({p['fft_ms']:.2f} ms); "
                  f"guided recovery {p['recover_ms']:.1f} ms ({p['n_recovered']} stars), "
                  f"with it {p['total_with_recover_ms']:.1f} ms")
    return 0


def _cmd_bench_startup(args) -> int:
    from starbench.eval.bench._startup import bench_startup
    from starbench.eval.cli._json import emit_json

    res = bench_startup(runs=args.runs)
    if args.json:
        emit_json(res)
    else:
        print(f"starbench --help {res['help_s']:.3f} s ({res['help_over_python']} x python -c "
              f"'import numpy' {res['python_s']:.3f} s); starbench render {res['render_s']:.3f} s "
              f"(medians of {res['runs']} processes)")
    return 0


def _cmd_bench_solve(args) -> int:
    from starbench.eval.bench._solve import bench_solve
    from starbench.eval.cli._json import emit_json

    res = bench_solve(runs=args.runs, repeats=args.repeats)
    if args.json:
        emit_json(res)
    else:
        print(f"starbench solve process {res['process_s']:.3f} s "
              f"({res['process_over_python']} x python -c 'import numpy' {res['python_s']:.3f} s);"
              f" in process: static {res['inproc_static_ms']:.1f} ms, blurred with a rate "
              f"{res['inproc_blurred_ms']:.1f} ms, no stars {res['no_match_ms']:.1f} ms, first "
              f"solve {res['first_solve_ms']:.1f} ms ({res['first_over_warm']} x warm)")
    return 0


def add_bench(sub) -> None:
    """Add ``starbench bench render|denoise|pipeline|trail|startup|solve|restore|detect``:
    speed benchmarks timed as ratios against a library floor, so they mean the same on a
    loaded or a fast machine.

    Parameters
    ----------
    sub : argparse._SubParsersAction
        The ``starbench`` parser's sub-commands.
    """
    p = sub.add_parser("bench", help="speed benchmarks (ratios against a library floor)")
    bsub = p.add_subparsers(dest="bench_cmd", required=True)
    r = bsub.add_parser("render", help="renderer (analytic or Mitsuba) and noise model")
    r.add_argument("--scene", default="star1000")
    r.add_argument("--renderer", choices=["analytic", "mitsuba"], default="analytic")
    r.add_argument("--repeats", type=count("--repeats"), default=None,
                   help="timed repeats (default 11; 3 with --renderer mitsuba, 1 on a lens scene)")
    r.add_argument("--json", action="store_true")
    r.set_defaults(func=_cmd_bench_render)
    d = bsub.add_parser("denoise", help="denoising methods vs a bare pywt round trip")
    d.add_argument("--repeats", type=count("--repeats"), default=7)
    d.add_argument("--json", action="store_true")
    d.set_defaults(func=_cmd_bench_denoise)
    pl = bsub.add_parser("pipeline", help="per-stage times for one full frame")
    pl.add_argument("--scene", default="star1000")
    pl.add_argument("--repeats", type=count("--repeats"), default=5)
    pl.add_argument("--json", action="store_true")
    pl.set_defaults(func=_cmd_bench_pipeline)
    tr = bsub.add_parser("trail", help="detection + trail_fit + identification + attitude "
                                       "of blurred frames, 1 core, vs one FFT correlation")
    tr.add_argument("--omega", default="10,20", help="rates, deg/s, comma-separated")
    tr.add_argument("--axis", default="x,z", help="rotation axes, comma-separated")
    tr.add_argument("--repeats", type=count("--repeats"), default=5)
    tr.add_argument("--json", action="store_true")
    tr.set_defaults(func=_cmd_bench_trail)
    st = bsub.add_parser("startup", help="whole-process start-up of --help and render vs "
                                         "python -c 'import numpy'")
    st.add_argument("--runs", type=count("--runs"), default=5,
                    help="processes per command (median)")
    st.add_argument("--json", action="store_true")
    st.set_defaults(func=_cmd_bench_startup)
    sv = bsub.add_parser("solve", help="starbench solve: whole process vs python -c 'import "
                                       "numpy', and in-process static / blurred / no-star")
    sv.add_argument("--runs", type=count("--runs"), default=5,
                    help="whole processes per figure (median)")
    sv.add_argument("--repeats", type=count("--repeats"), default=21,
                    help="in-process calls per figure (median)")
    sv.add_argument("--json", action="store_true")
    sv.set_defaults(func=_cmd_bench_solve)
    for name, helptext in (("restore", "Wiener restore vs a bare rfft2/irfft2 round trip"),
                           ("detect", "detection + centroiding vs sep.extract")):
        b = bsub.add_parser(name, help=helptext)
        b.add_argument("--repeats", type=count("--repeats"), default=7)
        b.add_argument("--json", action="store_true")
        b.set_defaults(func=_simple_bench(name))


def register(sub) -> None:
    """``starbench scene``, ``starbench render`` and ``starbench bench``."""
    add_scene(sub)
    add_render(sub)
    add_bench(sub)

"""CLI: ``starbench eval table3``, ``eval fig10`` and ``eval crlb`` (paper Table 3, Fig. 10,
and the centroid accuracy check against the Cramer-Rao bound)."""

from __future__ import annotations

import logging
from pathlib import Path

from starbench.eval.cli._argtypes import count, finite, seed

__all__ = ["register"]

log = logging.getLogger("starbench")


def _cmd_table3(args) -> int:
    from starbench.eval.cli._json import emit_json
    from starbench.eval.paper._table3 import format_table3, table3
    from starbench.eval.viz._rerun import sink_for

    with sink_for(args.rerun, "starbench-eval-table3") as sink:
        res = table3(omega_deg_s=args.omega, axis=args.axis, seed=args.seed, scene=args.scene,
                     restore_method=args.restore, sink=sink, calibration=args.calibration)
    if args.json:
        emit_json(res)
    else:
        print(format_table3(res))
    return 0


def _cmd_fig10(args) -> int:
    from starbench.eval._errors import UsageError
    from starbench.eval.cli._json import emit_json
    from starbench.eval.paper._fig10 import fig10, parse_omega_grid, plot_fig10

    try:
        omegas = parse_omega_grid(args.omega)
    except ValueError as exc:
        raise UsageError(str(exc)) from exc
    if args.runs < 1:
        raise UsageError(f"--runs must be >= 1, got {args.runs}")
    from starbench.eval.sweep._outdir import check_folder, claim_folder

    out = Path(args.out)
    check_folder(out, "eval-fig10")  # before the run: a foreign folder is refused at once
    rows = fig10(omegas_deg_s=omegas, runs=args.runs, seed=args.seed, axis=args.axis,
                 scene=args.scene, progress=not args.json, calibration=args.calibration)
    claim_folder(out, "eval-fig10")
    csv = out / "fig10.csv"
    rows.to_csv(csv, index=False, float_format="%.6g")
    png = plot_fig10(rows, out / "fig10.png")
    log.info("wrote %s and %s", csv, png)
    mean = rows.groupby(["method", "omega_deg_s"]).mean(numeric_only=True).reset_index()
    summary = {
        "csv": str(csv), "png": str(png), "omega_deg_s": omegas, "runs": args.runs,
        "points": [
            {k: (None if v != v else v) for k, v in r.items()}  # NaN -> null
            for r in mean[["method", "omega_deg_s", "mean_err_px", "mean_err_mid_px", "lost",
                           "false", "n_stars"]].to_dict("records")
        ],
    }
    if args.json:
        emit_json(summary)
    else:
        print(mean[["method", "omega_deg_s", "mean_err_px", "mean_err_mid_px", "lost",
                    "false"]].to_string(index=False, float_format=lambda v: f"{v:.3f}"))
        print(f"wrote {csv} and {png}")
    return 0


def _cmd_crlb(args) -> int:
    from starbench.eval._errors import UsageError
    from starbench.eval.cli._json import emit_json
    from starbench.eval.paper._crlb import MAX_DRAWS, PEAK_SNR_RANGE, crlb_monte_carlo

    lo, hi = PEAK_SNR_RANGE
    if not lo <= args.peak_snr <= hi:
        raise UsageError(f"--peak-snr must be within {lo:g} <= peak_snr <= {hi:g} (where the "
                         f"Monte Carlo RMS can be compared with the bound), got {args.peak_snr}")
    if not 10 <= args.draws <= MAX_DRAWS:
        raise UsageError(f"--draws must be a whole number within 10 <= draws <= {MAX_DRAWS}, "
                         f"got {args.draws}")
    res = crlb_monte_carlo(peak_snr=args.peak_snr, n_draws=args.draws, seed=args.seed)
    if args.json:
        emit_json(res)
    else:
        print(f"static stars at peak SNR {res['peak_snr']}: best method {res['method']} RMS "
              f"{res['rms_px']:.4f} px, CRLB {res['crlb_px']:.4f} px, ratio "
              f"{res['ratio']:.3f} (" + ", ".join(f"{k} {v:.4f}" for k, v in
                                                   res["methods"].items()) + ")")
    return 0


def register(esub) -> None:
    """Add ``starbench eval table3`` (the paper's Table 3: blurred against restored
    centroids of one frame) and its options.

    Parameters
    ----------
    esub : argparse._SubParsersAction
        The sub-commands of ``starbench eval``.
    """
    from starbench.eval.viz._rerun_mode import add_rerun_argument

    t = esub.add_parser("table3", help="paper Table 3: blurred vs restored centroids, one frame")
    t.add_argument("--omega", type=finite("--omega"), default=10.0, help="angular rate, deg/s (10)")
    t.add_argument("--axis", default="z", help="x | y | z | X,Y,Z (sensor frame; z = roll)")
    t.add_argument("--seed", type=seed, default=0, help="noise seed (0)")
    t.add_argument("--scene", default="star1000", help="scene name or TOML path")
    t.add_argument("--restore", choices=["wiener", "richardson_lucy"], default="wiener")
    t.add_argument("--calibration", choices=["dark", "dark+flat", "none"],
                   help="frame calibration before processing (default: dark in physical mode)")
    add_rerun_argument(t)
    t.add_argument("--json", action="store_true")
    t.set_defaults(func=_cmd_table3)

    f = esub.add_parser("fig10", help="paper Fig. 10: centroid error and lost stars vs omega")
    f.add_argument("--omega", default="0..10", help="A..B (inclusive, step 1), A..B:S or a,b,c")
    f.add_argument("--runs", type=count("--runs"), default=2, help="frames per rate (2)")
    f.add_argument("--seed", type=seed, default=0)
    f.add_argument("--axis", default="z")
    f.add_argument("--scene", default="star1000")
    f.add_argument("--out", default="fig10", help="output folder for fig10.csv and fig10.png")
    f.add_argument("--calibration", choices=["dark", "dark+flat", "none"],
                   help="frame calibration before processing (default: dark in physical mode)")
    f.add_argument("--json", action="store_true")
    f.set_defaults(func=_cmd_fig10)

    c = esub.add_parser("crlb", help="centroid RMS of static faint stars vs the Cramer-Rao bound")
    c.add_argument("--peak-snr", type=finite("--peak-snr"), default=5.5,
                   help="peak SNR (Table 1: 5.5)")
    c.add_argument("--draws", type=count("--draws", minimum=10, maximum=None), default=4000,
                   help="Monte-Carlo noise draws (10 .. 100000)")
    c.add_argument("--seed", type=seed, default=0)
    c.add_argument("--json", action="store_true")
    c.set_defaults(func=_cmd_crlb)

"""CLI: ``starbench eval rolling`` -- global vs rolling-shutter frames, restored with and
without knowing the read-out (:mod:`starbench.eval.paper._rolling`)."""

from __future__ import annotations

import logging
from pathlib import Path

from starbench.eval.cli._argtypes import count, seed

__all__ = ["register"]

log = logging.getLogger("starbench")


def _cmd_rolling(args) -> int:
    from starbench.eval._errors import UsageError
    from starbench.eval.cli._json import emit_json
    from starbench.eval.paper._fig10 import parse_omega_grid
    from starbench.eval.paper._rolling import (
        MATCHED_VARIANT,
        paired_errors,
        plot_rolling,
        pooled_errors,
        rolling_rows,
    )

    try:
        omegas = parse_omega_grid(args.omega)
    except ValueError as exc:
        raise UsageError(str(exc)) from exc
    from starbench.eval.sweep._outdir import check_folder, claim_folder

    out = Path(args.out)
    check_folder(out, "eval-rolling")  # before the run: a foreign folder is refused at once
    axes = [a.strip() for a in args.axes.split(",") if a.strip()]
    bad = [a for a in axes if a not in ("x", "y", "z")]
    if not axes or bad:
        raise UsageError(f"--axes must be a comma list of x, y, z, got {args.axes!r}")
    if args.runs < 1:
        raise UsageError(f"--runs must be >= 1, got {args.runs}")
    rows, stars = rolling_rows(omegas_deg_s=omegas, axes=axes, runs=args.runs,
                               seed=args.seed, scene=args.scene,
                               restore_method=args.restore, progress=not args.json,
                               star_rows=True, matched_exposure=args.matched_exposure,
                               attitudes=args.attitudes)
    claim_folder(out, "eval-rolling")
    csv = out / "rolling.csv"
    rows.to_csv(csv, index=False, float_format="%.6g")
    stars.to_csv(out / "rolling_stars.csv", index=False, float_format="%.6g")
    png = plot_rolling(rows, out / "rolling.png")
    log.info("wrote %s and %s", csv, png)
    pooled = pooled_errors(rows)
    summary = {
        "csv": str(csv), "png": str(png), "omega_deg_s": omegas, "axes": axes,
        "runs": args.runs, "scene": args.scene, "attitudes": args.attitudes,
        "points": [{k: (None if v != v else v) for k, v in r.items()}  # NaN -> null
                   for r in pooled.to_dict("records")],
        # the same stars found by both: global restored (a) vs rolling-aware restored (b)
        "paired": [{k: (None if v != v else v) for k, v in r.items()}
                   for r in paired_errors(stars).to_dict("records")],
    }
    if args.matched_exposure:  # the control: a global frame exposed as long as a rolling star
        summary["paired_matched_exposure"] = [
            {k: (None if v != v else v) for k, v in r.items()}
            for r in paired_errors(stars, a=MATCHED_VARIANT[0]).to_dict("records")]
    if args.json:
        emit_json(summary)
    else:
        print(pooled.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
        print(f"wrote {csv} and {png}")
    return 0


def register(esub) -> None:
    """Add ``starbench eval rolling`` (global against rolling-shutter read-out over the
    angular rate) and its options.

    Parameters
    ----------
    esub : argparse._SubParsersAction
        The sub-commands of ``starbench eval``.
    """
    r = esub.add_parser("rolling", help="global vs rolling-shutter frames: centroid error and "
                        "lost stars vs omega, restored with and without the read-out timing")
    r.add_argument("--omega", default="0..10", help="A..B (inclusive, step 1), A..B:S or a,b,c")
    r.add_argument("--axes", default="x,y",
                   help="rotation axes, comma list (x: along the read-out, y: across it)")
    r.add_argument("--runs", type=count("--runs"), default=2,
                   help="frames per rate and read-out (2)")
    r.add_argument("--seed", type=seed, default=0)
    r.add_argument("--scene", default="star1000_rolling",
                   help="scene (its sensor is read out both ways)")
    r.add_argument("--restore", choices=["wiener", "richardson_lucy"], default="wiener")
    r.add_argument("--out", default="out/rolling", help="folder for rolling.csv, rolling.png")
    r.add_argument("--attitudes", choices=["fixed", "random"], default="random",
                   help="one pointing drawn uniformly on SO(3) per run (random, the default: "
                   "different stars in every run), or the scene's pointing for every run "
                   "(fixed: the same few bright stars under new noise)")
    r.add_argument("--matched-exposure", action="store_true",
                   help="also restore a global frame exposed T / (1 - v tau), as long as a "
                   "rolling frame's star (the physical control of the comparison)")
    r.add_argument("--json", action="store_true")
    r.set_defaults(func=_cmd_rolling)

"""CLI: ``starbench eval identify`` (identification bench) and ``starbench catalog build-db``."""

from __future__ import annotations

import logging
import math

from starbench.eval.cli._argtypes import count, finite, seed

__all__ = ["register", "add_build_db", "parse_fov_range"]

log = logging.getLogger("starbench")


def parse_fov_range(text: str) -> tuple[float, float]:
    """Read a field of view, or a range of them, as ``--fov-deg`` gives it.

    ``"16"`` is (16, 16); ``"10..30"`` is (10, 30). The pattern database covers the range,
    so a solver is built for any field of view in it.

    Parameters
    ----------
    text : str
        ``F`` or ``A..B``, degrees.

    Returns
    -------
    tuple of float
        (smallest, largest) field of view, deg, with 0 < smallest <= largest.

    Raises
    ------
    ValueError
        Not a number or a range of two, not finite and positive, or reversed; the message
        names ``--fov-deg``.
    """
    parts = str(text).split("..")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        msg = f"--fov-deg must be F or A..B in degrees, got {text!r}"
        raise ValueError(msg) from None
    if len(vals) == 1:
        vals = vals * 2
    if len(vals) != 2 or not all(math.isfinite(v) and v > 0 for v in vals) or vals[1] < vals[0]:
        msg = f"--fov-deg must be F or A..B with 0 < A <= B degrees, got {text!r}"
        raise ValueError(msg)
    return vals[0], vals[1]


def _cmd_identify(args) -> int:
    from pathlib import Path

    from starbench.eval._errors import UsageError
    from starbench.eval._identify import identify_eval
    from starbench.eval.cli._json import emit_json
    from starbench.eval.sweep._outdir import check_folder, claim_folder

    if args.frames < 1:
        raise UsageError(f"--frames must be >= 1, got {args.frames}")
    if args.out:  # before the run: a foreign folder (or a file) is refused at once
        check_folder(args.out, "eval-identify")
    for name in ("false_fraction", "drop_fraction"):
        v = getattr(args, name)
        if not 0.0 <= v < 1.0:
            raise UsageError(f"--{name.replace('_', '-')} must be within [0, 1), got {v}")
    if not 0.0 <= args.fov_max_error < 0.5:
        raise UsageError(f"--fov-max-error must be a fraction within [0, 0.5), got "
                         f"{args.fov_max_error}")
    if args.dataset:
        from starbench.eval.sweep._identify_dataset import identify_dataset

        summary, _ = identify_dataset(args.dataset, method=args.method, catalog=args.catalog,
                                      progress=not args.json)
        if args.json:
            emit_json(summary)
        else:
            print(f"{summary['frames']} frames of {args.dataset}: correct "
                  f"{summary.get('correct_rate', float('nan')):.3f} -> {summary['out']}")
        return 0
    summary, table = identify_eval(
        frames=args.frames, attitudes=args.attitudes, omega_deg_s=args.omega, axis=args.axis,
        method=args.method, seed=args.seed, scene=args.scene, catalog=args.catalog,
        fov_max_error=args.fov_max_error, false_fraction=args.false_fraction,
        drop_fraction=args.drop_fraction, progress=not args.json)
    if args.out:
        out = claim_folder(Path(args.out), "eval-identify")
        table.to_parquet(out / "identify.parquet", index=False)
        summary["out"] = str(out / "identify.parquet")
    if args.json:
        emit_json(summary)
    else:
        print(f"{summary['frames']} frames, omega {summary['omega_deg_s']} deg/s about "
              f"{summary['axis']}: correct {summary['correct_rate']:.3f}, wrong "
              f"{summary['wrong_rate']:.3f}, none {summary['none_rate']:.3f}; median solve "
              f"{summary['median_solve_ms']:.1f} ms; attitude error median "
              f"{summary['attitude_err_arcsec_median']:.2f} arcsec; crlb_ratio "
              f"{summary['crlb_ratio']:.2f}")
        print(summary["correct_rule"])
    return 0


def register(sub) -> None:
    """Add ``starbench eval identify`` (lost-in-space identification and attitude of simulated
    frames, or of a dataset's, scored against the truth) and its options.

    Parameters
    ----------
    sub : argparse._SubParsersAction
        The sub-commands of ``starbench eval``.
    """
    p = sub.add_parser("identify", help="lost-in-space identification and attitude, scored")
    p.add_argument("--frames", type=count("--frames"), default=100)
    p.add_argument("--attitudes", choices=["fixed", "random"], default="random")
    p.add_argument("--omega", type=finite("--omega"), default=0.0, help="angular rate, deg/s")
    p.add_argument("--axis", default=None, help="rotation axis: x, y, z or 'ax,ay,az'")
    p.add_argument("--method", default=None,
                   help="processing method (default: none up to the sensor's dynamic range, "
                        "trail_matched above: the matched-filter trail detector)")
    p.add_argument("--scene", default="star1000")
    p.add_argument("--seed", type=seed, default=0)
    p.add_argument("--catalog", default=None)
    p.add_argument("--fov-max-error", type=finite("--fov-max-error"), default=0.0,
                   help="the solver is told a focal length off by up to this fraction "
                        "(uniform) and that it is uncertain by it")
    p.add_argument("--false-fraction", type=finite("--false-fraction"), default=0.0,
                   help="add false detections until they are this fraction of the list")
    p.add_argument("--drop-fraction", type=finite("--drop-fraction"), default=0.0,
                   help="remove this fraction of the detections first")
    p.add_argument("--out", default=None, help="write the per-frame table DIR/identify.parquet")
    p.add_argument("--dataset", default=None,
                   help="identify the frames of a dataset folder instead (writes "
                        "DIR/identify.parquet; --frames, --omega ... are then ignored)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_identify)


def _cmd_build_db(args) -> int:
    import time

    from starbench.catalog import load_pattern_db
    from starbench.eval._errors import UsageError
    from starbench.eval.cli._json import emit_json

    try:
        lo, hi = parse_fov_range(args.fov_deg)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    from starbench.catalog import STARS_PER_FOV_RANGE

    # a given 0 is a value to check against the range, not a request for the default
    extra = {} if args.stars_per_fov is None else {"stars_per_fov": args.stars_per_fov}
    if extra:
        s_lo, s_hi = STARS_PER_FOV_RANGE
        if not s_lo <= args.stars_per_fov <= s_hi:
            raise UsageError(f"--stars-per-fov must be within {s_lo:g} <= stars_per_fov <= "
                             f"{s_hi:g} pattern stars per (level size)^2 (the database grows "
                             f"as ~stars_per_fov^4.7), got {args.stars_per_fov:g}")
    timing: dict = {}
    db = load_pattern_db(args.catalog, fov_min_deg=lo, fov_max_deg=hi,
                         mag_limit=args.mag_limit, use_cache=True, timing=timing, **extra)
    t0 = time.perf_counter()
    load_pattern_db(args.catalog, fov_min_deg=lo, fov_max_deg=hi, mag_limit=args.mag_limit,
                    **extra)
    load_s = time.perf_counter() - t0
    res = {"path": timing["path"], "cached": timing["cached"],
           "build_or_load_s": round(timing["seconds"], 3), "load_s": round(load_s, 3),
           "fov_min_deg": lo, "fov_max_deg": hi, "mag_limit": args.mag_limit,
           "stars": db.meta["stars"], "patterns": db.meta["patterns"],
           "levels": db.meta["levels"], "build_s": round(db.meta["build_s"], 3)}
    if args.json:
        emit_json(res)
    else:
        print(f"{res['patterns']} patterns of {res['stars']} stars (V < {args.mag_limit}), "
              f"fov {lo}..{hi} deg, {len(res['levels'])} levels -> {res['path']} "
              f"({'cached' if res['cached'] else 'built'} in {res['build_or_load_s']} s; "
              f"load {res['load_s']} s)")
    return 0


def add_build_db(csub) -> None:
    """Add ``starbench catalog build-db`` (build, or load from its cache, the star-pattern
    database for a field-of-view range) and its options.

    Parameters
    ----------
    csub : argparse._SubParsersAction
        The sub-commands of ``starbench catalog``.
    """
    b = csub.add_parser("build-db", help="build (or load) the star-pattern database")
    b.add_argument("--fov-deg", default="10..30", help="field of view F or range A..B, deg")
    b.add_argument("--mag-limit", type=finite("--mag-limit"), default=7.5, help="stars with V < M")
    b.add_argument("--stars-per-fov", type=finite("--stars-per-fov"), default=None,
                   help="pattern-star density per (level size)^2 (default 30)")
    b.add_argument("--catalog", default=None)
    b.add_argument("--json", action="store_true")
    b.set_defaults(func=_cmd_build_db)

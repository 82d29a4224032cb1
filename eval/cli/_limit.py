"""CLI: ``starbench eval limit`` (each method against the physical limit; eval/_limit.py)."""

from __future__ import annotations

import logging

from starbench.eval.cli._argtypes import count, seed

__all__ = ["register"]

log = logging.getLogger("starbench")

#: the columns of the text table (``--json`` prints every key)
_TEXT_COLUMNS = (("omega_deg_s", "omega", "{:g}"), ("axis", "axis", "{}"),
                 ("method", "method", "{}"), ("frames", "frames", "{}"),
                 ("found_over_oracle", "found/oracle", "{:.3f}"),
                 ("false_per_frame", "false/frame", "{:.2f}"),
                 ("centroid_rms_over_crlb_along", "along/CRLB", "{:.2f}"),
                 ("centroid_rms_over_crlb_across", "across/CRLB", "{:.2f}"),
                 ("attitude_rms_over_crlb", "att/CRLB", "{:.2f}"),
                 ("id_correct", "id_ok", "{:.3f}"), ("id_wrong", "id_wrong", "{:.3f}"),
                 ("median_ms", "median_ms", "{:.0f}"))


def _fmt(fmt: str, v) -> str:
    if isinstance(v, float) and v != v:
        return "nan"
    return fmt.format(v)


def _cmd_limit(args) -> int:
    from starbench.eval._errors import UsageError
    from starbench.eval._limit import check_limit_options, limit_points, parse_list
    from starbench.eval.cli._json import emit_json
    from starbench.scenes import load_scene

    omegas = parse_list(args.omega)
    try:
        vals = [float(v) for v in omegas]
    except ValueError:
        raise UsageError(f"--omega must be a comma-separated list of rates in deg/s, got "
                         f"{args.omega!r}") from None
    try:
        check_limit_options(omega_deg_s=vals, axes=parse_list(args.axis),
                            frames=args.frames, methods=parse_list(args.methods))
    except ValueError as exc:
        text = str(exc)
        for name, opt in (("omega_deg_s", "--omega"), ("axis", "--axis"),
                          ("frames", "--frames"), ("methods", "--methods")):
            if text.startswith(name):
                text = opt + text[len(name):]
        raise UsageError(text) from None
    scene = load_scene(args.scene)
    points = limit_points(scene, omega_deg_s=vals, axes=parse_list(args.axis),
                          frames=args.frames, methods=parse_list(args.methods),
                          seed=args.seed, catalog=args.catalog, progress=True)
    if args.json:
        emit_json({"points": points})
        return 0
    print("  ".join(h for _, h, _ in _TEXT_COLUMNS))
    for p in points:
        print("  ".join(_fmt(f, p[k]) for k, _, f in _TEXT_COLUMNS))
    return 0


def register(sub) -> None:
    """Add ``starbench eval limit`` (each processing method against the physical limit per
    rate and axis) and its options.

    Parameters
    ----------
    sub : argparse._SubParsersAction
        The sub-commands of ``starbench eval``.
    """
    p = sub.add_parser("limit", help="each method against the physical limit (bounds, "
                                     "oracle detection, identification) per rate and axis")
    p.add_argument("--omega", default="1,2,5,10",
                   help="rates, deg/s, comma-separated (at most 100, 0 .. 60)")
    p.add_argument("--axis", default="x,y,z", help="rotation axes, comma-separated: x, y, z")
    p.add_argument("--frames", type=count("--frames"), default=10,
                   help="frames per point (random attitudes as eval identify), 1 .. 10000")
    p.add_argument("--methods", default="trail_matched,wiener",
                   help="processing methods, comma-separated (processing's PROCESS_METHODS)")
    p.add_argument("--scene", default="star1000")
    p.add_argument("--seed", type=seed, default=0)
    p.add_argument("--catalog", default=None)
    p.add_argument("--json", action="store_true",
                   help='print one JSON object {"points": [...]} on stdout')
    p.set_defaults(func=_cmd_limit)

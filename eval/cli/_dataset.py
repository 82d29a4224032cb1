"""``starbench dataset generate``: labelled frames at any scale (serial or on Dask)."""

from __future__ import annotations

from starbench.eval.cli._argtypes import count, seed

__all__ = ["register"]


def _cmd_generate(args) -> int:
    from starbench.eval._errors import UsageError
    from starbench.eval.cli._json import emit_json
    from starbench.eval.sweep._dataset import config_from_args, generate_dataset
    from starbench.eval.sweep._grammar import GRAMMAR, SweepError

    overrides = {}
    if args.axis:
        overrides["axis"] = args.axis
    try:
        cfg = config_from_args(args.scene, overrides, frames=args.frames,
                               sweeps=tuple(args.sweep or ()), attitudes=args.attitudes,
                               seed=args.seed, renderer=args.renderer, catalog=args.catalog)
        cfg.points()
    except SweepError as exc:
        raise UsageError(f"{exc}\n  grammar: {GRAMMAR}") from None
    out = args.out or f"out/dataset-{cfg.key}"
    from starbench.eval.viz._rerun import sink_for

    with sink_for(args.rerun, "starbench-dataset") as sink:
        res = generate_dataset(cfg, out, workers=args.workers, scheduler=args.scheduler,
                               no_worker_timeout_s=args.no_worker_timeout_s,
                               sink=sink)
    if args.json:
        emit_json(res)
    else:
        print(f"{res['frames']} frames ({res['new_frames']} new) in {res['wall_s']:.1f} s -> "
              f"{res['manifest']}")
    return 0


def register(sub) -> None:
    """Add ``starbench dataset generate`` (frames, labels and a manifest rendered one frame
    at a time, resumably) and its options, the cluster ones included.

    Parameters
    ----------
    sub : argparse._SubParsersAction
        The ``starbench`` parser's sub-commands.
    """
    from starbench.eval.sweep._cluster import add_cluster_arguments
    from starbench.sim import RENDERERS

    p = sub.add_parser("dataset", help="labelled datasets")
    dsub = p.add_subparsers(dest="dataset_cmd", required=True)
    g = dsub.add_parser("generate", help="render frames + labels + manifest (resumable)")
    g.add_argument("--scene", default="star1000")
    g.add_argument("--catalog")
    # a billion frames is a valid request: written one at a time, resumable
    g.add_argument("--frames", type=count("--frames", maximum=None), required=True,
                   help="number of frames")
    g.add_argument("--sweep", action="append", help="name=a..b | name=a..b:step | name=v1,v2 "
                   "(frames cycle through the grid)")
    g.add_argument("--axis", help="rotation axis x | y | z | X,Y,Z")
    g.add_argument("--attitudes", choices=["random", "fixed"], default="fixed")
    g.add_argument("--seed", type=seed, default=0)
    g.add_argument("--out", help="dataset folder (default out/dataset-<config hash>)")
    g.add_argument("--renderer", choices=list(RENDERERS), default="analytic")
    add_cluster_arguments(g)
    g.add_argument("--json", action="store_true")
    g.set_defaults(func=_cmd_generate)

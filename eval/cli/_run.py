"""``starbench eval run``: parameter sweeps with honest statistics."""

from __future__ import annotations

import logging

from starbench.eval.cli._argtypes import count, seed

log = logging.getLogger("starbench")

__all__ = ["register"]


def _cmd_run(args) -> int:
    from starbench.eval._errors import UsageError
    from starbench.eval.cli._json import emit_json
    from starbench.eval.sweep._grammar import GRAMMAR, Sweep, SweepError
    from starbench.eval.sweep._runner import DEFAULT_METHODS, RunConfig, run_sweep

    sweeps = tuple(args.sweep or ["omega=0..10"])
    try:
        for s in sweeps:
            Sweep.parse(s)
        methods = tuple(m.strip() for m in (args.methods or ",".join(DEFAULT_METHODS)).split(",")
                        if m.strip())
        _check_methods(methods)
        cfg = RunConfig(scene=args.scene, sweeps=sweeps, axis=args.axis, methods=methods,
                        runs=args.runs, seed=args.seed, renderer=args.renderer,
                        catalog=args.catalog)
        cfg.points()
    except SweepError as exc:
        raise UsageError(f"{exc}\n  grammar: {GRAMMAR}") from None
    out = args.out or f"out/run-{cfg.key}"
    if args.rerun and (args.workers or args.scheduler):
        raise UsageError("--rerun logs frames from the serial runner; drop --workers")
    from starbench.eval.viz._rerun import sink_for

    with sink_for(args.rerun, "starbench-eval-run") as sink:
        res = run_sweep(cfg, out, workers=args.workers, scheduler=args.scheduler,
                        no_worker_timeout_s=args.no_worker_timeout_s,
                        progress=True, sink=sink)
    if args.json:
        emit_json(res)
    else:
        print(f"{res['points']} points x {cfg.runs} runs x {len(cfg.methods)} methods in "
              f"{res['wall_s']:.1f} s -> {res['out']} (frames.parquet, stars.parquet, "
              f"summary.csv/.md, plots)")
        for r in res["summary"]:
            params = ", ".join(f"{k}={r[k]}" for k in r if k not in (
                "method", "method_used") and not k.startswith(("centroid", "lost", "false",
                                                                "psnr", "attitude", "id_",
                                                                "identified")))
            ce = r["centroid_err_px"]
            print(f"  {params:<24} {r['method']:<10} centroid "
                  f"{'n/a' if ce is None else f'{ce:.3f}'} px, lost {r['lost']:.1f}, "
                  f"false {r['false']:.1f}, PSNR {r['psnr_db']:.2f} dB"
                  + (f", identified {r['identified']:.2f}" if r.get("identified") is not None
                     else ""))
    return 0


def _check_methods(methods) -> None:
    from starbench.processing import PROCESS_METHODS

    bad = [m for m in methods if m not in PROCESS_METHODS]
    if bad:
        msg = f"unknown method(s) {bad}; valid: {sorted(PROCESS_METHODS)}"
        raise ValueError(msg)


def register(esub) -> None:
    """Add ``starbench eval run`` (a parameter sweep: render, noise, process, score) and its
    options, the cluster ones included.

    Parameters
    ----------
    esub : argparse._SubParsersAction
        The sub-commands of ``starbench eval``.
    """
    from starbench.eval.sweep._cluster import add_cluster_arguments
    from starbench.sim import RENDERERS

    p = esub.add_parser("run", help="sweep parameters: render, noise, process, score")
    p.add_argument("--scene", default="star1000")
    p.add_argument("--catalog", help="catalogue file or folder")
    p.add_argument("--sweep", action="append",
                   help="name=a..b | name=a..b:step | name=v1,v2 (repeat for a grid); "
                        "default omega=0..10")
    p.add_argument("--axis", help="rotation axis x | y | z | X,Y,Z (default: the scene's)")
    p.add_argument("--methods", help="comma-separated (default none,adaptthr,wiener,auto)")
    p.add_argument("--runs", type=count("--runs"), default=3, help="noise realisations per point")
    p.add_argument("--seed", type=seed, default=0)
    p.add_argument("--out", help="results folder (default out/run-<config hash>)")
    p.add_argument("--renderer", choices=list(RENDERERS), default="analytic")
    add_cluster_arguments(p)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_run)

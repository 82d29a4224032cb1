"""CLI: ``starbench eval table2`` -- the paper's Table 2 (and Fig. 5) regenerated.

See :mod:`starbench.eval.paper._table2` for the grid, the readings and the seeds.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

from starbench.eval.cli._argtypes import count, finite, seed

log = logging.getLogger("starbench")

__all__ = ["register"]


def _methods(text: str) -> tuple[str, ...]:
    return tuple(m.strip() for m in text.split(",") if m.strip())


def _json_rows(rows) -> list[dict]:
    out = []
    for r in rows.itertuples(index=False):
        se = float(r.psnr_se_db)
        paper = float(r.paper_psnr_db)
        out.append({
            "omega_deg_s": float(r.omega_deg_s), "sigma_dn": float(r.sigma_dn),
            "method": str(r.method), "psnr_db": float(r.psnr_db),
            "psnr_se_db": None if math.isnan(se) else se,
            "presegment": bool(r.presegment), "runs": int(r.runs), "axis": str(r.axis),
            "paper_psnr_db": None if math.isnan(paper) else paper,
        })
    return out


def _cmd_table2(args) -> int:
    from starbench.eval._errors import UsageError
    from starbench.eval.cli._json import emit_json
    from starbench.eval.paper._table2 import Table2Config, run_table2, table2_markdown, write_fig5

    try:
        cfg = Table2Config(
            scene=args.scene, axis=args.axis, runs=args.runs, seed=args.seed,
            methods=_methods(args.methods), presegment=args.presegment,
            segment_reading=args.segment_reading, sigma_source=args.sigma,
            threshold_dn=args.threshold_dn)
    except ValueError as exc:
        raise UsageError(str(exc)) from exc
    from starbench.eval.sweep._outdir import check_folder, claim_folder

    if args.out:  # before the run: a foreign folder is refused at once
        check_folder(args.out, "eval-table2")
    if args.figure:
        from starbench.sim import check_output_paths

        check_output_paths(args.figure, option="--figure")
    result = run_table2(cfg, progress=not args.no_progress,
                        fig5_omega_deg_s=None if args.no_figure else 0.6)
    md = table2_markdown(result)
    if args.out:
        out = claim_folder(Path(args.out), "eval-table2")
        result.rows.to_csv(out / "table2.csv", index=False, float_format="%.4f")
        result.per_run.to_csv(out / "table2_runs.csv", index=False, float_format="%.4f")
        (out / "table2.md").write_text(md + "\n", encoding="utf-8")
        log.info("wrote %s, %s and %s", out / "table2.csv", out / "table2_runs.csv",
                 out / "table2.md")
    fig_path = args.figure or (Path(args.out) / "table2_fig5.png" if args.out else None)
    if fig_path and not args.no_figure:
        written = write_fig5(result, fig_path)
        if written is None:
            log.warning("no star qualified for the Fig. 5 crop; no figure written")
        else:
            log.info("wrote %s", written)
    if args.json:
        emit_json({"rows": _json_rows(result.rows)})
    else:
        print(md)
    return 0


def register(esub) -> None:
    """Add ``starbench eval table2`` (the paper's Table 2: PSNR of every denoiser over
    sigma x omega) and its options.

    Parameters
    ----------
    esub : argparse._SubParsersAction
        The sub-commands of ``starbench eval``.
    """
    from starbench.eval.paper._table2_options import (
        DEFAULT_METHODS,
        PAPER_THRESHOLD_DN,
        PRESEGMENT_CHOICES,
        SEGMENT_READINGS,
        SIGMA_SOURCES,
    )

    p = esub.add_parser(
        "table2", help="the paper's Table 2: PSNR of every denoiser over sigma x omega",
        description="Regenerate Table 2 (sigma 70/80/90 DN x omega 0.1/1/5 deg/s, paper noise "
                    "mode): mean PSNR +- standard error over --runs seeds beside the paper's "
                    "numbers, with and without the Sec. 5.1 fixed-threshold pre-segmentation.")
    p.add_argument("--scene", default="star1000", help="scene name or TOML path")
    p.add_argument("--axis", default="z", help="rotation axis: x | y | z | X,Y,Z (default z)")
    p.add_argument("--runs", type=count("--runs"), default=4,
                   help="noise seeds per cell (default 4)")
    p.add_argument("--seed", type=seed, default=0, help="root seed (default 0)")
    p.add_argument("--methods", default=",".join(DEFAULT_METHODS),
                   help="comma-separated methods; 'noisy' is the unprocessed frame "
                        f"(default {','.join(DEFAULT_METHODS)})")
    p.add_argument("--presegment", choices=list(PRESEGMENT_CHOICES), default="both",
                   help="report the table with and/or without the Sec. 5.1 pre-segmentation "
                        "(default both)")
    p.add_argument("--segment-reading", choices=list(SEGMENT_READINGS), default="mask",
                   help="mask: zero the method's output where the noisy frame < Th (default); "
                        "input: denoise the fixed-thresholded frame")
    p.add_argument("--sigma", choices=list(SIGMA_SOURCES), default="known",
                   help="noise sigma given to the wavelet methods: the experiment's known "
                        "sigma_dn (default: Sec. 5.1 adds noise of known sigma, and the Eq. 5 "
                        "MAD estimate reads ~0.54 sigma on the clipped black background) or "
                        "the Eq. 5 estimate")
    p.add_argument("--threshold-dn", type=finite("--threshold-dn"), default=PAPER_THRESHOLD_DN,
                   help=f"fixed threshold Th, DN (default {PAPER_THRESHOLD_DN:g})")
    p.add_argument("--out", help="folder for table2.csv, table2_runs.csv, table2.md and "
                                 "table2_fig5.png")
    p.add_argument("--figure", help="write the Fig. 5 PNG here (default OUT/table2_fig5.png)")
    p.add_argument("--no-figure", action="store_true", help="skip the Fig. 5 frame")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--json", action="store_true", help="print {\"rows\": [...]} on stdout")
    p.set_defaults(func=_cmd_table2)

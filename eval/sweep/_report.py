"""Tables, summaries (mean with 95 % CI) and plots of a sweep, rebuilt from its point files."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pandas as pd

log = logging.getLogger("starbench")

__all__ = ["write_reports", "summarise", "plot_summary", "SUMMARY_METRICS", "BOUND_OF"]

# metric column -> (label for plots, unit)
SUMMARY_METRICS = {
    "centroid_err_px": ("centroid error δx+δy at the method's own instant", "px"),
    "rms_px": ("RMS radial centroid error at the method's own instant", "px"),
    "err_start_mean_px": ("δx+δy vs exposure start", "px"),
    "err_mid_mean_px": ("δx+δy vs mid-exposure", "px"),
    "err_mid_over_1px": ("lost or > 1 px from mid-exposure", "fraction"),
    "lost": ("lost stars", "count"),
    "false": ("false detections", "count"),
    "psnr_db": ("PSNR", "dB"),
    "attitude_err_arcsec": ("attitude error", "arcsec"),
    "identified": ("identified (correct, lost in space)", "fraction"),
    "id_attitude_err_arcsec": ("attitude error (identified)", "arcsec"),
}

#: metric -> the column of its Cramér-Rao bound over the same stars at the same instant
#: (eval/sweep/_runner.py ``bound_metrics``), drawn as a dashed line per method on its plots
BOUND_OF = {"centroid_err_px": "crlb_l1_px", "rms_px": "crlb_rms_px"}
#: the legend's name of each bound line
BOUND_LABEL = {"crlb_l1_px": "CRLB: an efficient Gaussian estimator's δx+δy",
               "crlb_rms_px": "CRLB of the RMS radial error"}


def summarise(frames: pd.DataFrame, param_cols: list[str]) -> pd.DataFrame:
    """Reduce the per-frame rows of a sweep to one row per point and method.

    Each of :data:`SUMMARY_METRICS` becomes its mean over the runs and the 95 % confidence
    half-width of that mean (Student t over runs); each :data:`BOUND_OF` bound its mean over
    runs. A metric or bound a point file predates is NaN.

    Parameters
    ----------
    frames : pandas.DataFrame
        One row per frame and method: ``point``, the swept columns, ``method``,
        ``method_used`` and the metric columns (units as in :data:`SUMMARY_METRICS`).
    param_cols : list of str
        The swept parameters' columns.

    Returns
    -------
    pandas.DataFrame
        One row per (point, parameters, method) in first-seen order: ``runs``,
        ``method_used`` (comma-joined), each metric and its ``<metric>_ci95``, and each bound.
    """
    from starbench.eval._metrics import mean_ci95

    rows = []
    keys = ["point", *param_cols, "method"]
    for key, g in frames.groupby(keys, sort=False, dropna=False):
        row = dict(zip(keys, key, strict=True))
        row["runs"] = int(len(g))
        row["method_used"] = ",".join(sorted(set(g["method_used"])))
        for col in SUMMARY_METRICS:
            if col not in g:  # a point file written before the column existed
                row[col] = row[f"{col}_ci95"] = float("nan")
                continue
            m, h = mean_ci95(g[col])
            row[col] = m
            row[f"{col}_ci95"] = h
        for col in BOUND_OF.values():
            row[col] = float(np.nanmean(g[col])) if col in g and g[col].notna().any() else (
                float("nan"))
        rows.append(row)
    return pd.DataFrame(rows)


def _markdown(summary: pd.DataFrame, param_cols: list[str]) -> str:
    cols = [*param_cols, "method", "method_used", "runs"]
    head = cols + [f"{SUMMARY_METRICS[c][0]} [{SUMMARY_METRICS[c][1]}]" for c in SUMMARY_METRICS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for _, r in summary.iterrows():
        vals = [str(r[c]) for c in cols]
        for c in SUMMARY_METRICS:
            m, h = r[c], r[f"{c}_ci95"]
            vals.append("n/a" if not np.isfinite(m) else (
                f"{m:.3f}" if not np.isfinite(h) else f"{m:.3f} ± {h:.3f}"))
        lines.append("| " + " | ".join(vals) + " |")
    return "\n".join(lines) + "\n"


def plot_summary(summary: pd.DataFrame, param_cols: list[str], out: Path) -> list[Path]:
    """One PNG per metric: metric vs the first swept parameter, a line per method (and per
    combination of the other swept parameters), 95 % CI bands; the centroid errors' plots
    (and the overview's centroid panel) also draw each method's Cramér-Rao bound over the
    same stars at the same instant (:data:`BOUND_OF`) as a dashed line in its colour,
    labelled "NAME: CRLB" (a note on the panel names the bound).

    Parameters
    ----------
    summary : pandas.DataFrame
        :func:`summarise`'s table.
    param_cols : list of str
        The swept parameters; the first is the x axis.
    out : pathlib.Path
        The folder the PNGs go to.

    Returns
    -------
    list of pathlib.Path
        The PNGs written (none when the first parameter is not numeric).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not param_cols:
        return []
    x = param_cols[0]
    if not pd.api.types.is_numeric_dtype(summary[x]):
        return []
    others = param_cols[1:]
    paths = []
    names = {"centroid_err_px": "centroid_err_vs", "rms_px": "rms_err_vs", "lost": "lost_vs",
             "false": "false_vs",
             "psnr_db": "psnr_vs", "attitude_err_arcsec": "attitude_err_vs",
             "identified": "identified_vs", "id_attitude_err_arcsec": "id_attitude_err_vs"}
    overview, axes = plt.subplots(2, 3, figsize=(14.0, 6.6), dpi=100)
    panel = dict(zip(("centroid_err_px", "lost", "psnr_db", "attitude_err_arcsec",
                      "identified", "id_attitude_err_arcsec"), axes.ravel(), strict=True))
    for col, (label, unit) in SUMMARY_METRICS.items():
        fig, ax = plt.subplots(figsize=(6.4, 4.0), dpi=110)
        targets = [ax] + ([panel[col]] if col in panel else [])
        groups = summary.groupby(["method", *others], sort=False) if others else summary.groupby(
            ["method"], sort=False)
        for key, g in groups:
            key = key if isinstance(key, tuple) else (key,)
            name = key[0] + "".join(f", {o}={v}" for o, v in zip(others, key[1:], strict=True))
            g = g.sort_values(x)
            y = g[col].to_numpy(dtype=float)
            h = g[f"{col}_ci95"].to_numpy(dtype=float)
            ok = np.isfinite(h)
            bound = BOUND_OF.get(col)
            b = (g[bound].to_numpy(dtype=float) if bound in g
                 else np.full(len(g), np.nan))
            for a in targets:
                line, = a.plot(g[x], y, marker="o", ms=3, label=name)
                if ok.any():
                    a.fill_between(g[x][ok], (y - h)[ok], (y + h)[ok], alpha=0.2,
                                   color=line.get_color(), lw=0)
                if np.isfinite(b).any():
                    fin = np.isfinite(b)
                    a.plot(g[x][fin], b[fin], ls="--", lw=1, color=line.get_color(),
                           label=f"{name}: CRLB")
        bound = BOUND_OF.get(col)
        drawn = bound in summary and bool(np.isfinite(summary[bound].to_numpy(float)).any())
        for a in targets:
            a.set_xlabel(x)
            a.set_ylabel(f"{label} [{unit}]")
            a.grid(alpha=0.3)
            a.legend(fontsize=7, ncol=2 if drawn else 1)
            if drawn:  # what the dashed lines are
                a.text(0.99, 0.01, f"dashed: {BOUND_LABEL[bound]} (same stars)",
                       transform=a.transAxes, ha="right", va="bottom", fontsize=7)
            a.set_title(f"{label} vs {x} (mean, 95 % CI)", fontsize=9)
        fig.tight_layout()
        p = out / f"{names.get(col, col + '_vs')}_{x}.png"
        fig.savefig(p)
        plt.close(fig)
        paths.append(p)
    overview.tight_layout()
    p = out / f"overview_vs_{x}.png"
    overview.savefig(p)
    plt.close(overview)
    paths.append(p)
    return paths


def write_reports(out: Path, cfg, points: list[dict]) -> list[dict]:
    """Gather a sweep's point files into its reports: ``frames.parquet``, ``stars.parquet``,
    ``summary.csv``, ``summary.md`` and the plots, all written atomically into ``out``.

    Points whose files are missing (not computed yet) are left out, so the reports of a run
    cut short show what it has.

    Parameters
    ----------
    out : pathlib.Path
        The results folder (point files under ``out/points/``).
    cfg : RunConfig
        The run's configuration (scene, sweeps, runs, seed: the Markdown's header).
    points : list of dict
        The sweep grid, one ``{name: value}`` per point, in point order.

    Returns
    -------
    list of dict
        The summary rows with the main columns (parameters, method, centroid error, RMS and
        their bounds, lost, false, PSNR, attitude and identification), NaN as None: the
        ``results`` of ``eval run --json``.
    """
    from starbench.eval.sweep._io import atomic_write_parquet, atomic_write_text, point_paths

    fparts, sparts = [], []
    for i in range(len(points)):
        fpath, spath = point_paths(out, i)
        if fpath.exists():
            fparts.append(pd.read_parquet(fpath))
            sparts.append(pd.read_parquet(spath))
    frames = pd.concat(fparts, ignore_index=True) if fparts else pd.DataFrame()
    stars = pd.concat(sparts, ignore_index=True) if sparts else pd.DataFrame()
    atomic_write_parquet(frames, out / "frames.parquet")
    atomic_write_parquet(stars, out / "stars.parquet")
    param_cols = list(points[0].keys()) if points else []
    summary = summarise(frames, param_cols) if len(frames) else pd.DataFrame()
    atomic_write_text(summary.to_csv(index=False), out / "summary.csv")
    atomic_write_text(
        f"# starbench eval run\n\nScene `{cfg.scene}`, sweeps {list(cfg.sweeps)}, "
        f"{cfg.runs} runs per point, seed {cfg.seed}; mean ± 95 % CI (Student t).\n\n"
        + (_markdown(summary, param_cols) if len(summary) else "(no points)\n"),
        out / "summary.md")
    if len(summary):
        plot_summary(summary, param_cols, out)
    keep = [*param_cols, "method", "method_used", "centroid_err_px", "centroid_err_px_ci95",
            "crlb_l1_px", "rms_px", "crlb_rms_px", "lost", "lost_ci95", "false", "psnr_db",
            "psnr_db_ci95", "attitude_err_arcsec",
            "identified", "id_attitude_err_arcsec"]
    records = []
    for r in summary[keep].to_dict("records") if len(summary) else []:
        records.append({k: (None if isinstance(v, float) and not np.isfinite(v) else v)
                        for k, v in r.items()})
    return records

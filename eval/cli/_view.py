"""CLI: ``starbench view PATH [--save OUT.rrd | --connect [ADDRESS]]``.

Logs a frame, a dataset or a results folder to rerun (via :mod:`starbench.eval.viz._rerun`) and
opens the native viewer, or writes the recording to an .rrd file. What PATH may be:

- ``FRAME.exr`` (with ``FRAME.parquet`` labels beside it): one frame;
- a dataset folder with ``manifest.parquet``, one row per frame, column ``exr_path`` relative
  to the folder; every numeric (non-bool) column of the manifest becomes a timeline, plus
  ``frame`` (the row number) unless the manifest has one;
- a results folder with ``frames.parquet`` (one row per frame and method): its metric
  columns are logged as ``metrics/<method>/<column>`` scalars on the timelines given by its
  parameter columns (scene field names, ``run``, ``point``, ``seed``, ``frame``; or
  ``--timelines``); an ``exr_path`` column, if any, adds the frames;
- a folder of ``*.exr`` frames without a manifest.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING

from starbench.eval.cli._argtypes import count

if TYPE_CHECKING:  # heavy imports live in the functions: building the parser stays light
    import numpy as np
    import pandas as pd

log = logging.getLogger("starbench")

__all__ = ["register", "log_path", "PARAMETER_COLUMNS"]

#: Columns of frames.parquet that index frames (timelines) besides the scene field names.
PARAMETER_COLUMNS = ("frame", "point", "run", "seed")


def register(sub) -> None:
    """Add ``starbench view`` (a frame, dataset or results folder shown in rerun) and its
    options.

    Parameters
    ----------
    sub : argparse._SubParsersAction
        The ``starbench`` parser's sub-commands.
    """
    p = sub.add_parser("view", help="open a frame, dataset or results folder in rerun")
    p.add_argument("path", help="FRAME.exr, a dataset folder (manifest.parquet) or a results "
                                "folder (frames.parquet)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--save", metavar="OUT.rrd", help="write the recording, start no viewer")
    where.add_argument("--connect", metavar="ADDRESS", nargs="?", const="",
                       help="log to a running viewer (default 127.0.0.1:9876)")
    p.add_argument("--denoise", metavar="METHOD",
                   help="also log camera/denoised/METHOD (starbench.processing.denoise)")
    p.add_argument("--detect", action="store_true",
                   help="also detect and centroid the stars (of the denoised frame with "
                        "--denoise, else the noisy one) and show them matched to the truth")
    p.add_argument("--timelines", help="comma-separated columns of frames.parquet to use as "
                                       "timelines (default: its parameter columns)")
    p.add_argument("--max-frames", type=count("--max-frames", maximum=None), default=None,
                   help="log at most N frames")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_view)


def _cmd_view(args) -> int:
    from starbench.eval._errors import UsageError
    from starbench.eval.cli._json import emit_json
    from starbench.eval.viz._rerun import RerunMode, open_sink, parse_rerun_mode

    if args.max_frames is not None and args.max_frames < 1:
        raise UsageError(f"--max-frames must be >= 1, got {args.max_frames}")
    from starbench.eval.viz._rerun import RerunUnavailableError, rerun_available
    from starbench.eval.viz._rerun_mode import INSTALL_HINT

    if not rerun_available():  # a usage error that says how to install it, before anything
        msg = f"starbench view needs the optional package rerun-sdk: {INSTALL_HINT}"
        raise RerunUnavailableError(msg)
    path = Path(args.path)
    _check_viewable(path)  # before the sink: a bad path leaves no .rrd behind
    if args.save:
        mode = parse_rerun_mode(f"save:{args.save}")
    elif args.connect is not None:
        mode = parse_rerun_mode(f"connect:{args.connect}" if args.connect else "connect")
    else:
        mode = RerunMode("spawn")
    timelines = ([c.strip() for c in args.timelines.split(",") if c.strip()]
                 if args.timelines else None)
    final = None
    if mode.kind == "save":  # written under a temporary name, renamed when complete
        from starbench.sim import check_output_paths, temporary_path

        final = Path(mode.target)
        check_output_paths(final, option="--save")
        mode = RerunMode("save", str(temporary_path(final)))
    sink = open_sink(mode, "starbench-view")
    ok = False
    try:
        summary = log_path(sink, path, detect=args.detect, denoise=args.denoise,
                           timelines=timelines, max_frames=args.max_frames)
        ok = True
    finally:
        sink.close()
        if final is not None:
            if ok:
                Path(mode.target).replace(final)
            else:  # no partial recording left behind
                Path(mode.target).unlink(missing_ok=True)
    if final is not None:
        mode = RerunMode("save", str(final))
    summary["mode"] = mode.kind
    summary["entities"] = sink.entity_paths
    if mode.kind == "save":
        summary["out"] = str(mode.target)
        summary["rrd_bytes"] = Path(mode.target).stat().st_size
    if args.json:
        emit_json(summary)
    else:
        where = (f"wrote {summary['out']}" if mode.kind == "save"
                 else f"sent to the viewer ({mode.kind})")
        print(f"{path}: {', '.join(summary['kinds'])}; {summary['frames']} frames, "
              f"{summary['metric_rows']} metric rows, {len(summary['entities'])} entities; "
              f"{where}")
    return 0


def _check_viewable(path: Path) -> None:
    """An OSError naming what is wrong unless ``path`` is a starbench frame or a folder of
    frames, a dataset or results."""
    import errno

    if not path.exists():
        raise FileNotFoundError(errno.ENOENT, f"no such frame, dataset or results folder: {path}")
    if path.is_dir():
        if not ((path / "manifest.parquet").exists() or (path / "frames.parquet").exists()
                or any(path.glob("*.exr"))):
            msg = (f"{path} holds no manifest.parquet (a dataset), frames.parquet (results) "
                   f"or *.exr frames")
            raise FileNotFoundError(errno.ENOENT, msg)
        return
    import OpenEXR

    try:
        with OpenEXR.File(str(path), header_only=True) as f:
            f.header()
    except (RuntimeError, ValueError) as exc:  # OpenEXR's errors for a damaged file
        msg = f"{path}: not a readable OpenEXR file (truncated or damaged: {exc})"
        raise OSError(errno.EIO, msg) from None


# --------------------------------------------------------------------------- readers
def log_path(sink, path, *, detect: bool = False, denoise: str | None = None,
             timelines: list[str] | None = None, max_frames: int | None = None) -> dict:
    """Log what ``path`` holds (see the module notes) to ``sink``.

    Parameters
    ----------
    sink : starbench.eval.viz._rerun.RerunSink
    path : path-like
        FRAME.exr, a dataset folder, a results folder or a folder of .exr frames.
    detect : bool
        Also detect and centroid stars (``starbench.processing``) in the denoised frames, or
        the noisy ones without ``denoise``; logged as ``camera/detections/<denoise or
        'detect'>`` with ``metrics/<same>/{found,lost,false,centroid_rms_px}``.
    denoise : str, optional
        Also log ``camera/denoised/<denoise>``, a :func:`starbench.processing.denoise` method.
    timelines : list of str, optional
        Columns of frames.parquet used as timelines.
    max_frames : int, optional
        Log at most this many frames.

    Returns
    -------
    dict
        ``path``, ``kinds`` (what was found), ``frames``, ``metric_rows``.
    """
    import pandas as pd

    path = Path(path)
    out = {"path": str(path), "kinds": [], "frames": 0, "metric_rows": 0}
    if path.is_file():
        if path.suffix.lower() != ".exr":
            msg = f"view takes FRAME.exr or a folder, got {str(path)!r}"
            raise ValueError(msg)
        _log_exr(sink, path, {"frame": 0}, detect=detect, denoise=denoise)
        out["kinds"].append("frame")
        out["frames"] = 1
        return out
    manifest, results = path / "manifest.parquet", path / "frames.parquet"
    if manifest.exists():
        out["frames"] += _log_dataset(sink, path, pd.read_parquet(manifest), detect=detect,
                                      denoise=denoise, max_frames=max_frames)
        out["kinds"].append("dataset")
    if results.exists():
        rows, frames = _log_results(sink, path, pd.read_parquet(results), timelines=timelines,
                                    detect=detect, denoise=denoise, max_frames=max_frames,
                                    frames_done=out["frames"] > 0)
        out["metric_rows"] += rows
        out["frames"] += frames
        out["kinds"].append("results")
    if not out["kinds"]:
        exrs = sorted(path.glob("*.exr"))
        if not exrs:
            msg = (f"{path} holds no manifest.parquet (a dataset), frames.parquet (results) "
                   "or *.exr frames")
            raise FileNotFoundError(msg)
        for k, exr in enumerate(exrs[:max_frames]):
            _log_exr(sink, exr, {"frame": k}, detect=detect, denoise=denoise)
        out["kinds"].append("frames")
        out["frames"] = len(exrs[:max_frames])
    return out


def _timeline_of(row: pd.Series, columns: list[str]) -> dict:
    import numpy as np

    tl = {}
    for c in columns:
        v = row[c]
        if isinstance(v, np.integer | int) and not isinstance(v, bool | np.bool_):
            tl[c] = int(v)
        elif v is not None and np.isfinite(float(v)):
            tl[c] = float(v)
    return tl


def _numeric_columns(table: pd.DataFrame) -> list[str]:
    import pandas as pd

    return [c for c in table.columns
            if pd.api.types.is_numeric_dtype(table[c]) and not pd.api.types.is_bool_dtype(table[c])]


def _log_exr(sink, exr: Path, timeline: dict, *, detect: bool, denoise: str | None = None,
             metrics: dict | None = None):
    from starbench.sim import read_frame

    frame, noisy = read_frame(exr)
    images = {"clean": frame.clean_e}
    if noisy is not None:
        images["noisy"] = noisy
    truth = frame.labels if len(frame.labels.columns) else None
    detections, metrics = {}, dict(metrics or {})
    work, name = noisy, "detect"
    if denoise and noisy is not None:
        from starbench.processing import denoise as denoise_image

        work = images[f"denoised/{denoise}"] = denoise_image(noisy, denoise)
        name = denoise
    if detect and work is not None:
        det, extra = _detect(work, frame, method=name)
        detections[name] = det
        metrics.update({f"{name}/{k}": v for k, v in extra.items()})
    sink.log_frame(timeline=timeline, images=images, truth=truth, detections=detections,
                   metrics=metrics)


def _detect(work: np.ndarray, frame, *, method: str) -> tuple[pd.DataFrame, dict]:
    """Detections (x_px, y_px, matched, truth_index) of a frame and their scores: the one
    scorer (:func:`starbench.eval.score`, truth at mid-exposure: the light centre of a blurred
    trail) when the EXR carries its scene and labels, the detection count otherwise."""
    import numpy as np
    import pandas as pd

    from starbench.processing import ProcessResult, centroid, detect

    found = detect(work)
    cen = centroid(work, found) if len(found) else pd.DataFrame({"x": [], "y": []})
    det = pd.DataFrame({"x_px": cen["x"].to_numpy(float), "y_px": cen["y"].to_numpy(float)})
    truth = frame.labels if len(frame.labels.columns) else None
    scene_doc = (frame.meta or {}).get("scene")
    if truth is None or not len(truth) or not scene_doc:
        det["matched"] = False
        det["truth_index"] = -1
        return det, {"detections": float(len(det))}
    from starbench.eval._score import score
    from starbench.scenes import scene_from_dict

    scene = scene_from_dict(scene_doc)
    res = ProcessResult(image=np.asarray(work, np.float32), detections=det, method=method,
                        truth_anchor="mid", timings_ms={})
    sc = score(res, frame, scene)
    truth_index = np.full(len(det), -1, dtype=int)
    st = sc.stars
    xy = det[["x_px", "y_px"]].to_numpy()
    for k in np.flatnonzero(st["found"].to_numpy()):  # each found star's own detection
        j = np.flatnonzero((xy[:, 0] == st["x_px"].iat[k]) & (xy[:, 1] == st["y_px"].iat[k]))
        truth_index[j[:1]] = k
    det["truth_index"] = truth_index
    det["matched"] = sc.matched
    m = sc.metrics
    return det, {"found": float(m["found"]), "lost": float(m["lost"]),
                 "false": float(m["false"]), "centroid_rms_px": m["err_mid_rms_px"],
                 "centroid_err_mid_px": m["err_mid_mean_px"]}


def _log_dataset(sink, folder: Path, manifest: pd.DataFrame, *, detect: bool,
                 denoise: str | None, max_frames: int | None) -> int:
    if "exr_path" not in manifest.columns:
        msg = f"{folder / 'manifest.parquet'} has no exr_path column: {list(manifest.columns)}"
        raise ValueError(msg)
    from starbench.eval.sweep._dataset import verify_frame_files

    cols = _numeric_columns(manifest)
    rows = manifest.iloc[:max_frames] if max_frames else manifest
    for k, (_, row) in enumerate(rows.iterrows()):
        tl = _timeline_of(row, cols)
        tl.setdefault("frame", k)
        verify_frame_files(folder, row.to_dict())  # the sha256 the manifest records, if any
        _log_exr(sink, folder / str(row["exr_path"]), tl, detect=detect, denoise=denoise)
    return len(rows)


def _parameter_columns(table: pd.DataFrame) -> list[str]:
    from starbench.scenes import valid_names

    names = set(valid_names()) | set(PARAMETER_COLUMNS)
    return [c for c in _numeric_columns(table) if c in names]


def _log_results(sink, folder: Path, table: pd.DataFrame, *, timelines: list[str] | None,
                 detect: bool, denoise: str | None, max_frames: int | None,
                 frames_done: bool) -> tuple[int, int]:
    """Metrics of frames.parquet as scalars; returns (rows logged, frames logged)."""
    import numpy as np
    import pandas as pd

    if timelines is None:
        timelines = _parameter_columns(table)
    missing = sorted(set(timelines) - set(table.columns))
    if missing:
        msg = f"--timelines: frames.parquet has no columns {missing}; it has {list(table.columns)}"
        raise ValueError(msg)
    metric_cols = [c for c in table.columns if c not in timelines and c != "exr_path"
                   and (pd.api.types.is_numeric_dtype(table[c]))]
    if "frame" not in timelines:
        # One frame per distinct combination of the parameter values, in order of appearance.
        key = table[timelines].astype(str).agg("|".join, axis=1) if timelines else None
        frame_no = (pd.factorize(key)[0] if key is not None else np.arange(len(table)))
    else:
        frame_no = None
    method = table["method"].astype(str) if "method" in table.columns else None
    n_frames, seen = 0, set()
    for k, (_, row) in enumerate(table.iterrows()):
        tl = _timeline_of(row, timelines)
        if frame_no is not None:
            tl["frame"] = int(frame_no[k])
        prefix = f"{method.iloc[k]}/" if method is not None else ""
        metrics = {f"{prefix}{c}": float(row[c]) for c in metric_cols}
        exr = row.get("exr_path") if "exr_path" in table.columns else None
        if exr is not None and not frames_done and exr not in seen and (
                max_frames is None or n_frames < max_frames):
            seen.add(exr)
            n_frames += 1
            _log_exr(sink, folder / str(exr), tl, detect=detect, denoise=denoise, metrics=metrics)
        else:
            sink.log_frame(timeline=tl, metrics=metrics)
    return len(table), n_frames

"""The sweep runner behind ``starbench eval run``: render, noise, process, score.

Every (point, run) is a pure task: the configuration and the seed go in, metric rows come
out. The noise seed is derived with ``numpy.random.SeedSequence([seed, point, run])`` so any
frame can be regenerated alone (:func:`regenerate_frame`). Points are written to
``DIR/points/`` atomically as they finish, so an interrupted run resumes where it stopped and
never trusts a partial file; the tables, summary and plots are rebuilt from those files.

Each point file carries a tag (:func:`point_tag`: a hash of the run's configuration, the
point's index and its parameters) in its Parquet metadata; a resumed run keeps a point file
only when its tag is the one this run would write, whatever ``run.json`` says (or if it is
missing or corrupt), so a folder never reports another run's numbers.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from dataclasses import asdict, dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np
import pandas as pd

from starbench.eval._frame import make_frame
from starbench.eval._identify import sweep_metrics
from starbench.eval._reference import reference_frames_dn
from starbench.eval._score import score
from starbench.eval.sweep._grammar import METHOD_PARAMS, Sweep, grid
from starbench.eval.sweep._io import (
    atomic_write_parquet,
    atomic_write_text,
    point_paths,
    read_parquet_tag,
)
from starbench.scenes import load_scene
from starbench.sim import field_stars, render

__all__ = ["RunConfig", "compute_point", "run_sweep", "regenerate_frame", "point_tag",
           "DEFAULT_METHODS", "RUN_FOLDER_KIND"]

log = logging.getLogger("starbench")

DEFAULT_METHODS = ("none", "adaptthr", "wiener", "auto")
#: most noise realisations per point (``--runs``)
MAX_RUNS = 10_000
#: the kind of folder ``eval run`` writes (its marker, eval/sweep/_outdir.py)
RUN_FOLDER_KIND = "eval-run"


@dataclass(frozen=True)
class RunConfig:
    """Everything that defines a sweep's results (its hash, :attr:`key`, names the run).

    Parameters
    ----------
    scene : str
        A bundled scene name or a TOML path.
    sweeps : tuple of str
        Sweeps in the grammar of ``starbench eval run --sweep`` (``"omega=0..10"``).
    axis : str, optional
        Rotation axis overriding the scene's.
    methods : tuple of str
        Processing methods scored at every point.
    runs : int
        Noise realisations per point (1..10000; a point's rows are held in memory until written).
    seed : int
        The run's seed (frame ``(seed, point, run)``).
    renderer : {"analytic", "mitsuba"}
        Renderer of the clean frames.
    match_radius_px : float
        Detection-to-truth matching radius, px.
    catalog : str, optional
        Catalogue file or folder; None: the default source.
    extra : dict
        Free-form values recorded with the configuration (and so part of its hash); the runner
        reads none of them.

    Raises
    ------
    ValueError
        ``runs`` out of range or no method.
    """

    scene: str = "star1000"
    sweeps: tuple[str, ...] = ("omega=0..10",)
    axis: str | None = None
    methods: tuple[str, ...] = DEFAULT_METHODS
    runs: int = 3
    seed: int = 0
    renderer: str = "analytic"
    match_radius_px: float = 3.0
    catalog: str | None = None
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        if int(self.runs) != self.runs or not 1 <= self.runs <= MAX_RUNS:
            msg = (f"runs must be a whole number within 1 <= runs <= {MAX_RUNS} (a point's "
                   f"rows are held in memory until it is written), got {self.runs!r}")
            raise ValueError(msg)
        if not self.methods:
            msg = "methods must name at least one method"
            raise ValueError(msg)

    def to_json(self) -> str:
        """The configuration as canonical JSON (sorted keys): what ``run.json`` holds.

        Returns
        -------
        str
            The text :attr:`key` hashes.
        """
        d = asdict(self)
        d["sweeps"] = list(self.sweeps)
        d["methods"] = list(self.methods)
        return json.dumps(d, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> RunConfig:
        """The configuration :meth:`to_json` wrote.

        Parameters
        ----------
        text : str

        Returns
        -------
        RunConfig
        """
        d = json.loads(text)
        d["sweeps"] = tuple(d["sweeps"])
        d["methods"] = tuple(d["methods"])
        return cls(**d)

    @property
    def key(self) -> str:
        """16 hex digits of the sha256 of :meth:`to_json`."""
        return hashlib.sha256(self.to_json().encode()).hexdigest()[:16]

    def points(self) -> list[dict]:
        """The sweep's grid: one dict of parameter values per point, in run order.

        Returns
        -------
        list of dict
        """
        return grid([Sweep.parse(s) for s in self.sweeps])

    def base_scene(self):
        """The scene every point starts from (``axis`` applied).

        Returns
        -------
        starbench.scenes.Scene
        """
        base = load_scene(self.scene)
        return base.replace(axis=self.axis) if self.axis else base


def _split(params: dict) -> tuple[dict, dict]:
    """(scene parameters, processing parameters) of a sweep point. Sweeping a gyro error
    (``gyro_bias_deg_s`` ...) makes the gyro the rate source of that point
    (``omega_source = 'gyro'``), as a scene's ``[gyro]`` keys do."""
    from starbench.sim import GYRO_PARAMS

    scene_p = {k: v for k, v in params.items() if k not in METHOD_PARAMS}
    method_p = {k: v for k, v in params.items() if k in METHOD_PARAMS}
    if any(k in scene_p for k in GYRO_PARAMS):
        scene_p.setdefault("omega_source", "gyro")
    return scene_p, method_p


@lru_cache(maxsize=32)
def _stars_for(scene_key) -> pd.DataFrame:
    scene, catalog = scene_key
    return field_stars(scene, catalog=catalog)


def _stars(scene, catalog):
    # The field depends on pointing, magnitude limit, exposure and the rate (trail margin).
    key_scene = scene.replace(mode="none", sigma_dn=0.0)
    return _stars_for((key_scene, catalog))


def regenerate_frame(cfg: RunConfig, point_index: int, run: int):
    """The scene, clean frame and noisy frame of one (point, run), exactly as the sweep made
    them: the same scene parameters and the frame seed ``(seed, point_index, run)``, so a
    result can be looked at again without storing its frames.

    Parameters
    ----------
    cfg : RunConfig
        The run's configuration (as in its ``run.json``).
    point_index : int
        Index of the point in the sweep grid.
    run : int
        Noise realisation, 0 .. ``cfg.runs`` - 1.

    Returns
    -------
    scene : starbench.scenes.Scene
        The point's scene.
    frame : starbench.sim.Frame
        The rendered frame (clean electrons and labels).
    noisy : numpy.ndarray
        The noisy frame, DN.
    """
    params = cfg.points()[point_index]
    scene_p, _ = _split(params)
    scene = cfg.base_scene().replace(**scene_p)
    draw = make_frame(scene, (cfg.seed, point_index, run), stars=_stars(scene, cfg.catalog),
                      renderer=cfg.renderer)
    return scene, draw.frame, draw.noisy_dn


def compute_point(cfg_json: str, point_index: int, params: dict, sink=None) -> dict:
    """Render, process and score every run and method of one sweep point.

    Each run draws frame ``(seed, point_index, run)``; every method processes the same noisy
    frame (calibration and background prepared once) and is scored against the truth, with
    the Cramér-Rao bounds of its stars and the identification metrics added. Pure: the same
    arguments give the same rows (timings aside), so a retried task on another worker
    produces the same results.

    Parameters
    ----------
    cfg_json : str
        The :class:`RunConfig` as JSON (what a Dask task carries).
    point_index : int
        Index of the point in the sweep grid (its seeds).
    params : dict
        The point's swept values, ``{name: value}``: scene fields and processing parameters
        (``wiener_balance``, ``threshold_sigma``, ``calibrate``).
    sink : RerunSink, optional
        When given, run 0's images, truth, detections and main metrics are logged to it.

    Returns
    -------
    dict
        ``frames``: one dict per (run, method) with ``point``, ``run``, the parameters,
        ``method``, the metrics (centroid error px, lost, false, PSNR dB, bounds,
        identification ...), the rate given to processing and the stage times (ms);
        ``stars``: a DataFrame of the per-star scores of every run and method, with their
        bounds (px).
    """
    from starbench.processing import ProcessOptions, prepare_frame, process
    from starbench.sim import calibration_for

    cfg = RunConfig.from_json(cfg_json)
    scene_p, method_p = _split(params)
    scene = cfg.base_scene().replace(**scene_p)
    stars = _stars(scene, cfg.catalog)
    options = {}
    if "wiener_balance" in method_p:
        options["balance"] = method_p["wiener_balance"]
    if "threshold_sigma" in method_p:
        options["threshold_sigma"] = method_p["threshold_sigma"]
    calibration = None
    if "calibrate" in method_p:  # --sweep calibrate=0,1: without / with the master dark
        calibration = "dark" if method_p["calibrate"] else "none"
    options = ProcessOptions(**options)
    noise = calibration_for(scene, calibration)
    camera = scene.camera
    # restored frames' PSNR reference: the static frame at t = 0 for a global shutter; a
    # rolling frame's is built from its labels (each star at its own start; eval/_reference.py)
    static = (render(scene.replace(omega_deg_s=0.0), stars, renderer=cfg.renderer)
              if scene.sensor.readout == "global" else None)
    frames, star_rows = [], []
    bounds = None  # the per-star trail bounds: noise-free, the same for every run
    for run in range(cfg.runs):
        t0 = time.perf_counter()
        frame = render(scene, stars, renderer=cfg.renderer)
        t1 = time.perf_counter()
        if bounds is None or len(bounds) != len(frame.labels):
            bounds = _bounds(scene, frame.labels)
        draw = make_frame(scene, (cfg.seed, point_index, run), frame=frame)
        noisy = draw.noisy_dn
        t2 = time.perf_counter()
        refs = reference_frames_dn(frame, scene,
                                   static_e=None if static is None else static.clean_e)
        static_dn = refs["start"]  # psnr_static_db's reference
        proc_rate, rate = _rate_source(scene, cfg.seed, point_index, run)
        images, dets = {"clean": refs["mid"], "noisy": noisy}, {}
        # calibration, background and the plain detection pass, once for every method
        t_prep = time.perf_counter()
        prep = prepare_frame(noisy, noise=noise)
        prepare_ms = 1e3 * (time.perf_counter() - t_prep)
        for method in cfg.methods:
            t3 = time.perf_counter()
            res = process(noisy, camera, proc_rate, method=method, noise=noise, options=options,
                          prepared=prep)
            t4 = time.perf_counter()
            sc = score(res, draw, scene, radius_px=cfg.match_radius_px, static_dn=static_dn,
                       clean_ref_dn=refs["mid"])
            metrics, srows = dict(sc.metrics), sc.stars.copy()
            metrics.update(bound_metrics(bounds, srows, res.truth_anchor))
            for c in STAR_BOUND_COLUMNS:
                srows[c] = bounds[c].to_numpy()
            # identification from the detections alone (eval/_identify.py)
            metrics.update(sweep_metrics(scene, frame, res, noisy, catalog=cfg.catalog))
            t5 = time.perf_counter()
            row = {"point": point_index, "run": run, **params, "method": method, **metrics,
                   **rate,
                   "render_ms": 1e3 * (t1 - t0), "noise_ms": 1e3 * (t2 - t1),
                   "prepare_ms": prepare_ms,
                   "process_ms": 1e3 * (t4 - t3), "score_ms": 1e3 * (t5 - t4)}
            for k, v in res.timings_ms.items():
                row[f"{k}_ms"] = float(v)
            frames.append(row)
            srows.insert(0, "method", method)
            srows.insert(0, "run", run)
            srows.insert(0, "point", point_index)
            for k, v in params.items():
                srows[k] = v
            star_rows.append(srows)
            if sink is not None and run == 0:
                kind = "restored" if res.truth_anchor == "start" else "denoised"
                if method != "none":
                    images[f"{kind}/{method}"] = res.image
                d = res.detections.copy()
                d["matched"] = sc.matched
                dets[method] = d
        if sink is not None and run == 0:
            sink.log_frame(timeline={**{k: v for k, v in params.items()
                                        if isinstance(v, int | float)}, "frame": point_index},
                           images=images, truth=frame.labels, detections=dets,
                           metrics={f"{r['method']}/{k}": r[k] for r in frames
                                    if r["run"] == 0 for k in ("centroid_err_px", "lost",
                                                                "psnr_db")})
    return {"frames": frames, "stars": pd.concat(star_rows, ignore_index=True)
            if star_rows else pd.DataFrame()}


#: the per-star trail bounds (eval/_trail_bound.py) each sweep star row carries, px
STAR_BOUND_COLUMNS = ("crlb_along_px", "crlb_across_px", "crlb_along_start_px",
                      "crlb_across_start_px")


def _bounds(scene, labels: pd.DataFrame) -> pd.DataFrame:
    """Every in-frame star's trail bounds (``all_bounds``: the found stars of every method
    have one, not only the oracle-detectable ones; ~1 s a star1000 frame)."""
    from starbench.eval._trail_bound import star_bounds

    return star_bounds(scene, labels, all_bounds=True).reset_index(drop=True)


def bound_metrics(bounds: pd.DataFrame, stars: pd.DataFrame, anchor: str) -> dict:
    """The Cramér-Rao bounds of a frame's two centroid-error figures, over the very stars
    those are averaged over (found scored stars) at the method's anchor instant.

    With C the star's position covariance bound at the anchor (eval/_trail_bound.py) and
    tr C = crlb_along^2 + crlb_across^2:

    - ``crlb_rms_px`` = sqrt(mean tr C), a lower bound on ``rms_px`` (RMS Euclidean error) of
      any unbiased estimator, since E|e|^2 >= tr C per star;
    - ``crlb_l1_px`` = mean sqrt(2/pi) (sqrt C_xx + sqrt C_yy): the ``centroid_err_px``
      (mean |dx| + |dy|) of an efficient unbiased estimator with Gaussian errors
      (E|X| = sqrt(2/pi) sigma for X ~ N(0, sigma^2)); a heavier-tailed estimator can go below it.

    ``crlb_stars`` counts the stars with a bound (NaN bounds: noise mode 'none').

    Parameters
    ----------
    bounds : pandas.DataFrame
        ``star_bounds(scene, labels, all_bounds=True)``, row for row with ``stars``.
    stars : pandas.DataFrame
        The scorer's per-star table (``found``, ``in_frame``).
    anchor : {"start", "mid"}
        The instant the method's centroids estimate (``ProcessResult.truth_anchor``).

    Returns
    -------
    dict
        ``crlb_rms_px``, ``crlb_l1_px`` (px; NaN with no bounded star) and ``crlb_stars``.
    """
    inst = "start" if anchor == "start" else "mid"
    xx = bounds[f"crlb_{inst}_xx_px2"].to_numpy(float)
    yy = bounds[f"crlb_{inst}_yy_px2"].to_numpy(float)
    use = (stars["found"].to_numpy(bool) & stars["in_frame"].to_numpy(bool)
           & np.isfinite(xx) & np.isfinite(yy))
    if not use.any():
        return {"crlb_rms_px": float("nan"), "crlb_l1_px": float("nan"), "crlb_stars": 0}
    xx, yy = np.maximum(xx[use], 0.0), np.maximum(yy[use], 0.0)
    return {"crlb_rms_px": float(np.sqrt(np.mean(xx + yy))),
            "crlb_l1_px": float(np.mean(np.sqrt(2.0 / np.pi) * (np.sqrt(xx) + np.sqrt(yy)))),
            "crlb_stars": int(use.sum())}


def _rate_source(scene, seed: int, point: int, run: int):
    """(the Rate given to processing, row fields): the scene's rate source ([gyro] keys,
    sim/tracks/_gyro.py): the truth, or the gyro's reading, its draws from SeedSequence([seed,
    point,
    run, 3]) (apart from the noise stream)."""
    from starbench.sim import processing_rate

    rng = np.random.default_rng(np.random.SeedSequence([seed, point, run, 3]))
    return processing_rate(scene, rng)


# --------------------------------------------------------------------------- files
def point_tag(cfg: RunConfig, i: int, params: dict) -> str:
    """What point ``i``'s files were computed for, as a hash a resumed run compares before
    reusing them.

    Parameters
    ----------
    cfg : RunConfig
        The run's configuration; its sweep strings are left out (they only enumerate the
        points, which ``i`` and ``params`` already say).
    i : int
        Point index (its seeds).
    params : dict
        The point's swept values.

    Returns
    -------
    str
        sha256 hex digest of the configuration, index and parameters (sorted-key JSON).
    """
    conf = json.loads(cfg.to_json())
    conf.pop("sweeps")
    doc = {"config": conf, "point": int(i), "params": params}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()


#: columns every point's frames file must hold (besides the swept parameters)
POINT_FRAME_COLUMNS = ("point", "run", "method", "psnr_db", "centroid_err_px", "lost", "false")


def _point_ok(out: Path, i: int, cfg: RunConfig, params: dict) -> bool:
    """True when point ``i``'s files are complete and hold what this run writes; otherwise
    they are removed (with a warning naming what is wrong) and the point is computed again.
    A resumed run never trusts a file it cannot check."""
    fpath, spath = point_paths(out, i)
    if not fpath.exists():
        return False
    try:
        want_tag = point_tag(cfg, i, params)
        for path in (fpath, spath):
            tag = read_parquet_tag(path)
            if tag != want_tag:
                msg = (f"{path.name} was computed for other parameters (tag "
                       f"{str(tag)[:12]}, this point's is {want_tag[:12]})" if tag else
                       f"{path.name} does not record what it was computed for")
                raise ValueError(msg)
        frames = pd.read_parquet(fpath)
        pd.read_parquet(spath)
        missing = [c for c in (*POINT_FRAME_COLUMNS, *params) if c not in frames.columns]
        if missing:
            msg = f"missing columns {missing}"
            raise ValueError(msg)
        want = cfg.runs * len(cfg.methods)
        if len(frames) != want or set(frames["point"]) != {i}:
            msg = (f"{len(frames)} rows for point(s) {sorted(set(frames['point']))}, expected "
                   f"{want} rows for point {i}")
            raise ValueError(msg)
        if set(frames["method"]) != set(cfg.methods):
            msg = f"methods {sorted(set(frames['method']))}, expected {sorted(cfg.methods)}"
            raise ValueError(msg)
    except Exception as exc:  # unreadable or wrong: recompute, never trust
        log.warning("recomputing point %d: %s holds a bad point file (%s)", i, out, exc)
        fpath.unlink(missing_ok=True)
        spath.unlink(missing_ok=True)
        return False
    return True


def _versions() -> dict:
    from importlib.metadata import PackageNotFoundError, version

    out = {}
    for pkg in ("starbench", "numpy", "scipy", "pandas", "PyWavelets", "numba", "astropy"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = None
    return out


def prepare_out(cfg: RunConfig, out: Path) -> None:
    """Create DIR, or check it holds this same run (resume); remove this kind of run's stale
    temporary files (only starbench's own names, only in DIR and DIR/points)."""
    from starbench.eval.sweep._outdir import claim_folder, clean_temporary_files

    claim_folder(out, RUN_FOLDER_KIND)
    (out / "points").mkdir(exist_ok=True)
    clean_temporary_files(out, out / "points")
    run_json = out / "run.json"
    if run_json.exists():
        try:
            old = json.loads(run_json.read_text())
        except (OSError, ValueError):
            old = {}
        if not isinstance(old, dict):
            old = {}
        if old.get("key") not in (None, cfg.key):
            msg = (f"--out {out} holds a different run (key {old.get('key')}, this run is "
                   f"{cfg.key}); choose another --out or delete it")
            raise ValueError(msg)
    doc = {"key": cfg.key, "config": json.loads(cfg.to_json()),
           "points": cfg.points(), "versions": _versions(),
           "seed_rule": "numpy.random.SeedSequence([seed, point, run])"}
    atomic_write_text(json.dumps(doc, indent=2, default=str), run_json)


def validate_points(cfg: RunConfig, points: list[dict]) -> None:
    """Every point's scene is built (and so validated) before anything is written; a swept
    parameter that does nothing in the points' noise mode or read-out is refused, naming the
    mode that uses it (``--sweep sigma=70,80`` on a physical-noise scene, or
    ``--sweep line_time_us=...`` on a global-shutter one, changes nothing)."""
    from starbench.eval.sweep._grammar import (
        MODE_ONLY_PARAMS,
        READOUT_ONLY_PARAMS,
        Sweep,
        SweepError,
    )

    base = cfg.base_scene()
    names = {Sweep.parse(s).name for s in cfg.sweeps}
    # (parameter, what it depends on, the values where it acts, the sweep that sets those)
    rules = [(n, "noise mode", MODE_ONLY_PARAMS[n], "noise") for n in MODE_ONLY_PARAMS]
    rules += [(n, "readout", READOUT_ONLY_PARAMS[n], "readout") for n in READOUT_ONLY_PARAMS]
    rules = [r for r in rules if r[0] in names]
    seen: dict[str, set] = {"noise mode": set(), "readout": set()}
    for params in points:
        scene_p, _ = _split(params)
        try:
            scene = base.replace(**scene_p)
        except (ValueError, TypeError) as exc:
            msg = f"sweep point {params}: {exc}"
            raise SweepError(msg) from None
        seen["noise mode"].add(scene.noise.mode)
        seen["readout"].add(getattr(scene.sensor, "readout", "global"))
    for name, what, using, sweep_name in rules:
        idle = sorted(seen[what] - set(using))
        if not idle:
            continue
        text = (f"--sweep {name}: {name} acts only with {what} {' or '.join(using)}; with "
                f"{what} {', '.join(map(repr, idle))} it changes nothing")
        if not seen[what] & set(using):
            msg = (f"{text}, and no point of this sweep has a {what} that uses it: add "
                   f"--sweep {sweep_name}={using[0]} or use a scene with it")
            raise SweepError(msg)
        log.warning("%s (those points repeat each other)", text)


def run_sweep(cfg: RunConfig, out: str | os.PathLike[str], *, workers: int | None = None,
              scheduler: str | None = None, progress: bool = True, sink=None,
              no_worker_timeout_s: float | None = None) -> dict:
    """Run (or resume) a sweep into ``out``.

    Everything is checked before ``out`` is touched (the sweep's points, the worker count, the
    scheduler), and ``out`` is locked for the run. Points already written with this run's tag
    are kept (module notes); the tables, summary and plots are rebuilt from the point files.

    Parameters
    ----------
    cfg : RunConfig
        What to run.
    out : str or os.PathLike
        The run folder.
    workers : int, optional
        Local Dask worker processes; None: in this process.
    scheduler : str, optional
        Address of a running Dask scheduler to use instead of local workers.
    progress : bool
        Show a progress bar on stderr.
    sink : optional
        A rerun sink (``starbench.eval.viz``) that each point's first run is logged to.
    no_worker_timeout_s : float, optional
        How long to wait with no live worker before failing, seconds (default 120).

    Returns
    -------
    dict
        The ``--json`` object: ``out``, ``points``, ``frames``, ``rows``, ``wall_s`` and
        ``summary`` (per method and point).

    Raises
    ------
    ValueError
        A bad sweep point, worker count or scheduler address, or ``out`` is a folder that is not
        a run (``ForeignFolderError``).
    OutputLockedError
        Another live process holds ``out``.
    OSError
        ``out`` cannot be written.
    """
    from starbench.eval.sweep._cluster import NO_WORKER_TIMEOUT_S, check_workers, probe_scheduler
    from starbench.eval.sweep._outdir import OutputLock

    if workers is not None and not scheduler:
        check_workers(workers)
    if no_worker_timeout_s is None:
        no_worker_timeout_s = NO_WORKER_TIMEOUT_S
    validate_points(cfg, cfg.points())
    if scheduler:
        probe_scheduler(scheduler)
    with OutputLock(out, kind=RUN_FOLDER_KIND):
        return _run_sweep_locked(cfg, out, workers=workers, scheduler=scheduler,
                                 progress=progress, sink=sink,
                                 no_worker_timeout_s=no_worker_timeout_s)


def _run_sweep_locked(cfg: RunConfig, out, *, workers, scheduler, progress, sink,
                      no_worker_timeout_s) -> dict:
    from tqdm.auto import tqdm

    from starbench.eval.sweep._report import write_reports

    t_start = time.perf_counter()
    out = Path(out)
    points = cfg.points()
    prepare_out(cfg, out)
    pending = [i for i in range(len(points)) if not _point_ok(out, i, cfg, points[i])]
    if len(pending) < len(points):
        log.info("resuming: %d of %d points already done", len(points) - len(pending),
                 len(points))
    cfg_json = cfg.to_json()

    def save(i: int, result: dict) -> None:
        fpath, spath = point_paths(out, i)
        tag = point_tag(cfg, i, points[i])
        # stars first: frames marks completion
        atomic_write_parquet(result["stars"], spath, tag=tag)
        atomic_write_parquet(pd.DataFrame(result["frames"]), fpath, tag=tag)

    bar = tqdm(total=len(points), initial=len(points) - len(pending), desc="sweep",
               unit="point", disable=not progress, leave=False)
    try:
        if workers is not None or scheduler:
            _run_dask(cfg_json, points, pending, save, bar, workers=workers, scheduler=scheduler,
                      no_worker_timeout_s=no_worker_timeout_s)
        else:
            for i in pending:
                save(i, compute_point(cfg_json, i, points[i], sink=sink))
                bar.update(1)
    finally:
        bar.close()
    summary = write_reports(out, cfg, points)
    wall = time.perf_counter() - t_start
    frames = pd.read_parquet(out / "frames.parquet")
    return {"out": str(out), "points": len(points), "frames": int(len(points) * cfg.runs),
            "rows": int(len(frames)), "wall_s": round(wall, 3), "summary": summary}


def _run_dask(cfg_json, points, pending, save, bar, *, workers, scheduler,
              no_worker_timeout_s) -> None:
    from starbench.eval.sweep._cluster import dask_client, results_as_completed

    tag = hashlib.sha256(cfg_json.encode()).hexdigest()[:12]
    with dask_client(workers=workers, scheduler=scheduler) as client:
        futs = {client.submit(compute_point, cfg_json, i, points[i], pure=True,
                              key=f"starbench-point-{tag}-{i}", retries=3): i for i in pending}
        where = f"eval run on {scheduler or f'a local cluster of {workers} workers'}"
        for fut, result in results_as_completed(client, futs, where=where,
                                                no_worker_timeout_s=no_worker_timeout_s):
            save(futs[fut], result)
            bar.update(1)

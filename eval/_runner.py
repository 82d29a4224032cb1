"""The sweep runner behind ``starbench eval run``: render, noise, process, score.

Every (point, run) is a pure task: the configuration and the seed go in, metric rows come
out. The noise seed is derived with ``numpy.random.SeedSequence([seed, point, run])`` so any
frame can be regenerated alone (:func:`regenerate_frame`). Points are written to
``DIR/points/`` atomically as they finish, so an interrupted run resumes where it stopped and
never trusts a partial file; the tables, summary and plots are rebuilt from those files.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import time
from dataclasses import asdict, dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np
import pandas as pd

from starbench.catalog import radec_to_unit
from starbench.scenes import attitude_at, load_scene
from starbench.sim import apply_noise, camera_for, field_stars, render

from ._identify import sweep_metrics
from ._match import match_stars
from ._metrics import psnr
from ._reference import reference_frames_dn
from ._sweep import METHOD_PARAMS, Sweep, grid

__all__ = ["RunConfig", "compute_point", "run_sweep", "regenerate_frame", "score_method",
           "DEFAULT_METHODS", "atomic_write_parquet"]

log = logging.getLogger("starbench")

DEFAULT_METHODS = ("none", "adaptthr", "wiener", "auto")
# Stars count as truth when this much of their flux lands in the frame; partly visible stars
# may be matched (not false) but are not counted as lost.
FULL_FRACTION = 0.999


@dataclass(frozen=True)
class RunConfig:
    """Everything that defines a sweep's results (its hash names the run)."""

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
        if int(self.runs) != self.runs or self.runs < 1:
            msg = f"runs must be a whole number >= 1, got {self.runs!r}"
            raise ValueError(msg)
        if not self.methods:
            msg = "methods must name at least one method"
            raise ValueError(msg)

    def to_json(self) -> str:
        d = asdict(self)
        d["sweeps"] = list(self.sweeps)
        d["methods"] = list(self.methods)
        return json.dumps(d, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> RunConfig:
        d = json.loads(text)
        d["sweeps"] = tuple(d["sweeps"])
        d["methods"] = tuple(d["methods"])
        return cls(**d)

    @property
    def key(self) -> str:
        return hashlib.sha256(self.to_json().encode()).hexdigest()[:16]

    def points(self) -> list[dict]:
        return grid([Sweep.parse(s) for s in self.sweeps])

    def base_scene(self):
        base = load_scene(self.scene)
        return base.replace(axis=self.axis) if self.axis else base


def _split(params: dict) -> tuple[dict, dict]:
    scene_p = {k: v for k, v in params.items() if k not in METHOD_PARAMS}
    method_p = {k: v for k, v in params.items() if k in METHOD_PARAMS}
    return scene_p, method_p


@lru_cache(maxsize=32)
def _stars_for(scene_key) -> pd.DataFrame:
    scene, catalog = scene_key
    return field_stars(scene, catalog=catalog)


def _stars(scene, catalog):
    # The field depends on pointing, magnitude limit, exposure and the rate (trail margin).
    key_scene = scene.replace(mode="none", sigma_dn=0.0)
    return _stars_for((key_scene, catalog))


def clean_dn(clean_e: np.ndarray, scene) -> np.ndarray:
    """The noiseless frame in DN: what the sensor would read without noise (bias included in
    physical mode, none in the paper's black-background mode), clipped to the ADC range."""
    s = scene.sensor
    bias = s.bias_dn if scene.noise.mode == "physical" else 0.0
    return np.clip(clean_e / scene.gain_e_per_dn + bias, 0.0, s.adc_max_dn).astype(np.float32)


def _false_on_defects(dxy: np.ndarray, table: pd.DataFrame, defects, shape,
                      radius_px: float = 2.0) -> int:
    """False detections (matched to no star) within ``radius_px`` of a defect pixel (hot
    pixel or cosmic-ray hit; ``apply_noise(..., defects=True)``)."""
    if defects is None or len(defects) == 0 or len(dxy) == 0:
        return 0
    matched = np.zeros(len(dxy), bool)
    di = table["detected_index"].to_numpy()
    matched[di[di >= 0]] = True
    mask = np.zeros(shape, bool)
    mask[defects["row"].to_numpy(), defects["col"].to_numpy()] = True
    r = int(np.ceil(radius_px))
    n = 0
    for x, y in dxy[~matched]:
        i, j = int(round(y)), int(round(x))
        if mask[max(i - r, 0):i + r + 1, max(j - r, 0):j + r + 1].any():
            n += 1
    return n


def score_method(res, frame, scene, *, radius_px: float, reference_dn: dict,
                 defects=None) -> tuple[dict, pd.DataFrame]:
    """Metrics of one processed frame against the truth labels.

    Detections estimate the exposure-start position (restored with the Eq. 12 kernel) or
    the flux-weighted centroid of the trail (blurred or denoised), as ``res.truth_anchor``
    says; they are scored against that truth. PSNR compares the processed image with the
    noiseless frame of the same kind (``reference_dn``, :mod:`._reference`: each star at its
    own exposure start for restored images -- on a rolling-shutter frame where its rows
    opened -- the blurred frame otherwise).
    """
    lab = frame.labels
    anchor = res.truth_anchor
    if anchor == "start":
        txy = lab[["x_start_px", "y_start_px"]].to_numpy()
    else:
        txy = lab[["x_centroid_px", "y_centroid_px"]].to_numpy()
    det = res.detections
    dxy = det[["x_px", "y_px"]].to_numpy() if len(det) else np.zeros((0, 2))
    m = match_stars(txy, dxy, radius_px=radius_px)
    table = m.table
    full = lab["in_frame_fraction"].to_numpy() >= FULL_FRACTION
    found = table["found"].to_numpy()
    n_truth = int(full.sum())
    lost = int((full & ~found).sum())
    errs = table["abs_sum_px"].to_numpy()[full & found]
    dist = table["dist_px"].to_numpy()[full & found]
    info = res.info or {}
    att = _attitude(scene, frame, table, dxy, anchor, readout=info.get("readout", "global"),
                    omega_rad_s=info.get("omega_rad_s"))
    ref = reference_dn["start" if anchor == "start" else "mid"]
    metrics = {
        "truth_anchor": anchor,
        "method_used": res.method,
        "psnr_db": float(psnr(ref, np.clip(res.image, 0, scene.sensor.adc_max_dn),
                              data_range=float(scene.sensor.adc_max_dn))),
        "centroid_err_px": float(errs.mean()) if errs.size else float("nan"),
        "rms_px": float(np.sqrt(np.mean(dist ** 2))) if dist.size else float("nan"),
        "n_truth": n_truth,
        "found": n_truth - lost,
        "lost": lost,
        "false": int(m.n_false),
        "false_on_defect": _false_on_defects(dxy, table, defects, frame.clean_e.shape),
        **att,
    }
    stars = pd.DataFrame({
        "tyc_id": lab["tyc_id"].to_numpy(), "v_mag": lab["v_mag"].to_numpy(),
        "in_frame": full, "truth_x_px": txy[:, 0], "truth_y_px": txy[:, 1],
        "found": found, "dx_px": table["dx_px"].to_numpy(), "dy_px": table["dy_px"].to_numpy(),
        "abs_sum_px": table["abs_sum_px"].to_numpy(),
        "peak_snr": lab["peak_snr"].to_numpy(),
        "trail_length_px": lab["trail_length_px"].to_numpy(),
    })
    return metrics, stars


def _attitude(scene, frame, table, dxy, anchor, *, readout: str = "global",
              omega_rad_s=None) -> dict:
    """Attitude error of the detections' solution. A rolling-shutter result (``readout``
    'rolling', what the processing assumed) times each detection by its row and carries it
    to mid-frame (starbench.processing._rolling) with the rate the processing was given
    (``omega_rad_s``, rad/s: the truth or a gyro's reading; default the scene's); it is
    compared with the true attitude at that instant. A global one is compared at the
    exposure start or middle (``anchor``)."""
    from starbench.processing import attitude_error_arcsec, solve_attitude
    from starbench.processing._rolling import detection_times_s, directions_at, reference_time_s

    nan = {"attitude_err_arcsec": float("nan"), "attitude_cross_arcsec": float("nan"),
           "attitude_roll_arcsec": float("nan")}
    found = table["found"].to_numpy()
    if found.sum() < 3:
        return nan
    cam = camera_for(scene)
    det = dxy[table["detected_index"].to_numpy()[found]]
    body = cam.unproject(det[:, 0], det[:, 1])
    lab = frame.labels[found]
    ref = radec_to_unit(lab["ra_deg"].to_numpy(), lab["dec_deg"].to_numpy())
    t = reference_time_s(scene, readout=readout, anchor=anchor)
    if readout == "rolling":
        w = scene.motion.omega_rad_s if omega_rad_s is None else np.asarray(omega_rad_s, float)
        body = directions_at(body, w, detection_times_s(scene, det[:, 1], anchor), t)
    truth = attitude_at(scene.pointing, scene.motion, t)
    try:
        sol = solve_attitude(body, ref)
    except ValueError:
        return nan
    e = attitude_error_arcsec(sol, truth)
    return {"attitude_err_arcsec": e["total_arcsec"], "attitude_cross_arcsec":
            e["cross_boresight_arcsec"], "attitude_roll_arcsec": e["roll_arcsec"]}


def regenerate_frame(cfg: RunConfig, point_index: int, run: int):
    """The (scene, frame, noisy DN) of one (point, run), exactly as the sweep made it."""
    params = cfg.points()[point_index]
    scene_p, _ = _split(params)
    scene = cfg.base_scene().replace(**scene_p)
    frame = render(scene, _stars(scene, cfg.catalog), renderer=cfg.renderer)
    rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, point_index, run]))
    return scene, frame, apply_noise(frame.clean_e, scene, rng)


def compute_point(cfg_json: str, point_index: int, params: dict, sink=None) -> dict:
    """All runs and methods of one sweep point -> {"frames": [...], "stars": [...]} records.

    Pure: the same arguments give the same rows (timings aside), so a retried task on
    another worker produces the same results.
    """
    from starbench.processing import process

    cfg = RunConfig.from_json(cfg_json)
    scene_p, method_p = _split(params)
    scene = cfg.base_scene().replace(**scene_p)
    stars = _stars(scene, cfg.catalog)
    options = {}
    if "wiener_balance" in method_p:
        options["balance"] = method_p["wiener_balance"]
    if "threshold_sigma" in method_p:
        options["threshold_sigma"] = method_p["threshold_sigma"]
    if "calibrate" in method_p:  # --sweep calibrate=0,1: without / with the master dark
        options["calibration"] = "dark" if method_p["calibrate"] else "none"
    # restored frames' PSNR reference: the static frame at t = 0 for a global shutter; a
    # rolling frame's is built from its labels (each star at its own start; eval/_reference.py)
    static = (render(scene.replace(omega_deg_s=0.0), stars, renderer=cfg.renderer)
              if scene.sensor.readout == "global" else None)
    frames, star_rows = [], []
    for run in range(cfg.runs):
        t0 = time.perf_counter()
        frame = render(scene, stars, renderer=cfg.renderer)
        t1 = time.perf_counter()
        rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, point_index, run]))
        noisy, defects = apply_noise(frame.clean_e, scene, rng, defects=True)
        t2 = time.perf_counter()
        refs = reference_frames_dn(frame, scene,
                                   static_e=None if static is None else static.clean_e)
        proc_scene, rate = _rate_source(scene, method_p, cfg.seed, point_index, run)
        images, dets = {"clean": refs["mid"], "noisy": noisy}, {}
        shared: dict = {}  # 'none' leaves its background and detections for the restorers
        for method in cfg.methods:
            t3 = time.perf_counter()
            res = process(noisy, proc_scene, method=method, shared=shared, **options)
            t4 = time.perf_counter()
            metrics, srows = score_method(res, frame, scene, radius_px=cfg.match_radius_px,
                                          reference_dn=refs, defects=defects)
            # identification from the detections alone (eval/_identify.py)
            metrics.update(sweep_metrics(scene, frame, res, noisy, catalog=cfg.catalog))
            t5 = time.perf_counter()
            row = {"point": point_index, "run": run, **params, "method": method, **metrics,
                   **rate,
                   "render_ms": 1e3 * (t1 - t0), "noise_ms": 1e3 * (t2 - t1),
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
                matched = np.zeros(len(d), bool)
                if len(d):
                    matched[_matched_detections(res, frame, cfg)] = True
                d["matched"] = matched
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


def _rate_source(scene, method_p: dict, seed: int, point: int, run: int):
    """(scene given to processing, row fields): the true rate, or with any gyro_* parameter
    the gyro's reading of it (sim/_gyro.py; its draws from SeedSequence([seed, point, run,
    3]), apart from the noise stream)."""
    from starbench.sim._gyro import GYRO_PARAMS, gyro_rate

    g = {k: float(method_p[k]) for k in GYRO_PARAMS if k in method_p}
    if not g:
        return scene, {"omega_source": "truth", "gyro_rate_err_deg_s": 0.0}
    rng = np.random.default_rng(np.random.SeedSequence([seed, point, run, 3]))
    w_true = scene.motion.omega_rad_s
    w = gyro_rate(w_true, bias_deg_s=g.get("gyro_bias_deg_s", 0.0),
                  noise_deg_s=g.get("gyro_noise_deg_s", 0.0),
                  misalignment_deg=g.get("gyro_misalignment_deg", 0.0), rng=rng)
    mag = float(np.linalg.norm(w))
    proc = scene.replace(omega_deg_s=math.degrees(mag),
                         axis=tuple(float(c) for c in w / mag) if mag > 0 else "z")
    return proc, {"omega_source": "gyro",
                  "gyro_rate_err_deg_s": math.degrees(float(np.linalg.norm(w - w_true)))}


def _matched_detections(res, frame, cfg) -> np.ndarray:
    lab = frame.labels
    cols = ["x_start_px", "y_start_px"] if res.truth_anchor == "start" else [
        "x_centroid_px", "y_centroid_px"]
    m = match_stars(lab[cols].to_numpy(), res.detections[["x_px", "y_px"]].to_numpy(),
                    radius_px=cfg.match_radius_px)
    di = m.table["detected_index"].to_numpy()
    return di[di >= 0]


# --------------------------------------------------------------------------- files
def atomic_write_parquet(df: pd.DataFrame, path: Path) -> None:
    """Write, fsync and rename: a reader never sees a partial file under ``path``."""
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    df.to_parquet(tmp, index=False)
    with open(tmp, "rb") as fh:
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def atomic_write_text(text: str, path: Path) -> None:
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    with open(tmp, "w", encoding="utf-8") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def point_paths(out: Path, i: int) -> tuple[Path, Path]:
    d = out / "points"
    return d / f"p{i:05d}.frames.parquet", d / f"p{i:05d}.stars.parquet"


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
    """Create DIR, or check it holds this same run (resume); remove stale temporary files."""
    out.mkdir(parents=True, exist_ok=True)
    (out / "points").mkdir(exist_ok=True)
    for stale in out.rglob(".*.tmp*"):
        stale.unlink(missing_ok=True)
    run_json = out / "run.json"
    if run_json.exists():
        try:
            old = json.loads(run_json.read_text())
        except json.JSONDecodeError:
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
    from ._sweep import MODE_ONLY_PARAMS, READOUT_ONLY_PARAMS, Sweep, SweepError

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
    """Run (or resume) a sweep into ``out``; returns a summary dict (the ``--json`` object).

    Everything is checked before ``out`` is touched (the sweep's points, the worker count, the
    scheduler), and ``out`` is locked for the run (:class:`~._outdir.OutputLock`).
    """
    from ._cluster import NO_WORKER_TIMEOUT_S, check_workers, probe_scheduler
    from ._outdir import OutputLock

    if workers is not None and not scheduler:
        check_workers(workers)
    if no_worker_timeout_s is None:
        no_worker_timeout_s = NO_WORKER_TIMEOUT_S
    validate_points(cfg, cfg.points())
    if scheduler:
        probe_scheduler(scheduler)
    with OutputLock(out):
        return _run_sweep_locked(cfg, out, workers=workers, scheduler=scheduler,
                                 progress=progress, sink=sink,
                                 no_worker_timeout_s=no_worker_timeout_s)


def _run_sweep_locked(cfg: RunConfig, out, *, workers, scheduler, progress, sink,
                      no_worker_timeout_s) -> dict:
    from tqdm.auto import tqdm

    from ._report import write_reports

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
        atomic_write_parquet(result["stars"], spath)  # stars first: frames marks completion
        atomic_write_parquet(pd.DataFrame(result["frames"]), fpath)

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
    from ._cluster import dask_client, results_as_completed

    tag = hashlib.sha256(cfg_json.encode()).hexdigest()[:12]
    with dask_client(workers=workers, scheduler=scheduler) as client:
        futs = {client.submit(compute_point, cfg_json, i, points[i], pure=True,
                              key=f"starbench-point-{tag}-{i}", retries=3): i for i in pending}
        where = f"eval run on {scheduler or f'a local cluster of {workers} workers'}"
        for fut, result in results_as_completed(client, futs, where=where,
                                                no_worker_timeout_s=no_worker_timeout_s):
            save(futs[fut], result)
            bar.update(1)


def mean_ci95(values) -> tuple[float, float]:
    """Mean and half-width of the 95 % confidence interval (Student t, n - 1 dof)."""
    from scipy import stats

    v = np.asarray(values, dtype=float)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return float("nan"), float("nan")
    if v.size == 1:
        return float(v[0]), float("nan")
    half = stats.t.ppf(0.975, v.size - 1) * v.std(ddof=1) / math.sqrt(v.size)
    return float(v.mean()), float(half)

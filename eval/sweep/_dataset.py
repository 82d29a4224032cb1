"""Labelled datasets: ``starbench dataset generate`` and :func:`load_dataset`.

Each frame is ``frames/fNNNNNN.exr`` (float32 channels ``clean_e`` and ``noisy_dn``, the
metadata in the header) with its labels ``frames/fNNNNNN.parquet``. ``manifest.parquet`` lists
every *complete* frame: its parameters, attitude, seed and the sha256 of both files.

Crash safety: every file is written under a temporary name, fsynced and renamed; the manifest
is rewritten the same way and only lists frames whose files are complete. A frame that was in
flight when the process died is simply made again on resume: it is a pure function of the
configuration and its index, so the bytes are the same.

Each frame records what it was made for, ``frame_tag`` (:func:`frame_tag`: a hash of the
configuration and the frame's index) in its header and its manifest row; a resumed run keeps
a frame only when its tag is the one it would write, whatever ``dataset.json`` says.
"""

from __future__ import annotations

import errno
import hashlib
import json
import logging
import os
import signal
import time
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from starbench.catalog import star_index_for
from starbench.eval._frame import make_frame
from starbench.eval.sweep._grammar import METHOD_PARAMS, Sweep, grid
from starbench.scenes import (
    Scene,
    load_scene,
    pointing_from_rotation,
    scene_from_dict,
    scene_to_toml,
)
from starbench.sim import field_stars, read_frame, render, write_frame

__all__ = ["DatasetConfig", "generate_dataset", "load_dataset", "write_dataset_frame",
           "DatasetError", "frame_tag", "verify_frame_files", "DATASET_FOLDER_KIND"]

log = logging.getLogger("starbench")

MANIFEST = "manifest.parquet"
#: columns load_dataset needs in the manifest (each row is a complete frame)
MANIFEST_COLUMNS = ("frame", "exr_path", "labels_path", "exr_sha256", "labels_sha256", "seed")
#: the kind of folder ``dataset generate`` writes (its marker, eval/sweep/_outdir.py)
DATASET_FOLDER_KIND = "dataset"


class DatasetError(OSError):
    """A dataset cannot be written or read (disk full, permissions, a foreign folder)."""


@dataclass(frozen=True)
class DatasetConfig:
    """Everything that defines a labelled dataset (its hash, :attr:`key`, names it).

    Parameters
    ----------
    scene_toml : str
        The full base scene as TOML, so a dataset folder is self-describing.
    frames : int
        Frames in the dataset (a whole number >= 1).
    sweeps : tuple of str
        Scene-parameter sweeps in ``eval run``'s grammar (``"omega=0..10"``); frame ``i``
        takes point ``i mod len(grid)``. Processing parameters are refused.
    attitudes : {"fixed", "random"}
        The scene's pointing, or one drawn uniformly on SO(3) per frame.
    seed : int
        The dataset's seed (frame ``i`` is named ``(seed, i, 0)``).
    renderer : {"analytic", "mitsuba"}
        Renderer of the clean frames.
    catalog : str, optional
        Catalogue file or folder; None: the default source.

    Raises
    ------
    ValueError
        ``frames`` is not a whole number >= 1, ``attitudes`` is unknown, or a sweep names a
        processing parameter.
    """
    scene_toml: str  # the full base scene, so a dataset folder is self-describing
    frames: int = 10
    sweeps: tuple[str, ...] = ()
    attitudes: str = "fixed"  # fixed | random (uniform on SO(3))
    seed: int = 0
    renderer: str = "analytic"
    catalog: str | None = None

    def __post_init__(self):
        if int(self.frames) != self.frames or self.frames < 1:
            msg = f"frames must be a whole number >= 1, got {self.frames!r}"
            raise ValueError(msg)
        if self.attitudes not in ("fixed", "random"):
            msg = f"attitudes must be one of ['fixed', 'random'], got {self.attitudes!r}"
            raise ValueError(msg)
        for s in self.sweeps:
            if Sweep.parse(s).name in METHOD_PARAMS:
                msg = f"dataset sweeps set scene parameters only, got {s!r}"
                raise ValueError(msg)

    def to_json(self) -> str:
        """The configuration as canonical JSON (sorted keys): what ``dataset.json`` holds.

        Returns
        -------
        str
            The text :attr:`key` hashes.
        """
        d = asdict(self)
        d["sweeps"] = list(self.sweeps)
        return json.dumps(d, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> DatasetConfig:
        """The configuration :meth:`to_json` wrote.

        Parameters
        ----------
        text : str

        Returns
        -------
        DatasetConfig
        """
        d = json.loads(text)
        d["sweeps"] = tuple(d["sweeps"])
        return cls(**d)

    @property
    def key(self) -> str:
        """16 hex digits of the sha256 of :meth:`to_json`."""
        return hashlib.sha256(self.to_json().encode()).hexdigest()[:16]

    def scene(self) -> Scene:
        """The base scene parsed from ``scene_toml``.

        Returns
        -------
        starbench.scenes.Scene
        """
        import tomllib

        return scene_from_dict(tomllib.loads(self.scene_toml))

    def points(self) -> list[dict]:
        """The sweep grid the frames cycle through: one dict of scene-parameter values per point.

        Returns
        -------
        list of dict
        """
        return grid([Sweep.parse(s) for s in self.sweeps])


def frame_params(cfg: DatasetConfig, i: int) -> dict:
    """Parameters of frame i: its sweep point (frames cycle through the grid) and, for random
    attitudes, a pointing drawn uniformly on SO(3) from the frame's own seed."""
    from scipy.spatial.transform import Rotation

    points = cfg.points()
    params = dict(points[i % len(points)])
    if cfg.attitudes == "random":
        rng = np.random.default_rng(np.random.SeedSequence([cfg.seed, i, 1]))
        rot = Rotation.random(random_state=rng)  # uniform (Haar) on SO(3)
        ra, dec, roll = pointing_from_rotation(rot.as_matrix())
        params.update(ra_deg=ra, dec_deg=dec, roll_deg=roll)
    return params


def frame_tag(cfg: DatasetConfig, i: int) -> str:
    """What frame ``i`` was made for, as a hash a resumed run compares before reusing a file.

    Parameters
    ----------
    cfg : DatasetConfig
        The dataset's configuration; its frame count is left out (asking for more frames
        does not change frame ``i``).
    i : int
        Frame index.

    Returns
    -------
    str
        sha256 hex digest of the configuration and the index (sorted-key JSON).
    """
    conf = json.loads(cfg.to_json())
    conf.pop("frames")
    doc = {"config": conf, "frame": int(i)}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def write_dataset_frame(cfg_json: str, i: int, out: str) -> dict:
    """Render frame ``i`` of a dataset, add its noise and write it with its labels.

    The frame recipe of eval/_frame.py: the scene with frame ``i``'s swept parameters, the
    noise drawn from ``SeedSequence([seed, i, 0])``. The EXR and labels Parquet are fsynced
    before the row is returned, so a manifest row never names a file still in the page
    cache. Pure and idempotent: a Dask task may run it again.

    Parameters
    ----------
    cfg_json : str
        The :class:`DatasetConfig` as JSON (what a Dask task carries).
    i : int
        Frame index.
    out : str
        The dataset folder; the files go to ``frames/f{i:06d}.exr`` and its ``.parquet``.

    Returns
    -------
    dict
        The frame's manifest row: ``frame``, ``frame_tag``, ``exr_path``, ``labels_path``
        (relative to ``out``), their ``exr_sha256`` and ``labels_sha256``, ``seed``,
        ``noise_seed_entropy``, ``stars`` (labels rows), the attitude (``ra_deg``,
        ``dec_deg``, ``roll_deg``), ``omega_deg_s``, ``axis``, ``noise_mode`` and the swept
        parameters.

    Raises
    ------
    OSError
        A file cannot be written, with a message naming it.
    """
    cfg = DatasetConfig.from_json(cfg_json)
    params = frame_params(cfg, i)
    scene = cfg.scene().replace(**params)
    stars = field_stars(scene, index=star_index_for(cfg.catalog))
    frame = render(scene, stars, renderer=cfg.renderer, seed=cfg.seed)
    noisy = make_frame(scene, (cfg.seed, i, 0), frame=frame).noisy_dn
    root = Path(out)
    exr = root / "frames" / f"f{i:06d}.exr"
    tag = frame_tag(cfg, i)
    extra = {"frame_index": i, "dataset_seed": cfg.seed, "frame_tag": tag,
             "seed_rule": "noise: SeedSequence([seed, frame, 0]); attitude: [seed, frame, 1]"}
    try:
        exr_path, lab_path = write_frame(exr, frame, noisy, extra_meta=extra)
        for p in (exr_path, lab_path):
            with open(p, "rb") as fh:
                os.fsync(fh.fileno())
    except OSError as exc:
        raise _os_error(exc, exr) from None
    row = {"frame": i, "frame_tag": tag, "exr_path": str(exr_path.relative_to(root)),
           "labels_path": str(lab_path.relative_to(root)), "seed": cfg.seed,
           "noise_seed_entropy": f"[{cfg.seed}, {i}, 0]", "stars": int(len(frame.labels)),
           "exr_sha256": _sha256(exr_path), "labels_sha256": _sha256(lab_path),
           "ra_deg": scene.pointing.ra_deg, "dec_deg": scene.pointing.dec_deg,
           "roll_deg": scene.pointing.roll_deg, "omega_deg_s": scene.motion.omega_deg_s,
           "axis": scene.motion.axis_name, "noise_mode": scene.noise.mode}
    for k, v in params.items():
        row.setdefault(k, v)
    return row


def _sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _os_error(exc: OSError, path: Path) -> DatasetError:
    if exc.errno == errno.ENOSPC:
        return DatasetError(exc.errno, f"disk full while writing {path}: free space and rerun "
                                       "the same command to resume")
    if exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return DatasetError(exc.errno, f"no permission to write {path} ({exc.strerror})")
    return DatasetError(exc.errno, f"cannot write {path}: {exc}")


def _write_manifest(rows: list[dict], out: Path) -> None:
    from starbench.eval.sweep._io import atomic_write_parquet

    df = pd.DataFrame(rows).sort_values("frame").reset_index(drop=True) if rows else (
        pd.DataFrame({"frame": pd.Series(dtype="int64")}))
    try:
        atomic_write_parquet(df, out / MANIFEST)
    except OSError as exc:
        raise _os_error(exc, out / MANIFEST) from None


def _prepare(cfg: DatasetConfig, out: Path) -> list[dict]:
    from starbench.eval.sweep._outdir import claim_folder, clean_temporary_files

    try:
        claim_folder(out, DATASET_FOLDER_KIND)
        (out / "frames").mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise _os_error(exc, out) from None
    clean_temporary_files(out, out / "frames")
    info = out / "dataset.json"
    old = None
    if info.exists():
        try:
            old = json.loads(info.read_text(encoding="utf-8"))
        except (OSError, ValueError) as exc:  # the frames' own tags decide what is kept
            log.warning("%s is unreadable (%s); rewriting it, frames checked by their tags",
                        info, exc)
        if not isinstance(old, dict):
            old = None
    if old is not None:
        if old.get("key") != cfg.key:
            msg = (f"--out {out} holds a different dataset (key {old.get('key')}, this one is "
                   f"{cfg.key}); choose another --out")
            raise ValueError(msg)
    else:
        from starbench.eval.sweep._io import atomic_write_text

        atomic_write_text(json.dumps({"key": cfg.key, "config": json.loads(cfg.to_json())},
                                      indent=2), info)
    mpath = out / MANIFEST
    if not mpath.exists():
        return []
    try:
        done = pd.read_parquet(mpath).to_dict("records")
    except Exception as exc:  # unreadable: every frame is made again, none is trusted
        log.warning("%s is unreadable (%s); regenerating its frames", mpath, exc)
        return []
    # Trust a manifest row only if it has every column and both files are there with the
    # checksums the manifest recorded (taken after fsync); others are made again.
    keep = []
    for r in done:
        if any(c not in r for c in MANIFEST_COLUMNS) or not 0 <= int(r["frame"]) < cfg.frames:
            continue
        if r.get("frame_tag") != frame_tag(cfg, int(r["frame"])):
            log.warning("frame %s was made for another configuration; making it again",
                        r["frame"])
            continue
        files = ((out / r["exr_path"], r["exr_sha256"]),
                 (out / r["labels_path"], r["labels_sha256"]))
        if all(f.exists() and _sha256(f) == h for f, h in files):
            keep.append(r)
        else:
            log.warning("frame %s: files missing or changed; making it again", r["frame"])
    return keep


def generate_dataset(cfg: DatasetConfig, out: str | os.PathLike[str], *,
                     workers: int | None = None, scheduler: str | None = None,
                     progress: bool = True, sink=None, manifest_every_s: float = 1.0,
                     no_worker_timeout_s: float | None = None) -> dict:
    """Generate (or resume) a dataset into ``out``.

    The worker count and the scheduler are checked before ``out`` is touched, and ``out`` is
    locked for the run, so two runs cannot write one folder. Frames already complete (their tag
    matches) are kept; the rest are made (module notes).

    Parameters
    ----------
    cfg : DatasetConfig
        What to make.
    out : str or os.PathLike
        The dataset folder.
    workers : int, optional
        Local Dask worker processes; None: in this process.
    scheduler : str, optional
        Address of a running Dask scheduler to use instead of local workers.
    progress : bool
        Show a progress bar on stderr.
    sink : optional
        A rerun sink (``starbench.eval.viz``) that each new frame is logged to.
    manifest_every_s : float
        Least time between rewrites of the manifest while frames arrive, seconds.
    no_worker_timeout_s : float, optional
        How long to wait with no live worker before failing, seconds (default 120).

    Returns
    -------
    dict
        ``out``, ``frames`` (complete frames), ``new_frames`` (made by this call), ``wall_s`` and
        ``manifest`` (its path).

    Raises
    ------
    ValueError
        A bad worker count, sweep point or scheduler address, or ``out`` is a folder that is not a
        dataset (``ForeignFolderError``).
    OutputLockedError
        Another live process holds ``out``.
    OSError
        ``out`` cannot be written (``DatasetError`` for a frame or manifest write).
    """
    from starbench.eval.sweep._cluster import NO_WORKER_TIMEOUT_S, check_workers, probe_scheduler
    from starbench.eval.sweep._outdir import OutputLock

    if workers is not None and not scheduler:
        check_workers(workers)
    if no_worker_timeout_s is None:
        no_worker_timeout_s = NO_WORKER_TIMEOUT_S
    validate_dataset_points(cfg)
    if scheduler:
        probe_scheduler(scheduler)
    with OutputLock(out, kind=DATASET_FOLDER_KIND):
        return _generate_locked(cfg, out, workers=workers, scheduler=scheduler,
                                progress=progress, sink=sink,
                                manifest_every_s=manifest_every_s,
                                no_worker_timeout_s=no_worker_timeout_s)


def validate_dataset_points(cfg: DatasetConfig) -> None:
    """Build every sweep point's scene (so validate it) before anything is written: a dataset
    must not stop half-way at a point the scene rejects (``--sweep adc_bits=8,32``)."""
    from starbench.eval.sweep._grammar import SweepError

    base = cfg.scene()
    for params in cfg.points():
        try:
            base.replace(**params)
        except (ValueError, TypeError) as exc:
            msg = f"sweep point {params}: {exc}"
            raise SweepError(msg) from None


#: a deterministic interruption point for the resume test (tests/test_dataset.py): with this
#: variable set to N the process kills itself (SIGKILL, no clean-up) right after its N-th new
#: frame's files are written, before the manifest lists it
FAULT_KILL_ENV = "STARBENCH_FAULT_KILL_AFTER_FRAMES"


def _fault_kill_after() -> int | None:
    text = os.environ.get(FAULT_KILL_ENV)
    if not text:
        return None
    try:
        n = int(text)
    except ValueError:
        n = 0
    if n < 1:
        msg = f"{FAULT_KILL_ENV} must be an integer >= 1 (frames), got {text!r}"
        raise ValueError(msg)
    return n


def _generate_locked(cfg, out, *, workers, scheduler, progress, sink, manifest_every_s,
                     no_worker_timeout_s) -> dict:
    from tqdm.auto import tqdm

    t0 = time.perf_counter()
    out = Path(out)
    rows = _prepare(cfg, out)
    have = {int(r["frame"]) for r in rows}
    pending = [i for i in range(cfg.frames) if i not in have]
    cfg_json = cfg.to_json()
    bar = tqdm(total=cfg.frames, initial=len(have), desc="dataset", unit="frame",
               disable=not progress, leave=False)
    last = time.perf_counter()
    kill_after = _fault_kill_after()

    def done(row: dict) -> None:
        nonlocal last
        rows.append(row)
        bar.update(1)
        if kill_after is not None and len(rows) - len(have) >= kill_after:
            os.kill(os.getpid(), signal.SIGKILL)  # the test's interruption point (see above)
        if sink is not None:
            frame, noisy = read_frame(out / row["exr_path"])
            sink.log_frame(timeline={"frame": row["frame"], "omega_deg_s": row["omega_deg_s"]},
                           images={"clean": frame.clean_e, "noisy": noisy}, truth=frame.labels,
                           detections={}, metrics={"stars": float(row["stars"])})
        if time.perf_counter() - last >= manifest_every_s:
            _write_manifest(rows, out)
            last = time.perf_counter()

    try:
        if workers is not None or scheduler:
            from starbench.eval.sweep._cluster import dask_client, results_as_completed

            with dask_client(workers=workers, scheduler=scheduler) as client:
                futs = [client.submit(write_dataset_frame, cfg_json, i, str(out), pure=True,
                                      key=f"starbench-frame-{cfg.key}-{i}", retries=3)
                        for i in pending]
                where = (f"dataset generate on "
                         f"{scheduler or f'a local cluster of {workers} workers'}")
                for _, row in results_as_completed(client, futs, where=where,
                                                   no_worker_timeout_s=no_worker_timeout_s):
                    done(row)
        else:
            for i in pending:
                done(write_dataset_frame(cfg_json, i, str(out)))
    finally:
        _write_manifest(rows, out)
        bar.close()
    return {"out": str(out), "frames": len(rows), "new_frames": len(pending),
            "wall_s": round(time.perf_counter() - t0, 3), "manifest": str(out / MANIFEST)}


def load_dataset(path: str | os.PathLike[str]) -> tuple[pd.DataFrame, Iterator]:
    """Open a dataset folder: its manifest and a lazy iterator over its frames.

    Frames are read one at a time, and each one's files are checked against the sha256 the
    manifest records before it is returned.

    Parameters
    ----------
    path : str or os.PathLike
        The dataset folder.

    Returns
    -------
    manifest : pandas.DataFrame
        One row per complete frame: its parameters, attitude, seed, file paths and sha256.
    frames : iterator of (Frame, numpy.ndarray, pandas.DataFrame)
        ``(frame, noisy_dn, labels)`` per manifest row.

    Raises
    ------
    DatasetError
        No or an unreadable manifest; while iterating, a missing or changed frame file or labels
        lacking columns.
    """
    root = Path(path)
    mpath = root / MANIFEST
    if not mpath.exists():
        msg = f"{root} is not a starbench dataset (no {MANIFEST})"
        raise DatasetError(errno.ENOENT, msg)
    try:
        manifest = pd.read_parquet(mpath)
    except Exception as exc:
        msg = f"{mpath}: not a readable manifest ({exc})"
        raise DatasetError(errno.EIO, msg) from None
    missing = [c for c in MANIFEST_COLUMNS if c not in manifest.columns]
    if missing:
        msg = f"{mpath}: manifest lacks columns {missing} (expected {list(MANIFEST_COLUMNS)})"
        raise DatasetError(errno.EIO, msg)

    def frames():
        from starbench.sim import LABEL_COLUMNS

        for r in manifest.itertuples(index=False):
            verify_frame_files(root, r._asdict())
            frame, noisy = read_frame(root / r.exr_path)
            lacking = [c for c in LABEL_COLUMNS if c not in frame.labels.columns]
            if lacking:
                msg = f"{root / r.labels_path}: labels lack columns {lacking}"
                raise DatasetError(errno.EIO, msg)
            yield frame, noisy, frame.labels

    return manifest, frames()


def verify_frame_files(root: str | os.PathLike[str], row: dict) -> None:
    """Check a manifest row's files against the sha256 it records (``exr_path`` /
    ``exr_sha256``, ``labels_path`` / ``labels_sha256``; a column the manifest lacks is not
    checked).

    Parameters
    ----------
    root : str or os.PathLike
        The dataset folder the row's paths are relative to.
    row : dict
        One manifest row.

    Raises
    ------
    DatasetError
        A listed file is missing or its sha256 differs (changed or corrupt).
    """
    root = Path(root)
    for path_col, sha_col in (("exr_path", "exr_sha256"), ("labels_path", "labels_sha256")):
        rel, want = row.get(path_col), row.get(sha_col)
        if rel is None or want is None:
            continue
        f = root / str(rel)
        if not f.exists():
            msg = f"{f}: listed in the manifest but missing"
            raise DatasetError(errno.ENOENT, msg)
        if _sha256(f) != want:
            msg = f"{f}: sha256 does not match the manifest (file changed or corrupt)"
            raise DatasetError(errno.EIO, msg)


def config_from_args(scene: str, overrides: dict, **kw) -> DatasetConfig:
    base = load_scene(scene, **overrides)
    return DatasetConfig(scene_toml=scene_to_toml(base), **kw)

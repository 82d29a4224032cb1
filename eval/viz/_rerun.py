"""The rerun layer: log frames, truth, detections and metrics to the rerun viewer.

This is the only module of starbench that imports ``rerun`` (the ``rerun-sdk`` package, the
optional extra ``starbench[rerun]``), and it does so lazily: importing this module, building
the CLI parser or calling :func:`open_sink` with ``mode=None`` works without rerun installed.
Asking for a sink without rerun raises :class:`RerunUnavailableError`, which the CLI reports
as a usage error (exit 2).

Entities (all in pixel coordinates, x right = column, y down = row, pixel centre at integer
coordinates, which is also rerun's 2-D image convention):

==============================  ==========================================================
``camera/<key>``                a frame image: ``camera/clean``, ``camera/noisy``,
                                ``camera/denoised/<method>``, ``camera/restored/<method>``
``camera/truth/points``         true star positions (``truth_anchor``), labels "TYC id V=mag"
``camera/truth/trails``         one line strip per star: start -> mid -> end of exposure
``camera/detections/<method>``  detections, green when matched, red when false
``camera/errors/<method>``      truth -> detection, scaled by ``error_scale``, labelled in px
``metrics/<name>``              scalars, e.g. ``metrics/psnr_db``,
                                ``metrics/<method>/centroid_err_px``
==============================  ==========================================================

Images are logged as single-channel ``rr.DepthImage`` in their own dtype, not as RGB:
``uint16`` when the values are integers in [0, 65535] (noisy DN from the ADC: lossless, half
the bytes of float32), ``float32`` otherwise (electrons). ``DepthImage`` is the rerun
archetype that carries a colormap and a value range (``rr.Image`` has neither in rerun 0.41),
so each image gets a perceptually uniform colormap (Inferno: black sky, faint stars dark red)
and a robust range from the median to max(99.9th percentile, median + 10 sigma) so stars a few
sigma above the noise are visible next to saturated ones. Hovering shows the raw pixel value
(``meter=1``; the viewer labels it as a depth). Nothing is copied per detection method: the
images logged are exactly the ``images`` the caller passes.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import math
import shutil
import sys
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import pandas as pd

from starbench.eval._errors import UsageError
from starbench.eval.viz._rerun_mode import (
    DEFAULT_VIEWER_URL,
    INSTALL_HINT,
    RERUN_MODES,
    RerunMode,
    add_rerun_argument,
    parse_rerun_mode,
)

log = logging.getLogger("starbench")

__all__ = [
    "ERROR_VECTOR_SCALE",
    "RERUN_MODES",
    "RerunMode",
    "RerunSink",
    "RerunUnavailableError",
    "add_rerun_argument",
    "open_sink",
    "parse_rerun_mode",
    "rerun_available",
]

#: Error vectors (truth -> detection) are drawn this many times longer than they are, so that
#: sub-pixel centroid errors are visible; their labels give the true length in px.
ERROR_VECTOR_SCALE = 10.0
_MATCHED_RGB = (40, 220, 90)
_FALSE_RGB = (240, 50, 50)
_TRUTH_RGB = (80, 170, 255)
_ERROR_RGB = (255, 210, 0)
_ANCHORS = ("centroid", "end", "mid", "start")


class RerunUnavailableError(UsageError, ImportError):
    """A rerun sink was asked for but ``rerun-sdk`` is not installed (CLI exit status 2)."""


def rerun_available() -> bool:
    """True when ``rerun-sdk`` can be imported."""
    try:
        _import_rerun()
    except RerunUnavailableError:
        return False
    return True


def _import_rerun():
    try:
        import rerun as rr
        import rerun.blueprint as rrb
    except ImportError as exc:
        msg = ("--rerun needs the optional package rerun-sdk, which is not installed: "
               f"{INSTALL_HINT}")
        raise RerunUnavailableError(msg) from exc
    return rr, rrb


@contextlib.contextmanager
def sink_for(mode: str | RerunMode | None, app_id: str, **kwargs):
    """``with sink_for(args.rerun, app_id) as sink:`` -- the sink of :func:`open_sink` (None
    when ``mode`` is None), closed when the block ends, also on errors."""
    sink = open_sink(mode, app_id, **kwargs)
    try:
        yield sink
    finally:
        if sink is not None:
            sink.close()


def open_sink(mode: str | RerunMode | None, app_id: str, *,
              recording_id: str | None = None, error_scale: float = ERROR_VECTOR_SCALE,
              colormap: str = "Inferno") -> RerunSink | None:
    """Open a rerun sink for ``--rerun MODE``, or return None when ``mode`` is None.

    Parameters
    ----------
    mode : str, RerunMode or None
        ``spawn``, ``save:PATH.rrd`` or ``connect[:ADDRESS]`` (see :func:`parse_rerun_mode`).
    app_id : str
        The rerun application id (e.g. ``"starbench-eval-run"``).
    recording_id : str, optional
        Give the same id to processes that should log into one recording.
    error_scale : float
        Length factor of the drawn truth -> detection vectors (> 0).
    colormap : str
        Colormap of the images (a ``rr.components.Colormap`` name).

    Returns
    -------
    RerunSink or None

    Raises
    ------
    RerunUnavailableError
        When ``mode`` is given but rerun-sdk is not installed.
    ValueError
        For a bad mode.
    """
    if mode is None:
        return None
    parsed = mode if isinstance(mode, RerunMode) else parse_rerun_mode(mode)
    rr, _ = _import_rerun()
    rec = rr.RecordingStream(app_id, recording_id=recording_id)
    # Our timelines are the sweep parameters and the frame number; wall-clock log time and
    # the log tick would only add noise to the time panel.
    rec.set_log_time_enabled(False)
    rec.set_log_tick_enabled(False)
    try:
        if parsed.kind == "save":
            from starbench.sim import check_output_paths

            path = Path(parsed.target)
            check_output_paths(path, option="--rerun save:")
            path.parent.mkdir(parents=True, exist_ok=True)
            rec.save(path)
        elif parsed.kind == "connect":
            rec.connect_grpc(parsed.target)
        else:
            rr.spawn(recording=rec, executable_path=_viewer_executable())
    except RuntimeError as exc:  # rerun's error for a sink it cannot open
        msg = f"--rerun {parsed.kind}{':' + parsed.target if parsed.target else ''}: {exc}"
        raise OSError(errno.EIO, msg) from None
    log.info("rerun: %s%s", parsed.kind, f" {parsed.target}" if parsed.target else "")
    return RerunSink(rec, mode=parsed, error_scale=error_scale, colormap=colormap)


def _viewer_executable() -> str | None:
    """The ``rerun`` viewer beside this interpreter (a venv not on PATH), else PATH's."""
    beside = Path(sys.executable).parent / "rerun"
    if beside.exists():
        return str(beside)
    return shutil.which("rerun")


# --------------------------------------------------------------------------- helpers
def image_range(image: np.ndarray) -> tuple[float, float]:
    """Display range (lo, hi) of a star frame: median to max(p99.9, median + 10 sigma).

    sigma is the MAD-based noise estimate of a 1-in-4 subsample (the range only sets the
    colormap, so a subsample is enough and keeps this at ~1 ms for 1024 x 1024).
    """
    sub = np.asarray(image[::4, ::4] if min(image.shape) >= 64 else image, dtype=np.float64)
    sub = sub[np.isfinite(sub)]
    if sub.size == 0:
        return 0.0, 1.0
    lo = float(np.median(sub))
    sigma = 1.4826 * float(np.median(np.abs(sub - lo)))
    hi = max(float(np.percentile(sub, 99.9)), lo + 10.0 * sigma)
    if not hi > lo:
        hi = max(float(np.nanmax(image)), lo + 1.0)
    return lo, hi


def _compact(image: np.ndarray) -> np.ndarray:
    """uint16 when lossless (integer values in [0, 65535]), else float32; 2-D only."""
    arr = np.asarray(image)
    if arr.ndim != 2:
        msg = f"images must be 2-D (H, W), got shape {arr.shape}"
        raise ValueError(msg)
    if arr.dtype == np.uint16 or arr.dtype == np.uint8:
        return arr
    if np.issubdtype(arr.dtype, np.integer):
        if arr.size and (arr.min() < 0 or arr.max() > 65535):
            return arr.astype(np.float32)
        return arr.astype(np.uint16)
    arr = arr.astype(np.float32, copy=False)
    finite = np.isfinite(arr)
    if finite.all() and arr.size and arr.min() >= 0 and arr.max() <= 65535:
        if np.array_equal(arr, np.rint(arr)):
            return arr.astype(np.uint16)
    return arr


def _xy(table: pd.DataFrame, x: str, y: str) -> np.ndarray:
    return np.column_stack([table[x].to_numpy(float), table[y].to_numpy(float)])


def _anchor_cols(anchor: str) -> tuple[str, str]:
    if anchor not in _ANCHORS:
        msg = f"truth_anchor only takes values from: {list(_ANCHORS)}, got {anchor!r}"
        raise ValueError(msg)
    return f"x_{anchor}_px", f"y_{anchor}_px"


def _truth_labels(truth: pd.DataFrame) -> list[str]:
    ids = truth["tyc_id"].astype(str) if "tyc_id" in truth else pd.Series([""] * len(truth))
    if "v_mag" in truth:
        return [f"TYC {t} V={v:.2f}" for t, v in zip(ids, truth["v_mag"], strict=True)]
    return [f"TYC {t}" for t in ids]


# --------------------------------------------------------------------------- the sink
class RerunSink:
    """Logs frames of a run (images, truth, detections, metrics) to one rerun recording.

    Made by :func:`open_sink`; use as a context manager or call :meth:`close`.

    Parameters
    ----------
    recording : rerun.RecordingStream
    mode : RerunMode
    error_scale : float
        Length factor of the drawn error vectors (> 0).
    colormap : str
        Colormap of the images.
    """

    def __init__(self, recording, *, mode: RerunMode, error_scale: float = ERROR_VECTOR_SCALE,
                 colormap: str = "Inferno") -> None:
        if not (math.isfinite(error_scale) and error_scale > 0):
            msg = f"error_scale must be > 0, got {error_scale!r}"
            raise ValueError(msg)
        self._rr, self._rrb = _import_rerun()
        self.recording = recording
        self.mode = mode
        self.error_scale = float(error_scale)
        self.colormap = colormap
        self.frames_logged = 0
        self._images: list[str] = []
        self._methods: list[str] = []
        self._metrics: list[str] = []
        self._timelines: list[str] = []
        self._timeline_kind: dict[str, str] = {}
        self._layout_sent: tuple | None = None
        self._paths: set[str] = set()
        self._closed = False
        self._following: str | None = None

    # -- context manager
    def __enter__(self) -> RerunSink:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- logging
    def _log(self, path: str, archetype) -> None:
        self.recording.log(path, archetype)
        self._paths.add(path)

    def set_timeline(self, timeline: Mapping[str, float | int]) -> None:
        """Set the current time on every timeline in ``timeline`` (others are cleared).

        Integers (and bools) go on sequence timelines; floats on duration timelines whose
        "second" is one unit of the parameter (rerun has no float timeline; a duration keeps
        the value to 1e-9 units and shows it with its magnitude, e.g. ``omega_deg_s`` 0.5 as
        ``0.5s``). A name keeps the kind it was first given.

        Parameters
        ----------
        timeline : Mapping[str, float or int]
            Timeline name -> this frame's value (``{'frame': 3, 'omega_deg_s': 0.5}``); at least
            one, every value finite.

        Raises
        ------
        ValueError
            An empty mapping, a non-finite value, or a fraction on a timeline first given
            integers.
        """
        if not timeline:
            msg = "timeline must name at least one timeline, e.g. {'frame': 0}"
            raise ValueError(msg)
        self.recording.reset_time()
        for name, value in timeline.items():
            kind = self._timeline_kind.get(name)
            if kind is None:
                kind = ("sequence" if isinstance(value, bool | int | np.integer | np.bool_)
                        else "duration")
                self._timeline_kind[name] = kind
                self._timelines.append(name)
            v = float(value)
            if not math.isfinite(v):
                msg = f"timeline {name!r} must be finite, got {value!r}"
                raise ValueError(msg)
            if kind == "sequence":
                if v != round(v):
                    msg = (f"timeline {name!r} was first given integers; got {value!r} "
                           "(pass floats from the first frame on)")
                    raise ValueError(msg)
                self.recording.set_time(name, sequence=int(round(v)))
            else:
                self.recording.set_time(name, duration=v)

    def log_images(self, images: Mapping[str, np.ndarray]) -> None:
        """Log frames as ``camera/<key>`` at the current time.

        Each is logged once, in its own dtype (``uint16`` when lossless, else ``float32``), with
        the sink's colormap over the robust range of :func:`image_range` (module notes).

        Parameters
        ----------
        images : Mapping[str, numpy.ndarray]
            Entity key -> 2-D frame (DN or e-): ``clean``, ``noisy``, ``denoised/<method>`` ...

        Raises
        ------
        ValueError
            An image that is not 2-D.
        """
        rr = self._rr
        for key, image in images.items():
            arr = _compact(image)
            lo, hi = image_range(arr)
            self._log(f"camera/{key}", rr.DepthImage(arr, meter=1.0, colormap=self.colormap,
                                                     depth_range=[lo, hi]))
            if key not in self._images:
                self._images.append(key)

    def log_truth(self, truth: pd.DataFrame, *, truth_anchor: str = "centroid") -> None:
        """Log the true star positions (points labelled "TYC id V=mag") and, where the labels have
        them, each star's trail (start -> mid -> end of exposure, a line strip).

        Parameters
        ----------
        truth : pandas.DataFrame
            Renderer labels: ``x_<anchor>_px``, ``y_<anchor>_px``; optional ``tyc_id``, ``v_mag``
            and the ``x/y_start/mid/end_px`` columns of the trails.
        truth_anchor : str
            Which position is drawn as the star's point: ``centroid``, ``start``, ``mid`` or
            ``end`` (columns ``x_<anchor>_px``, ``y_<anchor>_px``).
        """
        rr = self._rr
        xc, yc = _anchor_cols(truth_anchor)
        self._log("camera/truth/points", rr.Points2D(
            _xy(truth, xc, yc), labels=_truth_labels(truth), colors=_TRUTH_RGB, radii=1.5))
        cols = ["x_start_px", "y_start_px", "x_mid_px", "y_mid_px", "x_end_px", "y_end_px"]
        if all(c in truth for c in cols):
            strips = truth[cols].to_numpy(float).reshape(len(truth), 3, 2)
            self._log("camera/truth/trails", rr.LineStrips2D(strips, colors=_TRUTH_RGB,
                                                             radii=0.4))

    def log_detections(self, method: str, detections: pd.DataFrame, truth: pd.DataFrame | None,
                       *, truth_anchor: str = "centroid", radius_px: float = 3.0) -> None:
        """Detections coloured matched / false and the truth -> detection error vectors.

        Parameters
        ----------
        method : str
            Entity name under ``camera/detections/`` and ``camera/errors/``.
        detections : pandas.DataFrame
            Columns ``x_px, y_px``; optional ``matched`` (bool) for the colour and
            ``truth_index`` (row of ``truth``, -1 when false) for the pairing. Without them
            the pairing (and colour) comes from :func:`starbench.eval.match_stars` with
            ``radius_px``. Rows with non-finite positions are not drawn.
        truth : pandas.DataFrame or None
            Renderer labels; None draws the detections only (all as matched unless
            ``matched`` says otherwise).
        """
        rr = self._rr
        missing = sorted({"x_px", "y_px"} - set(detections.columns))
        if missing:
            msg = f"detections for {method!r} need columns x_px, y_px; missing {missing}"
            raise ValueError(msg)
        det = _xy(detections, "x_px", "y_px")
        pair = np.full(len(det), -1, dtype=int)
        t = None
        if truth is not None and len(truth):
            t = _xy(truth, *_anchor_cols(truth_anchor))
            if "truth_index" in detections:
                pair = detections["truth_index"].to_numpy(int)
            else:
                from starbench.eval._match import match_stars

                res = match_stars(t, det, radius_px=radius_px)
                ok = res.table["found"].to_numpy(bool)
                pair[res.table["detected_index"].to_numpy(int)[ok]] = np.flatnonzero(ok)
        if "matched" in detections:
            matched = detections["matched"].to_numpy(bool)
        elif t is not None:
            matched = pair >= 0
        else:
            matched = np.ones(len(det), bool)
        finite = np.all(np.isfinite(det), axis=1)
        colors = np.where(matched[:, None], _MATCHED_RGB, _FALSE_RGB).astype(np.uint8)
        self._log(f"camera/detections/{method}", rr.Points2D(
            det[finite], colors=colors[finite], radii=2.0))
        if t is not None:
            sel = finite & matched & (pair >= 0)
            err = det[sel] - t[pair[sel]]
            self._log(f"camera/errors/{method}", rr.Arrows2D(
                origins=t[pair[sel]], vectors=self.error_scale * err, colors=_ERROR_RGB,
                labels=[f"{d:.2f} px" for d in np.hypot(err[:, 0], err[:, 1])], radii=0.3))
        if method not in self._methods:
            self._methods.append(method)

    def log_metrics(self, metrics: Mapping[str, float]) -> None:
        """Log scalars as ``metrics/<name>`` at the current time; NaN and infinite values are
        skipped (a metric a frame does not have leaves a gap, not a zero).

        Parameters
        ----------
        metrics : Mapping[str, float]
            Metric name (may contain ``/``, e.g. ``wiener/centroid_err_px``) -> value, in the
            metric's own unit.
        """
        rr = self._rr
        for name, value in metrics.items():
            v = float(value)
            if not math.isfinite(v):
                continue
            self._log(f"metrics/{name}", rr.Scalars(v))
            if name not in self._metrics:
                self._metrics.append(name)

    def log_frame(self, *, timeline: Mapping[str, float | int],
                  images: Mapping[str, np.ndarray] | None = None,
                  truth: pd.DataFrame | None = None,
                  detections: Mapping[str, pd.DataFrame] | None = None,
                  metrics: Mapping[str, float] | None = None,
                  truth_anchor: str | Mapping[str, str] = "centroid",
                  radius_px: float = 3.0) -> None:
        """Log one frame of a run.

        Parameters
        ----------
        timeline : dict
            Timeline name -> value for this frame, e.g. ``{"omega_deg_s": 0.5, "frame": 3}``
            (ints -> sequence timelines, floats -> duration timelines; see
            :meth:`set_timeline`).
        images : dict, optional
            Key -> 2-D array, logged as ``camera/<key>``: ``"clean"`` (e-), ``"noisy"`` (DN),
            ``"denoised/<method>"``, ``"restored/<method>"``.
        truth : pandas.DataFrame, optional
            The renderer's labels (``tyc_id, v_mag``, ``x_/y_{start,mid,end,centroid}_px``).
        detections : dict, optional
            Method -> DataFrame with ``x_px, y_px`` and optionally ``matched``,
            ``truth_index`` (see :meth:`log_detections`).
        metrics : dict, optional
            Name -> value, logged as ``metrics/<name>`` (use ``"<method>/<metric>"`` for
            per-method values).
        truth_anchor : str or dict
            Which truth position the points and error vectors use: ``'centroid'`` (the
            trail's flux centroid, default), ``'start'``, ``'mid'``, ``'end'``; a dict gives
            it per method (e.g. ``'start'`` for restored images), points use ``'centroid'``.
        radius_px : float
            Matching radius when ``detections`` carry no ``truth_index``.
        """
        if self._closed:
            msg = "this RerunSink is closed"
            raise ValueError(msg)
        self.set_timeline(timeline)
        if images:
            self.log_images(images)
        point_anchor = truth_anchor if isinstance(truth_anchor, str) else "centroid"
        if truth is not None:
            self.log_truth(truth, truth_anchor=point_anchor)
        for method, det in (detections or {}).items():
            anchor = (truth_anchor if isinstance(truth_anchor, str)
                      else truth_anchor.get(method, "centroid"))
            self.log_detections(method, det, truth, truth_anchor=anchor, radius_px=radius_px)
        if metrics:
            self.log_metrics(metrics)
        self.frames_logged += 1
        if self._layout() != self._layout_sent:
            self.log_blueprint()

    # -- layout
    def _layout(self) -> tuple:
        return (tuple(self._images), tuple(self._methods), tuple(self._metrics),
                tuple(self._timelines))

    def blueprint(self):
        """The default layout: noisy | processed (tabs) | clean above, metrics plots below."""
        rrb = self._rrb
        methods = set(self._methods)

        def overlays(method: str | None) -> list[str]:
            out = ["/camera/truth/**"]
            if method is None:
                out += ["/camera/detections/**", "/camera/errors/**"]
            elif method in methods:
                out += [f"/camera/detections/{method}", f"/camera/errors/{method}"]
            return out

        def view(key: str, method: str | None):
            return rrb.Spatial2DView(origin="/camera", name=key,
                                     contents=[f"/camera/{key}", *overlays(method)])

        top = []
        if "noisy" in self._images:
            top.append(view("noisy", None))
        processed = [view(k, k.rsplit("/", 1)[-1]) for k in self._images
                     if k not in ("noisy", "clean")]
        if len(processed) == 1:
            top.append(processed[0])
        elif processed:
            top.append(rrb.Tabs(*processed, name="processed"))
        if "clean" in self._images:
            top.append(rrb.Spatial2DView(origin="/camera", name="clean",
                                         contents=["/camera/clean", "/camera/truth/**"]))
        by_name: dict[str, list[str]] = {}
        for m in self._metrics:
            by_name.setdefault(m.rsplit("/", 1)[-1], []).append(f"/metrics/{m}")
        plots = [rrb.TimeSeriesView(origin="/metrics", name=name, contents=paths)
                 for name, paths in by_name.items()]
        rows, shares = [], []
        if top:
            rows.append(rrb.Horizontal(*top))
            shares.append(3.0)
        if plots:
            rows.append(plots[0] if len(plots) == 1 else
                        (rrb.Horizontal(*plots) if len(plots) <= 4 else rrb.Tabs(*plots)))
            shares.append(1.0)
        primary = self.primary_timeline()
        parts = [rrb.Vertical(*rows, row_shares=shares)] if rows else []
        # The views get the room; the blueprint and selection panels open with one click.
        parts += [rrb.BlueprintPanel(state="collapsed"), rrb.SelectionPanel(state="collapsed")]
        if primary is not None:
            # rerun-sdk 0.46 took the play state out of the time panel's blueprint: "following"
            # (the cursor on the newest frame) is set on a live viewer by `_follow_newest`, and
            # a recording loaded from a file opens with the viewer's default, which follows
            # the data as it loads (the newest frame once loaded).
            parts.append(rrb.TimePanel(timeline=primary, state="expanded"))
        return rrb.Blueprint(*parts, collapse_panels=False)

    def primary_timeline(self) -> str | None:
        """The timeline the time panel shows: the first sweep parameter, else ``frame``."""
        sweep = [t for t in self._timelines if t != "frame"]
        return (sweep or self._timelines or [None])[0]

    def _follow_newest(self) -> None:
        """Put a live viewer's time cursor in "following" mode on the primary timeline.

        Since rerun-sdk 0.46 this is a viewer-control call (``rr.Viewer.set_time``), not a
        blueprint field. Files (``save:``) have no viewer to tell; failures are logged, never
        raised: the recording itself is complete either way.
        """
        primary = self.primary_timeline()
        if self.mode.kind == "save" or primary is None or primary == self._following:
            return
        self._following = primary
        url = self.mode.target or DEFAULT_VIEWER_URL
        try:
            self._rr.Viewer(url).set_time(primary, play_state="following")
        except Exception as exc:  # the viewer may be gone or too old: the data is sent anyway
            log.debug("rerun: could not set the viewer to follow %r at %s: %s", primary, url, exc)

    def log_blueprint(self) -> None:
        """Send the default layout (:meth:`blueprint`) for what has been logged so far."""
        self.recording.send_blueprint(self.blueprint(), make_active=True, make_default=True)
        self._layout_sent = self._layout()
        self._follow_newest()

    def close(self) -> None:
        """Send the blueprint if it is stale, flush and disconnect (idempotent)."""
        if self._closed:
            return
        if self.frames_logged and self._layout() != self._layout_sent:
            self.log_blueprint()
        self.recording.flush()
        self.recording.disconnect()
        self._closed = True

    @property
    def entity_paths(self) -> list[str]:
        """Entity paths this sink has logged to, sorted."""
        return sorted(self._paths)

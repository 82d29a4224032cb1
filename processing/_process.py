"""One named processing method, from a noisy frame to star detections: :func:`process`.

STATUS: usable

``process(image_dn, scene, *, method)`` strings the stages together for one method of
:data:`PROCESS_METHODS`:

- ``"none"``: detect and centroid the noisy (blurred) frame as it is;
- a denoise method (:data:`~starbench.processing.DENOISE_METHODS`): denoise, then detect;
- ``"wiener"`` / ``"richardson_lucy"``: restore the motion blur from the scene's angular rate
  (Sec. 4, Eqs. 8-14), then detect on the restored frame;
- ``"trail_matched"``: detect the blurred trails with a matched filter of the rate's trail
  template and a stated false-alarm rate (:func:`starbench.processing.detect_trails`); its
  positions are the trails' light centres (``truth_anchor = "mid"``);
- ``"auto"``: the paper's decision rule (Sec. 1 and Sec. 4): denoise with ``adaptthr`` when
  ``|omega| <= scene.sensor.dynamic_range_deg_s`` (Table 1: 2 deg/s), restore with ``wiener``
  when above.

Which truth position a method's centroids estimate (``ProcessResult.truth_anchor``): a restored
star sits at its exposure-*start* position (Eq. 12's kernel runs from 0 to l), a blurred or
denoised trail's light centre near its *mid*-exposure position.

Restoration of spatially varying blur (roll) is done per star window (fast,
:func:`starbench.processing.restore_windows`): a candidate pass on the blurred frame finds the
trails, each is restored with the exact local PSF of its own star, and detection on the
restored frame runs only inside the windows, with a threshold on the *propagated* noise of each
window (the Wiener filter amplifies the noise by ``sqrt(mean |W|^2)``, so the input frame's
rms would let its noise through). No detection post-filter is applied by default, to any
method; ``anchor_radius_px`` keeps a restored detection only near the anchor its window
predicts (ringing of saturated or frame-cut trails lands elsewhere), as an option.
``restore_spatial="tiles"`` restores the whole frame in tiles instead (~5 s per 1024^2 frame;
detection then runs on the whole restored frame with its own background mesh).

Why windows: at 10 deg/s roll the local trail changes by ``omega_z T`` = 0.035 px per px of
position, so a tile PSF is right only within ~7 px of the tile centre (a 16 px tile grid,
~4000 FFTs per frame); a window per star uses that star's own exact PSF (~0.8 ms a window:
41 ms for the 49 windows of the star1000 field at 10 deg/s roll, ``starbench bench
pipeline``). The price: stars that no candidate
pass sees are not restored (tiles restore everything, but a star invisible to the candidate
pass was also below the restored-frame threshold in our runs).

How the defaults were set (star1000, physical noise, 10 deg/s roll, seeds 0 and 1; lost of
54 stars wholly in frame / false; blurred pipeline 26 / 13-20): restored threshold x candidate
threshold (sigma) 5 x 5: 13-21 / 37-43 (150 noise windows); 6 x 5: 22 / 7-8; 6 x 6: 24-25 / 4;
7 x 6: 25-27 / 0-1; then adding the blurred pipeline's own 5-sigma detections as candidates
and the anchor rule: 6 x 6 -> 23 / 3-4, the default. Thresholds were chosen from the false
counts (the physical background is clipped at 0 DN and skewed, so its smoothed noise has a
heavier upper tail than a Gaussian: 8 components at 5 sigma on a noise-only frame), not to
match the paper's Table 3.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from ._candidates import find_candidates
from ._centroid import centroid
from ._denoise import DENOISE_METHODS, denoise
from ._detect import (
    BLOB_AREA_PX,
    HOT_PIXEL_RATIO,
    Background,
    NoStarsFoundWarning,
    background_mesh,
    detect,
    detect_core,
    empty_detections,
)
from ._filters import check_image, gauss_taps, smooth_sep
from ._psf import MotionBlur
from ._restore import restore
from ._windows import restore_windows

__all__ = ["PROCESS_METHODS", "PreparedFrame", "ProcessResult", "motion_blur_for", "prepare_frame",
           "process"]

RESTORE_METHODS = ("richardson_lucy", "wiener")
#: every method name :func:`process` accepts
PROCESS_METHODS: tuple[str, ...] = ("none", *DENOISE_METHODS, *RESTORE_METHODS,
                                    "trail_matched", "auto")
#: detection threshold in rms of the smoothed noise, blurred and denoised frames: 5 sigma
#: gave 8 noise components of >= 5 px on a noise-only 1024^2 frame of the star1000 physical
#: noise (its clipped, skewed background has a heavier upper tail than a Gaussian)
DETECT_THRESHOLD_SIGMA = 5.0
#: detection threshold on restored windows, in rms of the propagated (smoothed) noise; see
#: the module notes for the sweep that set it
RESTORED_THRESHOLD_SIGMA = 6.0
#: Gaussian detection filter (the 1 px optical PSF of Table 1)
FILTER_SIGMA_PX = 1.0
#: a restored star lies near its window's predicted anchor: the prediction (candidate light
#: centre minus half the trail) is good to ~1 px for a clean trail and to a fraction of the
#: trail for a faint, partly thresholded one
ANCHOR_RADIUS_PX = 3.0
ANCHOR_LENGTH_FRACTION = 0.3
MIN_AREA_PX = 5
_RESTORE_SPATIAL = ("tiles", "windows")


@dataclass(frozen=True, eq=False)
class ProcessResult:
    """Result of :func:`process`.

    Attributes
    ----------
    image : ndarray, float32 (H, W)
        The processed frame (DN): the input for 'none', denoised, or restored (for window
        restoration the frame outside the windows is the input).
    detections : pandas.DataFrame
        One row per detected star: ``x_px, y_px`` (centroid), ``flux`` (background-subtracted,
        DN), and the :func:`~starbench.processing.detect` columns (``x``, ``y`` there are the
        isophotal barycentres).
    method : str
        The method actually used ('auto' resolved to 'adaptthr' or 'wiener').
    truth_anchor : {'start', 'mid'}
        Which truth position the centroids estimate (module notes).
    timings_ms : dict
        Stage -> wall time in ms (``denoise``, ``background``, ``candidates``, ``restore``,
        ``detect``, ``centroid``, ``total``; only the stages that ran).
    info : dict
        Method details: the requested method, ``omega_deg_s``, the detection threshold, and for
        restoration the number of windows, the median Wiener constant and noise gain.
    """

    image: np.ndarray
    detections: pd.DataFrame
    method: str
    truth_anchor: str
    timings_ms: dict
    info: dict = field(default_factory=dict)


def motion_blur_for(scene, *, anchor: str = "start", track: str = "exact",
                    readout_aware: bool = True) -> MotionBlur:
    """The :class:`MotionBlur` of a scene's sensor motion over one exposure; with a
    rolling-shutter sensor (and ``readout_aware``) each star's PSF covers its own rows'
    window (``MotionBlur`` notes)."""
    s = scene.sensor
    omega = tuple(float(v) for v in np.degrees(scene.motion.omega_rad_s))
    rolling = readout_aware and s.readout == "rolling"
    return MotionBlur(omega_deg_s=omega, exposure_s=s.exposure_s,
                      focal_length_px=s.focal_length_px,
                      principal_point_px=((s.width_px - 1) / 2.0, (s.height_px - 1) / 2.0),
                      axis=None, anchor=anchor, track=track,
                      line_time_s=s.line_time_s if rolling else 0.0,
                      readout_direction=s.readout_direction, height_px=s.height_px)


def _resolve(method: str, scene) -> str:
    if method not in PROCESS_METHODS:
        msg = f"method only takes values from: {sorted(PROCESS_METHODS)}, got {method!r}"
        raise ValueError(msg)
    if method != "auto":
        return method
    rate = float(abs(scene.motion.omega_deg_s))
    return "adaptthr" if rate <= scene.sensor.dynamic_range_deg_s else "wiener"


def _finish(img, det, centroid_method, timings, **centroid_opts):
    t = time.perf_counter()
    if len(det):
        cen = centroid(img, det, method=centroid_method, **centroid_opts)
        det = det.assign(x_px=cen["x"].to_numpy(), y_px=cen["y"].to_numpy(),
                         flux=cen["flux"].to_numpy())
        det = det[np.isfinite(det["x_px"]) & np.isfinite(det["y_px"])].reset_index(drop=True)
    else:
        det = det.assign(x_px=pd.Series(dtype=float), y_px=pd.Series(dtype=float))
    timings["centroid"] = 1e3 * (time.perf_counter() - t)
    cols = ["x_px", "y_px", "flux"] + [c for c in det.columns if c not in ("x_px", "y_px",
                                                                            "flux")]
    return det[cols]


def _near_anchors(det: pd.DataFrame, windows: pd.DataFrame, radius_px: float) -> pd.DataFrame:
    """Detections within reach of a window's anchor (see ``process``'s anchor_radius_px)."""
    if len(windows) == 0:
        return det.iloc[:0]
    from scipy.spatial import cKDTree

    anchors = windows[["x_anchor_px", "y_anchor_px"]].to_numpy(float)
    reach = np.maximum(radius_px, ANCHOR_LENGTH_FRACTION * windows["length_px"].to_numpy(float))
    dist, idx = cKDTree(anchors).query(det[["x", "y"]].to_numpy(float), k=min(4, len(anchors)))
    dist, idx = np.atleast_2d(dist.T).T, np.atleast_2d(idx.T).T
    ok = np.any(dist <= reach[np.minimum(idx, len(anchors) - 1)], axis=1)
    return det[ok].reset_index(drop=True)


def _window_groups(windows: pd.DataFrame, margin_px: int, shape) -> np.ndarray:
    """(m, 4) boxes ``y0, y1, x0, x1`` (half-open, in the frame) of the windows' interiors
    grown by ``margin_px``, overlapping boxes merged until none overlap."""
    from scipy.sparse import csr_matrix
    from scipy.sparse.csgraph import connected_components

    h, w = shape
    b = np.stack([np.maximum(windows["y0"].to_numpy(int) - margin_px, 0),
                  np.minimum(windows["y1"].to_numpy(int) + margin_px, h),
                  np.maximum(windows["x0"].to_numpy(int) - margin_px, 0),
                  np.minimum(windows["x1"].to_numpy(int) + margin_px, w)], axis=1)
    while len(b) > 1:
        ov = ((b[:, None, 0] < b[None, :, 1]) & (b[None, :, 0] < b[:, None, 1])
              & (b[:, None, 2] < b[None, :, 3]) & (b[None, :, 2] < b[:, None, 3]))
        n, lab = connected_components(csr_matrix(ov), directed=False)
        if n == len(b):
            break
        merged = np.empty((n, 4), dtype=b.dtype)
        merged[:, 0] = merged[:, 2] = np.iinfo(b.dtype).max
        merged[:, 1] = merged[:, 3] = np.iinfo(b.dtype).min
        np.minimum.at(merged[:, 0], lab, b[:, 0])
        np.maximum.at(merged[:, 1], lab, b[:, 1])
        np.minimum.at(merged[:, 2], lab, b[:, 2])
        np.maximum.at(merged[:, 3], lab, b[:, 3])
        b = merged
    return b


def _detect_in_windows(out, res, bkg: Background, *, threshold_sigma: float,
                       filter_sigma_px: float, min_area_px: int) -> pd.DataFrame:
    """Detection on a window-restored frame, only inside the windows, against each window's
    propagated noise (``res.rms``, ``res.smoothed_rms``).

    The same result as :func:`detect` on the whole frame with ``smoothed_rms`` infinite
    outside the windows (tested), at the cost of the windows' area: each group of
    overlapping windows is cut out with a margin m = filter radius + 1 px, and the cuts are
    packed side by side into one mosaic on which one detection pass runs. Every window pixel
    keeps the smoothed value and 8 neighbours it has in the whole frame (a cut at the frame
    edge is edge-padded by m, as ``detect`` replicates the frame edge), and components,
    all of whose pixels lie in windows, cannot touch across cuts (their windows are >= 2m
    apart in the mosaic). Positions are mapped back by each cut's offset (barycentres to
    float round-off).
    """
    if not res.mask.any():
        return empty_detections()
    r = len(gauss_taps(filter_sigma_px)) // 2 if filter_sigma_px > 0 else 0
    m = r + 1
    h, w = out.shape
    boxes = _window_groups(res.windows, m, out.shape)
    # edge padding where a cut touches the frame edge (top, bottom, left, right)
    pads = np.stack([np.where(boxes[:, 0] == 0, m, 0), np.where(boxes[:, 1] == h, m, 0),
                     np.where(boxes[:, 2] == 0, m, 0), np.where(boxes[:, 3] == w, m, 0)],
                    axis=1)
    ch = boxes[:, 1] - boxes[:, 0] + pads[:, 0] + pads[:, 1]
    cw = boxes[:, 3] - boxes[:, 2] + pads[:, 2] + pads[:, 3]
    # shelf packing, tallest cuts first
    width = int(max(w, cw.max()))
    my = np.zeros(len(boxes), int)
    mx = np.zeros(len(boxes), int)
    cur_x = cur_y = shelf = 0
    for k in np.argsort(-ch, kind="stable"):
        if cur_x + cw[k] > width:
            cur_y, cur_x, shelf = cur_y + shelf, 0, 0
        my[k], mx[k] = cur_y, cur_x
        cur_x += cw[k]
        shelf = max(shelf, int(ch[k]))
    height = cur_y + shelf
    img = np.zeros((height, width), np.float32)
    level = np.zeros((height, width), np.float32)
    rms = np.ones((height, width), np.float32)
    srms = np.full((height, width), np.inf, np.float32)
    owner = np.full((height, width), -1, np.int32)
    for k, (y0, y1, x0, x1) in enumerate(boxes):
        pt, pb, pl, pr = (int(v) for v in pads[k])
        sy, sx = slice(y0, y1), slice(x0, x1)
        dst = (slice(my[k], my[k] + ch[k]), slice(mx[k], mx[k] + cw[k]))
        inner = (slice(my[k] + pt, my[k] + pt + (y1 - y0)),
                 slice(mx[k] + pl, mx[k] + pl + (x1 - x0)))
        padw = ((pt, pb), (pl, pr))
        img[dst] = np.pad(out[sy, sx], padw, mode="edge") if (pt or pb or pl or pr) else out[sy, sx]
        level[dst] = (np.pad(bkg.level[sy, sx], padw, mode="edge") if (pt or pb or pl or pr)
                      else bkg.level[sy, sx])
        rms[inner] = res.rms[sy, sx]
        srms[inner] = np.where(res.mask[sy, sx], res.smoothed_rms[sy, sx], np.float32(np.inf))
        owner[dst] = k
    back = Background(level=level, rms=rms, global_rms=bkg.global_rms, smoothed_rms=srms)
    # detect()'s steps after its checks, with its defaults for a float frame
    cols = detect_core(img, back, threshold_sigma=threshold_sigma,
                        filter_sigma_px=filter_sigma_px, min_area_px=min_area_px,
                        max_area_px=None, satmask=None, user_mask=None,
                        hot_pixel_ratio=HOT_PIXEL_RATIO, blob_area_px=BLOB_AREA_PX)
    if cols is None:
        return empty_detections()
    k = owner[cols["y_peak"], cols["x_peak"]]
    dy = boxes[k, 0] - my[k] - pads[k, 0]
    dx = boxes[k, 2] - mx[k] - pads[k, 2]
    for c in ("x", "x_peak", "x_min", "x_max"):
        cols[c] = cols[c] + dx
    for c in ("y", "y_peak", "y_min", "y_max"):
        cols[c] = cols[c] + dy
    return pd.DataFrame(cols).sort_values("flux", ascending=False, ignore_index=True)


def _quiet_detect(img, **kw):
    """detect() with the no-stars warning turned into an empty table (process warns once)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", NoStarsFoundWarning)
        return detect(img, **kw)


#: per-pixel false-alarm probability of the detection threshold on a *denoised* frame: the
#: threshold is this upper quantile of the filtered denoised background (stars masked); on a
#: 1024^2 frame about 10 background pixels exceed it, and the 5 px minimum area leaves ~1 false
#: detection per frame (measured: 0-2 with adaptthr on star1000, against 6-8 on the raw frame)
DENOISED_FALSE_ALARM = 1e-5


def _denoised_background(noisy: np.ndarray, out_bkg: Background, filter_sigma_px: float,
                         denoised: np.ndarray, threshold_sigma: float,
                         noisy_bkg: Background | None = None) -> Background:
    """Background for detecting on a *denoised* frame, with an empirical false-alarm threshold.

    A denoised background is not Gaussian: mostly zeros with sparse surviving coefficients
    whose tail is far heavier than a Gaussian's, so no rms-based k-sigma cut has a known
    false-alarm rate (5 x the MAD rms let ~50 specks through per star1000 frame, 5 x a clipped
    standard deviation ~30). Instead the threshold is the (1 - DENOISED_FALSE_ALARM) quantile
    of the filtered denoised frame over its background, the stars masked where the filtered
    *noisy* frame exceeds 3 sigma (grown by 3 px), and at least ``threshold_sigma`` times the
    background's clipped standard deviation. It is returned as ``smoothed_rms`` =
    threshold / ``threshold_sigma`` so that :func:`detect` applies it unchanged.
    """
    from scipy import ndimage

    taps = gauss_taps(filter_sigma_px) if filter_sigma_px > 0 else None

    def smooth(a):
        a = np.ascontiguousarray(a, dtype=np.float32)
        return smooth_sep(a, taps) if taps is not None else a

    b_in = noisy_bkg if noisy_bkg is not None else background_mesh(noisy)
    s_in = smooth(noisy - b_in.level)
    med = float(np.median(s_in[::4, ::4]))
    mad = 1.4826 * float(np.median(np.abs(s_in[::4, ::4] - med)))
    stars = ndimage.maximum_filter(s_in > med + 3.0 * mad, size=7)
    v = smooth(denoised - out_bkg.level)[~stars]
    if v.size < 1000:
        thr = float(threshold_sigma) * float(out_bkg.global_rms)
    else:
        k = int(np.ceil((1.0 - DENOISED_FALSE_ALARM) * (v.size - 1)))
        tail = float(np.partition(v, k)[k])
        # and never below threshold_sigma x the background's standard deviation (clipped at
        # 5 sigma): for a smooth, correlated residual (a linear filter) the per-pixel
        # quantile sits below 5 sigma while its noise blobs are large enough to pass
        w = v[::2].astype(np.float64)
        sd = float(w.std())
        for _ in range(3):
            sd = float(w[np.abs(w) <= 5.0 * sd].std())
        thr = max(tail, float(threshold_sigma) * sd)
    thr = max(thr, 1e-6)
    return Background(level=out_bkg.level, rms=out_bkg.rms, global_rms=out_bkg.global_rms,
                      smoothed_rms=np.full(denoised.shape, thr / threshold_sigma, np.float32))


def _calibrated(img, scene, calibration):
    """(frame after the requested calibration, its name)."""
    from ._calibrate import CALIBRATIONS, calibrate, master_dark, master_flat

    if calibration is None:
        calibration = "dark" if scene.noise.mode == "physical" else "none"
    if calibration not in CALIBRATIONS:
        msg = f"calibration must be one of {list(CALIBRATIONS)}, got {calibration!r}"
        raise ValueError(msg)
    if calibration == "none":
        return img, calibration
    flat = master_flat(scene) if calibration == "dark+flat" else None
    out = calibrate(img, dark=master_dark(scene), flat=flat,
                    pedestal_dn=scene.sensor.bias_dn)
    return out, calibration


@dataclass(frozen=True, eq=False)
class PreparedFrame:
    """The steps every method shares on one frame, done once (:func:`prepare_frame`), for
    several :func:`process` calls on that frame (``process(..., prepared=...)``). Results are
    the same as without it.

    Attributes
    ----------
    raw : ndarray
        The frame as given (DN); ``process`` checks it is handed this same array.
    calibration : str
        The calibration applied ('dark', 'dark+flat' or 'none').
    image : ndarray, float32
        The calibrated frame.
    background : Background
        ``background_mesh`` of ``image``.
    plain_detections : pandas.DataFrame
        The plain detection pass on ``image`` (``DETECT_THRESHOLD_SIGMA``, 1 px filter,
        ``MIN_AREA_PX``): method 'none''s detections before centroiding, and the restore
        methods' second candidate pass.
    """

    raw: np.ndarray
    calibration: str
    image: np.ndarray
    background: Background
    plain_detections: pd.DataFrame


def prepare_frame(image_dn, scene, *, calibration: str | None = None) -> PreparedFrame:
    """Calibrate a frame, and compute its background and plain detection pass, once for
    several methods (:class:`PreparedFrame`; ``calibration`` as in :func:`process`)."""
    raw = check_image(image_dn, "image_dn")
    img, cal = _calibrated(raw, scene, calibration)
    frame = img.astype(np.float32, copy=False)
    bkg = background_mesh(frame)
    det = _quiet_detect(frame, threshold_sigma=DETECT_THRESHOLD_SIGMA, background=bkg,
                        filter_sigma_px=FILTER_SIGMA_PX, min_area_px=MIN_AREA_PX)
    return PreparedFrame(raw=image_dn, calibration=cal, image=img, background=bkg,
                         plain_detections=det)


def process(
    image_dn,
    scene,
    *,
    method: str,
    centroid_method: str = "cog_threshold",
    threshold_sigma: float | None = None,
    filter_sigma_px: float = FILTER_SIGMA_PX,
    min_area_px: int = MIN_AREA_PX,
    balance: float | None = None,
    restore_spatial: str = "windows",
    positions_px=None,
    anchor_radius_px: float | None = None,
    denoise_options: dict | None = None,
    candidate_options: dict | None = None,
    restore_options: dict | None = None,
    centroid_options: dict | None = None,
    workers: int | None = None,
    prepared: PreparedFrame | None = None,
    calibration: str | None = None,
    readout_aware: bool = True,
) -> ProcessResult:
    """Process one noisy frame with one named method: denoise or restore, detect, centroid.

    Parameters
    ----------
    image_dn : array_like, shape (H, W)
        The noisy frame in DN (``starbench.sim.apply_noise``), finite.
    scene : starbench.scenes.Scene
        Supplies the angular rate, exposure, focal length and the dynamic range (for 'auto').
    method : str
        One of :data:`PROCESS_METHODS` (module notes).
    centroid_method : str
        :func:`~starbench.processing.centroid` method ('cog_threshold' is the paper's [2]).
    threshold_sigma : float, optional
        Detection threshold in rms of the smoothed noise; default
        :data:`DETECT_THRESHOLD_SIGMA` (blurred/denoised) or :data:`RESTORED_THRESHOLD_SIGMA`
        (restored; the rms there is each window's propagated noise).
    filter_sigma_px, min_area_px : float, int
        Detection filter and smallest component (:func:`~starbench.processing.detect`).
    balance : float, optional
        Wiener constant a (Eq. 13) for every window; default per window from its noise and
        signal power (``restore`` Notes).
    restore_spatial : {'windows', 'tiles'}
        Spatially varying restoration: per star window (default, fast) or whole-frame tiles.
    positions_px : array_like, shape (n, 2), optional
        Light centres of the trails to restore (windows); default a candidate pass.
    anchor_radius_px : float or None
        Window restoration: keep a restored detection only within
        ``max(anchor_radius_px, ANCHOR_LENGTH_FRACTION * trail length)`` of some window's
        predicted anchor (the star that window was opened for; :data:`ANCHOR_RADIUS_PX` is
        the value that was the default). Default None: no post-filter, as for every other
        method, so no method's false count is helped by a rule the others do not get (at
        10 deg/s roll, seeds 0-2, it removed 0-1 false detections a frame).
    denoise_options, candidate_options, restore_options, centroid_options : dict, optional
        Passed to ``denoise``, ``find_candidates``, ``restore_windows`` / ``restore`` and
        ``centroid``.
    workers : int, optional
        Threads for scipy.fft.
    prepared : PreparedFrame, optional
        The frame's shared steps from :func:`prepare_frame` (for several methods on the same
        frame: its calibration, background and plain detection pass are not computed again).
        It must have been made from this same ``image_dn`` array and with this
        ``calibration`` (or ``calibration`` left None). Results are unchanged.
    calibration : {'dark', 'dark+flat', 'none'}, optional
        On-board calibration applied first (:func:`~starbench.processing.calibrate`): the
        sensor's master dark (:func:`~starbench.processing.master_dark`), and its master
        flat with 'dark+flat'; the bias is added back so the frame keeps its DN scale.
        Default 'dark' in physical noise mode, 'none' otherwise (the paper's frames have no
        fixed patterns).
    readout_aware : bool
        For a rolling-shutter sensor (``scene.sensor.readout == 'rolling'``): restore each
        star with the PSF of its own rows' window (default). False: treat the frame as a
        global-shutter one (the rolling-unaware baseline). ``info['readout']`` records the
        read-out the result assumes (the attitude scorer times the detections by it).

    Returns
    -------
    ProcessResult
    """
    t_total = time.perf_counter()
    img = check_image(image_dn, "image_dn")
    used = _resolve(method, scene)
    t = time.perf_counter()
    if prepared is not None:
        if prepared.raw is not image_dn:
            msg = "prepared was made from another frame: prepare_frame(image_dn, scene) first"
            raise ValueError(msg)
        if calibration is not None and calibration != prepared.calibration:
            msg = (f"calibration={calibration!r} but prepared was calibrated with "
                   f"{prepared.calibration!r}")
            raise ValueError(msg)
        img, cal = prepared.image, prepared.calibration
    else:
        img, cal = _calibrated(img, scene, calibration)
    t_cal = 1e3 * (time.perf_counter() - t)
    if restore_spatial not in _RESTORE_SPATIAL:
        msg = (f"restore_spatial only takes values from: {sorted(_RESTORE_SPATIAL)}, "
               f"got {restore_spatial!r}")
        raise ValueError(msg)
    if threshold_sigma is not None and not (np.isfinite(threshold_sigma) and threshold_sigma > 0):
        msg = f"threshold_sigma must be > 0 (rms of the smoothed noise), got {threshold_sigma!r}"
        raise ValueError(msg)
    timings: dict[str, float] = {"calibrate": t_cal}
    info: dict = {"requested_method": method, "omega_deg_s": float(scene.motion.omega_deg_s),
                  # the rate the processing was given (truth or gyro): the attitude scorers
                  # carry rolling-shutter detections to mid-frame with it
                  "omega_rad_s": tuple(float(c) for c in scene.motion.omega_rad_s),
                  "calibration": cal,
                  "readout": scene.sensor.readout if readout_aware else "global"}
    det_kw = {"filter_sigma_px": float(filter_sigma_px), "min_area_px": int(min_area_px)}
    c_opts = dict(centroid_options or {})

    if used == "trail_matched":
        return _process_matched(img, scene, threshold_sigma=threshold_sigma,
                                readout_aware=readout_aware, timings=timings, info=info,
                                t_total=t_total)
    if used in RESTORE_METHODS:
        thr = RESTORED_THRESHOLD_SIGMA if threshold_sigma is None else float(threshold_sigma)
        info["threshold_sigma"] = thr
        frame = img.astype(np.float32, copy=False)
        t = time.perf_counter()
        bkg = prepared.background if prepared is not None else background_mesh(frame)
        timings["background"] = 1e3 * (time.perf_counter() - t)
        blur = motion_blur_for(scene, anchor="start", readout_aware=readout_aware)
        r_opts = dict(restore_options or {})
        if restore_spatial == "windows":
            t = time.perf_counter()
            cand_opts = dict(candidate_options or {})
            if prepared is not None and "also_threshold_sigma" not in cand_opts:
                cand_opts["plain_detections"] = prepared.plain_detections
            pos = (find_candidates(frame, background=bkg, **cand_opts)
                   if positions_px is None
                   else np.asarray(positions_px, float))
            timings["candidates"] = 1e3 * (time.perf_counter() - t)
            t = time.perf_counter()
            res = restore_windows(frame, blur, pos, used, balance=balance,
                                  noise_sigma=bkg.global_rms,
                                  filter_sigma_px=float(filter_sigma_px), workers=workers,
                                  **r_opts)
            timings["restore"] = 1e3 * (time.perf_counter() - t)
            out = res.image
            info.update(n_windows=int(len(res.windows)),
                        median_balance=float(np.nanmedian(res.windows["balance"]))
                        if len(res.windows) and used == "wiener" else None,
                        median_noise_gain=float(np.nanmedian(res.windows["noise_gain"]))
                        if len(res.windows) else None)
        else:
            t = time.perf_counter()
            out = restore(frame, blur, used, balance=balance, noise_sigma=bkg.global_rms,
                          spatial="tiles", workers=workers, **r_opts)
            timings["restore"] = 1e3 * (time.perf_counter() - t)
        t = time.perf_counter()
        if restore_spatial == "windows":
            # only inside the windows, against each window's propagated noise
            det = _detect_in_windows(out, res, bkg, threshold_sigma=thr, **det_kw)
            if len(det) and anchor_radius_px is not None:
                det = _near_anchors(det, res.windows, float(anchor_radius_px))
        else:
            det = _quiet_detect(out, threshold_sigma=thr, **det_kw)
        timings["detect"] = 1e3 * (time.perf_counter() - t)
        anchor = "start"
    else:
        thr = DETECT_THRESHOLD_SIGMA if threshold_sigma is None else float(threshold_sigma)
        info["threshold_sigma"] = thr
        if used == "none":
            out = img.astype(np.float32, copy=False)
        else:
            t = time.perf_counter()
            out = np.asarray(denoise(img, used, **(denoise_options or {})), dtype=np.float32)
            timings["denoise"] = 1e3 * (time.perf_counter() - t)
        plain = (prepared is not None and used == "none" and thr == DETECT_THRESHOLD_SIGMA
                 and float(filter_sigma_px) == FILTER_SIGMA_PX
                 and int(min_area_px) == MIN_AREA_PX)
        t = time.perf_counter()
        if plain:  # exactly the prepared background and plain detection pass
            bkg = prepared.background
        else:
            bkg = background_mesh(out)
        if used != "none":
            bkg = _denoised_background(img, bkg, float(det_kw.get("filter_sigma_px",
                                                                  FILTER_SIGMA_PX)),
                                       out, thr,
                                       prepared.background if prepared is not None else None)
        timings["background"] = 1e3 * (time.perf_counter() - t)
        t = time.perf_counter()
        det = (prepared.plain_detections if plain else
               _quiet_detect(out, threshold_sigma=thr, background=bkg, **det_kw))
        timings["detect"] = 1e3 * (time.perf_counter() - t)
        anchor = "mid"
    det = _finish(out, det, centroid_method, timings, **c_opts)
    if len(det) == 0:
        import warnings

        msg = (f"no stars found with method={used!r} at threshold_sigma={thr}; returning an "
               "empty table")
        warnings.warn(msg, NoStarsFoundWarning, stacklevel=2)
    timings["total"] = 1e3 * (time.perf_counter() - t_total)
    return ProcessResult(image=np.ascontiguousarray(out, dtype=np.float32), detections=det,
                         method=used, truth_anchor=anchor, timings_ms=timings, info=info)



def _process_matched(img, scene, *, threshold_sigma, readout_aware, timings, info, t_total):
    """The ``"trail_matched"`` method: :func:`~starbench.processing.detect_trails` on the
    calibrated frame with the scene's rate (its gyro reading when the caller passes that scene) and
    optical PSF sigma."""
    import warnings

    from ._trail_detect import detect_trails

    frame = img.astype(np.float32, copy=False)
    t = time.perf_counter()
    bkg = background_mesh(frame)
    timings["background"] = 1e3 * (time.perf_counter() - t)
    t = time.perf_counter()
    blur = motion_blur_for(scene, anchor="mid", readout_aware=readout_aware)
    det, _, u = detect_trails(frame, blur, psf_sigma_px=float(scene.sensor.psf_sigma_px),
                              threshold_sigma=threshold_sigma, background=bkg,
                              return_map=True)
    timings["detect"] = 1e3 * (time.perf_counter() - t)
    info["threshold_sigma"] = u
    if len(det) == 0:
        msg = (f"no stars found with method='trail_matched' at threshold_sigma={u:.3g}; "
               "returning an empty table")
        warnings.warn(msg, NoStarsFoundWarning, stacklevel=3)
    timings["total"] = 1e3 * (time.perf_counter() - t_total)
    return ProcessResult(image=np.ascontiguousarray(frame), detections=det,
                         method="trail_matched", truth_anchor="mid", timings_ms=timings, info=info)

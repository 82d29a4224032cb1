"""One named processing method, from a noisy frame to star detections: :func:`process`.

``process(image_dn, camera, rate, *, method)`` strings the stages together for one method of
:data:`PROCESS_METHODS`, given the sensor's :class:`~starbench.scenes.Camera` and its angular
:class:`~starbench.scenes.Rate` (a Scene makes both, ``scene.camera`` and ``scene.rate``; a
real sensor and gyro build them directly):

- ``"none"``: detect and centroid the noisy (blurred) frame as it is (with a camera that
  carries its local PSF, ``camera.psf``, and stars trailed less than
  :data:`PSF_FIT_MAX_TRAIL_PX`: the PSF fit's light centroids, centroid method 'psf_fit';
  ``info["centroid"]`` says which);
- a denoise method (:data:`~starbench.processing.DENOISE_METHODS`): denoise, then detect;
- ``"wiener"`` / ``"richardson_lucy"``: restore the motion blur from the angular rate
  (Sec. 4, Eqs. 8-14), then detect on the restored frame (with a camera that carries its
  local PSF, ``camera.psf``, each kernel is the track convolved with it, so the optics are
  restored too: ``info["restore_psf"]``);
- ``"trail_matched"``: detect the blurred trails with a matched filter of the rate's trail
  template (the track convolved with ``camera.psf`` where the camera carries one) and a
  stated false-alarm rate (:func:`starbench.processing.detect_trails`); its positions are
  the trails' light centres (``truth_anchor = "mid"``);
- ``"trail_fit"``: ``trail_matched``'s detections, each then fitted by maximum likelihood
  with its full trail model (the camera's PSF, projection and read-out; position, flux and
  local background; overlapping trails together; the rate refined over all trails when it
  is uncertain: :func:`starbench.processing.fit_trails`); positions at mid-exposure
  (``truth_anchor = "mid"``) and at the exposure start, with their covariances. Both trail
  methods give hot pixels (from the master dark, with the gain) and cosmic-ray pixels
  (:func:`sharp_pixel_mask`) no weight;
- ``"auto"``: the paper's decision rule (Sec. 1 and Sec. 4): denoise with ``adaptthr`` when
  ``|omega| <= camera.dynamic_range_deg_s`` (Table 1: 2 deg/s), restore with ``wiener``
  when above.

Which truth position a method's centroids estimate (``ProcessResult.truth_anchor``): a restored
star sits at its exposure-*start* position (Eq. 12's kernel runs from 0 to l), a blurred or
denoised trail's light centre near its *mid*-exposure position.

Restoration of spatially varying blur (roll) is done per star window (fast,
:func:`starbench.processing.restore_windows`): a candidate pass on the blurred frame finds the
trails, each is restored with the exact local PSF of its own star, and detection on the
restored frame runs only inside the windows, with a threshold on the *propagated* noise of each
window (the Wiener filter amplifies the noise by ``sqrt(mean |W|^2)``, so the input frame's
rms would let its noise through). No detection post-filter is applied to any method.
``ProcessOptions(restore_spatial="tiles")`` restores the whole frame in tiles instead (~5 s
per 1024^2 frame; detection then runs on the whole restored frame with its own background
mesh).

Why windows: at 10 deg/s roll the local trail changes by ``omega_z T`` = 0.035 px per px of
position, so a tile PSF is right only within ~7 px of the tile centre (a 16 px tile grid,
~4000 FFTs per frame); a window per star uses that star's own exact PSF (~0.8 ms a window:
41 ms for the 49 windows of the star1000 field at 10 deg/s roll, ``starbench bench
pipeline``). The price: stars that no candidate
pass sees are not restored (tiles restore everything, but a star invisible to the candidate
pass was also below the restored-frame threshold on the star1000 field).

The thresholds (:data:`DETECT_THRESHOLD_SIGMA`, :data:`RESTORED_THRESHOLD_SIGMA`) are set
from the false-detection counts on noise (the physical background is clipped at 0 DN and
skewed, so its smoothed noise has a heavier upper tail than a Gaussian), not to match the
paper's Table 3.
"""

from __future__ import annotations

import dataclasses
import functools
import time
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from ._caches import BoundedCache
from ._filters import check_image, gauss_taps, smooth_sep
from ._registry import Method, Registry
from .calibration._calibrate import apply_calibration
from .centroids._centroid import centroid_detections
from .denoising._denoise import DENOISE_METHODS, denoise
from .detection._candidates import find_candidates
from .detection._detect import (
    BLOB_AREA_PX,
    HOT_PIXEL_RATIO,
    Background,
    NoStarsFoundWarning,
    background_mesh,
    detect,
    detect_core,
    empty_detections,
)
from .restoration._deconvolve import RESTORERS
from .restoration._motion_psf import MotionBlur
from .restoration._restore import restore
from .restoration._windowed import restore_windows

__all__ = ["PROCESS_METHODS", "PreparedFrame", "ProcessOptions", "ProcessResult",
           "motion_blur_for", "prepare_frame", "process", "solve"]

RESTORE_METHODS: tuple[str, ...] = RESTORERS.names
#: detection threshold in rms of the smoothed noise, blurred and denoised frames: 5 sigma
#: gave 8 noise components of >= 5 px on a noise-only 1024^2 frame of the star1000 physical
#: noise (its clipped, skewed background has a heavier upper tail than a Gaussian)
DETECT_THRESHOLD_SIGMA = 5.0
#: detection threshold on restored windows, in rms of the propagated (smoothed) noise
#: (module notes)
RESTORED_THRESHOLD_SIGMA = 6.0
#: Gaussian detection filter (the 1 px optical PSF of Table 1)
FILTER_SIGMA_PX = 1.0
MIN_AREA_PX = 5
#: with a camera that carries its local PSF (``camera.psf``), method 'none' centroids by the
#: PSF fit ('psf_fit') while the longest trail of the rate over the exposure stays under this
#: (px; the Gaussian refit's compact-star limit): a slightly trailed star's light is still
#: centred on the static PSF's centroid, a longer trail is not that PSF
PSF_FIT_MAX_TRAIL_PX = 1.5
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
        Method details: the requested method, the rate given (``omega_rad_s``, and its
        magnitude ``omega_deg_s``), the calibration, the read-out assumed, the detection
        threshold, and for restoration the number of windows, the median Wiener constant and
        noise gain.
    """

    image: np.ndarray
    detections: pd.DataFrame
    method: str
    truth_anchor: str
    timings_ms: dict
    info: dict = field(default_factory=dict)
    #: what a later step needs of the trail fit (``method="trail_fit"``; None otherwise):
    #: ``background`` (the mesh the fit weighted by, hot pixels at a huge rms), ``blur``
    #: (the refined rate's), ``saturated``, ``gain_e_per_dn``, ``prnu_frac``,
    #: ``threshold_sigma``, ``omega_sigma_rad_s`` (the rate's given sigma)
    #: (:func:`~starbench.processing.recover_stars`)
    fit_state: dict | None = field(default=None, repr=False)


@dataclass(frozen=True)
class ProcessOptions:
    """The rarely changed settings of :func:`process`, checked when built.

    Attributes
    ----------
    threshold_sigma : float, optional
        Detection threshold in rms of the smoothed noise; default
        :data:`DETECT_THRESHOLD_SIGMA` (blurred/denoised) or :data:`RESTORED_THRESHOLD_SIGMA`
        (restored; the rms there is each window's propagated noise).
    balance : float, optional
        Wiener constant a (Eq. 13) for every window; default per window from its noise and
        signal power (``restore`` Notes).
    restore_spatial : {'windows', 'tiles'}
        Spatially varying restoration: per star window (default, fast) or whole-frame tiles.
    readout_aware : bool
        For a rolling-shutter camera: restore each star with the PSF of its own rows' window
        (default). False: treat the frame as a global-shutter one (the rolling-unaware
        baseline). ``info['readout']`` records the read-out the result assumes (the attitude
        scorer times the detections by it).
    filter_sigma_px, min_area_px : float, int
        Detection filter and smallest component (:func:`~starbench.processing.detect`).
    workers : int, optional
        Threads for scipy.fft.
    gain_e_per_dn : float, optional
        The sensor's conversion gain (e-/DN): ``"trail_fit"`` weights each pixel with the
        star's own shot noise too (:mod:`starbench.processing.centroids._trail_fit`); None: the
        background's variance alone.
    prnu_frac : float
        The pixels' rms gain non-uniformity left in the frame (no master flat):
        ``"trail_fit"`` adds ``(prnu s)^2`` to a pixel of star signal s; 0: none.
    saturation_dn : float, optional
        The raw frame's level (DN, before calibration) at and above which a pixel is
        saturated: ``"trail_fit"`` gives those pixels no weight (a clipped pixel says only
        that the signal exceeded the level). None: the raw frame's histogram pile-up
        (:func:`~starbench.processing.detection._quickdetect.saturation_from_histogram`;
        no pixel saturated when there is none). A simulated sensor's is
        ``sensor.adc_max_dn - 0.5``, the level its bound uses.
    residual_trails : bool
        ``"trail_fit"`` searches each fitted group's residual for trails the detector did
        not report (:mod:`~starbench.processing.centroids._trail_fit`, "Residual trails");
        False: not, where the catalogue-guided recovery follows
        (:func:`~starbench.processing.recover_stars` tests and fits the catalogue's stars
        beside each reported trail, and takes the light of those below any threshold out).
    """

    threshold_sigma: float | None = None
    balance: float | None = None
    restore_spatial: str = "windows"
    readout_aware: bool = True
    filter_sigma_px: float = FILTER_SIGMA_PX
    min_area_px: int = MIN_AREA_PX
    workers: int | None = None
    gain_e_per_dn: float | None = None
    prnu_frac: float = 0.0
    saturation_dn: float | None = None
    residual_trails: bool = True

    def __post_init__(self):
        if not isinstance(self.residual_trails, (bool, np.bool_)):
            msg = f"residual_trails must be True or False, got {self.residual_trails!r}"
            raise ValueError(msg)
        if self.restore_spatial not in _RESTORE_SPATIAL:
            msg = (f"restore_spatial only takes values from: {sorted(_RESTORE_SPATIAL)}, "
                   f"got {self.restore_spatial!r}")
            raise ValueError(msg)
        g = self.gain_e_per_dn
        if g is not None and not (np.isfinite(g) and g > 0):
            msg = f"gain_e_per_dn must be > 0 (e-/DN), got {g!r}"
            raise ValueError(msg)
        p = self.prnu_frac
        if not (np.isfinite(p) and 0.0 <= p < 1.0):
            msg = f"prnu_frac must be within 0 <= prnu_frac < 1 (rms fraction), got {p!r}"
            raise ValueError(msg)
        sd = self.saturation_dn
        if sd is not None and not (isinstance(sd, (int, float, np.number))
                                   and not isinstance(sd, bool) and np.isfinite(sd)
                                   and sd > 0):
            msg = f"saturation_dn must be finite and > 0 (DN of the raw frame), got {sd!r}"
            raise ValueError(msg)
        t = self.threshold_sigma
        if t is not None and not (np.isfinite(t) and t > 0):
            msg = f"threshold_sigma must be > 0 (rms of the smoothed noise), got {t!r}"
            raise ValueError(msg)


def motion_blur_for(camera, rate, *, anchor: str = "start", track: str = "exact",
                    readout_aware: bool = True) -> MotionBlur:
    """The :class:`MotionBlur` of a camera turning at ``rate`` over one exposure.

    Parameters
    ----------
    camera : starbench.scenes.Camera
        Exposure, focal length, principal point, read-out and distortion (each star's PSF
        follows the distorted track).
    rate : starbench.scenes.Rate
        The angular rate (rad/s, sensor frame).
    anchor : {'start', 'mid', 'end'}
        The instant the PSF's origin stands for (``motion_psf``).
    track : str
        The track model (``MotionBlur``).
    readout_aware : bool
        With a rolling-shutter camera, each star's PSF covers its own rows' window
        (``MotionBlur`` notes); False treats the frame as global-shutter.

    Returns
    -------
    MotionBlur
    """
    rolling = readout_aware and camera.readout == "rolling"
    return MotionBlur(omega_rad_s=rate.omega_rad_s, exposure_s=camera.exposure(),
                      focal_length_px=camera.focal_length_px,
                      principal_point_px=camera.principal_point_px, anchor=anchor,
                      track=track, line_time_s=camera.line_time_s if rolling else 0.0,
                      readout_direction=camera.readout_direction, height_px=camera.height_px,
                      distortion=camera.distortion if camera.is_distorted else None)


#: relative slack of the 'auto' rule's switch, so that a rate given as exactly the dynamic
#: range in deg/s stays within it after its conversion to rad/s
_AUTO_RTOL = 1e-12


def _resolve(method: str, camera, rate) -> str:
    if _PIPELINES.lookup(method).family != "auto":
        return method
    within = rate.magnitude_deg_s <= camera.dynamic_range_deg_s * (1.0 + _AUTO_RTOL)
    return "adaptthr" if within else "wiener"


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


@dataclass(frozen=True, eq=False)
class PreparedFrame:
    """The steps every method shares on one frame, done once (:func:`prepare_frame`), for
    several :func:`process` calls on that frame (``process(..., prepared=...)``). Results are
    the same as without it.

    Attributes
    ----------
    raw : ndarray
        The frame as given (DN); ``process`` checks it is handed this same array.
    noise : Calibration or None
        The calibration it was made with.
    calibration : str
        Its kind ('dark', 'dark+flat', 'flat' or 'none').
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
    noise: object
    calibration: str
    image: np.ndarray
    background: Background
    plain_detections: pd.DataFrame


def _kind(noise) -> str:
    return "none" if noise is None else noise.kind


def prepare_frame(image_dn, *, noise=None) -> PreparedFrame:
    """Calibrate a frame and compute its background and plain detection pass once, for
    several methods on the same frame.

    Parameters
    ----------
    image_dn : array_like (H, W)
        The noisy frame in DN.
    noise : starbench.scenes.Calibration, optional
        As in :func:`process`.

    Returns
    -------
    PreparedFrame
        Pass it to :func:`process` as ``prepared`` (results are unchanged).
    """
    raw = check_image(image_dn, "image_dn")
    img = apply_calibration(raw, noise)
    frame = img.astype(np.float32, copy=False)
    bkg = background_mesh(frame)
    det = _quiet_detect(frame, threshold_sigma=DETECT_THRESHOLD_SIGMA, background=bkg,
                        filter_sigma_px=FILTER_SIGMA_PX, min_area_px=MIN_AREA_PX)
    return PreparedFrame(raw=image_dn, noise=noise, calibration=_kind(noise), image=img,
                         background=bkg, plain_detections=det)


def _timed_centroids(img, det, timings, psf=None):
    t = time.perf_counter()
    det = centroid_detections(img, det, psf=psf)
    timings["centroid"] = 1e3 * (time.perf_counter() - t)
    return det


def process(image_dn, camera, rate, *, method: str, noise=None,
            options: ProcessOptions | None = None,
            prepared: PreparedFrame | None = None) -> ProcessResult:
    """Process one noisy frame with one named method: denoise or restore, detect, centroid.

    Parameters
    ----------
    image_dn : array_like, shape (H, W)
        The noisy frame in DN (``starbench.sim.apply_noise``), finite.
    camera : starbench.scenes.Camera
        Exposure, focal length, principal point, read-out, optical PSF sigma and the dynamic
        range (for 'auto'); ``scene.camera`` for a simulated frame.
    rate : starbench.scenes.Rate
        The angular rate the blur is restored with (the truth, ``scene.rate``, or a gyro's
        reading, ``starbench.sim.processing_rate``).
    method : str
        One of :data:`PROCESS_METHODS` (module notes).
    noise : starbench.scenes.Calibration, optional
        On-board calibration applied first (:func:`~starbench.processing.calibrate`): the
        sensor's master dark, and its master flat (``starbench.sim.calibration_for(scene)``
        for a simulated frame: the master dark in physical noise mode). None: the frame as
        it is.
    options : ProcessOptions, optional
        Thresholds, Wiener constant, restoration layout, read-out awareness.
    prepared : PreparedFrame, optional
        The frame's shared steps from :func:`prepare_frame` (for several methods on the same
        frame: its calibration, background and plain detection pass are not computed again).
        It must have been made from this same ``image_dn`` array and with this ``noise`` (or
        ``noise`` left None). Results are unchanged.

    Returns
    -------
    ProcessResult
    """
    t_total = time.perf_counter()
    opts = ProcessOptions() if options is None else options
    img = raw = check_image(image_dn, "image_dn")
    used = _resolve(method, camera, rate)
    t = time.perf_counter()
    if prepared is not None:
        if prepared.raw is not image_dn:
            msg = "prepared was made from another frame: prepare_frame(image_dn, noise=...) first"
            raise ValueError(msg)
        if noise is not None and noise is not prepared.noise:
            msg = (f"noise ({_kind(noise)!r}) is not the calibration prepared was made with "
                   f"({prepared.calibration!r})")
            raise ValueError(msg)
        img, cal = prepared.image, prepared.calibration
    else:
        img, cal = apply_calibration(img, noise), _kind(noise)
    t_cal = 1e3 * (time.perf_counter() - t)
    timings: dict[str, float] = {"calibrate": t_cal}
    info: dict = {"requested_method": method, "omega_deg_s": rate.magnitude_deg_s,
                  # the rate the processing was given (truth or gyro): the attitude scorers
                  # carry rolling-shutter detections to mid-frame with it
                  "omega_rad_s": rate.omega_rad_s,
                  "calibration": cal,
                  "readout": camera.readout if opts.readout_aware else "global"}
    det_kw = {"filter_sigma_px": float(opts.filter_sigma_px),
              "min_area_px": int(opts.min_area_px)}
    run = _PIPELINES[used].func
    if noise is None and prepared is not None:
        noise = prepared.noise
    kw = {"raw": raw} if used == "trail_fit" else {}
    return run(img, camera, rate, used, opts=opts, prepared=prepared, timings=timings,
               info=info, det_kw=det_kw, t_total=t_total, noise=noise, **kw)


def _run_restored(img, camera, rate, used, *, opts, prepared, timings, info, det_kw, noise,
                  t_total) -> ProcessResult:
    """A restoration method: restore the blur (per star window or in tiles), then detect on
    the restored frame against its propagated noise."""
    threshold_sigma, readout_aware = opts.threshold_sigma, opts.readout_aware
    thr = RESTORED_THRESHOLD_SIGMA if threshold_sigma is None else float(threshold_sigma)
    info["threshold_sigma"] = thr
    frame = img.astype(np.float32, copy=False)
    t = time.perf_counter()
    bkg = prepared.background if prepared is not None else background_mesh(frame)
    timings["background"] = 1e3 * (time.perf_counter() - t)
    blur = motion_blur_for(camera, rate, anchor="start", readout_aware=readout_aware)
    if getattr(camera, "psf", None) is not None:
        # the camera's local PSF in each kernel: the optics restored with the motion, so that
        # the restored star is the filter's compact, zero-phase response about its light
        # centroid (a lens's coma left in would pull a thresholded centroid to its core)
        import dataclasses

        blur = dataclasses.replace(blur, psf=camera.psf)
    info["restore_psf"] = "local" if blur.psf is not None else "none"
    if opts.restore_spatial == "windows":
        t = time.perf_counter()
        cand_opts = {}
        if prepared is not None:
            cand_opts["plain_detections"] = prepared.plain_detections
        pos = find_candidates(frame, background=bkg, **cand_opts)
        timings["candidates"] = 1e3 * (time.perf_counter() - t)
        t = time.perf_counter()
        res = restore_windows(frame, blur, pos, used, balance=opts.balance,
                              noise_sigma=bkg.global_rms,
                              filter_sigma_px=float(opts.filter_sigma_px),
                              workers=opts.workers)
        timings["restore"] = 1e3 * (time.perf_counter() - t)
        out = res.image
        info.update(n_windows=int(len(res.windows)),
                    median_balance=float(np.nanmedian(res.windows["balance"]))
                    if len(res.windows) and used == "wiener" else None,
                    median_noise_gain=float(np.nanmedian(res.windows["noise_gain"]))
                    if len(res.windows) else None)
    else:
        t = time.perf_counter()
        out = restore(frame, blur, used, balance=opts.balance, noise_sigma=bkg.global_rms,
                      spatial="tiles", workers=opts.workers)
        timings["restore"] = 1e3 * (time.perf_counter() - t)
    t = time.perf_counter()
    if opts.restore_spatial == "windows":
        # only inside the windows, against each window's propagated noise
        det = _detect_in_windows(out, res, bkg, threshold_sigma=thr, **det_kw)
    else:
        det = _quiet_detect(out, threshold_sigma=thr, **det_kw)
    timings["detect"] = 1e3 * (time.perf_counter() - t)
    anchor = "start"
    return _finish(out, det, used, thr, anchor, timings, info, t_total)


def _run_denoised(img, camera, rate, used, *, opts, prepared, timings, info, det_kw, noise,
                  t_total) -> ProcessResult:
    """'none' or a denoise method: (denoise,) then detect against the background."""
    threshold_sigma = opts.threshold_sigma
    thr = DETECT_THRESHOLD_SIGMA if threshold_sigma is None else float(threshold_sigma)
    info["threshold_sigma"] = thr
    if used == "none":
        out = img.astype(np.float32, copy=False)
    else:
        t = time.perf_counter()
        out = np.asarray(denoise(img, used), dtype=np.float32)
        timings["denoise"] = 1e3 * (time.perf_counter() - t)
    plain = (prepared is not None and used == "none" and thr == DETECT_THRESHOLD_SIGMA
             and det_kw["filter_sigma_px"] == FILTER_SIGMA_PX
             and det_kw["min_area_px"] == MIN_AREA_PX)
    t = time.perf_counter()
    if plain:  # exactly the prepared background and plain detection pass
        bkg = prepared.background
    else:
        bkg = background_mesh(out)
    if used != "none":
        bkg = _denoised_background(img, bkg, det_kw["filter_sigma_px"], out, thr,
                                   prepared.background if prepared is not None else None)
    timings["background"] = 1e3 * (time.perf_counter() - t)
    t = time.perf_counter()
    det = (prepared.plain_detections if plain else
           _quiet_detect(out, threshold_sigma=thr, background=bkg, **det_kw))
    timings["detect"] = 1e3 * (time.perf_counter() - t)
    anchor = "mid"
    # the plain frame of a camera with its local PSF, stars compact: the PSF fit's light
    # centroids (a denoised frame's PSF is no longer the camera's)
    psf = _static_psf(camera, rate) if used == "none" else None
    return _finish(out, det, used, thr, anchor, timings, info, t_total, psf)


def _static_psf(camera, rate):
    """The local PSF the static centroids fit (``camera.psf``), or None: none carried, or the
    rate trails stars longer than :data:`PSF_FIT_MAX_TRAIL_PX` over the exposure."""
    if getattr(camera, "psf", None) is None:
        return None
    w = np.asarray(rate.omega_rad_s, dtype=float) if rate is not None else np.zeros(3)
    if not np.any(w):
        return camera.psf
    if camera.exposure_s is None:
        return None
    r = float(np.hypot(camera.width_px / 2.0, camera.height_px / 2.0))
    trail = camera.exposure_s * (camera.focal_length_px * float(np.hypot(w[0], w[1]))
                                 + r * abs(float(w[2])))
    return camera.psf if trail < PSF_FIT_MAX_TRAIL_PX else None


def _finish(out, det, used, thr, anchor, timings, info, t_total, psf=None) -> ProcessResult:
    """Centroid the detections and pack the result (the restored and denoised branches);
    ``psf``: the local PSF of a static frame (:func:`_static_psf`), fitted for the centroids."""
    info["centroid"] = "psf_fit" if psf is not None else "cog_threshold"
    det = _timed_centroids(out, det, timings, psf)
    if len(det) == 0:
        import warnings

        msg = (f"no stars found with method={used!r} at threshold_sigma={thr}; returning an "
               "empty table")
        warnings.warn(msg, NoStarsFoundWarning, stacklevel=4)
    timings["total"] = 1e3 * (time.perf_counter() - t_total)
    return ProcessResult(image=np.ascontiguousarray(out, dtype=np.float32), detections=det,
                         method=used, truth_anchor=anchor, timings_ms=timings, info=info)


#: a pixel whose dark charge's own shot noise (the master dark above the frame's median, over
#: the conversion gain) reaches this fraction of the background variance is hot: the matched
#: filter and the trail fit give it no weight (its shot noise, 2-4x the background rms on the
#: star1000, is white noise to neither; 1049 of 10^6 pixels)
HOT_PIXEL_VAR_FRACTION = 1.0


#: per Calibration (hashed by identity): its master dark's signal less the signal's median
#: (DN, float32), the fixed part of :func:`hot_pixel_mask` (a 1 Mpx median is ~10 ms a frame)
HOT_EXCESS_CACHE = BoundedCache(4)


def hot_pixel_mask(noise, gain_e_per_dn, background_rms):
    """Hot pixels of a dark-calibrated frame: the shot noise of a pixel's dark charge,
    ``(d - median d) / gain`` (DN^2, ``d = dark_dn - pedestal_dn`` the master dark's signal in
    DN: Poisson charge, variance = mean in e-), at least :data:`HOT_PIXEL_VAR_FRACTION` of the
    background variance (the mesh's ``rms^2``, which holds the median pixel's).

    Parameters
    ----------
    noise : starbench.scenes.Calibration or None
        The calibration the frame was given (its ``dark_dn``).
    gain_e_per_dn : float or None
        The sensor's conversion gain (e-/DN).
    background_rms : ndarray (H, W)
        The calibrated frame's background rms (DN).

    Returns
    -------
    ndarray of bool (H, W) or None
        None without a master dark or a gain.
    """
    dark = getattr(noise, "dark_dn", None)
    if dark is None or not gain_e_per_dn:
        return None
    if np.shape(dark) != np.shape(background_rms):
        return None

    def dark_excess_dn():
        d = np.asarray(dark, np.float32) - np.float32(noise.pedestal_dn)
        return d - np.median(d)

    excess = HOT_EXCESS_CACHE.get(noise, dark_excess_dn) / np.float32(gain_e_per_dn)
    return excess >= HOT_PIXEL_VAR_FRACTION * np.square(background_rms, dtype=np.float32)


#: a pixel is sharp (a cosmic-ray hit) when it exceeds SHARP_PIXEL_RATIO(psf) x the median
#: of its 4 neighbours by this many sigma: the optical PSF band-limits a star, so its
#: brightest pixel is at most that ratio over them (1.58 for sigma = 1 px, a centred star;
#: a trail only lowers it), while a particle's charge sits in 1-4 pixels (van Dokkum 2001,
#: PASP 113:1420, the same argument with the Laplacian)
SHARP_PIXEL_SIGMAS = 5.0


def sharp_pixel_ratio(psf_sigma_px: float) -> float:
    """The largest ratio of a star's brightest pixel to the median of its 4 neighbours: a
    pixel-integrated Gaussian of ``psf_sigma_px``, its centre over a 21 x 21 grid of phases
    within a pixel (the centred star gives the largest; kept per sigma, ~4 ms each)."""
    return _sharp_pixel_ratio(max(float(psf_sigma_px), 0.05))


@functools.lru_cache(maxsize=16)
def _sharp_pixel_ratio(sig: float) -> float:
    from scipy.special import ndtr

    ph = np.linspace(-0.5, 0.5, 21)[:, None]
    c = np.arange(-2, 3)[None, :]
    p1 = ndtr((c + 0.5 - ph) / sig) - ndtr((c - 0.5 - ph) / sig)  # (phase, pixel -2..2)
    best = 0.0
    for py in p1:
        for px in p1:
            k = py[:, None] * px[None, :]
            i, j = np.unravel_index(np.argmax(k[1:4, 1:4]), (3, 3))
            i, j = i + 1, j + 1
            nb = np.sort([k[i - 1, j], k[i + 1, j], k[i, j - 1], k[i, j + 1]])
            best = max(best, float(k[i, j] / (0.5 * (nb[1] + nb[2]))))
    return best


def sharp_pixel_mask(frame, level, rms, gain_e_per_dn, psf_sigma_px: float):
    """Cosmic-ray pixels of a calibrated frame: ``r - K m > SHARP_PIXEL_SIGMAS sqrt(var (1 +
    K^2 / 2))`` (``r`` the frame less its background level, ``m`` the median of the 4
    neighbours, K = :func:`sharp_pixel_ratio`, ``var`` the pixel variance: the background's
    ``rms^2`` plus, with the gain, the star's own shot noise ``max(r, 0) / gain``; the median
    of 4 has ~var / 2), grown by one pixel (a track's middle pixels and charge shared with
    the next ones). Tested only where ``r`` > 2 sqrt(var) (else ``m`` would have to be below
    -3.5 sigma). One compiled pass in float32 (``sharp_pixel_flags`` of the trail
    detector's kernels, numpy's values to the bit)."""
    from .detection._trail_kernels import sharp_pixel_flags

    gain = float(gain_e_per_dn) if gain_e_per_dn else 1.0
    return sharp_pixel_flags(np.ascontiguousarray(frame, np.float32),
                             np.ascontiguousarray(level, np.float32),
                             np.ascontiguousarray(rms, np.float32), np.float32(gain),
                             bool(gain_e_per_dn), np.float32(sharp_pixel_ratio(psf_sigma_px)),
                             np.float32(SHARP_PIXEL_SIGMAS))


def _saturated(raw, level) -> np.ndarray | None:
    """The raw frame's saturated pixels (``raw >= level``; ``level`` None: the histogram
    pile-up's top value), or None when there are none."""
    from .detection._quickdetect import saturation_from_histogram

    lev = saturation_from_histogram(raw) if level is None else float(level)
    if lev is None:
        return None
    mask = np.asarray(raw) >= lev
    return mask if mask.any() else None


def _run_matched(img, camera, rate, used, *, opts, prepared, timings, info, det_kw, t_total,
                 noise=None, raw=None):
    """The ``"trail_matched"`` method: :func:`~starbench.processing.detect_trails` on the
    calibrated frame with the given rate and the camera's optical PSF sigma; ``fit``
    (``"trail_fit"``): then the maximum-likelihood trail fit of its detections
    (:mod:`starbench.processing.centroids._trail_fit`), the rate refined when uncertain.
    With a master dark and the gain, hot pixels (:func:`hot_pixel_mask`), and cosmic-ray
    hits (:func:`sharp_pixel_mask`), have no weight in either: the detector sees the
    background level there, the fit an infinite variance."""
    import warnings

    from .detection._trail_detect import detect_trails

    threshold_sigma, readout_aware = opts.threshold_sigma, opts.readout_aware
    fit = used == "trail_fit"
    gain_e_per_dn, prnu_frac = opts.gain_e_per_dn, opts.prnu_frac
    frame = img.astype(np.float32, copy=False)
    t = time.perf_counter()
    bkg = background_mesh(frame)
    hot = hot_pixel_mask(noise, gain_e_per_dn, bkg.rms)
    sharp = sharp_pixel_mask(frame, bkg.level, bkg.rms, gain_e_per_dn,
                             float(camera.psf_sigma_px))
    info["n_sharp_pixels"] = int(sharp.sum())
    hot = sharp if hot is None else (hot | sharp)
    det_frame, fit_bkg = frame, bkg
    if hot is not None and hot.any():
        det_frame = np.where(hot, bkg.level, frame).astype(np.float32, copy=False)
        fit_bkg = Background(level=bkg.level, rms=np.where(hot, np.float32(1e6), bkg.rms),
                             global_rms=bkg.global_rms)
    info["n_hot_pixels"] = int(hot.sum()) if hot is not None else 0
    timings["background"] = 1e3 * (time.perf_counter() - t)
    t = time.perf_counter()
    blur = motion_blur_for(camera, rate, anchor="mid", readout_aware=readout_aware)
    det, _, u = detect_trails(det_frame, blur, psf_sigma_px=float(camera.psf_sigma_px),
                              threshold_sigma=threshold_sigma, background=bkg,
                              return_map=True, psf=getattr(camera, "psf", None))
    timings["detect"] = 1e3 * (time.perf_counter() - t)
    info["threshold_sigma"] = u
    name = "trail_fit" if fit else "trail_matched"
    state = None
    if len(det) == 0:
        msg = (f"no stars found with method={name!r} at threshold_sigma={u:.3g}; "
               "returning an empty table")
        warnings.warn(msg, NoStarsFoundWarning, stacklevel=3)
    elif fit:
        from .centroids._trail_fit import fit_trails

        t = time.perf_counter()
        # saturation is read on the raw frame: the master dark moves a clipped pixel's
        # calibrated value by its own dark level
        sat = _saturated(img if raw is None else raw, opts.saturation_dn)
        tf = fit_trails(frame, camera, blur, det, background=fit_bkg,
                        omega_sigma_rad_s=float(rate.sigma_rad_s),
                        gain_e_per_dn=gain_e_per_dn, prnu_frac=prnu_frac, prune_snr=u,
                        residual_snr=u if opts.residual_trails else None, saturated=sat)
        info["n_saturated_px"] = 0 if sat is None else int(np.count_nonzero(sat))
        timings["fit"] = 1e3 * (time.perf_counter() - t)
        det = tf.detections
        sig = np.sqrt(np.diag(tf.omega_cov))
        info.update(tf.info, omega_fit_rad_s=tuple(float(v) for v in tf.omega_rad_s),
                    omega_fit_sigma_rad_s=tuple(float(v) for v in sig),
                    omega_fit_cov_rad2_s2=tf.omega_cov.tolist(),
                    gain_e_per_dn=gain_e_per_dn, prnu_frac=prnu_frac)
        # the attitude scorers carry rolling-shutter detections with the rate given them
        info["omega_rad_s"] = tuple(float(v) for v in tf.omega_rad_s)
        state = {"background": fit_bkg, "saturated": sat, "gain_e_per_dn": gain_e_per_dn,
                 "prnu_frac": prnu_frac, "threshold_sigma": float(u),
                 "omega_sigma_rad_s": float(rate.sigma_rad_s),
                 "blur": dataclasses.replace(blur, omega_rad_s=tuple(
                     float(v) for v in tf.omega_rad_s))}
    timings["total"] = 1e3 * (time.perf_counter() - t_total)
    return ProcessResult(image=np.ascontiguousarray(frame), detections=det,
                         method=name, truth_anchor="mid", timings_ms=timings, info=info,
                         fit_state=state)


def _run_auto(*args, **kwargs):  # pragma: no cover - 'auto' is resolved before dispatch
    msg = "method='auto' is resolved to 'adaptthr' or 'wiener' before it runs"
    raise AssertionError(msg)


#: the branch of :func:`process` each method name runs, in the order of PROCESS_METHODS
_PIPELINES = Registry("method", [
    Method("none", _run_denoised, family="plain"),
    *(Method(n, _run_denoised, family="denoise") for n in DENOISE_METHODS),
    *(Method(n, _run_restored, family="restore") for n in RESTORE_METHODS),
    Method("trail_matched", _run_matched, family="matched"),
    Method("trail_fit", _run_matched, family="matched"),
    Method("auto", _run_auto, family="auto"),
])
#: every method name :func:`process` accepts
PROCESS_METHODS: tuple[str, ...] = _PIPELINES.names


def solve(image, camera, *, database, rate=None, **kwargs):
    """Detect, centroid and identify the stars of one frame of a known camera.

    Without a ``rate``, or one within the camera's dynamic range, the stars are detected as
    points (``solve_image``: its own background mesh, thresholded centre of gravity, or the
    fit of the camera's local PSF where it carries one, ``camera.psf``, and the stars are
    compact (:data:`PSF_FIT_MAX_TRAIL_PX`), then the identified stars refined by a Gaussian
    fit with the camera's ``psf_sigma_px``; with the camera's distortion, given to
    ``solve_image`` when its principal point is the image centre, that pinhole refinement is
    skipped). Above it
    they are detected as trails of that rate (the matched-filter trail detector: their light
    centres, mid-exposure) and identified as they are.

    Parameters
    ----------
    image : array_like (H, W)
        The frame (DN), calibrated or not.
    camera : starbench.scenes.Camera
        Focal length, PSF sigma, exposure and dynamic range.
    database : PatternDB
        The pattern database (``starbench.catalog.load_pattern_db``).
    rate : starbench.scenes.Rate, optional
        The angular rate (a gyro's reading, or the truth); None: a static solve.
    **kwargs
        To ``solve_image`` (``parity``, ``blind``, ``saturation_level``) and
        :func:`~starbench.processing.identify` (``fov_max_error``, ``prior`` ...).

    Returns
    -------
    Identification
        The match and attitude (``info["rate"]`` says which rate was used).
    pandas.DataFrame
        The detections with their centroids ``x_px, y_px``.
    """
    from .identification._star_id import solve_image

    kw = {"focal_length_px": camera.focal_length_px, "psf_sigma_px": camera.psf_sigma_px or None}
    if rate is not None and rate.magnitude_deg_s > camera.dynamic_range_deg_s * (1 + _AUTO_RTOL):
        kw.update(omega_rad_s=rate.omega_rad_s, exposure_s=camera.exposure_s)
    h, w = np.shape(image)[:2]
    centred = camera.principal_point_px == ((w - 1) / 2.0, (h - 1) / 2.0)
    if camera.is_distorted and centred and "distortion" not in kwargs:
        # solve_image's distortion is about the image centre, as a scene's camera's
        kw["distortion"] = camera.distortion
    psf = _static_psf(camera, rate)
    if psf is not None:  # the camera's local PSF: the static detections' light centroids
        kw["psf"] = psf
    return solve_image(image, database, **kw, **kwargs)

"""The angular rate of a blurred frame from the frame itself: :func:`estimate_rates`.

A sensor turning at a constant rate omega over an exposure T smears each star into a trail.
Two kinds of motion are told apart, each measured from an autocorrelation of the frame:

- **cross-boresight** (omega_x, omega_y): near the boresight every trail is the same segment
  ``d = f T (-omega_y, omega_x)`` px (a star's sensor-frame direction moves as
  ``db/dt = -omega x b``, the convention of :func:`starbench.scenes.attitude_at`, and
  ``x = cx + f b_x / b_z``). The autocorrelation of the background-subtracted frame is the
  sum of the stars' own autocorrelations (their cross terms average out over random
  positions) plus the noise's, a spike at lag 0: a ridge along ``d`` whose profile is the
  autocorrelation of a uniform segment, the triangle ``A (1 - |s| / L)`` for ``|s| < L``
  (Papoulis, *The Fourier Integral and its Applications*, 1962, ch. 2: the self-convolution of a
  rectangle), blurred by the PSF. The trail's direction is the one whose strip through the
  autocorrelation holds the most of it (a scan); the least-squares triangle fitted to the
  profile along it (lags ``|s| > EXCLUDE_LAG_PX``, clear of the noise spike and the PSF) gives
  the length L.
- **roll** (omega_z): trails are arcs about the principal point, ``r omega_z T`` long at radius
  r. Resampled to polar coordinates (r, phi) every arc becomes a segment of the same angular
  length ``omega_z T`` along phi, so the same triangle fit on the autocorrelation along phi
  (summed over the radii, the phi axis periodic) gives ``omega_z T``. Only the outer half of
  the radii is used (:data:`POLAR_R_MIN_FRACTION`): there a static PSF is short in phi.

Each candidate's uncertainty is the larger of the standard error of L from the fit (the
curvature of its sum of squares over the grid of L, scaled by the residual variance;
Bevington & Robinson, *Data Reduction and Error Analysis*, 3rd ed., Sec. 8.2) and the spread
of L fitted on four independent parts of the frame (quadrants; phi sectors for roll) over
sqrt(4), propagated to the rate. The fit's own error alone is far too small: neighbouring
lags of an autocorrelation are not independent. The sign of
the rate is not observable from one exposure (a trail has no head: ``omega`` and ``-omega``
give the same image and the same mid-exposure attitude), so each estimate is returned with its
largest component positive. A candidate is returned only when its triangle is significant
(amplitude over its standard error above :data:`MIN_RIDGE_SNR`) and the trail is longer than
:data:`MIN_TRAIL_PX` somewhere in the frame; a frame with neither gives no candidate.

Hot pixels would add a spike at lag 0 only, but a saturated one outweighs faint trails in
the noise estimate, so single-pixel spikes are replaced by their neighbours' mean first
(:func:`remove_spikes`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..detection._quickdetect import SPIKE_MIN_SIGMA

__all__ = ["RateEstimate", "estimate_rates", "refine_rate", "remove_spikes"]

#: lags closer to 0 than this are left out of the ridge fit (the noise spike and the PSF, px)
EXCLUDE_LAG_PX = 4.0
#: half-width of the strip summed across the ridge (px)
STRIP_HALF_PX = 2
#: longest trail searched for (px); the autocorrelation window is this big
MAX_TRAIL_PX = 300
#: a ridge is a candidate only above this amplitude / standard error (on static star1000
#: frames spurious roll ridges reached 14, on frames blurred about x 25; true ones >= 57)
MIN_RIDGE_SNR = 30.0
#: ... and when the trail exceeds this length somewhere in the frame (px)
MIN_TRAIL_PX = 3.0
#: inner radius of the polar resampling (px): closer to the centre arcs are a pixel or two
POLAR_R_MIN_PX = 40.0
#: ... and at least this fraction of the largest radius: nearer the centre a static PSF spans
#: many phi samples (sigma / r rad) and would read as a short arc
POLAR_R_MIN_FRACTION = 0.5
#: the direction scan of the cross-boresight ridge (deg)
DIRECTION_STEP_DEG = 3.0


@dataclass(frozen=True)
class RateEstimate:
    """A rate estimated from the frame (module notes).

    Attributes
    ----------
    kind : {'cross', 'roll'}
    omega_rad_s : ndarray (3,)
        Sensor-frame angular velocity (rad/s), largest component positive (the sign is not
        observable).
    sigma_rad_s : ndarray (3,)
        1-sigma uncertainty of each component (rad/s).
    trail_length_px : float
        The fitted trail length (cross: everywhere near the boresight; roll: at the frame's
        half-width).
    snr : float
        The ridge amplitude over its standard error.
    """

    kind: str
    omega_rad_s: np.ndarray
    sigma_rad_s: np.ndarray
    trail_length_px: float
    snr: float

    @property
    def omega_deg_s(self) -> np.ndarray:
        return np.degrees(self.omega_rad_s)

    @property
    def sigma_deg_s(self) -> np.ndarray:
        return np.degrees(self.sigma_rad_s)


def remove_spikes(image, background, *, min_sigma: float = SPIKE_MIN_SIGMA,
                  ratio: float | None = None) -> np.ndarray:
    """The frame with single-pixel spikes replaced by the mean of their 8 neighbours.

    A spike is a pixel more than ``min_sigma`` local rms above the background whose 8
    neighbours' mean excess is below ``ratio`` of its own (default
    :data:`~starbench.processing.detection._detect.HOT_PIXEL_RATIO`, the hot-pixel rule of
    :func:`~starbench.processing.detect`: a PSF of sigma >= 0.5 px keeps >= 0.14 of its peak
    in that mean, a trail more). Hot pixels are what an uncalibrated frame has most of: left
    in, each is a bright point the trail matched filter scores as a star, and the
    autocorrelation's noise estimate grows with them.

    Parameters
    ----------
    image : array_like
        The frame, 2-D, image units (DN or e-).
    background : Background
        The frame's background level and local rms (from the detection stage's estimate).
    min_sigma : float
        The detection threshold, in local rms above the background.
    ratio : float, optional
        The largest neighbour-mean-to-pixel excess ratio of a spike; default the hot-pixel
        rule's.

    Returns
    -------
    numpy.ndarray
        The despiked frame, float32, image units.
    """
    from ..detection._quickdetect import despike

    # one implementation: solve_image's detector uses it with the frame minus its level
    return despike(image, background, min_sigma=min_sigma, ratio=ratio)[0]


def _clean(image, background):
    d = remove_spikes(image, background) - background.level
    return np.maximum(d, -5.0 * background.rms).astype(np.float64)


def fit_triangle(lag, profile, *, min_len: float, max_len: float,
                 step: float = 0.5) -> tuple[float, float, float]:
    """Least-squares ``A (1 - |s| / L)_+`` to a profile: (L, sigma_L, A / sigma_A).

    L on a grid (``step`` px, the amplitude solved linearly at each), then a parabola through
    the sum of squares around its minimum; sigma_L from its curvature with the residual
    variance (``sigma_L^2 = 2 s^2 / chi2''``). Returns (nan, nan, 0) when no positive fit."""
    s = np.abs(np.asarray(lag, float))
    p = np.asarray(profile, float)
    grid = np.arange(max(min_len, 1.0), max_len, float(step))
    if grid.size < 3:
        return math.nan, math.nan, 0.0
    tri = np.maximum(1.0 - s[None, :] / grid[:, None], 0.0)  # (g, n)
    tt = np.sum(tri * tri, axis=1)
    amp = np.where(tt > 0, (tri @ p) / np.where(tt > 0, tt, 1.0), 0.0)
    ss = np.sum(p * p) - amp * (tri @ p)
    ss = np.where(amp > 0, ss, np.inf)
    k = int(np.argmin(ss))
    if not np.isfinite(ss[k]):
        return math.nan, math.nan, 0.0
    dof = max(p.size - 2, 1)
    var = ss[k] / dof
    sig_a = math.sqrt(var / tt[k]) if tt[k] > 0 else math.inf
    snr = float(amp[k] / sig_a) if sig_a > 0 else 0.0
    if 0 < k < grid.size - 1 and np.all(np.isfinite(ss[k - 1:k + 2])):
        h = grid[1] - grid[0]
        c2 = (ss[k - 1] - 2 * ss[k] + ss[k + 1]) / h**2
        off = 0.5 * (ss[k - 1] - ss[k + 1]) / (ss[k - 1] - 2 * ss[k] + ss[k + 1]) \
            if c2 > 0 else 0.0
        length = float(grid[k] + np.clip(off, -1, 1) * h)
        sig_l = math.sqrt(2 * var / c2) if c2 > 0 else math.inf
    else:
        length, sig_l = float(grid[k]), math.inf
    return length, sig_l, snr


def _acf2(data, reach):
    """The autocorrelation (lags -reach..reach in y and x) of a frame, zero-padded FFT."""
    h, w = data.shape
    sh = (int(2 ** math.ceil(math.log2(h + reach))), int(2 ** math.ceil(math.log2(w + reach))))
    f = np.fft.rfft2(data, s=sh)
    a = np.fft.irfft2(f.real**2 + f.imag**2, s=sh)
    a = np.roll(np.roll(a, reach, axis=0), reach, axis=1)
    return a[:2 * reach + 1, :2 * reach + 1]


def _profile(a, reach, theta, med):
    """The autocorrelation along direction ``theta`` (lags -reach..reach), summed over a
    strip of 2 STRIP_HALF_PX + 1 lines, baseline removed; (lags, profile) clear of lag 0."""
    from scipy import ndimage

    ux, uy = math.cos(theta), math.sin(theta)
    s = np.arange(-reach, reach + 1, dtype=float)
    prof = np.zeros(s.size)
    for t in range(-STRIP_HALF_PX, STRIP_HALF_PX + 1):
        prof += ndimage.map_coordinates(a, [s * uy + t * ux + reach, s * ux - t * uy + reach],
                                        order=1, cval=np.nan)
    keep = np.isfinite(prof) & (np.abs(s) > EXCLUDE_LAG_PX)
    return s[keep], prof[keep] - (2 * STRIP_HALF_PX + 1) * med


def _spread(sig_fit: float, parts) -> float:
    """max(fit error, std of the independent parts' estimates / sqrt(n)): the whole frame's
    estimate pools the parts, so its scatter is theirs over sqrt(n)."""
    v = np.asarray([p for p in parts if math.isfinite(p)], float)
    if v.size < 2:
        return float(sig_fit)
    return float(max(sig_fit, np.std(v, ddof=1) / math.sqrt(v.size)))


def _cross(data, f_px, exposure_s):
    """The cross-boresight candidate: the direction whose autocorrelation profile holds the
    most significant triangle (a scan in :data:`DIRECTION_STEP_DEG` steps, refined to a
    tenth of that), its length from the triangle fit."""
    h, w = data.shape
    reach = int(min(MAX_TRAIL_PX, min(h, w) // 2 - 1))
    a = _acf2(data, reach)
    yy, xx = np.mgrid[-reach:reach + 1, -reach:reach + 1]
    ring = np.hypot(xx, yy) > EXCLUDE_LAG_PX
    med = float(np.median(a[ring]))

    def mass(theta):
        # the ridge's mass inside the strip: all of it only when the strip lies along it (a
        # fit's SNR would also reward a strip that cuts a long ridge's tail off)
        return float(np.sum(_profile(a, reach, theta, med)[1]))

    coarse = np.radians(np.arange(0.0, 180.0, DIRECTION_STEP_DEG))
    t0 = float(coarse[int(np.argmax([mass(t) for t in coarse]))])
    fine = t0 + np.radians(np.linspace(-DIRECTION_STEP_DEG, DIRECTION_STEP_DEG, 31))
    theta = float(fine[int(np.argmax([mass(t) for t in fine]))])
    lag, prof = _profile(a, reach, theta, med)
    length, sig_l, snr = fit_triangle(lag, prof, min_len=EXCLUDE_LAG_PX, max_len=reach,
                                      step=0.5)
    if not (math.isfinite(length) and snr >= MIN_RIDGE_SNR and length >= MIN_TRAIL_PX):
        return None
    # the spread over the frame's quadrants (each its own stars): the fit's own error assumes
    # independent lags, which an autocorrelation's are not
    parts = []
    for qy in (slice(0, h // 2), slice(h // 2, h)):
        for qx in (slice(0, w // 2), slice(w // 2, w)):
            q = data[qy, qx]
            rq = int(min(reach, min(q.shape) - 1))
            aq = _acf2(q, rq)
            lag, prof = _profile(aq, rq, theta, float(np.median(aq)))
            parts.append(fit_triangle(lag, prof, min_len=EXCLUDE_LAG_PX, max_len=rq,
                                      step=0.5)[0])
    sig_l = _spread(sig_l, parts)
    if not math.isfinite(sig_l):
        sig_l = length  # no curvature: as uncertain as the length itself
    ux, uy = math.cos(theta), math.sin(theta)
    kk = 1.0 / (f_px * exposure_s)
    om = np.array([uy * length * kk, -ux * length * kk, 0.0])
    sg = np.abs(np.array([uy, -ux, 0.0])) * sig_l * kk
    om = om if om[np.argmax(np.abs(om))] >= 0 else -om
    return RateEstimate("cross", om, sg, float(length), float(snr))


def _roll(data, exposure_s, principal_point_px):
    from scipy import ndimage

    h, w = data.shape
    cx, cy = principal_point_px
    r1 = math.hypot(max(cx, w - 1 - cx), max(cy, h - 1 - cy))
    if r1 <= 2 * POLAR_R_MIN_PX:
        return None
    n_phi = int(2 ** math.ceil(math.log2(2 * math.pi * r1)))
    r0 = max(POLAR_R_MIN_PX, POLAR_R_MIN_FRACTION * r1)
    radii = np.arange(r0, r1, 1.0)
    phi = np.arange(n_phi) * (2 * math.pi / n_phi)
    ys = cy + radii[:, None] * np.sin(phi)[None, :]
    xs = cx + radii[:, None] * np.cos(phi)[None, :]
    polar = ndimage.map_coordinates(data, [ys, xs], order=1, cval=0.0)
    f = np.fft.rfft(polar, axis=1)
    acf = np.fft.irfft(np.sum(f.real**2 + f.imag**2, axis=0), n=n_phi)
    reach = int(min(n_phi // 4, MAX_TRAIL_PX * n_phi / (2 * math.pi * (w / 2.0))))
    lag = np.concatenate([np.arange(0, reach + 1), np.arange(-reach, 0)])
    prof = np.concatenate([acf[:reach + 1], acf[-reach:]])
    far = acf[n_phi // 4: 3 * n_phi // 4]
    base = float(np.median(far))
    excl = EXCLUDE_LAG_PX * n_phi / (2 * math.pi * r0)  # samples at the inner radius
    keep = np.abs(lag) > max(excl, 2.0)
    length, sig_l, snr = fit_triangle(lag[keep], prof[keep] - base, min_len=max(excl, 2.0),
                                      max_len=reach)
    if not math.isfinite(length):
        return None
    dphi = length * 2 * math.pi / n_phi
    if not (snr >= MIN_RIDGE_SNR and dphi * r1 >= MIN_TRAIL_PX):
        return None
    parts = []  # four phi sectors, each its own stars (see _spread)
    for k in range(4):
        sector = np.zeros_like(polar)
        sl = slice(k * n_phi // 4, (k + 1) * n_phi // 4)
        sector[:, sl] = polar[:, sl]
        fk = np.fft.rfft(sector, axis=1)
        ak = np.fft.irfft(np.sum(fk.real**2 + fk.imag**2, axis=0), n=n_phi)
        pk = np.concatenate([ak[:reach + 1], ak[-reach:]])
        bk = float(np.median(ak[n_phi // 4: 3 * n_phi // 4]))
        parts.append(fit_triangle(lag[keep], pk[keep] - bk, min_len=max(excl, 2.0),
                                  max_len=reach)[0])
    sig_l = _spread(sig_l, parts)
    if not math.isfinite(sig_l):
        sig_l = length
    wz = dphi / exposure_s
    return RateEstimate("roll", np.array([0.0, 0.0, wz]),
                        np.array([0.0, 0.0, sig_l * 2 * math.pi / n_phi / exposure_s]),
                        float(dphi * w / 2.0), float(snr))


def estimate_rates(image, *, focal_length_px: float, exposure_s: float,
                   principal_point_px=None, background=None) -> list[RateEstimate]:
    """Candidate rates of a blurred frame, most significant first (module notes).

    Parameters
    ----------
    image : array_like (H, W)
    focal_length_px : float
        Focal length in pixel widths (the cross-boresight rate is ``L / (f T)``).
    exposure_s : float
        Exposure time (s): the frame gives the rotation angle, the rate is that over T.
    principal_point_px : (float, float), optional
        Default the frame centre ((W - 1) / 2, (H - 1) / 2).
    background : Background, optional
        Default :func:`~starbench.processing.background_mesh` of the frame.

    Returns
    -------
    list of RateEstimate
        Zero, one or two candidates ('cross', 'roll'), sorted by ``snr``.
    """
    from .._filters import check_image
    from ..detection._detect import background_mesh

    for name, v in (("exposure_s", exposure_s), ("focal_length_px", focal_length_px)):
        if not (math.isfinite(v) and v > 0):
            unit = "s" if name == "exposure_s" else "px"
            msg = f"{name} must be > 0 {unit}, got {v!r}"
            raise ValueError(msg)
    img = check_image(image).astype(np.float32, copy=False)
    h, w = img.shape
    pp = ((w - 1) / 2.0, (h - 1) / 2.0) if principal_point_px is None else principal_point_px
    bkg = background if background is not None else background_mesh(img)
    data = _clean(img, bkg)
    out = [c for c in (_cross(data, float(focal_length_px), float(exposure_s)),
                       _roll(data, float(exposure_s), pp)) if c is not None]
    return sorted(out, key=lambda c: -c.snr)


#: the matched-filter refinement's grid: trail length scales (a first pass at the estimated
#: direction; the autocorrelation's length came out 4-27 % short on the frames of 10 deg/s
#: about x that failed to solve, so the grid reaches 1.3) and then direction offsets (deg) at
#: the best scale
REFINE_SCALES = tuple(round(0.8 + 0.05 * k, 2) for k in range(11))
REFINE_ANGLES_DEG = (-1.5, -0.75, 0.0, 0.75, 1.5)
#: windows around this many of the brightest trails (distinct, wholly inside the frame)
REFINE_WINDOWS = 3
#: two centres this close across the trail direction (px), and within a trail length along
#: it, are pieces of one trail (a faint trail breaks into several static detections)
SAME_TRAIL_ACROSS_PX = 6.0


def _parabola_vertex(x, y) -> float:
    """The abscissa of the parabola's vertex through three equally spaced points (x[1] the
    largest), clamped to the middle one's neighbours."""
    den = y[0] - 2.0 * y[1] + y[2]
    if not (den < 0):
        return float(x[1])
    off = 0.5 * (y[0] - y[2]) / den
    return float(x[1] + np.clip(off, -1.0, 1.0) * (x[1] - x[0]))


def _same_trail(dx, dy, ux, uy, l_max, length) -> bool:
    """Whether a centre (dx, dy) px from a kept one lies on its trail (direction (ux, uy);
    (0, 0) for roll arcs: within half a trail)."""
    if ux == 0.0 and uy == 0.0:
        return math.hypot(dx, dy) < 0.5 * length
    return abs(dx * uy - dy * ux) < SAME_TRAIL_ACROSS_PX and abs(dx * ux + dy * uy) < l_max


def refine_rate(image, background, estimate: RateEstimate, centres_px, *,
                focal_length_px: float, exposure_s: float, psf_sigma_px: float = 1.0,
                principal_point_px=None) -> RateEstimate:
    """The rate around ``estimate`` that maximises the matched filter
    (:func:`~starbench.processing.detection._trail_detect.trail_template`, the normalised
    correlation z) summed over windows around the brightest trails ``centres_px`` ((n, 2) x,
    y, brightest first). For a uniform trail of length L0 the normalised response of a
    template of length L grows as sqrt(L) below L0 and falls as L0 / sqrt(L) above it: its
    maximum is at the true length, and likewise in direction. The autocorrelation's length is
    biased by the frame's edges and faint trail ends by up to ~30 %, more than a 127 px matched
    filter tolerates.

    Search: the length scales :data:`REFINE_SCALES` at the estimated direction, then (a
    cross-boresight rate) the direction offsets :data:`REFINE_ANGLES_DEG` at the best scale,
    and the scale's parabola vertex through the best and its two neighbours. Windows: the
    centres are trail mid-points (the trail detector's positions at the estimated rate: a
    static detection may be a fragment at one end of a faint trail), each window reaches half
    a (largest) trail beyond its centre plus the template's margin; a window the frame's edge
    cuts is left out (a trail cut by the edge prefers a short template), and so is a centre
    on the line of
    a brighter one's trail within a trail length (:data:`SAME_TRAIL_ACROSS_PX`; roll: within
    half a trail), the same trail twice. The uncertainty becomes at least half the
    grid step.

    Parameters
    ----------
    image : array_like (H, W)
        The frame (DN), single-pixel spikes removed.
    background : Background
        Its background (``level``, ``rms``).
    estimate : RateEstimate
        The candidate from :func:`estimate_rates`.
    centres_px : array_like (n, 2)
        Trail mid-points (x, y px), brightest first.
    focal_length_px : float
        Focal length (px).
    exposure_s : float
        Exposure (s).
    psf_sigma_px : float
        Optical PSF sigma (px).
    principal_point_px : (float, float), optional
        Default the frame centre.

    Returns
    -------
    RateEstimate
        The refined rate (``estimate`` itself when no window qualifies).
    """
    from scipy.signal import fftconvolve

    from ..detection._trail_detect import BACKGROUND_MARGIN_PX, trail_template
    from ..restoration._motion_psf import MotionBlur

    img = np.asarray(image, np.float32)
    h, w = img.shape
    pp = ((w - 1) / 2.0, (h - 1) / 2.0) if principal_point_px is None else principal_point_px
    resid = (img - background.level).astype(np.float64)
    om0 = np.asarray(estimate.omega_rad_s, float)
    l_max = estimate.trail_length_px * max(REFINE_SCALES)
    # per axis: the trail's extent along it (cross: the direction d = (-omega_y, omega_x);
    # roll: arcs, every direction) plus the template's margin and the PSF
    if estimate.kind == "cross" and np.hypot(om0[0], om0[1]) > 0:
        ux, uy = np.array([-om0[1], om0[0]]) / np.hypot(om0[0], om0[1])
        ex, ey = abs(ux), abs(uy)
    else:  # roll: arcs in every direction; the same-trail test then by distance alone
        ux = uy = 0.0
        ex = ey = 1.0
    # the centre's own error along the trail (the template at the estimated rate) is a few px
    pad = BACKGROUND_MARGIN_PX + 8
    reach_x = int(math.ceil(0.5 * l_max * ex)) + pad
    reach_y = int(math.ceil(0.5 * l_max * ey)) + pad
    wins, kept = [], []
    for x, y in np.asarray(centres_px, float).reshape(-1, 2):
        if len(wins) == REFINE_WINDOWS:
            break
        x0, x1 = int(x) - reach_x, int(x) + reach_x + 1
        y0, y1 = int(y) - reach_y, int(y) + reach_y + 1
        if x0 < 0 or y0 < 0 or x1 > w or y1 > h:
            continue
        # the same trail: within a trail length along it and SAME_TRAIL_ACROSS_PX across
        if any(_same_trail(x - a, y - b, ux, uy, l_max, estimate.trail_length_px)
               for a, b in kept):
            continue
        kept.append((x, y))
        wins.append(((x0 + x1 - 1) / 2.0, (y0 + y1 - 1) / 2.0, resid[y0:y1, x0:x1],
                     float(np.median(background.rms[y0:y1, x0:x1]))))
    if not wins:
        return estimate

    def score(om):
        blur = MotionBlur(omega_rad_s=tuple(float(v) for v in om), exposure_s=float(exposure_s),
                          focal_length_px=float(focal_length_px), principal_point_px=pp,
                          anchor="mid")
        total = 0.0
        for xc, yc, win, rms in wins:
            k = trail_template(blur, xc, yc, psf_sigma_px=psf_sigma_px,
                               background_margin_px=BACKGROUND_MARGIN_PX).kernel
            if win.shape[0] < k.shape[0] or win.shape[1] < k.shape[1]:
                return -np.inf
            z = fftconvolve(win, k[::-1, ::-1], mode="valid")
            total += float(z.max()) / (rms * math.sqrt(float(np.sum(k * k))))
        return total

    def turned(da_deg):
        c, s_ = math.cos(math.radians(da_deg)), math.sin(math.radians(da_deg))
        return np.array([[c, -s_, 0.0], [s_, c, 0.0], [0.0, 0.0, 1.0]]) @ om0

    scales = np.asarray(REFINE_SCALES, float)
    sc_score = np.array([score(sc * om0) for sc in scales])
    kb = int(np.argmax(sc_score))
    if not np.isfinite(sc_score[kb]):
        return estimate
    best_sc, best_dir = float(scales[kb]), om0
    if estimate.kind == "cross":
        a_score = [sc_score[kb] if da == 0.0 else score(best_sc * turned(da))
                   for da in REFINE_ANGLES_DEG]
        da_best = REFINE_ANGLES_DEG[int(np.argmax(a_score))]
        if da_best != 0.0:
            best_dir = turned(da_best)
            sc_score = np.array([score(sc * best_dir) if abs(k - kb) <= 1 else -np.inf
                                 for k, sc in enumerate(scales)])
            kb = int(np.argmax(sc_score))
            best_sc = float(scales[kb])
    if 0 < kb < scales.size - 1 and np.all(np.isfinite(sc_score[kb - 1:kb + 2])):
        best_sc = _parabola_vertex(scales[kb - 1:kb + 2], sc_score[kb - 1:kb + 2])
    best_om = best_sc * best_dir
    step = np.abs(best_om) * (REFINE_SCALES[1] - REFINE_SCALES[0]) / 2.0
    sig = np.maximum(np.asarray(estimate.sigma_rad_s, float), step)
    length = estimate.trail_length_px * best_sc
    return RateEstimate(estimate.kind, best_om, sig, length, estimate.snr)

"""The exact analytic renderer: stars' pixel-integrated PSFs along their exact tracks."""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass, field
from functools import lru_cache
from importlib.metadata import PackageNotFoundError, version

import numpy as np
import pandas as pd

from starbench.catalog import radec_to_unit
from starbench.scenes import (
    BrownConrady,
    Camera,
    Scene,
    attitude_at,
    quaternion_icrs_from_sensor,
    sensor_from_icrs,
)

from ._choices import RENDERERS
from ._diffraction import diffraction_psf_for
from ._kernels import (
    ERF_DTABLE,
    ERF_TABLE,
    NO_DISTORTION,
    splat_gaussian,
    splat_table,
    track_samples,
    track_samples_span,
)
from ._psf import PSFTable, gauss_pillbox_table, pillbox_table, psf_table_from_array

__all__ = ["Frame", "render_analytic", "camera_for", "distortion_array",
           "distortion_margin_deg", "field_stars", "start_frame_e",
           "LABEL_COLUMNS", "RENDERERS", "SKY_DEPTH_MAG"]


LABEL_COLUMNS = [
    "tyc_id", "ra_deg", "dec_deg", "v_mag", "electrons",
    "x_start_px", "y_start_px", "x_mid_px", "y_mid_px", "x_end_px", "y_end_px",
    "x_centroid_px", "y_centroid_px", "trail_length_px", "in_frame_fraction", "peak_e",
    "peak_snr", "t_first_s", "t_last_s",
]
_NO_GATE = np.zeros(0)

# Gaussian window: pixel centres within +-5 sigma of the sample, i.e. edges at >= 5 sigma;
# the mass outside is < 6e-7 per axis (flux is conserved to 1e-4 as required).
GAUSS_HALF_WIDTH_SIGMA = 5.0


@lru_cache(maxsize=1)
def _starbench_version() -> str:
    try:
        return version("starbench")
    except PackageNotFoundError:
        return "0+unknown"


@dataclass(frozen=True, eq=False)
class Frame:
    """A rendered frame: the stars' clean signal (e-, float32, no background, dark or bias),
    one label row per star, and metadata (scene, attitude, seed, version)."""

    clean_e: np.ndarray
    labels: pd.DataFrame
    meta: dict = field(default_factory=dict)


def camera_for(scene: Scene, *, focal_length_px: float | None = None) -> Camera:
    """The scene's camera (``scene.camera``), with ``focal_length_px`` in place of the
    sensor's when given."""
    cam = scene.camera
    if focal_length_px is None:
        return cam
    return dataclasses.replace(cam, focal_length_px=float(focal_length_px))


def distortion_array(cam: Camera) -> np.ndarray:
    """(k1, k2, p1, p2, valid radius^2) of the camera's lens distortion for the kernels
    (:data:`NO_DISTORTION`: none)."""
    d = cam.distortion
    if d is None or d.is_identity:
        return NO_DISTORTION
    if not isinstance(d, BrownConrady):  # a traced lens's table: its own renderer (_atlas)
        msg = (f"the analytic kernels take a Brown-Conrady distortion, got "
               f"{type(d).__name__} (a traced lens renders through its PSF atlas)")
        raise TypeError(msg)
    return np.array([d.k1, d.k2, d.p1, d.p2, d.valid_radius ** 2], dtype=float)


def distortion_margin_deg(scene: Scene) -> float:
    """How much farther out (deg) than the pinhole the frame's border sees through the lens
    distortion: the largest angle between the undistorted and the pinhole direction of the
    frame's border pixels (0 without distortion, or where the distortion pulls inwards)."""
    s = scene.sensor
    if not s.has_distortion:
        return 0.0
    cam = camera_for(scene)
    w, h = s.width_px, s.height_px
    # the frame's outer edge (pixel edges at -0.5 and W - 0.5, H - 0.5), 64 points a side
    t = np.linspace(0.0, 1.0, 65)
    ex = t * w - 0.5
    ey = t * h - 0.5
    bx = np.concatenate([ex, np.full_like(ex, w - 0.5), ex, np.full_like(ex, -0.5)])
    by = np.concatenate([np.full_like(ey, -0.5), ey, np.full_like(ey, h - 0.5), ey])
    v = cam.unproject(bx, by)
    ideal = Camera(w, h, cam.focal_length_px).unproject(bx, by)
    ang_v = np.degrees(np.arccos(np.clip(v[:, 2], -1.0, 1.0)))
    ang_i = np.degrees(np.arccos(np.clip(ideal[:, 2], -1.0, 1.0)))
    extra = np.nan_to_num(ang_v - ang_i, nan=0.0)
    return float(max(0.0, extra.max()))


#: the sky is rendered this many magnitudes fainter than the scene's (the pattern database's)
#: magnitude limit: the stars a real sky adds below the database (clutter, false detections);
#: the labels' ``in_database`` marks the stars the database holds (V < mag_limit)
SKY_DEPTH_MAG = 2.0


def field_stars(scene: Scene, *, catalog=None, index=None,
                depth_mag: float = SKY_DEPTH_MAG) -> pd.DataFrame:
    """Catalogue stars that can reach the frame during the exposure (V < scene.mag_limit +
    ``depth_mag``; :data:`SKY_DEPTH_MAG` by default, 0 for the database's stars alone).

    The square query field is the sensor's larger side, widened by the angle turned during
    the exposure (rolling read-out: from the first row's reset to the last row's read) and a
    PSF margin, so that stars entering the frame are included.
    """
    from starbench.catalog import StarIndex, load_tycho2

    if index is None:
        index = StarIndex(load_tycho2(catalog))
    s = scene.sensor
    fov = max(s.derived_fov_deg, s.derived_fov_y_deg)
    turn_deg = abs(scene.motion.omega_deg_s) * s.readout_span_s  # T for a global shutter
    # a traced lens's PSF (sim/_atlas.py) reaches farther: its atlas's grid margin, 48 px
    psf_margin_deg = math.degrees((20.0 if s.optics == "psf" else 48.0) / s.focal_length_px)
    # barrel distortion (k1 < 0) shows sky beyond the pinhole's field
    margin_deg = turn_deg + psf_margin_deg + distortion_margin_deg(scene)
    p = scene.pointing
    return index.query(p.ra_deg, p.dec_deg, fov_deg=fov, roll_deg=p.roll_deg,
                       mag_limit=scene.mag_limit + float(depth_mag), margin_deg=margin_deg,
                       epoch=p.epoch_yr)


def psf_model(scene: Scene, psf_table=None, psf_oversample=None) -> PSFTable | None:
    s = scene.sensor
    if s.psf_kind == "gaussian":
        return None
    if s.psf_kind == "pillbox":
        return pillbox_table(s.pillbox_radius_px)
    if s.psf_kind == "gauss_pillbox":
        return gauss_pillbox_table(s.pillbox_radius_px, s.psf_sigma_px)
    if s.psf_kind in ("airy", "airy_pillbox"):
        return diffraction_psf_for(s).table
    if psf_table is None:
        msg = "psf_kind='table' needs psf_table (a square array) and psf_oversample"
        raise ValueError(msg)
    if isinstance(psf_table, PSFTable):
        return psf_table
    return psf_table_from_array(psf_table, oversample=psf_oversample or 1)


def rotate_about(v: np.ndarray, axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rodrigues: rotate vectors v (..., 3) about unit axis by angle (...) radians."""
    c = np.cos(angle)[..., None]
    s = np.sin(angle)[..., None]
    kxv = np.cross(axis, v)
    kdv = (v @ axis)[..., None]
    return v * c + kxv * s + axis * kdv * (1.0 - c)


def star_directions(scene: Scene, stars: pd.DataFrame) -> tuple[np.ndarray, np.ndarray, float]:
    """(v0, axis, |omega|): the stars' unit directions in the sensor frame at exposure start
    (n, 3), the unit rotation axis (z when the sensor does not turn) and the rate in rad/s."""
    m0 = sensor_from_icrs(scene.pointing)
    u = radec_to_unit(np.asarray(stars["ra_deg"], dtype=float),
                      np.asarray(stars["dec_deg"], dtype=float))
    v0 = np.atleast_2d(u @ m0.T)
    omega = scene.motion.omega_rad_s
    wmag = float(np.linalg.norm(omega))
    axis = omega / wmag if wmag > 0 else np.array([0.0, 0.0, 1.0])
    return v0, axis, wmag


def coarse_tracks(cam: Camera, v0, axis, wmag: float, exposure_s: float,
                  reach_px: float) -> tuple[np.ndarray, np.ndarray]:
    """(length px, visible): each star's track length over the exposure from 9 points (0 for
    a star that leaves the visible hemisphere), and whether it comes within ``reach_px`` of
    the frame (stars whose whole coarse track is farther out need no samples)."""
    t_coarse = np.linspace(0.0, exposure_s, 9)
    vc = rotate_about(v0[:, None, :], axis, -wmag * t_coarse[None, :])
    return _coarse_extent(cam, vc, reach_px)


def _coarse_extent(cam: Camera, vc: np.ndarray, reach_px: float):
    """(length px, visible) of coarse track directions vc (n, m, 3): see coarse_tracks."""
    xc, yc = cam.project(vc)
    ahead = np.all(vc[..., 2] > 0, axis=1)
    seg = np.hypot(np.diff(xc, axis=1), np.diff(yc, axis=1))
    length = np.where(ahead, np.nansum(seg, axis=1), 0.0)
    # NaN points (behind the camera, or beyond the lens distortion's range) image nothing;
    # a track with none left is off the frame
    ok = np.isfinite(xc) & np.isfinite(yc)
    off = ((np.where(ok, xc, -np.inf).max(axis=1) < -reach_px)
           | (np.where(ok, xc, np.inf).min(axis=1) > cam.width_px + reach_px)
           | (np.where(ok, yc, -np.inf).max(axis=1) < -reach_px)
           | (np.where(ok, yc, np.inf).min(axis=1) > cam.height_px + reach_px))
    return length, ahead & ~off


def track_xy(cam: Camera, v0, axis, wmag: float, t_s) -> tuple[np.ndarray, np.ndarray]:
    """Exact focal-plane positions (x, y) px of the stars v0 (n, 3) at times ``t_s`` (n, m)
    in s: v(t) = R(-|omega| t) v0 by Rodrigues, then the pinhole (NaN behind the camera)."""
    t_s = np.asarray(t_s, dtype=float)
    return cam.project(rotate_about(v0[:, None, :], axis, -wmag * t_s))


#: fixed-point iterations for a star's rolling-shutter window (each multiplies the error by
#: the row speed x line time, 0.056 at 10 deg/s for star1000)
_WINDOW_ITERATIONS = 200


def rolling_windows(scene: Scene, cam: Camera, v0, axis, wmag: float,
                    levels_s) -> np.ndarray:
    """Times t (n, len(levels)) at which each star's centre crosses ``t - t_row(y(t)) = c``
    for each level c: c = 0 is when the row under the star opens (t_first), c = T when it
    closes (t_last).

    The row under the star at time t is its continuous row coordinate y(t) on the exact track
    (rows are opened at ``sensor.row_start_s(y)``). Solved by the fixed-point iteration t <-
    c + t_row(y(t)), a contraction while the star crosses rows slower than the read-out
    (|dy/dt| x line time < 1; 179 deg/s across the rows for star1000).
    """
    s = scene.sensor
    levels = np.asarray(levels_s, dtype=float)[None, :]
    t = np.broadcast_to(levels, (len(v0), levels.shape[1])).copy()
    for _ in range(_WINDOW_ITERATIONS):
        _, y = track_xy(cam, v0, axis, wmag, t)
        t_new = levels + s.row_start_s(y)
        with np.errstate(invalid="ignore"):
            step = np.nanmax(np.abs(t_new - t)) if np.isfinite(t_new).any() else 0.0
        t = t_new
        if step <= 1e-13:
            return t
    msg = (f"readout='rolling': a star crosses the rows faster than the read-out (|dy/dt| x "
           f"line_time_us >= 1 at omega = {scene.motion.omega_deg_s} deg/s, line_time_us = "
           f"{s.line_time_us} us); its exposure window is not one interval")
    raise ValueError(msg)


#: float32 frames of the sensor's size that rendering, noise and processing hold at once
#: (clean e-, noisy DN, the noise model's work arrays, a processed frame), about
_FRAMES_IN_MEMORY = 8


def check_frame_memory(scene: Scene) -> None:
    """A MemoryError naming the sensor size when one frame's arrays cannot fit this machine's
    memory (instead of numpy failing deep inside with a traceback)."""
    s = scene.sensor
    need = s.width_px * s.height_px * 4 * _FRAMES_IN_MEMORY
    try:
        total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):  # not POSIX: let numpy tell
        return
    if need > total:
        msg = (f"sensor width_px x height_px = {s.width_px} x {s.height_px} px needs about "
               f"{need / 2**30:.1f} GiB for one frame's arrays ({_FRAMES_IN_MEMORY} float32 "
               f"frames); this machine has {total / 2**30:.1f} GiB")
        raise MemoryError(msg)


def rolling_spans(scene, cam, v0, axis, wmag, reach_px: float):
    """Each star's rolling-shutter window and span: ``win`` (n, 4: the row under the star
    opens / closes, and with a margin of the PSF's reach), the span [t_lo, t_hi] during which
    any row its PSF reaches (+-``reach_px``) is open, within the frame's read-out, and 9
    coarse times ``tc`` (n, 9) over that span."""
    s = scene.sensor
    T = s.exposure_s
    margin = abs(s.row_time_rate_s_px) * (reach_px + 1.0)
    win = rolling_windows(scene, cam, v0, axis, wmag, [0.0, T, -margin, T + margin])
    t_lo = np.clip(np.nan_to_num(win[:, 2], nan=0.0), 0.0, s.readout_span_s)
    t_hi = np.clip(np.nan_to_num(win[:, 3], nan=0.0), t_lo, s.readout_span_s)
    tc = t_lo[:, None] + (t_hi - t_lo)[:, None] * np.linspace(0.0, 1.0, 9)[None, :]
    return win, t_lo, t_hi, tc


def sample_tracks(v0, axis, wmag, nsamp, electrons, cam, sensor, t_lo=None, t_hi=None,
                  dist=None):
    """Every star's track samples for the splat kernels: (x, y, electrons per sample, gate).

    Global shutter (``t_lo`` None): ``nsamp[i]`` midpoint samples of star i over the exposure,
    each carrying electrons / n. Rolling: samples of the star's span [t_lo, t_hi]; sample k
    stands for [t_k - dt/2, t_k + dt/2] and the kernels keep the part of it during which each
    row is open (Phi dt x the open fraction), through ``gate``.
    """
    n_total = int(np.sum(nsamp))
    dist = distortion_array(cam) if dist is None else dist
    T = sensor.exposure_s
    xk = np.empty(n_total)
    yk = np.empty(n_total)
    v0, axis = np.ascontiguousarray(v0), np.ascontiguousarray(axis)
    if t_lo is not None:
        tk = np.empty(n_total)
        track_samples_span(v0, axis, wmag, t_lo, t_hi, nsamp, cam.focal_length_px, cam.cx,
                           cam.cy, xk, yk, tk, dist)
        dt = (t_hi - t_lo) / np.maximum(nsamp, 1)
        wk = np.repeat(electrons / T * dt, nsamp)
        gate = (tk, np.repeat(0.5 * dt, nsamp), float(sensor.row_time_rate_s_px),
                float(sensor.first_row), float(T))
    else:
        track_samples(v0, axis, wmag, T, nsamp, cam.focal_length_px, cam.cx, cam.cy, xk, yk,
                      dist)
        wk = np.repeat(electrons / np.maximum(nsamp, 1), nsamp)
        gate = (_NO_GATE, _NO_GATE, 0.0, 0.0, float(T))
    return xk, yk, wk, gate


def render_analytic(
    scene: Scene,
    stars: pd.DataFrame | None = None,
    *,
    catalog=None,
    psf_table=None,
    psf_oversample: int | None = None,
    time_step_px: float | None = None,
    seed: int | None = None,
) -> Frame:
    """Render the clean frame (e-) and labels of ``scene`` with the exact analytic renderer
    (``starbench.sim.render(..., renderer="analytic")``).

    Parameters
    ----------
    scene
        The scene (sensor, pointing, motion, noise).
    stars
        Catalogue rows (``tyc_id, ra_deg, dec_deg, v_mag``); default: :func:`field_stars`.
    psf_table, psf_oversample
        For ``psf_kind='table'``: a square PSF array and its oversampling (cells per px).
    time_step_px
        Largest focal-plane step between time samples; default 0.5 sigma for the Gaussian
        (sampling ripple ~exp(-2 pi^2 sigma^2 / step^2) < 1e-30) and 0.25 px for tables
        (diffraction tables: :attr:`~._diffraction.DiffractionPSF.time_step_px`).
    seed
        Recorded in the metadata (the clean frame itself is deterministic).

    Notes
    -----
    The attitude turns with omega t (sensor frame); each star's direction is rotated exactly
    (Rodrigues) at N midpoint times t_k = (k + 1/2) T / N and projected through the pinhole,
    so roll gives true arcs about the principal point. N is chosen per star so that
    consecutive samples are at most ``time_step_px`` apart. Each sample deposits e-/N with
    the PSF integrated over pixel areas.
    """
    if scene.sensor.optics != "psf":  # a traced lens: sim/_atlas.py, through render()
        msg = (f"render_analytic takes optics='psf', got optics={scene.sensor.optics!r}: a traced "
               "lens renders through its PSF atlas, starbench.sim.render(scene, "
               "renderer='analytic')")
        raise ValueError(msg)
    check_frame_memory(scene)
    if stars is None:
        stars = field_stars(scene, catalog=catalog)
    s = scene.sensor
    cam = camera_for(scene)
    T = s.exposure_s
    psf = psf_model(scene, psf_table, psf_oversample)
    if time_step_px is None:
        if psf is None:
            time_step_px = 0.5 * s.psf_sigma_px
        elif s.psf_kind in ("airy", "airy_pillbox"):
            time_step_px = diffraction_psf_for(s).time_step_px
        else:
            time_step_px = 0.25
    if not (time_step_px > 0 and math.isfinite(time_step_px)):
        msg = f"time_step_px must be > 0 px, got {time_step_px!r}"
        raise ValueError(msg)

    v0, axis, wmag = star_directions(scene, stars)
    # paper mode renders the paper's colour-blind stars (Table 2 is measured on them)
    electrons = s.electrons_for_mag(stars["v_mag"].to_numpy(), star_colours(stars),
                                    colour=scene.noise.mode != "paper")

    # Coarse track -> length -> number of samples per star.
    reach = (GAUSS_HALF_WIDTH_SIGMA * s.psf_sigma_px + 2) if psf is None else psf.radius_px + 2
    rolling = s.readout == "rolling"
    if rolling:
        # each star's window (row under it opens / closes) and its span: the times when any
        # row of its PSF stamp (+-reach px) is open, within the frame's read-out
        win, t_lo, t_hi, tc = rolling_spans(scene, cam, v0, axis, wmag, reach)
        length, visible = _coarse_extent(cam, rotate_about(v0[:, None, :], axis, -wmag * tc), reach)
        visible &= np.all(np.isfinite(win[:, :2]), axis=1) & (t_hi > t_lo)
    else:
        length, visible = coarse_tracks(cam, v0, axis, wmag, T, reach)
    # The arc between coarse points is longer than its chord by <= 1 %: pad by 2 %.
    nsamp = np.maximum(1, np.ceil(1.02 * length / time_step_px).astype(np.int64))
    nsamp[~visible] = 0
    star_idx = np.repeat(np.arange(len(stars)), nsamp)
    xk, yk, wk, gate = sample_tracks(v0, axis, wmag, nsamp, electrons, cam, s,
                                     t_lo if rolling else None, t_hi if rolling else None,
                                     distortion_array(cam))

    image = np.zeros((s.height_px, s.width_px), dtype=np.float32)
    deposited = np.zeros(len(stars))
    args = (xk, yk, wk, star_idx)
    if psf is None:
        radius = int(math.ceil(GAUSS_HALF_WIDTH_SIGMA * s.psf_sigma_px))
        splat_gaussian(image, *args, float(s.psf_sigma_px), radius, deposited, ERF_TABLE,
                       ERF_DTABLE, *gate)
    else:
        splat_table(image, *args, psf.cdf, float(psf.oversample), float(psf.centre_px),
                    int(psf.radius_px), deposited, *gate)
    clean = image
    if rolling:
        labels = _rolling_labels(scene, cam, stars, v0, axis, wmag, electrons, win, nsamp,
                                 star_idx, xk, yk, gate[0],
                                 0.5 * (t_hi - t_lo) / np.maximum(nsamp, 1), deposited, clean)
        keep = labels["in_frame_fraction"].to_numpy() > 0
        labels = labels.loc[keep].reset_index(drop=True)
        return Frame(clean, labels, frame_meta(scene, seed=seed, renderer="analytic"))

    # Labels: exact start/mid/end, and the flux-weighted centroid of the noiseless trail's
    # pixel image: the time average of each sample's pixel-sampled PSF centroid. For a
    # Gaussian PSF that is the track's time average (the PSFs are centred on the track; the
    # pixel-sampling term is below 1e-8 px at sigma >= 1 px); a tabulated PSF with sharp edges
    # (a defocus disk) keeps a sub-pixel-phase bias of up to ~0.015 px, which the label carries.
    ends = rotate_about(v0[:, None, :], axis, -wmag * np.array([0.0, T / 2, T])[None, :])
    xe, ye = cam.project(ends)
    if psf is None:
        cx, cy = xk, yk
    else:
        c = psf.cdf
        cx = pixel_sampled_centroid(xk, c[-1, :], psf.oversample, psf.centre_px, psf.radius_px)
        cy = pixel_sampled_centroid(yk, c[:, -1], psf.oversample, psf.centre_px, psf.radius_px)
    sums_x = np.bincount(star_idx, weights=cx, minlength=len(stars))
    sums_y = np.bincount(star_idx, weights=cy, minlength=len(stars))
    with np.errstate(invalid="ignore", divide="ignore"):
        xcen = np.where(nsamp > 0, sums_x / np.maximum(nsamp, 1), np.nan)
        ycen = np.where(nsamp > 0, sums_y / np.maximum(nsamp, 1), np.nan)
        frac = np.where(electrons > 0, deposited / electrons, 0.0)
    dx = np.diff(xk)
    dy = np.diff(yk)
    same = star_idx[1:] == star_idx[:-1]
    tl = np.bincount(star_idx[1:][same], weights=np.hypot(dx, dy)[same], minlength=len(stars))
    tl = tl * (nsamp / np.maximum(nsamp - 1, 1))  # N midpoints span (N - 1)/N of the trail
    tl = np.where(nsamp > 1, tl, length)
    peak = peak_pixels(clean, xk, yk, star_idx, len(stars))
    labels = _label_table(scene, stars, electrons, xe, ye, xcen, ycen, tl, frac, peak,
                          np.zeros(len(stars)), np.full(len(stars), T))
    keep = frac > 0
    labels = labels.loc[keep].reset_index(drop=True)
    meta = frame_meta(scene, seed=seed, renderer="analytic")
    return Frame(clean, labels, meta)


def pixel_sampled_centroid(coord, marginal_cdf, oversample: float, centre_px: float,
                           radius_px: int) -> np.ndarray:
    """Centroid (px) along one axis of a tabulated PSF centred at each ``coord`` (px), as its
    pixel image shows it: sum over pixels j of j times the PSF's mass in [j - 1/2, j + 1/2]
    (``marginal_cdf``: the table's corner CDF along this axis, integrated over the other; the
    same bilinear-CDF pixel integrals as ``splat_table``). It differs from ``coord`` by the
    sub-pixel-phase bias of a PSF with sharp edges."""
    coord = np.asarray(coord, dtype=float)
    if coord.size == 0:
        return coord.copy()
    a = np.arange(-(int(radius_px) + 1), int(radius_px) + 2, dtype=float)
    j = np.floor(coord + 0.5)[:, None] + a[None, :]
    grid = np.arange(marginal_cdf.size, dtype=float)
    rel = (j - coord[:, None] + float(centre_px)) * float(oversample)
    m = (np.interp(rel + 0.5 * oversample, grid, marginal_cdf)
         - np.interp(rel - 0.5 * oversample, grid, marginal_cdf))
    return (j * m).sum(axis=1) / m.sum(axis=1)


def start_frame_e(scene: Scene, labels: pd.DataFrame, *, psf_table=None,
                  psf_oversample: int | None = None) -> np.ndarray:
    """The frame a perfect motion restoration of ``scene``'s frame gives (e-, float32): each
    star of ``labels`` standing still at its exposure-start position (``x_start_px``,
    ``y_start_px``), holding the electrons its window delivered (``electrons``), spread only
    by the optics PSF (pixel-integrated).

    The restoration kernel (Eq. 12) has unit sum and its origin at the star's start, so a
    restored star keeps the light of its trail. On a global-shutter frame this is the static
    frame at t = 0 (``render`` with omega = 0); on a rolling-shutter one each star is where it
    was when its own rows opened (``t_first_s``) and holds Phi (t_last - t_first) -- along the
    read-out Phi T / (1 - v tau), not Phi T. Stars with a non-finite start are left out.
    """
    s = scene.sensor
    psf = psf_model(scene, psf_table, psf_oversample)
    x = labels["x_start_px"].to_numpy(float)
    y = labels["y_start_px"].to_numpy(float)
    e = labels["electrons"].to_numpy(float)
    ok = np.isfinite(x) & np.isfinite(y) & np.isfinite(e) & (e > 0)
    xk, yk, wk = (np.ascontiguousarray(a[ok]) for a in (x, y, e))
    star_idx = np.arange(len(xk), dtype=np.int64)
    image = np.zeros((s.height_px, s.width_px), dtype=np.float32)
    deposited = np.zeros(len(xk))
    gate = (_NO_GATE, _NO_GATE, 0.0, 0.0, float(s.exposure_s))
    if psf is None:
        radius = int(math.ceil(GAUSS_HALF_WIDTH_SIGMA * s.psf_sigma_px))
        splat_gaussian(image, xk, yk, wk, star_idx, float(s.psf_sigma_px), radius, deposited,
                       ERF_TABLE, ERF_DTABLE, *gate)
    else:
        splat_table(image, xk, yk, wk, star_idx, psf.cdf, float(psf.oversample),
                    float(psf.centre_px), int(psf.radius_px), deposited, *gate)
    return image


def _rolling_labels(scene, cam, stars, v0, axis, wmag, electrons_t, win, nsamp, star_idx,
                    xk, yk, tk, half_dt, deposited, clean) -> pd.DataFrame:
    """Labels of a rolling-shutter frame: each star's own window [t_first, t_last] (the row
    under it opens / closes), its start / mid / end positions at t_first, the middle and
    t_last, the electrons it delivers in that window (Phi (t_last - t_first), Phi = e- per
    exposure T / T), and the light centre of the gated track."""
    s = scene.sensor
    T = s.exposure_s
    n = len(stars)
    t_first, t_last = win[:, 0], win[:, 1]
    times = np.stack([t_first, 0.5 * (t_first + t_last), t_last], axis=1)
    xe, ye = track_xy(cam, v0, axis, wmag, np.nan_to_num(times))
    electrons = electrons_t / T * np.nan_to_num(t_last - t_first)
    # the light centre: track samples weighted by how long the row under each one was open
    # during its interval (the PSF rows around it are open within +-radius x line time)
    t_row = s.row_start_s(yk)
    lo = np.maximum(tk - half_dt[star_idx], t_row)
    hi = np.minimum(tk + half_dt[star_idx], t_row + T)
    g = np.where(np.isfinite(yk), np.clip(hi - lo, 0.0, None), 0.0)
    sw = np.bincount(star_idx, weights=g, minlength=n)
    with np.errstate(invalid="ignore", divide="ignore"):
        xcen = np.where(sw > 0, np.bincount(star_idx, weights=g * np.nan_to_num(xk),
                                             minlength=n) / sw, np.nan)
        ycen = np.where(sw > 0, np.bincount(star_idx, weights=g * np.nan_to_num(yk),
                                             minlength=n) / sw, np.nan)
        frac = np.where(electrons > 0, deposited / electrons, 0.0)
    # trail length: the exact track over [t_first, t_last], 64 chords
    u = np.linspace(0.0, 1.0, 65)[None, :]
    xt, yt = track_xy(cam, v0, axis, wmag,
                      np.nan_to_num(t_first[:, None] + (t_last - t_first)[:, None] * u))
    tl = np.nansum(np.hypot(np.diff(xt, axis=1), np.diff(yt, axis=1)), axis=1)
    peak = peak_pixels(clean, xk, yk, star_idx, n)
    frac = np.where(nsamp > 0, frac, 0.0)
    return _label_table(scene, stars, electrons, xe, ye, xcen, ycen, tl, frac, peak, t_first,
                        t_last)


def _label_table(scene, stars, electrons, xe, ye, xcen, ycen, tl, frac, peak, t_first,
                 t_last) -> pd.DataFrame:
    """One row per star in :data:`LABEL_COLUMNS` order: catalogue entry, signal, start / mid /
    end positions (``xe``, ``ye``: (n, 3)), light centre, trail, exposure window."""
    return pd.DataFrame({
        "tyc_id": stars["tyc_id"].to_numpy(),
        "ra_deg": stars["ra_deg"].to_numpy(),
        "dec_deg": stars["dec_deg"].to_numpy(),
        "v_mag": stars["v_mag"].to_numpy(),
        "electrons": electrons,
        "x_start_px": xe[:, 0], "y_start_px": ye[:, 0],
        "x_mid_px": xe[:, 1], "y_mid_px": ye[:, 1],
        "x_end_px": xe[:, 2], "y_end_px": ye[:, 2],
        "x_centroid_px": xcen, "y_centroid_px": ycen,
        "trail_length_px": tl,
        "in_frame_fraction": frac,
        "peak_e": peak,
        "peak_snr": peak_snr(scene, peak),
        "t_first_s": t_first,
        "t_last_s": t_last,
    })


#: the label table of a frame, for the lens renderer (sim/_atlas.py)
label_table = _label_table


def peak_pixels(clean, xk, yk, star_idx, n) -> np.ndarray:
    """Clean-signal peak (e-) of each star: the largest pixel under its track samples."""
    h, w = clean.shape
    fin = np.isfinite(xk) & np.isfinite(yk)  # NaN: behind the camera or beyond the lens' range
    j = np.rint(np.where(fin, xk, -1.0)).astype(np.int64)
    i = np.rint(np.where(fin, yk, -1.0)).astype(np.int64)
    ok = fin & (i >= 0) & (i < h) & (j >= 0) & (j < w)
    peak = np.zeros(n)
    if ok.any():
        np.maximum.at(peak, star_idx[ok], clean[i[ok], j[ok]].astype(np.float64))
    return peak


def star_colours(stars: pd.DataFrame) -> np.ndarray | None:
    """The stars' B-V for the colour factor: NaN (no colour: the sensor's default) kept,
    catalogue colours beyond the colour table clipped to its edges (scenes._colour)."""
    from starbench.scenes import BV_RANGE

    if "bv_mag" not in stars:
        return None
    bv = stars["bv_mag"].to_numpy(dtype=float)
    return np.where(np.isnan(bv), np.nan, np.clip(bv, *BV_RANGE))


#: dark frames averaged into the master dark of the default calibration
#: (starbench.sim.master_dark); its temporal noise adds 1/N of the frame's variance
MASTER_DARK_FRAMES = 16


def noise_sigma_e(scene: Scene, signal_e, *, dsnu: bool = True,
                  master_dark_frames: int | None = None) -> np.ndarray:
    """Total noise standard deviation (e-) at a pixel holding ``signal_e`` of star signal.

    Physical mode: shot (signal + sky), dark shot, read and quantisation noise, plus the
    DSNU's spatial rms (dark current non-uniformity x exposure) when ``dsnu``; with
    ``master_dark_frames=N`` (a dark-calibrated frame) the DSNU is removed and the master
    dark's own temporal noise, 1/N of the dark-frame variance, is added instead.
    """
    s, nz = scene.sensor, scene.noise
    signal_e = np.asarray(signal_e, dtype=float)
    if nz.mode == "paper":
        return np.full_like(signal_e, nz.sigma_dn * scene.gain_e_per_dn)
    if nz.mode == "none":
        return np.full_like(signal_e, np.nan)
    g = s.conversion_gain_e_per_dn
    var = np.zeros_like(signal_e)
    dark_var = 0.0
    if nz.shot:
        var = var + signal_e
        dark_var += s.sky_background_e_s * s.exposure_s
    if nz.dark:
        dark_var += s.dark_current_e_s * s.exposure_s
    if nz.read:
        dark_var += s.read_noise_e ** 2
    if nz.quantize:
        dark_var += g ** 2 / 12.0
    if master_dark_frames:
        dark_var *= 1.0 + 1.0 / master_dark_frames
    elif dsnu and nz.dark and nz.dsnu:
        dark_var += (s.dsnu_e_s * s.exposure_s) ** 2
    return np.sqrt(var + dark_var)


def peak_snr(scene: Scene, peak_e) -> np.ndarray:
    """Peak SNR: clean peak signal over the noise at that pixel (NaN when noise is 'none'),
    on the frame as the default pipeline sees it: dark-calibrated in physical mode
    (``MASTER_DARK_FRAMES`` dark frames), the paper's sigma in paper mode."""
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.asarray(peak_e, dtype=float) / noise_sigma_e(
            scene, peak_e, master_dark_frames=MASTER_DARK_FRAMES)


@lru_cache(maxsize=256)
def _static_meta(scene: Scene) -> tuple:
    s = scene.sensor
    T = s.exposure_s
    q = {name: quaternion_icrs_from_sensor(attitude_at(scene.pointing, scene.motion, t))
         for name, t in (("start", 0.0), ("mid", T / 2), ("end", T),
                         ("ref", s.reference_time_s))}
    return scene.to_dict(), q


def readout_meta(scene: Scene) -> dict:
    """The frame's row timing (EXR header): row i integrates over [t_i, t_i + T] with
    t_i = line_time_s x (i - first_row) x (+1 reading down, -1 up); 0 for a global shutter."""
    s = scene.sensor
    return {"readout": s.readout, "line_time_s": s.line_time_s,
            "readout_direction": s.readout_direction, "first_row": s.first_row,
            "row_start_s": "line_time_s * (row - first_row) * (1 if down else -1)",
            "exposure_s": s.exposure_s, "readout_span_s": s.readout_span_s,
            "reference_time_s": s.reference_time_s}


def frame_meta(scene: Scene, *, seed, renderer: str) -> dict:
    """Frame metadata: scene, attitude quaternions at start/mid/end, omega, seed, version."""
    import copy

    T = scene.sensor.exposure_s
    d, q = _static_meta(scene)
    d = copy.deepcopy(d)
    return {
        "scene": d,
        "scene_name": scene.name,
        "renderer": renderer,
        "q_icrs_from_sensor_start": q["start"],
        "q_icrs_from_sensor_mid": q["mid"],
        "q_icrs_from_sensor_end": q["end"],
        "q_icrs_from_sensor_ref": q["ref"],
        "row_timing": readout_meta(scene),
        "omega_rad_s": [float(c) for c in scene.motion.omega_rad_s],
        "exposure_s": T,
        "noise": d["noise"],
        "seed": seed,
        "starbench_version": _starbench_version(),
        "units": {"clean_e": "electrons", "noisy_dn": "DN"},
        "pixel_convention": "centre of pixel (row i, col j) at (x=j, y=i); x right, y down",
    }

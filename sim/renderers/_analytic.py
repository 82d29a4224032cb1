"""The exact analytic renderer: stars' pixel-integrated PSFs along their exact tracks."""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from starbench.scenes import (
    Scene,
)

from .._kernels import (
    ERF_DTABLE,
    ERF_TABLE,
    splat_gaussian,
    splat_table,
)
from ..labels._frame_meta import frame_meta
from ..labels._labels import label_table, peak_pixels, pixel_sampled_centroid, rolling_labels
from ..optics._airy import diffraction_psf_for
from ..tracks._exact_tracks import (
    NO_GATE,
    coarse_extent,
    coarse_tracks,
    distortion_array,
    rolling_spans,
    rotate_about,
    sample_tracks,
    star_directions,
)
from ._choices import RENDERERS
from ._field import camera_for, field_stars, psf_model, star_colours

__all__ = ["Frame", "RENDERERS", "check_frame_memory", "render_analytic", "start_frame_e"]



# Gaussian window: pixel centres within +-5 sigma of the sample, i.e. edges at >= 5 sigma;
# the mass outside is < 6e-7 per axis (flux is conserved to 1e-4 as required).
GAUSS_HALF_WIDTH_SIGMA = 5.0




@dataclass(frozen=True, eq=False)
class Frame:
    """A rendered frame.

    Attributes
    ----------
    clean_e : numpy.ndarray of float32
        The stars' clean signal, e- (no background, dark or bias), shape (height_px, width_px).
    labels : pandas.DataFrame
        One row per star (:data:`~starbench.sim.LABEL_COLUMNS`).
    meta : dict
        Scene, attitude quaternions, row timing, seed, renderer, version
        (:func:`~starbench.sim.frame_meta`).
    """

    clean_e: np.ndarray
    labels: pd.DataFrame
    meta: dict = field(default_factory=dict)




























#: float32 frames of the sensor's size that rendering, noise and processing hold at once
#: (clean e-, noisy DN, the noise model's work arrays, a processed frame), about
_FRAMES_IN_MEMORY = 8


def check_frame_memory(scene: Scene) -> None:
    """A MemoryError naming the sensor size when one frame's arrays cannot fit this machine's
    memory (instead of numpy failing deep inside with a traceback).

    Parameters
    ----------
    scene : starbench.scenes.Scene
        The scene; its sensor's ``width_px`` x ``height_px`` sets the need.

    Raises
    ------
    MemoryError
        If the frame's float32 arrays exceed the machine's physical memory (not checked
        where the OS does not report it).
    """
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
        (diffraction tables: ``DiffractionPSF.time_step_px``).
    seed
        Recorded in the metadata (the clean frame itself is deterministic).

    Returns
    -------
    Frame
        The clean signal (e-, float32), the labels and the metadata.

    Notes
    -----
    The attitude turns with omega t (sensor frame); each star's direction is rotated exactly
    (Rodrigues) at N midpoint times t_k = (k + 1/2) T / N and projected through the pinhole,
    so roll gives true arcs about the principal point. N is chosen per star so that
    consecutive samples are at most ``time_step_px`` apart. Each sample deposits e-/N with
    the PSF integrated over pixel areas.
    """
    if scene.sensor.optics != "psf":  # a traced lens: renderers/_lens_atlas.py, via render()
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
        length, visible = coarse_extent(cam, rotate_about(v0[:, None, :], axis, -wmag * tc), reach)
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
        labels = rolling_labels(scene, cam, stars, v0, axis, wmag, electrons, win, nsamp,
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
    labels = label_table(scene, stars, electrons, xe, ye, xcen, ycen, tl, frac, peak,
                          np.zeros(len(stars)), np.full(len(stars), T))
    keep = frac > 0
    labels = labels.loc[keep].reset_index(drop=True)
    meta = frame_meta(scene, seed=seed, renderer="analytic")
    return Frame(clean, labels, meta)




def start_frame_e(scene: Scene, labels: pd.DataFrame, *, psf_table=None,
                  psf_oversample: int | None = None) -> np.ndarray:
    """The frame a perfect motion restoration of ``scene``'s frame gives.

    Each star of ``labels`` stands still at its exposure-start position (``x_start_px``,
    ``y_start_px``), holding the electrons its window delivered (``electrons``), spread only by
    the optics PSF (pixel-integrated).

    The restoration kernel (Eq. 12) has unit sum and its origin at the star's start, so a
    restored star keeps the light of its trail. On a global-shutter frame this is the static
    frame at t = 0 (``render`` with omega = 0); on a rolling-shutter one each star is where it
    was when its own rows opened (``t_first_s``) and holds Phi (t_last - t_first) -- along the
    read-out Phi T / (1 - v tau), not Phi T. Stars with a non-finite start are left out.

    Parameters
    ----------
    scene : starbench.scenes.Scene
        The scene rendered.
    labels : pandas.DataFrame
        The frame's labels.
    psf_table : PSFTable, optional
        A table PSF to draw with instead of the scene's.
    psf_oversample : int, optional
        Oversampling of the scene's table PSF.

    Returns
    -------
    numpy.ndarray of float32
        The frame, e-.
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
    gate = (NO_GATE, NO_GATE, 0.0, 0.0, float(s.exposure_s))
    if psf is None:
        radius = int(math.ceil(GAUSS_HALF_WIDTH_SIGMA * s.psf_sigma_px))
        splat_gaussian(image, xk, yk, wk, star_idx, float(s.psf_sigma_px), radius, deposited,
                       ERF_TABLE, ERF_DTABLE, *gate)
    else:
        splat_table(image, xk, yk, wk, star_idx, psf.cdf, float(psf.oversample),
                    float(psf.centre_px), int(psf.radius_px), deposited, *gate)
    return image























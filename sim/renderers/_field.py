"""What a renderer needs from a scene before drawing: the camera, the catalogue stars in (and
just beyond) the field, the PSF model and the stars' colours.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pandas as pd

from starbench.scenes import (
    Camera,
    Scene,
)

from ..optics._airy import diffraction_psf_for
from ..optics._psf_tables import PSFTable, gauss_pillbox_table, pillbox_table, psf_table_from_array

__all__ = ["SKY_DEPTH_MAG", "camera_for", "distortion_margin_deg", "field_stars", "psf_model",
           "star_colours"]


def camera_for(scene: Scene, *, focal_length_px: float | None = None) -> Camera:
    """The scene's camera (``scene.camera``), with another focal length if given.

    Parameters
    ----------
    scene : starbench.scenes.Scene
    focal_length_px : float, optional
        In place of the sensor's.

    Returns
    -------
    starbench.scenes.Camera
    """
    cam = scene.camera
    if focal_length_px is None:
        return cam
    return dataclasses.replace(cam, focal_length_px=float(focal_length_px))


def distortion_margin_deg(scene: Scene) -> float:
    """How much farther out than the pinhole the frame's border sees through the lens distortion.

    The largest angle between the undistorted and the pinhole direction of the frame's border
    pixels; the field query widens by it so no star that lands in the frame is missed.

    Parameters
    ----------
    scene : starbench.scenes.Scene

    Returns
    -------
    float
        Degrees; 0 without distortion, or where the distortion pulls inwards.
    """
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


SKY_DEPTH_MAG = 2.0
"""The sky is rendered this many magnitudes fainter than the scene's (the pattern database's)
magnitude limit: the stars a real sky adds below the database (clutter, false detections).
The labels' ``in_database`` marks the stars the database holds (V < mag_limit).
"""


def field_stars(scene: Scene, *, catalog=None, index=None,
                depth_mag: float = SKY_DEPTH_MAG) -> pd.DataFrame:
    """Catalogue stars that can reach the frame during the exposure.

    The square query field is the sensor's larger side, widened by the angle turned during
    the exposure (rolling read-out: from the first row's reset to the last row's read) and a
    PSF margin, so that stars entering the frame are included.

    Parameters
    ----------
    scene : starbench.scenes.Scene
    catalog : optional
        Catalogue source (default the embedded Tycho-2 subset).
    index : StarIndex, optional
        A prebuilt index of it.
    depth_mag : float
        Stars down to V < ``scene.mag_limit + depth_mag`` (:data:`SKY_DEPTH_MAG`; 0 for the
        database's stars alone).

    Returns
    -------
    pandas.DataFrame
        The rows of ``StarIndex.query`` (``tyc_id, ra_deg, dec_deg, v_mag`` ...), positions
        at the pointing's epoch.
    """
    from starbench.catalog import StarIndex, load_tycho2

    if index is None:
        index = StarIndex(load_tycho2(catalog))
    s = scene.sensor
    fov = max(s.derived_fov_deg, s.derived_fov_y_deg)
    turn_deg = abs(scene.motion.omega_deg_s) * s.readout_span_s  # T for a global shutter
    # a traced lens's PSF (renderers/_lens_atlas.py) reaches farther: its atlas's grid
    # margin, 48 px
    psf_margin_deg = math.degrees((20.0 if s.optics == "psf" else 48.0) / s.focal_length_px)
    # barrel distortion (k1 < 0) shows sky beyond the pinhole's field
    margin_deg = turn_deg + psf_margin_deg + distortion_margin_deg(scene)
    p = scene.pointing
    return index.query(p.ra_deg, p.dec_deg, fov_deg=fov, roll_deg=p.roll_deg,
                       mag_limit=scene.mag_limit + float(depth_mag), margin_deg=margin_deg,
                       epoch=p.epoch_yr)


def psf_model(scene: Scene, psf_table=None, psf_oversample=None) -> PSFTable | None:
    """The tabulated PSF the renderer integrates for the sensor's ``psf_kind``.

    Parameters
    ----------
    scene : starbench.scenes.Scene
        The scene; its sensor's ``psf_kind`` (and pillbox radius, sigma, optics) pick it.
    psf_table : PSFTable or array_like, optional
        For ``psf_kind='table'``: the PSF, a table or a square array.
    psf_oversample : int, optional
        Cells per px of an array ``psf_table`` (default 1).

    Returns
    -------
    PSFTable or None
        The table; None for the Gaussian PSF (integrated analytically).

    Raises
    ------
    ValueError
        If ``psf_kind='table'`` and no ``psf_table`` is given.
    """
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


def star_colours(stars: pd.DataFrame) -> np.ndarray | None:
    """The stars' B-V for the colour factor: NaN (no colour: the sensor's default) kept,
    catalogue colours beyond the colour table clipped to its edges (scenes._colour).

    Parameters
    ----------
    stars : pandas.DataFrame
        The stars; their ``bv_mag`` column (mag) if there is one.

    Returns
    -------
    numpy.ndarray or None
        B-V per star, mag, clipped to :data:`~starbench.scenes.BV_RANGE`, NaN kept; None
        when the table has no ``bv_mag`` column.
    """
    from starbench.scenes import BV_RANGE

    if "bv_mag" not in stars:
        return None
    bv = stars["bv_mag"].to_numpy(dtype=float)
    return np.where(np.isnan(bv), np.nan, np.clip(bv, *BV_RANGE))

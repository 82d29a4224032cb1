"""Per-star windows and their atlas: where each star's light can land, packed into one film.

Pure numpy, no Mitsuba. A star's window is the bounding box of its exact track over the
exposure, widened by the defocus disk radius, the detector-side Gaussian's largest offset
(5.8 sigma) and 2 px; no light of that star can land outside it, so cropping changes
nothing physical. The windows are packed side by side (shelves) into one atlas, the film
Mitsuba renders; the host then copies each window back to its place in the frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..renderers._field import camera_for
from ..tracks._exact_tracks import rotate_about, star_directions

__all__ = ["Atlas", "plan_atlas", "group_owners", "WINDOW_MARGIN_PX"]

#: extra room around a window (px): covers the chord error of the 65-point track outline
#: (< 1e-3 px for the paper's motions) with a wide margin
WINDOW_MARGIN_PX = 2.0
_OUTLINE_POINTS = 65


@dataclass(frozen=True, eq=False)
class Atlas:
    """Windows (frame px) and their places in the atlas (fine px = px x ``oversample``).

    Attributes
    ----------
    star : ndarray of int
        Index into the stars table of each window.
    j0, i0 : ndarray of int
        The window's first column / row in the frame.
    w, h : ndarray of int
        Its size, px.
    ax, ay : ndarray of int
        Its top-left corner in the atlas, fine px.
    width, height : int
        The atlas, fine px.
    oversample : int
        Fine px per px.
    """

    star: np.ndarray
    j0: np.ndarray
    i0: np.ndarray
    w: np.ndarray
    h: np.ndarray
    ax: np.ndarray
    ay: np.ndarray
    width: int
    height: int
    oversample: int

    @property
    def n(self) -> int:
        """The number of windows."""
        return int(self.star.shape[0])


def plan_atlas(scene, stars, *, reach_px: float, oversample: int, span_s: float) -> Atlas:
    """Windows of the stars whose light can reach the frame over [0, span_s], packed.

    Each window bounds the star's track over the span (65 points) grown by ``reach_px`` and
    a margin; the windows are shelf-packed into one film, tallest first.

    Parameters
    ----------
    scene : Scene
        The scene (camera, attitude, motion).
    stars : DataFrame
        Catalogue rows.
    reach_px : float
        The PSF's reach from the star's centre, px.
    oversample : int
        Fine px per px.
    span_s : float
        The time span, s.

    Returns
    -------
    Atlas
        The windows of the stars that touch the frame.
    """
    s = scene.sensor
    cam = camera_for(scene)
    v0, axis, wmag = star_directions(scene, stars)
    t = np.linspace(0.0, span_s, _OUTLINE_POINTS)
    vt = rotate_about(v0[:, None, :], axis, -wmag * t[None, :])
    ahead = np.all(vt[..., 2] > 1e-6, axis=1)
    x, y = cam.project(np.where(ahead[:, None, None], vt, np.array([0.0, 0.0, 1.0])))
    # a lens distortion images nothing beyond its range (NaN): such a star has no window
    ahead &= np.all(np.isfinite(x) & np.isfinite(y), axis=1)
    x = np.where(ahead[:, None], x, 0.0)
    y = np.where(ahead[:, None], y, 0.0)
    pad = reach_px + WINDOW_MARGIN_PX
    j0 = np.floor(x.min(axis=1) - pad).astype(np.int64)
    j1 = np.ceil(x.max(axis=1) + pad).astype(np.int64)
    i0 = np.floor(y.min(axis=1) - pad).astype(np.int64)
    i1 = np.ceil(y.max(axis=1) + pad).astype(np.int64)
    touches = ahead & (j1 >= 0) & (i1 >= 0) & (j0 < s.width_px) & (i0 < s.height_px)
    sel = np.flatnonzero(touches)
    w = (j1 - j0 + 1)[sel]
    h = (i1 - i0 + 1)[sel]
    # Shelf packing in fine px: tallest first, shelves as wide as the widest window or the
    # square root of the total area, whichever is larger.
    os_ = int(oversample)
    wf, hf = w * os_, h * os_
    order = np.argsort(-hf, kind="stable")
    shelf_w = int(max(wf.max(initial=1), math.ceil(math.sqrt(float((wf * hf).sum())) * 1.1)))
    ax = np.zeros(len(sel), np.int64)
    ay = np.zeros(len(sel), np.int64)
    cur_x = cur_y = shelf_h = 0
    for k in order:
        if cur_x + wf[k] > shelf_w:
            cur_y += shelf_h
            cur_x = shelf_h = 0
        ax[k], ay[k] = cur_x, cur_y
        cur_x += wf[k]
        shelf_h = max(shelf_h, int(hf[k]))
    height = max(1, cur_y + shelf_h)
    return Atlas(star=sel, j0=j0[sel], i0=i0[sel], w=w, h=h, ax=ax, ay=ay, width=shelf_w,
                 height=height, oversample=os_)


def group_owners(atlas: Atlas) -> np.ndarray:
    """Which window each sample group (one per atlas pixel, Mitsuba's film size) serves:
    contiguous runs, each window's run as long as its area (fine px) share of the atlas.

    Parameters
    ----------
    atlas : Atlas
        The packed windows.

    Returns
    -------
    owner : ndarray of int, shape (width * height,)
        The window of each group.
    groups : ndarray of int, shape (n,)
        Groups per window (>= 1).
    """
    n_groups = atlas.width * atlas.height
    area = (atlas.w * atlas.h).astype(float)
    g = np.floor(n_groups * area / area.sum()).astype(np.int64)
    g = np.maximum(g, 1)
    short = n_groups - int(g.sum())
    order = np.argsort(-area, kind="stable")
    i = 0
    while short != 0:  # hand out (or take back) the rounding remainder, largest first
        k = order[i % len(order)]
        if short > 0:
            g[k] += 1
            short -= 1
        elif g[k] > 1:
            g[k] -= 1
            short += 1
        i += 1
    return np.repeat(np.arange(atlas.n), g), g

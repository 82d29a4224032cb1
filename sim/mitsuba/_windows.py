"""Per-star windows and their atlas: where each star's light can land, packed into one film.

Pure numpy, no Mitsuba. A star's window is the bounding box of its exact track over the
exposure, widened by the defocus disk radius, 5 sigma of the detector-side Gaussian and 2 px;
no light of that star can land outside it, so cropping changes nothing physical. The windows
are packed side by side (shelves) into one atlas, the film Mitsuba renders; the host then
copies each window back to its place in the frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .._render import camera_for, rotate_about, star_directions

__all__ = ["Atlas", "plan_atlas", "star_frames", "WINDOW_MARGIN_PX", "GAUSS_REACH_SIGMA"]

#: extra room around a window (px): covers the chord error of the 65-point track outline
#: (< 1e-3 px for the paper's motions) with a wide margin
WINDOW_MARGIN_PX = 2.0
#: the detector-side Gaussian's reach: its mass beyond 5 sigma is < 6e-7 per axis
GAUSS_REACH_SIGMA = 5.0
_OUTLINE_POINTS = 65


@dataclass(frozen=True, eq=False)
class Atlas:
    """Windows (frame px) and their places in the atlas (fine px = px x ``oversample``).

    ``star``: index into the stars table of each window; ``j0, i0``: the window's first
    column / row in the frame; ``w, h``: its size (px); ``ax, ay``: its top-left corner in the
    atlas (fine px); ``width, height``: the atlas (fine px).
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
        return int(self.star.shape[0])


def star_frames(v0: np.ndarray) -> np.ndarray:
    """Rotations Q (n, 3, 3) with Q e_z = v0 (unit rows of ``v0``), shortest arc: the star's
    own frame, in which its light arrives along +z, to the sensor frame at t = 0."""
    v = v0 / np.linalg.norm(v0, axis=1, keepdims=True)
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(z, v)
    s = np.linalg.norm(axis, axis=1)
    c = v[:, 2]
    q = np.empty((len(v), 3, 3))
    for k in range(len(v)):
        if s[k] < 1e-15:
            q[k] = np.eye(3) if c[k] > 0 else np.diag([1.0, -1.0, -1.0])
            continue
        a = axis[k] / s[k]
        kx = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
        # Rodrigues: R = I + sin K + (1 - cos) K^2
        q[k] = np.eye(3) + s[k] * kx + (1.0 - c[k]) * (kx @ kx)
    return q


def plan_atlas(scene, stars, *, reach_px: float, oversample: int, span_s: float) -> Atlas:
    """Windows of the stars whose light can reach the frame over [0, span_s], packed."""
    s = scene.sensor
    cam = camera_for(scene)
    v0, axis, wmag = star_directions(scene, stars)
    t = np.linspace(0.0, span_s, _OUTLINE_POINTS)
    vt = rotate_about(v0[:, None, :], axis, -wmag * t[None, :])
    ahead = np.all(vt[..., 2] > 1e-6, axis=1)
    x, y = cam.project(np.where(ahead[:, None, None], vt, np.array([0.0, 0.0, 1.0])))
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
    contiguous runs, each window's run as long as its area (fine px) share of the atlas."""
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

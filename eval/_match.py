"""Matching detections to truth (KD-tree, one-to-one) and the paper's Table 3 error columns."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy.spatial import cKDTree

__all__ = ["MatchResult", "match_stars"]


@dataclass(frozen=True, eq=False)
class MatchResult:
    """Result of :func:`match_stars`.

    Attributes
    ----------
    table : pandas.DataFrame
        One row per truth star: ``truth_index``, ``detected_index`` (-1 when lost),
        ``found``, ``dx_px, dy_px`` (detected - truth), ``abs_sum_px`` (|dx| + |dy|, the paper's
        Table 3 / Fig. 10 "dx + dy"), ``dist_px``.
    n_found, n_lost, n_false : int
        Matched truth stars, unmatched truth stars, unmatched detections.
    rms_px : float
        RMS of the radial error over matched stars (NaN if none).
    mean_abs_sum_px : float
        Mean |dx| + |dy| over matched stars (NaN if none).
    false_indices : ndarray
        Indices (rows of ``detected_xy``) of the unmatched detections.
    """

    table: pd.DataFrame
    n_found: int
    n_lost: int
    n_false: int
    rms_px: float
    mean_abs_sum_px: float
    false_indices: np.ndarray


def _xy(a, name: str) -> np.ndarray:
    arr = np.asarray(a, dtype=float)
    if arr.size == 0:
        return np.zeros((0, 2))
    if arr.ndim != 2 or arr.shape[1] != 2:
        msg = f"{name} must have shape (n, 2) of (x, y) in px, got {arr.shape}"
        raise ValueError(msg)
    return arr


def _trail_pairs(t, d, radius_px, along_px, direction):
    """Candidate (truth, detection, normalised distance) within each truth star's trail box
    (:func:`match_stars`)."""
    a = np.maximum(np.nan_to_num(np.asarray(along_px, float).reshape(len(t)), nan=0.0),
                   radius_px)
    u = np.asarray(direction, float).reshape(len(t), 2)
    # candidates within the box's circumscribed radius, then the box
    reach = float(np.hypot(a.max(), radius_px))
    pairs = cKDTree(t).sparse_distance_matrix(cKDTree(d), reach, output_type="ndarray")
    ti, dj = pairs["i"], pairs["j"]
    ex = d[dj, 0] - t[ti, 0]
    ey = d[dj, 1] - t[ti, 1]
    along = ex * u[ti, 0] + ey * u[ti, 1]
    across = -ex * u[ti, 1] + ey * u[ti, 0]
    ok = (np.abs(along) <= a[ti]) & (np.abs(across) <= radius_px)
    cost = np.hypot(along / a[ti], across / radius_px)
    return ti[ok], dj[ok], cost[ok]


def match_stars(truth_xy, detected_xy, *, radius_px: float = 3.0, along_px=None,
                direction=None, rank=None) -> MatchResult:
    """Match detections to truth positions one-to-one within ``radius_px``, or, for trails,
    within a box along each truth star's trail.

    Candidate pairs within the radius (``cKDTree.sparse_distance_matrix``) are assigned
    greedily from the closest, so each truth star and each detection is used at most once.
    Detections with NaN coordinates (a failed centroid) count as false. With ``along_px`` and
    ``direction``, a pair is a candidate when the detection lies within ``radius_px`` across
    truth star i's trail and within ``max(radius_px, along_px[i])`` along it (``direction[i]``
    the unit vector along it), and pairs are assigned from the smallest normalised distance
    ``hypot(along / max(radius_px, along_px[i]), across / radius_px)``: a trail's detection
    moves along it by much more than across (the along-trail bound), and one on the trail's
    light is that star's, however far along it lies; a second detection of the trail still
    finds no star.

    Parameters
    ----------
    truth_xy : array_like, shape (n, 2)
        True positions (x, y) in px -- state which instant (exposure start for the paper's
        restored-image convention, mid-exposure for blurred trails).
    detected_xy : array_like, shape (m, 2)
    radius_px : float
        Matching radius in px (> 0).
    along_px : array_like, shape (n,), optional
        Per truth star, the half-length (px) of the box along its trail (0 for a compact star).
    direction : array_like, shape (n, 2), optional
        Per truth star, the unit vector (dx, dy) along its trail (with ``along_px``).
    rank : array_like of int, shape (n,), optional
        Pairs are assigned by increasing rank of their truth star first, then distance (the
        scorer ranks a blended star after the brighter star it is blended with).

    Returns
    -------
    MatchResult
    """
    if not (np.isfinite(radius_px) and radius_px > 0):
        msg = f"radius_px must be > 0 px, got {radius_px!r}"
        raise ValueError(msg)
    t = _xy(truth_xy, "truth_xy")
    d = _xy(detected_xy, "detected_xy")
    # a truth star without a position at this instant (its track leaves the camera's
    # distortion table) is never matched
    t_idx = np.flatnonzero(np.all(np.isfinite(t), axis=1))
    ok = np.all(np.isfinite(d), axis=1)
    d_idx = np.flatnonzero(ok)
    det_of = np.full(len(t), -1, dtype=int)
    if (along_px is None) != (direction is None):
        msg = "along_px and direction must be given together (px, unit vectors)"
        raise ValueError(msg)
    if len(t_idx) and len(d_idx):
        if along_px is None:
            pairs = cKDTree(t[t_idx]).sparse_distance_matrix(cKDTree(d[d_idx]), radius_px,
                                                             output_type="ndarray")
            ti, dj, cost = pairs["i"], pairs["j"], pairs["v"]
        else:
            ti, dj, cost = _trail_pairs(t[t_idx], d[d_idx], radius_px,
                                        np.broadcast_to(along_px, len(t))[t_idx],
                                        np.asarray(direction).reshape(len(t), 2)[t_idx])
        ti = t_idx[ti]
        if rank is None:
            order = np.argsort(cost, kind="stable")
        else:
            order = np.lexsort((cost, np.asarray(rank).reshape(len(t))[ti]))
        used_t = np.zeros(len(t), bool)
        used_d = np.zeros(len(d_idx), bool)
        for i, j in zip(ti[order], dj[order], strict=True):
            if not (used_t[i] or used_d[j]):
                used_t[i] = used_d[j] = True
                det_of[i] = d_idx[j]
    found = det_of >= 0
    dx = np.full(len(t), np.nan)
    dy = np.full(len(t), np.nan)
    dx[found] = d[det_of[found], 0] - t[found, 0]
    dy[found] = d[det_of[found], 1] - t[found, 1]
    table = pd.DataFrame({
        "truth_index": np.arange(len(t)), "detected_index": det_of, "found": found,
        "dx_px": dx, "dy_px": dy, "abs_sum_px": np.abs(dx) + np.abs(dy),
        "dist_px": np.hypot(dx, dy),
    })
    matched = np.zeros(len(d), bool)
    matched[det_of[found]] = True
    n_found = int(found.sum())
    rms = float(np.sqrt(np.mean(table["dist_px"][found] ** 2))) if n_found else float("nan")
    mean_abs = float(table["abs_sum_px"][found].mean()) if n_found else float("nan")
    return MatchResult(table=table, n_found=n_found, n_lost=int(len(t) - n_found),
                       n_false=int(len(d) - matched.sum()), rms_px=rms, mean_abs_sum_px=mean_abs,
                       false_indices=np.flatnonzero(~matched))

"""Star identification from detections alone: lost-in-space and tracking, then the attitude.

Lost in space (:func:`identify` without a prior) is 4-star geometric hashing as described by
Brown & Stubis ("TETRA: Star Identification with Hash Tables", 34th AIAA/USU SmallSat
Conference, 2017), written here from that description:

1. the brightest ``pattern_detections`` detections are turned into sensor-frame directions with
   the nominal focal length (and the pixel aspect ratio, pixel height / pixel width);
2. every 4-subset whose separations fit a database level becomes a query; its five sorted-edge
   ratios do not depend on the focal length, so an uncertain field of view costs nothing;
3. the 2^5 ratio bins around each query are looked up in the
   :class:`~starbench.catalog.PatternDB`; a candidate must agree in every ratio to
   ``ratio_tol`` and in scale to the stated field-of-view error;
4. each candidate's four stars, in the database's canonical order, give an attitude by Wahba's
   problem (both parities, for mirrored images) after rescaling the focal length by the ratio
   of the largest separations; candidates fitting to ``pattern_tol_px`` go on;
5. **verification**: with a candidate attitude the catalogue stars are projected into the frame
   and the other detections are matched within ``match_radius_px``. Were the attitude wrong,
   each detection would fall within the radius of some projected star with probability
   ``p = n_projected pi r^2 / (W H)``, so ``k`` or more matches out of ``m`` happen with the
   binomial tail ``P(X >= k; m, p)``; times the number of candidates tested (Bonferroni) this
   is the stated false-match probability, and a candidate is accepted only when it is below
   ``false_match_probability`` (default 1e-6 per frame);
6. the attitude is refined from all matched stars (weighted Wahba, and the focal length by
   least squares when the field of view was uncertain), matching again with the refined one.

With error ellipses (``cov_px``: each detection's position covariance, e.g. the trail
fit's, ~0.1 px across a trail and several px along it) a detection matches a star inside its
own gate, the ellipse of :func:`match_gates`, in place of the ``match_radius_px`` circle; the
verification charges each detection its own gate's area (``p_i = n_projected a_i / (W H)``,
the Poisson-binomial tail :func:`poisson_binomial_sf`); a pattern's attitude is refined from
its four stars' covariances before it is verified; when no pattern verifies, the patterns
are tried once more with every ratio bin within ``ratio_tol`` and all 24 star orders
(:func:`_lost_in_space`); the verified attitude is polished (:func:`_polish`) and the
attitude solved from the identified stars within :data:`ATTITUDE_RADIUS_PX`.

Tracking (``prior=`` a previous attitude, the angular rate and the time step) predicts the
attitude ``A(t + dt) = R(-omega dt) A(t)`` (the sensor-frame rate convention of
:func:`starbench.scenes.attitude_at`), matches detections to the projected catalogue within
``track_window_px`` and verifies the result with the same binomial test; when it fails,
:func:`identify` falls back to lost in space.

Coordinates: pixel (x, y) as everywhere in starbench, principal point ((W-1)/2, (H-1)/2); the
returned matrix maps ICRS unit vectors to the sensor frame (``b = A r``).
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import time
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np

from ..attitude._wahba import AttitudeSolution, solve_attitude
from ..centroids._psffit import fit_gaussian_batch, gaussian_fisher
from ..detection._quickdetect import (
    as_table,
    background_mesh_numpy,
    despike,
    detect_static,
    median,
    nanmedian,
    saturation_from_histogram,
)

__all__ = ["Identification", "TrackingPrior", "identify", "attitude_crlb",
           "FALSE_MATCH_PROBABILITY"]

#: accept a match only when the chance that a wrong attitude explains as many matched
#: detections is below this (per frame, Bonferroni over the candidates tested)
FALSE_MATCH_PROBABILITY = 1e-6
PATTERN_DETECTIONS = 20
VERIFY_DETECTIONS = 60
MATCH_RADIUS_PX = 3.0
PATTERN_TOL_PX = 4.0
MAX_VERIFY = 64
TRACK_WINDOW_PX = 12.0
#: error-ellipse match gates (:func:`match_gates`): this many sigmas of the covariance
#: widened by GATE_COV_SCALE, with GATE_FLOOR_PX (px) added in quadrature
GATE_SIGMAS = 3.0
GATE_COV_SCALE = 1.5
GATE_FLOOR_PX = 0.3
#: a verified attitude from error ellipses is polished with the gates this much wider
#: (:func:`_polish`)
POLISH_WIDEN = 3.0
#: Gauss-Newton steps of the covariance-weighted attitude (from Wahba's or a pattern's)
COV_GN_STEPS = 3
#: the wide pattern pass looks a quad up within this many sigmas of its ratios
WIDE_RATIO_SIGMAS = 3.0
#: with error ellipses the attitude is solved from the identified stars within this of their
#: catalogue positions (px): the trail fit's faint trails err along the track beyond their
#: stated covariance (at 20 deg/s, SNR < 8: median |error| / sigma 1.1-1.4, against 0.67
#: for a normal), and with them in the attitude RMS over its bound rose from 0.94 to 1.22
#: at 10 deg/s about x (50 frames)
ATTITUDE_RADIUS_PX = 3.0
#: catalogue neighbours closer than this (px) blend with a star (PSF sigma 1 px: ~4 sigma)
BLEND_PX = 4.0
#: a refitted centroid more than this from the detection's is a failed fit (px)
MAX_REFIT_SHIFT_PX = 1.5
#: attitude outlier rejection, in each star's own centroid sigma
REJECT_SIGMA = 5.0
MIN_IDENTIFIED = 5


@dataclass(frozen=True)
class TrackingPrior:
    """A previous attitude and the motion since, for tracking identification.

    Attributes
    ----------
    matrix : ndarray (3, 3)
        The previous attitude ``A`` (``b = A r``: reference to sensor frame).
    omega_rad_s : array_like (3,)
        Angular rate (rad/s, sensor frame).
    dt_s : float
        Time since that attitude (s).
    """

    matrix: np.ndarray
    omega_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    dt_s: float = 0.0

    def predicted(self) -> np.ndarray:
        """The attitude now: the previous one turned by the sensor's rotation over ``dt_s``.

        Returns
        -------
        ndarray, shape (3, 3)
            ``R(-omega dt) A``: a fixed reference vector seen from a sensor turning at omega
            turns by -omega dt in the sensor frame.
        """
        from scipy.spatial.transform import Rotation

        w = np.asarray(self.omega_rad_s, dtype=float).reshape(3)
        return Rotation.from_rotvec(-w * float(self.dt_s)).as_matrix() @ np.asarray(
            self.matrix, dtype=float)


@dataclass(frozen=True, eq=False)
class Identification:
    """Result of :func:`identify`.

    Attributes
    ----------
    status : {'solved', 'no_match'}
    mode : {'lost_in_space', 'tracking', 'none'}
        How the solution was found.
    matrix : ndarray (3, 3) or None
        Sensor-from-ICRS attitude (``b = A r``), of the un-mirrored sky when ``parity`` is -1.
    parity : int
        +1, or -1 when the image is mirrored (x flipped).
    focal_length_px : float
        The focal length used (refined when the field of view was uncertain).
    detection_index, star_index : ndarray (k,)
        Identified detections (rows of the input) and their database stars.
    tyc_id : ndarray (k,) of str
    residual_arcsec : ndarray (k,)
        Angle between each identified detection and its star after the fit.
    rms_residual_arcsec : float
    false_match_probability : float
        The verification's bound on the chance the match is wrong (see the module notes).
    n_candidates : int
        Candidate patterns that reached the attitude check.
    used : ndarray (k,) of bool
        Identified stars the attitude was solved from: not blended with a neighbour
        (:func:`blended`) and not rejected as outliers (:func:`robust_solve`).
    blended : ndarray (k,) of bool
        Identified stars with a close, similarly bright catalogue neighbour.
    solve_ms : float
    attitude : AttitudeSolution or None
    """

    status: str
    mode: str
    matrix: np.ndarray | None
    parity: int
    focal_length_px: float
    detection_index: np.ndarray
    star_index: np.ndarray
    tyc_id: np.ndarray
    residual_arcsec: np.ndarray
    rms_residual_arcsec: float
    false_match_probability: float
    n_candidates: int
    solve_ms: float
    attitude: AttitudeSolution | None = None
    info: dict = field(default_factory=dict)
    used: np.ndarray | None = None  # identified stars that entered the attitude
    blended: np.ndarray | None = None  # identified stars with a close catalogue neighbour

    @property
    def n_identified(self) -> int:
        """The number of identified detections."""
        return int(self.detection_index.size)


@lru_cache(maxsize=8)
def index_combos(n: int) -> np.ndarray:
    """Every 4-subset of range(n) (the n brightest detections' indices), in lexicographic
    order (memoised).

    Parameters
    ----------
    n : int
        Detections the patterns are drawn from.

    Returns
    -------
    ndarray of int64, shape (C(n, 4), 4)
        Detection indices, each row ascending.
    """
    return np.array(list(itertools.combinations(range(n), 4)), dtype=np.int64).reshape(-1, 4)


_EDGE_PAIRS = np.array([(0, 1), (0, 2), (0, 3), (1, 2), (1, 3), (2, 3)])
#: the 24 orders of four stars (the identity first)
_PERMS = np.array(sorted(itertools.permutations(range(4))), dtype=np.int64)


def _body(x, y, cx, cy, f_px, aspect, parity):
    """Pixel positions -> unit sensor-frame vectors (pixel height / width = aspect)."""
    v = np.stack([parity * (np.asarray(x, float) - cx), (np.asarray(y, float) - cy) * aspect,
                  np.broadcast_to(np.asarray(f_px, float), np.shape(x))], axis=-1)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _project(v, cx, cy, f_px, aspect, parity):
    """Sensor-frame vectors -> pixel (x, y); behind the sensor gives NaN."""
    z = v[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = np.where(z > 0, 1.0 / z, np.nan)
    return cx + parity * f_px * v[..., 0] * inv, cy + f_px * v[..., 1] * inv / aspect


def _batch_wahba(b, r):
    """Proper rotations A (n, 3, 3) minimising sum |b_i - A r_i|^2 for (n, k, 3) sets."""
    bm = np.einsum("nki,nkj->nij", b, r)
    u, _, vt = np.linalg.svd(bm)
    d = np.sign(np.linalg.det(u) * np.linalg.det(vt))
    u = u.copy()
    u[:, :, 2] *= d[:, None]
    return u @ vt


def binomial_sf(k: int, m: int, p: float) -> float:
    """P(X >= k) for X ~ Binomial(m, p): the sum of the tail's terms
    ``C(m, i) p^i (1 - p)^(m - i)``, i = k..m, each from log-gamma (no scipy on the solve
    path: scipy.special costs a process 0.2 s of import; m is at most a few hundred
    detections). Positive terms only, so the tiny tails the verification meets (1e-100)
    keep their relative precision.

    Parameters
    ----------
    k : int
        Successes at least.
    m : int
        Trials.
    p : float
        Success probability per trial.

    Returns
    -------
    float
        The tail probability, in [0, 1].
    """
    k, m = int(k), int(m)
    if k <= 0:
        return 1.0
    if k > m or p <= 0.0:
        return 0.0
    if p >= 1.0:
        return 1.0
    lp, lq = math.log(p), math.log1p(-p)
    lg_m = math.lgamma(m + 1)
    logs = [lg_m - math.lgamma(i + 1) - math.lgamma(m - i + 1) + i * lp + (m - i) * lq
            for i in range(k, m + 1)]
    top = max(logs)
    return min(1.0, math.exp(top) * math.fsum(math.exp(v - top) for v in logs))


class _Frame:
    """Detections of one frame and the camera model, prepared once per call.

    With ``cov_px`` each detection's match gate is its error ellipse (:func:`match_gates`):
    ``gate_inv`` (n, 2, 2), ``gate_area_px2`` (n,), ``gate_reach_px`` (the longest semi-axis);
    without, the gates are the circles of the ``radius_px`` each call names."""

    def __init__(self, xy, flux, width_px, height_px, f_px, aspect, cov_px=None,
                 gate_sigmas=GATE_SIGMAS, cov_scale=GATE_COV_SCALE,
                 floor_px=GATE_FLOOR_PX):
        self.xy = xy
        self.order = np.argsort(-np.where(np.isnan(flux), -np.inf, flux), kind="stable")
        self.w, self.h = int(width_px), int(height_px)
        self.cx, self.cy = (self.w - 1) / 2.0, (self.h - 1) / 2.0
        self.f = float(f_px)
        self.aspect = float(aspect)
        self.gate_inv = None
        if cov_px is not None:
            self.gate_inv, self.gate_area_px2, semi = match_gates(
                cov_px, gate_sigmas=gate_sigmas, cov_scale=cov_scale, floor_px=floor_px)
            self.gate_reach_px = float(np.max(semi)) if semi.size else 0.0
            # the widened covariance the gates are gate_sigmas of: the attitude's weights
            # and its outlier test (in the pinhole plane u = parity (x - cx), v = aspect
            # (y - cy): the aspect scales y)
            c = np.linalg.inv(self.gate_inv) / float(gate_sigmas) ** 2
            c[:, 1, :] *= self.aspect
            c[:, :, 1] *= self.aspect
            self.plane_cov = c

    def body(self, f_px, parity, idx=None):
        xy = self.xy if idx is None else self.xy[idx]
        return _body(xy[:, 0], xy[:, 1], self.cx, self.cy, f_px, self.aspect, parity)

    def half_diag_rad(self, f_px):
        return math.atan(math.hypot(self.w / 2.0, self.h * self.aspect / 2.0) / f_px)


def _match(fr: _Frame, db, matrix, f_px, parity, radius_px, det_idx, gated=True,
           widen=1.0):
    """Project the catalogue with ``matrix`` and match detections ``det_idx`` to it: within
    ``radius_px``, or, when the frame has error ellipses and ``gated``, within each
    detection's gate (:func:`match_gates`; the nearest star in its Mahalanobis metric).

    Returns (matched detection rows, their star indices, residual (px, or gate units with
    ellipses), n projected). ``widen`` scales the ellipses."""
    ell = gated and fr.gate_inv is not None
    bore = matrix[2]  # boresight in ICRS
    reach = fr.half_diag_rad(f_px) + (widen * fr.gate_reach_px if ell else radius_px) / f_px
    # brute force over the catalogue (a matrix-vector product of ~15k stars: faster than a
    # KD-tree query, and no scipy.spatial import on the solve path)
    near = np.flatnonzero(db.star_xyz @ bore >= math.cos(min(reach, math.pi)))
    if near.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), 0
    v = db.star_xyz[near] @ matrix.T
    px, py = _project(v, fr.cx, fr.cy, f_px, fr.aspect, parity)
    inside = np.isfinite(px) & (px >= -0.5) & (px <= fr.w - 0.5) & (py >= -0.5) & (
        py <= fr.h - 0.5)
    near, px, py = near[inside], px[inside], py[inside]
    if near.size == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), 0
    q = fr.xy[det_idx]
    ex = q[:, 0, None] - px[None, :]
    ey = q[:, 1, None] - py[None, :]
    if ell:  # e^T G^-1 e, G the gate (1 on its edge)
        g = fr.gate_inv[det_idx]
        d2 = (g[:, 0, 0, None] * ex * ex + 2.0 * g[:, 0, 1, None] * ex * ey
              + g[:, 1, 1, None] * ey * ey)
        lim = float(widen)  # the gates scaled by widen
    else:
        d2 = ex * ex + ey * ey
        lim = radius_px
    j = np.argmin(d2, axis=1) if d2.size else np.zeros(0, np.int64)
    d = np.sqrt(d2[np.arange(q.shape[0]), j]) if d2.size else np.zeros(0)
    ok = d <= lim
    rows, stars, dist = det_idx[ok], near[j[ok]], d[ok]
    # one detection per star: keep the closest
    order = np.lexsort((dist, stars))
    first = np.ones(order.size, bool)
    first[1:] = stars[order][1:] != stars[order][:-1]
    keep = order[first]
    return rows[keep], stars[keep], dist[keep], int(near.size)


def _false_prob(n_matched_extra, n_tested, n_projected, radius_px, fr: _Frame, n_hyp,
                tested=None):
    """Bonferroni over ``n_hyp`` of the chance that a wrong attitude matches
    ``n_matched_extra`` or more of the ``n_tested`` detections (module notes): each falls in
    a circle of ``radius_px`` around one of ``n_projected`` stars with ``p = n pi r^2 / (W
    H)``; with error ellipses (``tested``: the detections' rows), in its own gate with
    ``p_i = n a_i / (W H)`` (:func:`poisson_binomial_sf`)."""
    area = float(fr.w * fr.h)
    if fr.gate_inv is not None and tested is not None:
        p = np.minimum(1.0, n_projected * fr.gate_area_px2[np.asarray(tested)] / area)
        return min(1.0, n_hyp * poisson_binomial_sf(n_matched_extra, p))
    p = min(1.0, n_projected * math.pi * radius_px**2 / area)
    return min(1.0, n_hyp * binomial_sf(n_matched_extra, n_tested, p))


def poisson_binomial_sf(k: int, p) -> float:
    """P(X >= k) for X the number of successes of independent trials of probabilities ``p``
    (the Poisson-binomial distribution), by the exact recursion over the trials:
    ``P_j(i) = P_{j-1}(i) (1 - p_j) + P_{j-1}(i - 1) p_j`` (sums of positive terms only, so a
    tail of 1e-100 keeps its relative precision).

    Parameters
    ----------
    k : int
        Successes at least.
    p : array_like (m,)
        Each trial's success probability, in [0, 1].

    Returns
    -------
    float
        The tail probability, in [0, 1].
    """
    p = np.clip(np.asarray(p, dtype=float).reshape(-1), 0.0, 1.0)
    k = int(k)
    if k <= 0:
        return 1.0
    if k > p.size:
        return 0.0
    dist = np.zeros(p.size + 1)
    dist[0] = 1.0
    for j, pj in enumerate(p.tolist(), start=1):
        dist[1:j + 1] = dist[1:j + 1] * (1.0 - pj) + dist[:j] * pj
        dist[0] *= 1.0 - pj
    return float(min(1.0, math.fsum(dist[k:].tolist())))


def match_gates(cov_px, *, gate_sigmas: float = GATE_SIGMAS,
                cov_scale: float = GATE_COV_SCALE, floor_px: float = GATE_FLOOR_PX):
    """Match gates from the detections' position covariances: the ellipse
    ``e^T G^-1 e <= 1`` with ``G = gate_sigmas^2 (cov_scale^2 C + floor_px^2 I)``.

    A trail's fitted position is known to ~0.1 px across the trail and to several px along it
    (its ends alone fix it there), so a circle either rejects the true star along the trail
    or takes in a large area across it; the ellipse does neither, and its area (which is
    what the verification's false-match test charges, :func:`_false_prob`) follows each
    detection's own accuracy. ``cov_scale`` widens the stated covariance (the trail fit's is
    its Cramér-Rao covariance; its errors at SNR < 15 run ~1.5 x wider, with heavier tails),
    ``floor_px`` adds what the covariance leaves out (the catalogue's and the pattern
    attitude's errors).

    Parameters
    ----------
    cov_px : array_like (n, 2, 2)
        Position covariances (px^2); a non-finite or non-positive one is taken as the
        isotropic ``floor_px`` alone widened to :data:`MATCH_RADIUS_PX`.
    gate_sigmas, cov_scale, floor_px : float
        As above (dimensionless, dimensionless, px).

    Returns
    -------
    gate_inv : ndarray (n, 2, 2)
        ``G^-1`` (px^-2).
    area_px2 : ndarray (n,)
        The gates' areas, ``pi sqrt(det G)`` (px^2).
    semi_px : ndarray (n,)
        Their longest semi-axes (px).
    """
    c = np.asarray(cov_px, dtype=float).reshape(-1, 2, 2)
    c = 0.5 * (c + np.swapaxes(c, 1, 2))
    det = c[:, 0, 0] * c[:, 1, 1] - c[:, 0, 1] ** 2
    bad = ~(np.all(np.isfinite(c), axis=(1, 2)) & (c[:, 0, 0] > 0) & (det > 0))
    fallback = (MATCH_RADIUS_PX / float(gate_sigmas)) ** 2 - float(floor_px) ** 2
    c[bad] = np.eye(2) * max(fallback, 0.0) / float(cov_scale) ** 2
    g = float(gate_sigmas) ** 2 * (float(cov_scale) ** 2 * c + float(floor_px) ** 2 * np.eye(2))
    det = g[:, 0, 0] * g[:, 1, 1] - g[:, 0, 1] ** 2
    inv = np.empty_like(g)
    inv[:, 0, 0] = g[:, 1, 1] / det
    inv[:, 1, 1] = g[:, 0, 0] / det
    inv[:, 0, 1] = inv[:, 1, 0] = -g[:, 0, 1] / det
    half_tr = 0.5 * (g[:, 0, 0] + g[:, 1, 1])
    lam = half_tr + np.sqrt(np.maximum(half_tr ** 2 - det, 0.0))
    return inv, math.pi * np.sqrt(det), np.sqrt(lam)


def _refine(fr: _Frame, db, matrix, f_px, parity, radius_px, det_idx, fit_focal, weights_fn):
    """Re-match all detections, weighted Wahba (and focal length); two passes."""
    rows = stars = dist = None
    sol = None
    # with error ellipses one pass: identify polishes the attitude after (_polish)
    for _ in range(1 if fr.gate_inv is not None else 2):
        rows, stars, dist, nproj = _match(fr, db, matrix, f_px, parity, radius_px, det_idx)
        if rows.size < 3:
            break
        if fit_focal:
            f_px = _fit_focal(fr, db, matrix, f_px, parity, rows, stars)
        b = fr.body(f_px, parity, rows)
        w = weights_fn(rows)
        try:
            if fr.gate_inv is not None:
                sol, _ = cov_solve(fr, rows, db.star_xyz[stars], f_px, parity,
                                   np.ones(rows.size, bool), start=matrix)
            else:
                sol = solve_attitude(b, db.star_xyz[stars], weights=w)
        except (ValueError, np.linalg.LinAlgError):
            break
        matrix = sol.matrix
    return matrix, f_px, sol


def _solution(body, ref, matrix, weights) -> AttitudeSolution:
    """An :class:`AttitudeSolution` of ``matrix`` with its Wahba loss and weighted RMS
    residual over the stars (``weights`` normalised to sum 1; equal when None)."""
    b = body / np.linalg.norm(body, axis=1, keepdims=True)
    w = np.full(len(b), 1.0 / len(b)) if weights is None else np.asarray(weights, float)
    w = w / w.sum()
    pred = ref @ matrix.T
    chord2 = np.sum((b - pred) ** 2, axis=1)
    ang = 2.0 * np.arcsin(np.minimum(0.5 * np.sqrt(chord2), 1.0))  # unit vectors' angle
    loss = 0.5 * float(np.sum(w * chord2))
    return AttitudeSolution(matrix=matrix, loss=loss, rms_residual_arcsec=float(
        np.sqrt(np.sum(w * ang ** 2))) * 180.0 / math.pi * 3600.0, n_stars=len(b))


def _polish(fr: _Frame, db, matrix, f_px, parity, info) -> np.ndarray:
    """A verified attitude from error-ellipse detections, polished: every detection matched
    within :data:`POLISH_WIDEN` x its gate, :func:`cov_solve` (outliers out), then matched
    within its gate and solved again; kept when it matches more detections than the
    attitude it started from. A pattern of trails all displaced along their common direction
    (the fit's tails) verifies with its attitude shifted along it, its precise stars then
    just outside their narrow gates; the wider gates let them pull the attitude back. The
    identification's false-match probability is the verification's, of the pattern it
    started from."""
    det_idx = np.arange(len(fr.xy))
    n0 = _match(fr, db, matrix, f_px, parity, 0.0, det_idx)[0].size
    a = matrix
    try:
        for widen in (POLISH_WIDEN, 1.0):
            rows, stars, _, _ = _match(fr, db, a, f_px, parity, 0.0, det_idx, widen=widen)
            if rows.size < 3:
                return matrix
            a = cov_solve(fr, rows, db.star_xyz[stars], f_px, parity,
                          np.ones(rows.size, bool), start=a)[0].matrix
    except (ValueError, np.linalg.LinAlgError):
        return matrix
    n1 = _match(fr, db, a, f_px, parity, 0.0, det_idx)[0].size
    info["polish_matches"] = [int(n0), int(n1)]
    return a if n1 > n0 else matrix


def _plane(fr: _Frame, rows, parity):
    """Detections ``rows`` in the pinhole plane (u = parity (x - cx), v = aspect (y - cy),
    px) with their widened covariances there."""
    xy = fr.xy[rows]
    uv = np.column_stack([parity * (xy[:, 0] - fr.cx), fr.aspect * (xy[:, 1] - fr.cy)])
    c = fr.plane_cov[rows].copy()
    c[:, 0, 1] *= parity
    c[:, 1, 0] *= parity
    return uv, c


def _cov_gn(matrix, uv, cinv, ref, f_px, steps: int = COV_GN_STEPS) -> np.ndarray:
    """Gauss-Newton on ``sum r_i^T C_i^-1 r_i`` over the small rotation (the model of
    :func:`~starbench.processing.refine_attitude_cov`, written out here for the pinhole plane
    of principal point 0 without its scipy rotations: it runs for every pattern candidate).
    A rotation phi turns a star's direction b to ``b + b x phi``; ``d p / d phi = (d p /
    d b) [b]_x``; the update is ``A <- R(-phi) A`` (Rodrigues)."""
    a = np.asarray(matrix, float)
    f = float(f_px)
    for _ in range(int(steps)):
        b = ref @ a.T
        bx, by, bz = b[:, 0], b[:, 1], b[:, 2]
        r = uv - f * b[:, :2] / bz[:, None]
        # [b]_x rows: (0, -bz, by), (bz, 0, -bx), (-by, bx, 0)
        s0 = np.stack([np.zeros_like(bz), -bz, by], -1)
        s1 = np.stack([bz, np.zeros_like(bz), -bx], -1)
        s2 = np.stack([-by, bx, np.zeros_like(bz)], -1)
        j0 = (f / bz)[:, None] * s0 - (f * bx / bz ** 2)[:, None] * s2
        j1 = (f / bz)[:, None] * s1 - (f * by / bz ** 2)[:, None] * s2
        # J^T C^-1 with J = [j0; j1] (n, 2, 3)
        t0 = cinv[:, 0, 0, None] * j0 + cinv[:, 0, 1, None] * j1
        t1 = cinv[:, 1, 0, None] * j0 + cinv[:, 1, 1, None] * j1
        h = t0.T @ j0 + t1.T @ j1
        g = t0.T @ r[:, 0] + t1.T @ r[:, 1]
        phi = np.linalg.solve(h, g)
        th = math.sqrt(float(phi @ phi))
        if th < 1e-12:
            break
        k = -phi / th
        kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
        a = (np.eye(3) + math.sin(th) * kx + (1.0 - math.cos(th)) * (kx @ kx)) @ a
    return a


def _cov_refine(fr: _Frame, rows, ref, matrix, f_px, parity) -> np.ndarray:
    """``matrix`` refined by the detections ``rows``' full widened covariances (no outlier
    test: :func:`cov_solve` for that)."""
    uv, c = _plane(fr, rows, parity)
    return _cov_gn(matrix, uv, np.linalg.inv(c), ref, f_px)


def cov_solve(fr: _Frame, rows, ref, f_px, parity, used, *, start=None,
              reject_sigma: float = REJECT_SIGMA, max_passes: int = 12):
    """The attitude from detections with error ellipses: weighted Wahba as the start, then
    the maximum-likelihood refinement with each star's full widened covariance
    (``fr.plane_cov``; :func:`~starbench.processing.refine_attitude_cov`), with
    :func:`robust_solve`'s outlier rule on the Mahalanobis residuals
    ``sqrt(r^T C^-1 r)``: a star long along its trail is not rejected for an error along it
    that its covariance allows, nor kept for one across it that it does not.

    Parameters
    ----------
    fr : _Frame
        The frame, with error ellipses.
    rows : ndarray of int (n,)
        The detections' rows.
    ref : ndarray (n, 3)
        Their catalogue unit vectors.
    f_px : float
        Focal length, px.
    parity : {1, -1}
    used : ndarray of bool (n,)
        The stars solved with at first.
    start : ndarray (3, 3), optional
        The attitude to start from (one that matched these stars); default Wahba's.
    reject_sigma : float
        Rejection threshold (Mahalanobis, in each star's own widened sigma).
    max_passes : int
        Solve-and-reject passes at most.

    Returns
    -------
    solution : AttitudeSolution
    used : ndarray of bool (n,)
    """
    rows = np.asarray(rows)
    used = np.asarray(used, bool).copy()
    n_min = int(math.ceil(0.5 * used.sum()))
    uv, c = _plane(fr, rows, parity)
    cinv = np.linalg.inv(c)
    body = fr.body(f_px, parity, rows)
    w_iso = 2.0 / (c[:, 0, 0] + c[:, 1, 1])
    matrix = (solve_attitude(body[used], ref[used], weights=w_iso[used]).matrix
              if start is None else np.asarray(start, float))
    for _ in range(max_passes):
        matrix = _cov_gn(matrix, uv[used], cinv[used], ref[used], f_px)
        v = ref @ matrix.T
        with np.errstate(divide="ignore", invalid="ignore"):
            r = uv - f_px * v[:, :2] / v[:, 2:3]
        z = np.sqrt(np.maximum(np.einsum("ni,nij,nj->n", r, cinv, r), 0.0))
        z = np.where(np.isfinite(z), z, np.inf)
        zmax = float(np.max(z[used]))
        if zmax <= reject_sigma:
            break
        new = used & (z <= max(reject_sigma, 0.5 * zmax))
        if new.sum() < max(3, n_min):
            break
        used = new
    return _solution(body[used], ref[used], matrix, w_iso[used]), used


def _fit_focal(fr, db, matrix, f_px, parity, rows, stars):
    """Least-squares focal length from matched stars: x_i - c = f u_i with u = X/Z, Y/Z."""
    v = db.star_xyz[stars] @ matrix.T
    u = np.concatenate([parity * v[:, 0] / v[:, 2], v[:, 1] / v[:, 2]])
    m = np.concatenate([fr.xy[rows, 0] - fr.cx, (fr.xy[rows, 1] - fr.cy) * fr.aspect])
    den = float(u @ u)
    return float(u @ m / den) if den > 0 else f_px


def _lost_in_space(fr, db, *, n_pattern, info, **kw):
    """Patterns from the brightest 8, then 12, ... ``n_pattern`` detections (each pass only
    the 4-subsets holding a detection the previous pass did not use)."""
    prev = 0
    n_all = min(int(n_pattern), len(fr.xy))
    schedule = [n for n in range(8, n_all, 4)] + [n_all]
    for n in schedule:
        if n < 4 or n <= prev:
            continue
        combos = index_combos(n)
        combos = combos[combos.max(axis=1) >= prev]
        res = _lis_pass(fr, db, combos, info=info, **kw)
        info["pattern_detections_used"] = n
        if res is not None:
            return res
        prev = n
    from starbench.catalog import RATIO_BIN

    if fr.gate_inv is not None and kw["ratio_tol"] > 0.5 * RATIO_BIN and prev >= 4:
        # error ellipses (trails): the patterns once more, every ratio bin within ratio_tol
        # of the query's looked up (3^5 in place of 2^5 bins; a faint trail's ends shift an
        # edge ratio by up to ~0.01) and the four stars' correspondence by the best of their
        # 24 orders when the canonical one does not fit (the canonical order swaps stars
        # at near ties)
        info["wide_pass"] = True
        return _lis_pass(fr, db, index_combos(prev), info=info, wide=True, **kw)
    return None


def _ratio_tol(fr: _Frame, quads, edges, ratio_tol: float) -> np.ndarray:
    """Per quad, :data:`WIDE_RATIO_SIGMAS` x the largest standard deviation of its five
    edge ratios (``e_k / e_max``: ``var = (var e_k + r_k^2 var e_max) / e_max^2``, each
    edge's length variance ``n^T (C_i + C_j) n`` along it from the widened covariances),
    at most ``ratio_tol``."""
    uv = np.column_stack([fr.xy[:, 0] - fr.cx, fr.aspect * (fr.xy[:, 1] - fr.cy)])
    a, b = quads[:, _EDGE_PAIRS[:, 0]], quads[:, _EDGE_PAIRS[:, 1]]  # (q, 6)
    d = uv[b] - uv[a]
    length = np.maximum(np.hypot(d[..., 0], d[..., 1]), 1e-9)
    nv = d / length[..., None]
    c = fr.plane_cov[a] + fr.plane_cov[b]  # (q, 6, 2, 2)
    var = np.einsum("qei,qeij,qej->qe", nv, c, nv)
    order = np.argsort(edges, axis=1)
    length = np.take_along_axis(length, order, axis=1)
    var = np.take_along_axis(var, order, axis=1)
    r = length[:, :5] / length[:, 5:6]
    sd = np.sqrt(var[:, :5] + r ** 2 * var[:, 5:6]) / length[:, 5:6]
    return np.minimum(WIDE_RATIO_SIGMAS * np.max(sd, axis=1), float(ratio_tol))


def _lis_pass(fr, db, combos, *, fov_err, ratio_tol, pattern_tol_px, n_verify,
              radius_px, p_false, max_verify, parities, fit_focal, weights_fn, info,
              wide=False):
    from starbench.catalog import RATIO_BIN, canonical_order, key_of_bins

    n = int(combos.max()) + 1
    top = fr.order[:n]
    v = fr.body(fr.f, 1, top)
    ang = np.arccos(np.clip(v @ v.T, -1.0, 1.0))
    quads = top[combos]
    edges = ang[combos[:, _EDGE_PAIRS[:, 0]], combos[:, _EDGE_PAIRS[:, 1]]]
    srt = np.sort(edges, axis=1)
    largest = srt[:, 5]
    sizes = np.radians(db.level_size_deg)
    seps = np.radians(db.level_separation_deg)
    lo_s, hi_s = 1.0 / (1.0 + fov_err), 1.0 / max(1.0 - fov_err, 1e-6)
    # a pattern of level k has all edges in [sep_k, size_k]; scale by the focal-length error
    ok = np.zeros(len(combos), bool)
    for s_k, e_k in zip(sizes, seps, strict=True):
        ok |= (largest * lo_s <= s_k * 1.0001) & (srt[:, 0] * hi_s >= e_k * 0.97)
    if wide:  # each quad's own ratio tolerance from its stars' ellipses
        tol_q = _ratio_tol(fr, quads, edges, ratio_tol)
        ok &= tol_q > 0.5 * RATIO_BIN  # the others' bins were all looked up already
        tol_q = tol_q[ok]
    combos, quads, srt, largest = combos[ok], quads[ok], srt[ok], largest[ok]
    if len(combos) == 0:
        return None
    ratios = srt[:, :5] / largest[:, None]
    if wide:  # every bin within tol_q: floor((r - tol) / bin) .. floor((r + tol) / bin)
        base = np.floor((ratios - tol_q[:, None]) / RATIO_BIN).astype(np.int64)
        top_bin = np.floor((ratios + tol_q[:, None]) / RATIO_BIN).astype(np.int64)
        offs = np.array(np.meshgrid(*[[0, 1, 2]] * 5, indexing="ij")).reshape(5, -1).T
        bins = base[:, None, :] + offs[None, :, :]
        live = np.flatnonzero(~np.any(bins > top_bin[:, None, :], axis=2).ravel())
        keys = key_of_bins(bins).ravel()[live]  # the (quad, bin set)s within tolerance
        srt_k = np.argsort(keys, kind="stable")  # sorted needles: a cache-friendly search
        qi, pi = db.lookup(keys[srt_k])
        qi = live[srt_k[qi]] // offs.shape[0]
    else:
        base = np.floor(ratios / RATIO_BIN - 0.5).astype(np.int64)
        offs = np.array(np.meshgrid(*[[0, 1]] * 5, indexing="ij")).reshape(5, -1).T
        keys = key_of_bins(base[:, None, :] + offs[None, :, :]).ravel()  # (q * 32)
        srt_k = np.argsort(keys, kind="stable")
        qi, pi = db.lookup(keys[srt_k])
        qi = srt_k[qi] // offs.shape[0]
    info["queries"] = info.get("queries", 0) + int(len(combos))
    info["hash_hits"] = info.get("hash_hits", 0) + int(qi.size)
    if qi.size == 0:
        return None
    # scale and ratio agreement
    db_v4 = db.star_xyz[db.pattern_stars[pi]]
    db_edges = np.arccos(np.clip(np.einsum("nki,nki->nk", db_v4[:, _EDGE_PAIRS[:, 0]],
                                           db_v4[:, _EDGE_PAIRS[:, 1]]), -1.0, 1.0))
    db_srt = np.sort(db_edges, axis=1)
    scale = db_srt[:, 5] / largest[qi]  # true angle / nominal-focal angle ~ f_nom / f_true
    good = (scale >= lo_s * 0.995) & (scale <= hi_s * 1.005)
    good &= np.max(np.abs(db_srt[:, :5] / db_srt[:, 5:6] - ratios[qi]), axis=1) <= ratio_tol
    qi, pi, scale, db_v4 = qi[good], pi[good], scale[good], db_v4[good]
    info["candidates"] = info.get("candidates", 0) + int(qi.size)
    if qi.size == 0:
        return None
    # each candidate: image quad in canonical order with the rescaled focal length
    f_c = fr.f / scale
    best = []
    for parity in parities:
        xy = fr.xy[quads[qi]]  # (c, 4, 2)
        b = _body(xy[..., 0], xy[..., 1], fr.cx, fr.cy, f_c[:, None], fr.aspect, parity)
        ordr = canonical_order(b)  # (c, 4): the quad's members in the database's order
        b = np.take_along_axis(b, ordr[:, :, None], axis=1)
        a = _batch_wahba(b, db_v4)
        pred = np.einsum("nij,nkj->nki", a, db_v4)
        res = np.max(np.linalg.norm(b - pred, axis=2), axis=1) * f_c  # px (small angles)
        if wide and (res > pattern_tol_px).any():
            # the candidates the canonical order failed: the best of the 24 orders
            bad = np.flatnonzero(res > pattern_tol_px)
            for perm in _PERMS[1:]:
                bp = b[bad][:, perm]
                ap = _batch_wahba(bp, db_v4[bad])
                rp = np.max(np.linalg.norm(bp - np.einsum("nij,nkj->nki", ap, db_v4[bad]),
                                           axis=2), axis=1) * f_c[bad]
                better = rp < res[bad]
                res[bad[better]] = rp[better]
                a[bad[better]] = ap[better]
                ordr[bad[better]] = ordr[bad[better]][:, perm]
        for c in np.flatnonzero(res <= pattern_tol_px):
            best.append((float(res[c]), int(c), parity, a[c], float(f_c[c]), ordr[c]))
    info["pattern_fits"] = info.get("pattern_fits", 0) + len(best)
    if not best:
        return None
    best.sort(key=lambda t: t[0])
    det_idx = fr.order[:n_verify]
    tried = []
    n_hyp = min(len(best), max_verify)
    for _res_px, c, parity, a, f_cand, ordr_c in best[:max_verify]:
        if not fit_focal:  # the focal length is known: the pattern's scale only filtered
            f_cand = fr.f
        if fr.gate_inv is not None:
            # the pattern's attitude from its four stars' full covariances (Wahba's equal
            # weights let a trail's along-track error turn the attitude by ~0.1 deg): the
            # verification's matches then sit inside the narrow across-track gates. The
            # four are the pattern's own stars, so the test below stays one of the others
            try:
                a = _cov_refine(fr, quads[qi[c]][ordr_c], db_v4[c], a, f_cand, parity)
            except (ValueError, np.linalg.LinAlgError):
                pass
        bore = a[2]
        if any(par == parity and float(bore @ b0) > math.cos(2 * radius_px / fr.f)
               for par, b0 in tried):
            continue  # the same attitude again (a pattern shared by another quad)
        tried.append((parity, bore))
        rows, stars, _, nproj = _match(fr, db, a, f_cand, parity, radius_px, det_idx)
        extra = int(np.sum(~np.isin(rows, quads[qi[c]])))
        m_extra = int(det_idx.size - 4)
        prob = _false_prob(extra, m_extra, nproj, radius_px, fr, n_hyp,
                           tested=det_idx[~np.isin(det_idx, quads[qi[c]])])
        # the smallest probability any candidate reached (for calibration on star-free
        # frames: under a wrong attitude P(min <= p) <= p)
        info["min_false_match_probability"] = min(info.get("min_false_match_probability", 1.0),
                                                  prob)
        if prob > p_false or rows.size < MIN_IDENTIFIED:
            continue
        matrix, f_fin, sol = _refine(fr, db, a, f_cand, parity, radius_px, np.arange(
            len(fr.xy)), fit_focal, weights_fn)
        if sol is None:
            continue
        info["verified_after"] = len(tried)
        return matrix, f_fin, parity, prob, len(best)
    return None


def _tracking(fr, db, prior: TrackingPrior, *, window_px, radius_px, p_false, parity,
              fit_focal, weights_fn, info):
    a = prior.predicted()
    det_idx = np.arange(len(fr.xy))
    rows, stars, _, nproj = _match(fr, db, a, fr.f, parity, window_px, det_idx, gated=False)
    if rows.size < 3:
        return None
    try:
        sol = solve_attitude(fr.body(fr.f, parity, rows), db.star_xyz[stars])
    except ValueError:
        return None
    matrix, f_fin, sol = _refine(fr, db, sol.matrix, fr.f, parity, radius_px, det_idx,
                                 fit_focal, weights_fn)
    if sol is None:
        return None
    rows, stars, _, nproj = _match(fr, db, matrix, f_fin, parity, radius_px, det_idx)
    m = min(len(det_idx), VERIFY_DETECTIONS)
    # the window search tried one hypothesis, but its first matches were free: discount 3
    # (with error ellipses the 3 matched with the smallest gates, the strongest evidence)
    tested = None
    if fr.gate_inv is not None:
        free = rows[np.argsort(fr.gate_area_px2[rows], kind="stable")[:3]]
        tested = det_idx[~np.isin(det_idx, free)]
    prob = _false_prob(max(rows.size - 3, 0), max(m - 3, 1), nproj, radius_px, fr, 1,
                       tested=tested)
    info["tracking_matches"] = int(rows.size)
    if prob > p_false or rows.size < MIN_IDENTIFIED:
        return None
    return matrix, f_fin, parity, prob, 0


def identify(xy_px, flux, database, *, width_px: int, height_px: int, focal_length_px: float,
             fov_max_error: float = 0.0, pixel_aspect: float = 1.0, prior=None,
             sigma_px=None, parity: int | None = 1,
             false_match_probability: float = FALSE_MATCH_PROBABILITY,
             match_radius_px: float = MATCH_RADIUS_PX, pattern_tol_px: float = PATTERN_TOL_PX,
             pattern_detections: int = PATTERN_DETECTIONS,
             verify_detections: int = VERIFY_DETECTIONS, ratio_tol: float | None = None,
             track_window_px: float = TRACK_WINDOW_PX, max_verify: int = MAX_VERIFY,
             blend_px: float = BLEND_PX, cov_px=None) -> Identification:
    """Identify detected stars against a pattern database and solve the attitude.

    Parameters
    ----------
    xy_px : array_like (n, 2)
        Detection centroids (x = column, y = row), pixels.
    flux : array_like (n,)
        Their brightness (any unit); the brightest are used for patterns.
    database : PatternDB
        From :func:`starbench.catalog.load_pattern_db`.
    width_px, height_px : int
        Frame size.
    focal_length_px : float
        Nominal focal length in pixel widths.
    fov_max_error : float
        Relative uncertainty of the focal length (0.05: within +-5 %); when > 0 the focal
        length is refined from the identified stars.
    pixel_aspect : float
        Pixel height / pixel width.
    prior : TrackingPrior, optional
        Try tracking first; fall back to lost in space.
    sigma_px : array_like (n,), optional
        Centroid standard deviation of each detection (weights 1/sigma^2 in Wahba's problem);
        equal weights when None.
    parity : {1, -1, None}
        Image parity; None tries both (mirrored images).
    false_match_probability : float
        Largest accepted false-match probability of the verification (module notes).
    cov_px : array_like (n, 2, 2), optional
        Each detection's position covariance (px^2, e.g. the trail fit's): detections are
        then matched within their error ellipses (:func:`match_gates`) in place of the
        ``match_radius_px`` circle, and the verification charges each its own gate's area
        (module notes).

    Returns
    -------
    Identification
    """
    t0 = time.perf_counter()
    xy = np.asarray(xy_px, dtype=float).reshape(-1, 2)
    fl = np.asarray(flux, dtype=float).reshape(-1)
    if fl.shape[0] != xy.shape[0]:
        msg = f"flux must have one value per detection ({xy.shape[0]}), got {fl.shape[0]}"
        raise ValueError(msg)
    for name, val, lo, hi in (("focal_length_px", focal_length_px, 0.0, math.inf),
                              ("pixel_aspect", pixel_aspect, 0.0, math.inf)):
        if not (math.isfinite(val) and lo < val < hi):
            msg = f"{name} must be finite and > 0, got {val!r}"
            raise ValueError(msg)
    if not (math.isfinite(fov_max_error) and 0.0 <= fov_max_error < 0.5):
        msg = f"fov_max_error must be within 0 <= fov_max_error < 0.5 (a fraction), got " \
              f"{fov_max_error!r}"
        raise ValueError(msg)
    if parity not in (1, -1, None):
        msg = f"parity must be one of [-1, 1, None], got {parity!r}"
        raise ValueError(msg)
    keep = np.all(np.isfinite(xy), axis=1)
    idx_map = np.flatnonzero(keep)
    xy, fl = xy[keep], fl[keep]
    cov = None
    if cov_px is not None:
        cov = np.asarray(cov_px, dtype=float).reshape(-1, 2, 2)
        if cov.shape[0] != keep.size:
            msg = (f"cov_px must have one 2 x 2 covariance per detection ({keep.size}), got "
                   f"{cov.shape[0]}")
            raise ValueError(msg)
        cov = cov[keep]
    fr = _Frame(xy, fl, width_px, height_px, focal_length_px, pixel_aspect, cov)
    if sigma_px is not None:
        sig = np.asarray(sigma_px, dtype=float).reshape(-1)[keep]
        sig = np.where(np.isfinite(sig) & (sig > 0), sig, np.nanmedian(sig))

        def weights_fn(rows):
            return 1.0 / sig[rows] ** 2
    else:
        def weights_fn(rows):
            return None
    parities = (1, -1) if parity is None else (parity,)
    info: dict = {}
    fit_focal = fov_max_error > 0
    res, mode = None, "none"
    if prior is not None:
        for par in parities:
            res = _tracking(fr, db := database, prior, window_px=track_window_px,
                            radius_px=match_radius_px, p_false=false_match_probability,
                            parity=par, fit_focal=fit_focal, weights_fn=weights_fn, info=info)
            if res is not None:
                mode = "tracking"
                break
    if res is None:
        db = database
        res = _lost_in_space(
            fr, db, fov_err=fov_max_error + 1e-3, ratio_tol=RATIO_TOL if ratio_tol is None
            else ratio_tol, pattern_tol_px=pattern_tol_px, n_pattern=pattern_detections,
            n_verify=verify_detections, radius_px=match_radius_px,
            p_false=false_match_probability, max_verify=max_verify, parities=parities,
            fit_focal=fit_focal, weights_fn=weights_fn, info=info)
        mode = "lost_in_space" if res is not None else "none"
    if res is None:
        e = np.zeros(0, np.int64)
        return Identification("no_match", "none", None, 1, float(focal_length_px), e, e,
                              np.zeros(0, dtype=str), np.zeros(0), float("nan"), 1.0,
                              int(info.get("pattern_fits", 0)),
                              1e3 * (time.perf_counter() - t0), None, info,
                              np.zeros(0, bool), np.zeros(0, bool))
    matrix, f_fin, par, prob, ncand = res
    if fr.gate_inv is not None:
        matrix = _polish(fr, database, matrix, f_fin, par, info)
    rows, stars, _, _ = _match(fr, database, matrix, f_fin, par, match_radius_px,
                               np.arange(len(xy)))
    order = np.argsort(rows)
    rows, stars = rows[order], stars[order]
    b = fr.body(f_fin, par, rows)
    blend = blended(database, stars, matrix, f_fin, blend_px)
    used = ~blend
    if used.sum() < 3:
        used[:] = True
    w = weights_fn(rows)
    if fr.gate_inv is not None:
        # error ellipses: the attitude from the identified stars within ATTITUDE_RADIUS_PX
        # of their catalogue positions under the verified (polished) attitude; the others
        # stay identified
        v = database.star_xyz[stars] @ matrix.T
        px, py = _project(v, fr.cx, fr.cy, f_fin, fr.aspect, par)
        near = np.hypot(fr.xy[rows, 0] - px, fr.xy[rows, 1] - py) <= ATTITUDE_RADIUS_PX
        if (used & near).sum() >= 3:
            used = used & near
    sol, used = robust_solve(b, database.star_xyz[stars], w, used, f_fin)
    matrix = sol.matrix
    pred = database.star_xyz[stars] @ matrix.T
    resid = np.degrees(np.arctan2(np.linalg.norm(np.cross(b, pred), axis=1),
                                  np.sum(b * pred, axis=1))) * 3600.0
    return Identification(
        "solved", mode, matrix, int(par), float(f_fin), idx_map[rows], stars,
        database.star_tyc[stars], resid, float(np.sqrt(np.mean(resid[used]**2))), float(prob),
        int(ncand), 1e3 * (time.perf_counter() - t0), sol, info, used, blend)


def blended(database, stars, matrix, f_px, blend_px: float) -> np.ndarray:
    """Which stars have a catalogue neighbour close and bright enough to pull their centroids.

    A neighbour within ``blend_px`` that is at most 2.5 mag fainter (flux ratio 10) pulls
    the centroid, so the attitude leaves such stars out (they stay identified).

    Parameters
    ----------
    database : PatternDatabase
        The catalogue (``star_xyz``, ``star_v_mag``).
    stars : array_like of int, shape (k,)
        Database rows of the identified stars.
    matrix : ndarray, shape (3, 3)
        The attitude (unused by the angular test).
    f_px : float
        Focal length, px (turns ``blend_px`` into an angle).
    blend_px : float
        Blend radius, px.

    Returns
    -------
    ndarray of bool, shape (k,)
        True for a blended star.
    """
    stars = np.asarray(stars, dtype=np.int64)
    if stars.size == 0:
        return np.zeros(0, bool)
    cos_lim = math.cos(blend_px / f_px)
    xyz = database.star_xyz
    mid = xyz[stars].sum(axis=0)
    mid /= np.linalg.norm(mid)
    spread = float(np.max(np.arccos(np.clip(xyz[stars] @ mid, -1.0, 1.0))))
    near = np.flatnonzero(xyz @ mid >= math.cos(min(spread + 2 * blend_px / f_px, math.pi)))
    close = (xyz[near] @ xyz[stars].T) >= cos_lim  # (near, k): the field's stars only
    close &= near[:, None] != stars[None, :]
    v = np.asarray(database.star_v_mag, float)
    bright = v[near][:, None] <= v[stars][None, :] + 2.5
    return np.any(close & bright, axis=0)


def neighbour_pull_px(database, stars, f_px: float, psf_sigma_px: float) -> np.ndarray:
    """How far the catalogue's neighbours pull each star's PSF-fit centroid (px).

    A least-squares fit of one Gaussian PSF (sigma s, position free) to a star of flux F
    with an unmodelled neighbour of flux r F at distance d moves the position towards the
    neighbour by

    ``delta = r d exp(-d^2 / (4 s^2))``

    (the overlap of the neighbour with the position derivative ``(x / s^2) g(x)`` over that
    derivative's norm: for normalised 2-D Gaussians ``(d/2) e^{-d^2/4s^2} / (4 pi s^4)``
    over ``1 / (8 pi s^4)``); ``r`` from the catalogue's V magnitudes. The pulls of every
    neighbour within ``6 s`` add (an upper bound: their directions are not combined).

    Parameters
    ----------
    database : PatternDB
        The catalogue (``star_xyz``, ``star_v_mag``).
    stars : array_like of int, shape (k,)
        Database rows of the identified stars.
    f_px : float
        Focal length, px.
    psf_sigma_px : float
        The PSF's sigma, px.

    Returns
    -------
    ndarray, shape (k,)
        The pull of each star's neighbours, px (0 with none).
    """
    stars = np.asarray(stars, dtype=np.int64)
    out = np.zeros(stars.size)
    if stars.size == 0:
        return out
    s = float(psf_sigma_px)
    reach = 6.0 * s / float(f_px)
    xyz = database.star_xyz
    mid = xyz[stars].sum(axis=0)
    mid /= np.linalg.norm(mid)
    spread = float(np.max(np.arccos(np.clip(xyz[stars] @ mid, -1.0, 1.0))))
    near = np.flatnonzero(xyz @ mid >= math.cos(min(spread + 2 * reach, math.pi)))
    cosang = np.clip(xyz[near] @ xyz[stars].T, -1.0, 1.0)  # (near, k)
    close = (cosang >= math.cos(reach)) & (near[:, None] != stars[None, :])
    if not close.any():
        return out
    d = np.arccos(cosang) * float(f_px)
    v = np.asarray(database.star_v_mag, float)
    r = 10.0 ** (-0.4 * (v[near][:, None] - v[stars][None, :]))
    return np.sum(np.where(close, r * d * np.exp(-d ** 2 / (4.0 * s * s)), 0.0), axis=0)


def robust_solve(body, ref, weights, used, f_px, *, reject_sigma: float = REJECT_SIGMA,
                 max_passes: int = 12):
    """Weighted Wahba over ``used`` stars with outlier rejection: while some used star's
    residual exceeds ``reject_sigma`` of its own sigma (``weights`` = 1/sigma_px^2; a robust
    scale of the residuals when None), drop the stars above max(reject_sigma, half the largest
    normalised residual) and solve again (one bad star biases the others' residuals, so only
    the worst go each pass); at least half of the stars first used are kept.

    Parameters
    ----------
    body : array_like, shape (n, 3)
        Sensor-frame directions of the detections (normalised here).
    ref : array_like, shape (n, 3)
        Their catalogue unit vectors.
    weights : array_like, shape (n,), or None
        1 / sigma_px^2 per star; None: a robust scale of the residuals.
    used : array_like of bool, shape (n,)
        The stars solved with at first.
    f_px : float
        Focal length, px (residual angles to px).
    reject_sigma : float
        Rejection threshold, in each star's own sigma.
    max_passes : int
        Solve-and-reject passes at most.

    Returns
    -------
    solution : AttitudeSolution
        The last weighted Wahba solution.
    used : ndarray of bool, shape (n,)
        The stars it used.
    """
    used = np.asarray(used, bool).copy()
    n_min = int(math.ceil(0.5 * used.sum()))
    body = np.asarray(body, float)
    body = body / np.linalg.norm(body, axis=1, keepdims=True)
    w_all = None if weights is None else np.asarray(weights, float)
    sol = None
    for _ in range(max_passes):
        w = None if w_all is None else w_all[used]
        sol = solve_attitude(body[used], ref[used], weights=w)
        pred = ref @ sol.matrix.T
        r_px = np.arctan2(np.linalg.norm(np.cross(body, pred), axis=1),
                          np.sum(body * pred, axis=1)) * f_px
        if w_all is not None:
            z = r_px * np.sqrt(w_all)
        else:
            scale = median(r_px[used]) / 1.1774 + 1e-9  # Rayleigh median -> sigma
            z = r_px / scale
        zmax = float(np.max(z[used]))
        if zmax <= reject_sigma:
            break
        new = used & (z <= max(reject_sigma, 0.5 * zmax))
        if new.sum() < max(3, n_min):  # never let rejection eat the solution
            break
        used = new
    return sol, used


#: largest difference in any edge ratio between a query and a candidate pattern
RATIO_TOL = 0.005


def attitude_crlb(body_vectors, sigma_rad) -> dict:
    """Attitude Cramér-Rao bound from per-star direction errors.

    Parameters
    ----------
    body_vectors : array_like (n, 3)
        Sensor-frame unit vectors of the identified stars.
    sigma_rad : array_like (n,)
        Each star's direction error (1 sigma per axis perpendicular to it, radians), e.g. its
        centroid CRLB in px divided by the focal length in px.

    Returns
    -------
    dict
        ``cross_boresight_arcsec`` = sqrt(P_xx + P_yy), ``roll_arcsec`` = sqrt(P_zz),
        ``total_arcsec`` = sqrt(trace P), with ``P`` the inverse of the Fisher information
        ``F = sum_i (I - b_i b_i^T) / sigma_i^2`` of the small rotation angles (sensor frame).

    Notes
    -----
    Shuster & Oh (1981, J. Guid. Control 4:70), the QUEST measurement model: a unit-vector
    measurement with isotropic error sigma_i perpendicular to b_i informs the two rotation
    angles perpendicular to it. The cross-boresight and roll components are the ones
    :func:`~starbench.processing.attitude_error_arcsec` reports.
    """
    b = np.asarray(body_vectors, dtype=float).reshape(-1, 3)
    s = np.asarray(sigma_rad, dtype=float).reshape(-1)
    if b.shape[0] != s.shape[0] or b.shape[0] < 2:
        msg = f"attitude_crlb needs >= 2 stars with one sigma each, got {b.shape[0]} and " \
              f"{s.shape[0]}"
        raise ValueError(msg)
    if not np.all(np.isfinite(s) & (s > 0)):
        msg = "sigma_rad must be finite and > 0 rad"
        raise ValueError(msg)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    proj = np.eye(3)[None] - b[:, :, None] * b[:, None, :]
    fisher = np.sum(proj / s[:, None, None] ** 2, axis=0)
    cov = np.linalg.inv(fisher)
    k = 180.0 / math.pi * 3600.0
    return {"cross_boresight_arcsec": float(math.sqrt(cov[0, 0] + cov[1, 1]) * k),
            "roll_arcsec": float(math.sqrt(cov[2, 2]) * k),
            "total_arcsec": float(math.sqrt(np.trace(cov)) * k)}


def refine(image, xy_px, idn: Identification, database, *, psf_sigma_px: float, var0,
           gain=None, prnu: float = 0.0, saturation=None, pixel_aspect: float = 1.0,
           body_fn=None, psf=None) -> tuple[Identification, np.ndarray]:
    """Fine centroids of the identified stars, and the attitude again from them.

    The identified detections (``xy_px[idn.detection_index]``) are re-centroided by the
    maximum-likelihood PSF fit (``fit_gaussian_batch``); each star's weight is the inverse of
    its Cramér-Rao variance at the fitted flux (:func:`~starbench.processing.gaussian_fisher`),
    five times smaller where the fit failed (its first centroid is then kept); then
    :func:`robust_solve` over the stars that are not blended.

    Parameters
    ----------
    image : array_like (H, W)
        The frame (image units, DN).
    xy_px : ndarray (n, 2)
        All detections' positions (px).
    idn : Identification
        The match to refine.
    database : PatternDB
        The pattern database (the stars' catalogue vectors).
    psf_sigma_px : float
        Gaussian PSF sigma (px) of the fit.
    var0, gain, prnu, saturation
        The noise model in image units (``gaussian_fisher``).
    pixel_aspect : float
        Pixel height over width.
    body_fn : callable, optional
        ``body_fn(x, y, f_px)`` -> unit sensor-frame directions (n, 3) (e.g. a rolling-shutter
        frame's detections carried to mid-frame, ``body_at_reference``); default the pinhole
        with this identification's focal length and parity.
    psf : starbench.scenes.PSFGrid, optional
        The camera's local PSF (``camera.psf``): the stars are then re-centroided by its fit
        (``fit_psf_grid``, light centroids) and weighted by that fit's own position sigma, in
        place of the Gaussian's.

    Returns
    -------
    Identification
        The refined match and attitude.
    ndarray (k, 2)
        The refined positions (px).
    """

    if idn.status != "solved" or idn.n_identified < 3:
        return idn, np.asarray(xy_px, float)[idn.detection_index]
    img = np.asarray(image, dtype=float)
    xy0 = np.asarray(xy_px, float)[idn.detection_index]
    if psf is not None:
        from ..centroids._psf_grid_fit import fit_psf_grid

        fit = fit_psf_grid(img, xy0[:, 0], xy0[:, 1], psf, rms=math.sqrt(float(var0)),
                           gain=gain, saturation=saturation)
    else:
        fit = fit_gaussian_batch(img, xy0[:, 0], xy0[:, 1], sigma_px=psf_sigma_px, var0=var0,
                                 gain=gain, prnu=prnu, saturation=saturation)
    # a fit that wandered off its first centroid found a neighbour or a defect: keep the first
    ok = fit["ok"] & (np.hypot(fit["x"] - xy0[:, 0], fit["y"] - xy0[:, 1]) <= MAX_REFIT_SHIFT_PX)
    x = np.where(ok, fit["x"], xy0[:, 0])
    y = np.where(ok, fit["y"], xy0[:, 1])
    fl = np.where(ok, fit["flux"], np.nan)
    bg = np.where(ok, fit["background"], nanmedian(fit["background"]))
    fl = np.where(np.isfinite(fl) & (fl > 0), fl, nanmedian(fl[ok]) if ok.any() else 1.0)
    fisher = gaussian_fisher(fl, x, y, bg, sigma_px=psf_sigma_px, var0=var0, gain=gain,
                             prnu=prnu, saturation=saturation)
    sig = sigma_from_fisher(fisher)
    if psf is not None:  # the local PSF fit's own bound where it converged
        sig = np.where(ok & np.isfinite(fit["sigma_px"]), fit["sigma_px"], sig)
    good = np.isfinite(sig) & (sig > 0)
    sig = np.where(good, sig, np.nanmax(sig[good]) if good.any() else 1.0)
    sig = np.where(ok, sig, 5.0 * sig)
    h, w = img.shape
    f_px = idn.focal_length_px
    # a catalogue neighbour the single-star fit does not model pulls the centroid: add its
    # pull to the star's variance (a bright star's own sigma is a few mpx, so a neighbour
    # 5 mag fainter 2 px away moves it by several sigmas)
    sig = np.sqrt(sig ** 2 + neighbour_pull_px(database, idn.star_index, f_px,
                                               psf_sigma_px) ** 2)
    v = (_body(x, y, (w - 1) / 2.0, (h - 1) / 2.0, f_px, pixel_aspect, idn.parity)
         if body_fn is None else np.asarray(body_fn(x, y, f_px), dtype=float))
    used = ~idn.blended if idn.blended is not None else np.ones(x.size, bool)
    if used.sum() < 3:
        used[:] = True
    sol, used = robust_solve(v, database.star_xyz[idn.star_index], 1.0 / sig**2, used, f_px)
    pred = database.star_xyz[idn.star_index] @ sol.matrix.T
    resid = np.degrees(np.arctan2(np.linalg.norm(np.cross(v, pred), axis=1),
                                  np.sum(v * pred, axis=1))) * 3600.0
    new = Identification(idn.status, idn.mode, sol.matrix, idn.parity, f_px,
                         idn.detection_index, idn.star_index, idn.tyc_id, resid,
                         float(np.sqrt(np.mean(resid[used] ** 2))),
                         idn.false_match_probability, idn.n_candidates, idn.solve_ms, sol,
                         {**idn.info, "refined": int(ok.sum()), **_sigma_info(v[used],
                                                                             sig[used] / f_px)},
                         used, idn.blended)
    return new, np.column_stack([x, y])


def _sigma_info(v, sig_rad) -> dict:
    """The attitude bound of the stars used, from their estimated centroid sigmas."""
    try:
        b = attitude_crlb(v, sig_rad)
    except (ValueError, np.linalg.LinAlgError):
        return {}
    return {"sigma_cross_arcsec": b["cross_boresight_arcsec"], "sigma_roll_arcsec":
            b["roll_arcsec"]}


def sigma_from_fisher(fisher: np.ndarray) -> np.ndarray:
    """The centroid's Cramér-Rao sigma from Fisher matrices of (x, y, F, B).

    Parameters
    ----------
    fisher : ndarray (n, 4, 4)
        Fisher matrices (:func:`~starbench.processing.gaussian_fisher`).

    Returns
    -------
    ndarray (n,)
        sqrt of the mean of the x and y CRLB variances (px); NaN where a matrix is singular.
    """
    det = np.linalg.det(fisher)
    ok = np.isfinite(det) & (np.abs(det) > 0)
    out = np.full(len(fisher), np.nan)
    if ok.any():
        c = np.linalg.inv(fisher[ok])
        out[ok] = np.sqrt(np.maximum(0.5 * (c[:, 0, 0] + c[:, 1, 1]), 0.0))
    return out


#: lost-in-space tolerances for the matched-filter trail detector's positions: along a trail
#: its maxima wander by ~2 L / SNR^2 px with a heavy tail (processing/detection/_trail_detect.py),
#: so the
#: pattern ratios and the pattern fit get twice the static tolerances (the values
#: starbench.eval's TRAIL_ID_TOLERANCES measured on star1000 frames at 5-10 deg/s)
TRAIL_RATIO_TOL = 0.01
TRAIL_PATTERN_TOL_PX = 8.0
#: the trail detector's noise detections per frame in solve_image: ten times detect_trails'
#: default, for the fainter trails of an uncalibrated frame (the verification's binomial test
#: counts every detection, false ones included; on star1000 frames at 10 deg/s about x it
#: turned a marginal 3.6e-7 match into 6e-9)
TRAIL_FALSE_ALARMS_PER_FRAME = 1.0
#: a rate whose longest trail in the frame is shorter than this (px) leaves stars compact
COMPACT_TRAIL_PX = 1.5


def longest_trail_px(omega_rad_s, exposure_s: float, focal_length_px: float, width_px: int,
                     height_px: int) -> float:
    """Longest trail (px) of a rate over the frame: ``f |omega_xy| T`` at the boresight plus
    ``r |omega_z| T`` at the corner radius r (an upper bound for the small-angle track).

    Parameters
    ----------
    omega_rad_s : array_like, shape (3,)
        Angular rate, rad/s, sensor frame.
    exposure_s : float
        Exposure, s.
    focal_length_px : float
        Focal length, px.
    width_px, height_px : int
        Frame size, px.

    Returns
    -------
    float
        The bound, px.
    """
    w = np.asarray(omega_rad_s, float).reshape(3)
    r = math.hypot(width_px / 2.0, height_px / 2.0)
    return float(exposure_s) * (float(focal_length_px) * math.hypot(w[0], w[1])
                                + r * abs(w[2]))


#: saturated pixels' surroundings masked from the background mesh: detect's 8 dilations
SATURATION_MARGIN_PX = 8
#: above this many saturated pixels the mask is one maximum filter instead of boxes
MAX_SATURATED_BOXES = 2000


def saturation_mask(image, saturation) -> np.ndarray | None:
    """Pixels within :data:`SATURATION_MARGIN_PX` (a square) of a saturated one, or None.

    The boxes are painted one by one when there are few saturated pixels (the stuck hot pixels
    of an 8-bit copy: tens), the frame's maximum filter otherwise.

    Parameters
    ----------
    image : ndarray, 2-D
        The frame.
    saturation : float or None
        The saturation level, in the frame's units; None: no mask.

    Returns
    -------
    ndarray of bool or None
        The mask (the frame's shape), or None when nothing is saturated.
    """
    if saturation is None:
        return None
    sy, sx = np.divmod(np.flatnonzero(image >= saturation), image.shape[1])
    if sy.size == 0:
        return None
    m = SATURATION_MARGIN_PX
    if sy.size > MAX_SATURATED_BOXES:
        from ..detection._quickdetect import box_dilate

        return box_dilate(image >= saturation, m)
    mask = np.zeros(image.shape, bool)
    h, w = image.shape
    for y, x in zip(sy.tolist(), sx.tolist(), strict=True):
        mask[max(y - m, 0):min(y + m + 1, h), max(x - m, 0):min(x + m + 1, w)] = True
    return mask


#: a detection is elongated when its bounding box's long side is at least this (px) ...
ELONGATED_MIN_PX = 6
#: ... and it is this much longer than wide, or fills at most BLUR_FILL of its box (diagonal)
ELONGATED_RATIO = 1.5
BLUR_FILL = 0.5
#: blind solving is tried when at least this fraction (and one) of the brightest 30
#: detections are elongated (static star1000 frames: at most 2 of 30)
MIN_ELONGATED_FRACTION = 0.1
#: the blind rate is refined again, from the trails found at the refined rate, when the first
#: refinement moved it by more than this fraction
REFINE_AGAIN_FRACTION = 0.05


def _col(det, name: str) -> np.ndarray:
    """A column of a detections DataFrame or dict of arrays, as float."""
    return np.asarray(det[name], dtype=float)


def _rows(det, idx):
    """Rows ``idx`` of a detections DataFrame or dict of arrays."""
    if isinstance(det, dict):
        return {k: np.asarray(v)[idx] for k, v in det.items()}
    return det.iloc[idx]


def _n_rows(det) -> int:
    return len(det["flux"]) if isinstance(det, dict) else len(det)


def elongated(det) -> np.ndarray:
    """Mask over ``det``'s rows: bounding box at least :data:`ELONGATED_MIN_PX` long and
    :data:`ELONGATED_RATIO` times longer than wide, or filled to at most :data:`BLUR_FILL` (a
    diagonal trail).

    Parameters
    ----------
    det : DataFrame or dict of arrays
        Detections with ``x_min, x_max, y_min, y_max`` (px) and ``area_px``.

    Returns
    -------
    ndarray of bool
        One per detection.
    """
    wx = _col(det, "x_max") - _col(det, "x_min") + 1
    wy = _col(det, "y_max") - _col(det, "y_min") + 1
    long, short = np.maximum(wx, wy), np.minimum(wx, wy)
    fill = _col(det, "area_px") / (wx * wy)
    return (long >= ELONGATED_MIN_PX) & ((long >= ELONGATED_RATIO * short) | (fill <= BLUR_FILL))


def looks_blurred(det) -> bool:
    """Whether a frame's static detections show trails: at least
    :data:`MIN_ELONGATED_FRACTION` of the 30 brightest (and at least one) are
    :func:`elongated`. A static star of this optics is round: a frame of noise, hot pixels and
    round stars skips the rate estimate (and its cost) altogether. (A peak-sharpness test does
    not help: a long trail's brightest pixel is a noise peak along it, 0.18 of it in its
    neighbours' mean.)

    Parameters
    ----------
    det : DataFrame or dict of arrays
        Static detections with ``flux`` and the columns :func:`elongated` reads.

    Returns
    -------
    bool
        True when the frame looks blurred.
    """
    if _n_rows(det) < 4:
        return False
    top = _rows(det, np.argsort(-_col(det, "flux"), kind="stable")[:30])
    return int(elongated(top).sum()) >= max(1.0, MIN_ELONGATED_FRACTION * _n_rows(top))


def solve_image(image, database, *, focal_length_px: float, fov_max_error: float = 0.0,
                pixel_aspect: float = 1.0, parity: int | None = 1,
                threshold_sigma: float = 5.0, psf_sigma_px: float | None = 1.0,
                saturation_level: float | None = None, omega_rad_s=None,
                exposure_s: float | None = None, blind: bool = False, table: bool = True,
                distortion=None, psf=None, **kwargs) -> tuple[Identification, object]:
    """Detect, centroid and identify the stars of one image (any frame, no scene).

    ``distortion`` (a ``starbench.scenes.BrownConrady`` or ``RadialDistortion`` on the
    normalised coordinates of ``focal_length_px`` and the image centre): the lens's; the
    detections are undistorted before identification and the trail templates follow the
    distorted tracks. The detections keep their image positions; the PSF refinement
    (:func:`refine`, pinhole-only) is skipped (``info["refine"]`` says so).

    Static (no rate, or one whose trails stay under :data:`COMPACT_TRAIL_PX`): detection
    follows :func:`~starbench.processing.detect` (its own background mesh, a
    ``threshold_sigma`` threshold, the hot-pixel and blob rules) in numpy alone
    (:func:`~starbench.processing.detection._quickdetect.detect_static`: no scipy, pandas or numba
    on
    this path, whose whole process has a few hundred ms), centroids the thresholded centre of
    gravity; with ``psf_sigma_px`` the identified stars are then refined by :func:`refine`
    (noise: the detections' background rms, no shot-noise term, saturation at
    ``saturation_level``, default the frame's histogram pile-up,
    :func:`~starbench.processing.detection._quickdetect.saturation_from_histogram`).

    ``blind=True``: when the static solve finds no match and its detections show trails
    (:func:`looks_blurred`), the rate is estimated from the frame and each candidate rate is
    tried. Every attempt is held to ``false_match_probability`` divided by the number of
    attempts that could be made (Bonferroni), and the reported probability is multiplied back.

    ``blind=True`` (``exposure_s`` required): when the static solve finds no match and its
    detections show trails (:func:`looks_blurred`), the rate is estimated from the frame
    (:func:`~starbench.processing.identification._trail_rate.estimate_rates`) and each candidate is
    tried as
    a given rate. Every attempt is held to
    ``false_match_probability`` divided by the number of attempts that could be made
    (Bonferroni), and the reported probability is multiplied back. ``kwargs`` go to
    :func:`identify`. Returns (Identification, detections): a pandas DataFrame, or with
    ``table=False`` a dict of column arrays (no pandas import: what ``starbench solve``
    uses).

    Parameters
    ----------
    image : array_like (H, W)
        The frame (DN).
    database : PatternDB
        The pattern database.
    focal_length_px : float
        Focal length (px).
    fov_max_error : float
        Relative uncertainty of the focal length the match allows.
    pixel_aspect : float
        Pixel height over width.
    parity : {1, -1} or None
        The image's handedness; None tries both.
    threshold_sigma : float
        Detection threshold (rms of the smoothed noise).
    psf_sigma_px : float or None
        Optical PSF sigma (px) for the refinement and the trail templates; None: no refinement.
    saturation_level : float, optional
        DN at which a pixel saturates (default from the histogram).
    omega_rad_s : array_like (3,), optional
        Angular rate (rad/s, sensor frame); with ``exposure_s`` it selects the trail detector.
    exposure_s : float, optional
        Exposure (s); required with ``omega_rad_s`` or ``blind``.
    blind : bool
        Estimate the rate from the frame when the static solve fails.
    table : bool
        Return the detections as a pandas DataFrame (default) or a dict of column arrays.
    distortion : BrownConrady or RadialDistortion, optional
        The lens's distortion (above).
    psf : starbench.scenes.PSFGrid, optional
        The camera's local PSF (``camera.psf``): the static detections are centroided by its
        fit (:func:`~starbench.processing.fit_psf_grid`, light centroids; the thresholded CoG
        where it fails) and :func:`refine` fits it in place of the Gaussian.
    **kwargs
        To :func:`identify`.

    Returns
    -------
    Identification
        ``info["rate"]`` says which rate was used (``source``: 'given', 'estimated', or absent
        for static) and, when estimated, its components and 1-sigma uncertainty in deg/s.
    pandas.DataFrame or dict
        The detections with their centroids (a dict of column arrays with ``table=False``).
    """
    img = np.asarray(image)
    if img.ndim != 2:
        msg = f"image must be 2-D (H, W), got shape {img.shape}"
        raise ValueError(msg)
    if (omega_rad_s is not None or blind) and not (
            exposure_s is not None and math.isfinite(exposure_s) and exposure_s > 0):
        msg = f"exposure_s must be > 0 s with a rate or blind solving, got {exposure_s!r}"
        raise ValueError(msg)
    h, w = img.shape
    sat = saturation_from_histogram(img) if saturation_level is None else float(
        saturation_level)
    p_false = float(kwargs.pop("false_match_probability", FALSE_MATCH_PROBABILITY))
    # static, then at most two estimated rates (a given rate is one attempt)
    n_attempts = 3 if blind and omega_rad_s is None else 1
    imgf = img.astype(np.float32, copy=False)
    owned = imgf is not img and not np.shares_memory(imgf, img)  # a copy: despike in place
    if imgf.dtype.kind == "f" and not np.isfinite(imgf).all():
        msg = "image must be finite everywhere (NaN or infinite pixels)"
        raise ValueError(msg)
    # one background for every detector: the sigma-clipped mesh with saturated pixels and
    # their surroundings masked (as detect does); then single-pixel spikes (hot pixels, the
    # bulk of an uncalibrated frame's bright points, 255 in an 8-bit copy) replaced by their
    # neighbours' mean, so that a star beside one is not taken for it
    smask = saturation_mask(imgf, sat)
    bkg = background_mesh_numpy(imgf, mesh_px=min(64, max(8, min(h, w))), mask=smask)
    clean, data = despike(imgf, bkg, in_place=owned)

    def out_table(d):
        if table:
            return d if not isinstance(d, dict) else as_table(d)
        return d if isinstance(d, dict) else {c: d[c].to_numpy() for c in d.columns}
    dist = None if distortion is None or distortion.is_identity else distortion

    def pinhole_xy(d):
        """The detections' positions as the pinhole of ``focal_length_px`` would see them."""
        xy = np.column_stack([np.asarray(d["x_px"], float), np.asarray(d["y_px"], float)])
        if dist is None or not len(xy):
            return xy
        cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
        f = float(focal_length_px)
        xn, yn = dist.undistort((xy[:, 0] - cx) / f, (xy[:, 1] - cy) / f)
        return np.column_stack([cx + f * xn, cy + f * yn])

    sig_psf = 1.0 if psf_sigma_px is None else float(psf_sigma_px)

    def trails(omega):
        from ..detection._trail_detect import detect_trails
        from ..restoration._motion_psf import MotionBlur

        blur = MotionBlur(omega_rad_s=tuple(float(v) for v in omega),
                          exposure_s=float(exposure_s), focal_length_px=float(focal_length_px),
                          principal_point_px=((w - 1) / 2.0, (h - 1) / 2.0), anchor="mid",
                          distortion=dist)
        return detect_trails(clean, blur, psf_sigma_px=sig_psf, background=bkg,
                             false_alarms_per_frame=TRAIL_FALSE_ALARMS_PER_FRAME)

    def with_trails(omega, source, extra):
        from ..detection._trail_detect import position_sigma_px

        d = trails(omega)
        opts = {"ratio_tol": TRAIL_RATIO_TOL, "pattern_tol_px": TRAIL_PATTERN_TOL_PX, **kwargs}
        sig = (position_sigma_px(d["snr"].to_numpy(float), d["trail_length_px"].to_numpy(float),
                                 sig_psf) if len(d) else None)
        res = identify(pinhole_xy(d), d["flux"].to_numpy(float),
                       database, width_px=w, height_px=h, focal_length_px=focal_length_px,
                       fov_max_error=fov_max_error, pixel_aspect=pixel_aspect, parity=parity,
                       sigma_px=sig, false_match_probability=p_false / n_attempts, **opts)
        res.info["rate"] = {"source": source,
                            "omega_deg_s": [float(v) for v in np.degrees(omega)], **extra}
        res.info["detector"] = "trail_matched"
        return res, d

    t_start = time.perf_counter()
    if omega_rad_s is not None:
        omega = np.asarray(omega_rad_s, float).reshape(3)
        if longest_trail_px(omega, exposure_s, focal_length_px, w, h) > COMPACT_TRAIL_PX:
            idn, det = with_trails(omega, "given", {})
            return _with_prob(idn, n_attempts, t_start), out_table(det)
    det = detect_static(clean, bkg, threshold_sigma=threshold_sigma, saturation_level=sat,
                        data=data)
    del data
    if psf is not None and det["x_px"].size:
        # the camera's local PSF: its fit's light centroids (the CoG where it fails)
        from ..centroids._psf_grid_fit import fit_psf_grid

        fit = fit_psf_grid(clean, det["x_px"], det["y_px"], psf, rms=det["rms"],
                           saturation=sat)
        det["x_px"] = np.where(fit["ok"], fit["x"], det["x_px"])
        det["y_px"] = np.where(fit["ok"], fit["y"], det["y_px"])
    xy = pinhole_xy(det)
    idn = identify(xy, det["flux"], database, width_px=w, height_px=h,
                   focal_length_px=focal_length_px, fov_max_error=fov_max_error,
                   pixel_aspect=pixel_aspect, parity=parity,
                   false_match_probability=p_false / n_attempts, **kwargs)
    idn.info["detector"] = "static"
    if idn.status != "solved" and blind and looks_blurred(det):
        from ._trail_rate import estimate_rates, refine_rate

        cands = estimate_rates(clean, focal_length_px=float(focal_length_px),
                               exposure_s=float(exposure_s), background=bkg)
        tried = []
        for c in cands[:2]:
            # the refinement's windows sit on the trails the matched filter finds at the
            # estimated rate (their mid-points, brightest first: a static detection of a
            # faint trail is often a fragment at one end of it); a second pass from the
            # trails at the refined rate when the first moved it by more than
            # REFINE_AGAIN_FRACTION (a template 20 % short finds pieces, not whole trails)
            for _ in range(2):
                d0 = trails(c.omega_rad_s)
                centres = np.column_stack([d0["x_px"].to_numpy(float),
                                           d0["y_px"].to_numpy(float)])
                c0, c = c, refine_rate(clean, bkg, c, centres,
                                       focal_length_px=float(focal_length_px),
                                       exposure_s=float(exposure_s), psf_sigma_px=sig_psf)
                moved = np.linalg.norm(c.omega_rad_s - c0.omega_rad_s)
                if moved <= REFINE_AGAIN_FRACTION * np.linalg.norm(c0.omega_rad_s):
                    break
            extra = {"kind": c.kind, "sigma_deg_s": [float(v) for v in c.sigma_deg_s],
                     "trail_length_px": c.trail_length_px, "snr": c.snr}
            res, d = with_trails(c.omega_rad_s, "estimated", extra)
            tried.append(extra | {"omega_deg_s": [float(v) for v in c.omega_deg_s]})
            if res.status == "solved":
                res.info["rate_candidates"] = tried
                return _with_prob(res, n_attempts, t_start), out_table(d)
        idn.info["rate_candidates"] = tried
    if dist is not None and idn.status == "solved":
        idn.info["refine"] = "skipped: the PSF refinement models a pinhole, not the distortion"
    elif psf_sigma_px is not None and idn.status == "solved":
        t0 = time.perf_counter()
        rms = nanmedian(det["rms"]) if det["rms"].size else 1.0
        idn, xy_ref = refine(clean, xy, idn, database, psf_sigma_px=psf_sigma_px,
                             var0=rms**2, saturation=sat, pixel_aspect=pixel_aspect,
                             psf=psf)
        det["x_px"] = det["x_px"].copy()
        det["y_px"] = det["y_px"].copy()
        det["x_px"][idn.detection_index] = xy_ref[:, 0]
        det["y_px"][idn.detection_index] = xy_ref[:, 1]
        idn = dataclasses.replace(idn, solve_ms=idn.solve_ms + 1e3 * (time.perf_counter() - t0))
    return _with_prob(idn, n_attempts, t_start), out_table(det)


def _with_prob(idn: Identification, n_attempts: int, t_start: float) -> Identification:
    """The Bonferroni-corrected false-match probability over the attempts, and the time of
    the whole solve (detection included) in ``info['total_ms']``."""
    idn.info["total_ms"] = 1e3 * (time.perf_counter() - t_start)
    if idn.status != "solved" or n_attempts == 1:
        return idn
    return dataclasses.replace(idn, false_match_probability=min(
        1.0, idn.false_match_probability * n_attempts))

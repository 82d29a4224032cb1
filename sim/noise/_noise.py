"""Sensor noise: physical (shot, dark + DSNU, PRNU, read, gain, bias, ADC) or the paper's
additive Gaussian experiment. All randomness comes from the ``rng`` argument.

Two implementations of one model:

- the direct one (:func:`apply_noise_direct`): Poisson draws for signal and dark, a Gaussian
  read-noise draw, then gain, bias, rounding and clipping, pixel by pixel;
- the fast one, used when the output is quantised (the default). A pixel without star signal
  has a *discrete* output distribution, P(DN = d), that depends only on its mean dark level.
  That distribution is computed exactly once per sensor (Poisson pmf convolved with the
  Gaussian read noise, integrated over each DN bin, clipped to the ADC range), and each dark
  pixel's DN is drawn from it with one 64-bit word (Walker's alias method, ``_alias``). Pixels
  with star signal take the direct path, except that a faint one (mean star signal < 0.5 e-,
  most of a trail's wings) first draws its star electrons alone and keeps its dark-pixel value
  when there are none (Poisson thinning: exact, :func:`_lit_physical`). Both give the same
  distribution (tested); the fast one costs one word per dark pixel instead of a Poisson and a
  Gaussian draw.

Where the words come from: in physical mode from an SFC64 generator seeded by ``rng`` and
stepped in compiled code (numpy's SFC64 bit for bit, tested; 4.7 -> ~1 ns per word against
calling ``rng``'s PCG64 per word); in paper mode from ``rng`` itself, so paper-mode frames
(Table 2) keep the noise stream of ``default_rng(seed)``.

The mean dark signal map (dark current x exposure with DSNU, and the hot pixels) is kept in
whole electrons, so that dark pixels fall into a few hundred classes; that is the sensor's
fixed pattern. A stray-light ramp (whole e- per pixel too) is folded into those classes.
Pixels the alias tables do not cover are drawn by the direct model after the fast passes
(:func:`_special_physical`): hot pixels, classes beyond ``MAX_CLASSES`` and pixels hit by
cosmic rays (``_cosmic``: Poisson count per exposure, isotropic incidence, track
length from the sensitive depth, charge per um of silicon path).

Read-out chain (physical mode): e = min(e, full well), optionally compressed near full well
(e (1 - b e / FW)), minus the black-level clamp, / conversion gain (``Sensor.
conversion_gain_e_per_dn``: full well / ((2^bits - 1) x analog gain) unless stated) + bias,
rounded and clipped to [0, 2^bits - 1]: the ADC top or the full well, whichever comes first,
is the saturation level (``starbench.sim.saturation_signal_e``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numba
import numpy as np

from starbench.scenes import Scene

from .._diskcache import cached_arrays
from ._alias import build_alias, pack_alias, sample_dark, sample_dark_sfc, sfc64_state
from ._cosmic import cosmic_charge, cosmic_hits

__all__ = ["apply_noise", "apply_noise_direct", "fixed_patterns", "check_frame", "hot_pixel_mask",
           "sky_map"]


def check_frame(image, name: str = "clean_e") -> np.ndarray:
    """Check a clean frame: a 2-D, numeric, finite, non-negative array.

    Parameters
    ----------
    image : array_like
        The frame, e-.
    name : str
        The parameter name used in the error message.

    Returns
    -------
    numpy.ndarray
        ``image`` as an array (not copied).

    Raises
    ------
    ValueError
        Naming what is wrong (shape, dtype, NaN/inf or negative values).
    """
    a = np.asarray(image)
    if a.ndim != 2:
        msg = f"{name} must be a 2-D array, got shape {a.shape}"
        raise ValueError(msg)
    if not np.issubdtype(a.dtype, np.number):
        msg = f"{name} must be numeric, got dtype {a.dtype}"
        raise ValueError(msg)
    if a.size == 0:
        return a
    lo, hi = a.min(), a.max()  # NaN propagates into both; inf shows in one of them
    if np.isfinite(lo) and np.isfinite(hi) and lo >= 0:
        return a
    bad = ~np.isfinite(a)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        msg = (f"{name} must be finite: {int(bad.sum())} NaN/inf pixel(s), first at "
               f"(row {i}, col {j}) = {a[i, j]}")
        raise ValueError(msg)
    msg = f"{name} must be >= 0 e-, got minimum {lo}"
    raise ValueError(msg)


@lru_cache(maxsize=8)
def _patterns(seed: int, shape: tuple[int, int], prnu_frac: float, dark_e: float,
              dsnu_e: float, hot: tuple = ()) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_compute_patterns`, kept in memory and on disk (sim/_diskcache.py): the same
    for every frame of a sensor, and ~80 ms of a 1024^2 frame to draw."""
    args = (int(seed), tuple(int(n) for n in shape), float(prnu_frac), float(dark_e),
            float(dsnu_e), tuple(float(h) for h in hot))
    gain, dark = cached_arrays("patterns", args, lambda: _compute_patterns(*args),
                               code=(_compute_patterns,))
    gain.setflags(write=False)
    dark.setflags(write=False)
    return gain, dark


def _compute_patterns(seed: int, shape: tuple[int, int], prnu_frac: float, dark_e: float,
                      dsnu_e: float, hot: tuple = ()) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x5354_4152]))  # "STAR"
    gain = (1.0 + prnu_frac * rng.standard_normal(shape)).astype(np.float32)
    np.maximum(gain, 0.0, out=gain)
    if dsnu_e > 0 and dark_e > 0:
        # Dark signal per pixel: gamma distributed (non-negative and right-skewed like real
        # dark maps) with mean dark_e and rms dsnu_e, kept in whole electrons.
        k = (dark_e / dsnu_e) ** 2
        dark = np.rint(rng.gamma(k, dsnu_e ** 2 / dark_e, size=shape))
    else:
        dark = np.full(shape, float(np.rint(dark_e)))
    if hot and dark_e > 0:
        # Hot pixels (their own stream, so the rest of the pattern does not change): a
        # fraction of the pixels at f x the mean dark signal, f Pareto distributed above the
        # minimum factor, capped where the pixel would fill 4 full wells.
        frac, fmin, index, cap_e = hot
        rh = np.random.default_rng(np.random.SeedSequence([seed, 0x5354_4152, 0x484F54]))
        n = int(round(frac * dark.size))
        where = rh.choice(dark.size, size=n, replace=False)
        factor = fmin * (1.0 + rh.pareto(index, size=n))
        dark.reshape(-1)[where] = np.rint(np.minimum(factor * dark_e, cap_e))
    dark = dark.astype(np.int32)
    gain.setflags(write=False)
    dark.setflags(write=False)
    return gain, dark


def fixed_patterns(scene: Scene, shape=None) -> tuple[np.ndarray, np.ndarray]:
    """The sensor's fixed patterns: the same in every frame of one sensor (``noise.sensor_seed``).

    The dark map includes the hot pixels (``hot_pixel_fraction`` > 0); terms switched off give a
    gain of 1 and a dark signal of 0.

    Parameters
    ----------
    scene : starbench.scenes.Scene
        Sensor and noise model.
    shape : tuple of int, optional
        (height, width) in pixels; None: the sensor's.

    Returns
    -------
    prnu_gain : numpy.ndarray of float
        Per-pixel gain (PRNU), mean 1.
    dark_e : numpy.ndarray of int32
        Mean dark signal over the exposure, whole e- per pixel.
    """
    s, nz = scene.sensor, scene.noise
    shape = (s.height_px, s.width_px) if shape is None else tuple(shape)
    dark_e = s.dark_current_e_s * s.exposure_s if nz.dark else 0.0
    dsnu_e = s.dsnu_e_s * s.exposure_s if (nz.dsnu and nz.dark) else 0.0
    hot = ()
    if s.hot_pixel_fraction > 0:
        hot = (s.hot_pixel_fraction, s.hot_pixel_min_factor, s.hot_pixel_pareto_index,
               4.0 * s.full_well_e)
    return _patterns(int(nz.sensor_seed), shape, s.prnu_frac if nz.prnu else 0.0,
                     float(dark_e), float(dsnu_e), hot)


def hot_pixel_mask(scene: Scene, shape=None) -> np.ndarray:
    """The hot pixels: mean dark signal at least ``hot_pixel_min_factor`` times the sensor's mean.

    Parameters
    ----------
    scene : starbench.scenes.Scene
        Sensor and noise model.
    shape : tuple of int, optional
        (height, width) in pixels; None: the sensor's.

    Returns
    -------
    numpy.ndarray of bool
        True at hot pixels (all False when the sensor has none or no dark current).
    """
    s = scene.sensor
    _, dark = fixed_patterns(scene, shape)
    mean_e = s.dark_current_e_s * s.exposure_s
    if s.hot_pixel_fraction <= 0 or mean_e <= 0:
        return np.zeros(dark.shape, bool)
    return dark >= s.hot_pixel_min_factor * mean_e


@lru_cache(maxsize=8)
def _rts_pixels(seed: int, shape: tuple[int, int], frac: float) -> np.ndarray:
    rr = np.random.default_rng(np.random.SeedSequence([seed, 0x5354_4152, 0x525453]))  # RTS
    idx = np.sort(rr.choice(shape[0] * shape[1], size=int(round(frac * shape[0] * shape[1])),
                            replace=False)).astype(np.int64)
    idx.setflags(write=False)
    return idx


def rts_pixels(scene: Scene, shape=None) -> np.ndarray:
    """Flat indices of the random-telegraph pixels (fixed per ``sensor_seed``; none when
    ``rts_pixel_fraction`` or ``rts_amplitude_e_s`` is 0 or dark current is off)."""
    s, nz = scene.sensor, scene.noise
    shape = (s.height_px, s.width_px) if shape is None else tuple(shape)
    if s.rts_pixel_fraction <= 0 or s.rts_amplitude_e_s <= 0 or not nz.dark:
        return np.zeros(0, np.int64)
    return _rts_pixels(int(nz.sensor_seed), shape, float(s.rts_pixel_fraction))


def _rts_extra(scene: Scene, shape, rng) -> tuple[np.ndarray, np.ndarray]:
    """(RTS pixels, their extra mean dark signal this frame in e-): each is high with
    probability 1/2, independently per frame."""
    idx = rts_pixels(scene, shape)
    if idx.size == 0:
        return idx, np.zeros(0)
    high = rng.random(idx.size) < 0.5
    s = scene.sensor
    return idx, np.where(high, s.rts_amplitude_e_s * s.exposure_s, 0.0)


@lru_cache(maxsize=8)
def _sky_map(shape: tuple[int, int], sky_e: float, gx_e: float, gy_e: float) -> np.ndarray:
    """Sky / stray-light mean per pixel over the exposure (whole e-, int32, like the dark
    map): a level plus a linear ramp from the frame centre, floored at 0."""
    h, w = shape
    x = np.arange(w) - (w - 1) / 2.0
    y = np.arange(h) - (h - 1) / 2.0
    m = np.rint(np.maximum(sky_e + gx_e * x[None, :] + gy_e * y[:, None], 0.0)).astype(np.int32)
    m.setflags(write=False)
    return m


def sky_map(scene: Scene, shape=None) -> np.ndarray | float:
    """The sky background's mean per pixel over the exposure, e-.

    Parameters
    ----------
    scene : starbench.scenes.Scene
        Sensor (sky level and stray-light gradient) and noise model.
    shape : tuple of int, optional
        (height, width) in pixels; None: the sensor's.

    Returns
    -------
    float or numpy.ndarray
        A float when the sky is uniform (0 without shot noise), else a whole-e- map with the
        stray-light gradient.
    """
    s, nz = scene.sensor, scene.noise
    shape = (s.height_px, s.width_px) if shape is None else tuple(shape)
    T = s.exposure_s
    if not nz.shot:
        return 0.0
    if s.sky_gradient_x_e_s_px == 0 and s.sky_gradient_y_e_s_px == 0:
        return s.sky_background_e_s * T
    return _sky_map(shape, s.sky_background_e_s * T, s.sky_gradient_x_e_s_px * T,
                    s.sky_gradient_y_e_s_px * T)


def _params(scene: Scene) -> dict:
    s, nz = scene.sensor, scene.noise
    T = s.exposure_s
    return {
        "sky_e": s.sky_background_e_s * T if nz.shot else 0.0,
        "clamp_e": s.dark_current_e_s * T if (nz.dark and nz.dark_clamp) else 0.0,
        "read_e": s.read_noise_e if nz.read else 0.0,
        "gain": s.conversion_gain_e_per_dn,
        "bias": s.bias_dn,
        "adc_max": s.adc_max_dn,
        "full_well": s.full_well_e if nz.saturate else math.inf,
        "nl": s.nonlinearity_frac if math.isfinite(s.full_well_e) else 0.0,
        "fw_nl": s.full_well_e,
    }


def _nonlinear(e, nl: float, fw: float):
    """Compression near full well: e (1 - nl e / FW) (monotonic for nl <= 0.5)."""
    if nl == 0:
        return e
    return e * (1.0 - nl * np.minimum(e, fw) / fw)


def _gain(scene: Scene) -> float:
    return scene.gain_e_per_dn


def _defect_table(scene: Scene, shape, cosmic_idx, cosmic_e, rts=None):
    """Defect pixels of one frame: hot pixels (fixed), RTS pixels in their high state and
    the pixels cosmic rays hit."""
    import pandas as pd

    hot = np.flatnonzero(hot_pixel_mask(scene, shape))
    _, dark = fixed_patterns(scene, shape)
    w = shape[1]
    rows = [pd.DataFrame({"row": hot // w, "col": hot % w, "kind": "hot",
                          "charge_e": dark.reshape(-1)[hot].astype(float)})]
    if rts is not None and rts[0].size:
        on = rts[1] > 0
        rows.append(pd.DataFrame({"row": rts[0][on] // w, "col": rts[0][on] % w,
                                  "kind": "rts", "charge_e": rts[1][on]}))
    rows.append(pd.DataFrame({"row": cosmic_idx // w, "col": cosmic_idx % w, "kind": "cosmic",
                              "charge_e": np.asarray(cosmic_e, float)}))
    return pd.concat(rows, ignore_index=True)


def apply_noise_direct(clean_e, scene: Scene, rng=None, *, defects: bool = False):
    """The noise model written out draw by draw (reference for :func:`apply_noise`).

    The same physics as :func:`apply_noise` (shot, dark with RTS, cosmic rays, full well
    and non-linearity, read noise, bias and quantisation; or the paper's Gaussian noise,
    Sec. 5.1), each term drawn with plain numpy calls, so the fast path can be tested
    against it in distribution.

    Parameters
    ----------
    clean_e : array_like (H, W)
        Clean signal (e-, >= 0).
    scene : starbench.scenes.Scene
        Sensor and noise settings.
    rng : int or numpy.random.Generator, optional
        The only source of randomness.
    defects : bool
        Also return the defects table.

    Returns
    -------
    ndarray (H, W), float32
        The frame in DN.
    pandas.DataFrame
        With ``defects=True`` only: one row per hot pixel and per cosmic-ray pixel (row,
        col, kind, charge_e), as :func:`apply_noise` gives.
    """
    clean = check_frame(clean_e).astype(np.float64, copy=False)
    rng = np.random.default_rng(rng)
    s, nz = scene.sensor, scene.noise
    g = _gain(scene)
    c_idx, c_e = np.zeros(0, np.int64), np.zeros(0)
    rts = None
    if nz.mode == "physical":
        p = _params(scene)
        gain_map, dark = fixed_patterns(scene, clean.shape)
        mean = clean * gain_map + sky_map(scene, clean.shape)
        e = rng.poisson(mean).astype(np.float64) if nz.shot else mean
        if nz.dark:
            rts = _rts_extra(scene, clean.shape, rng)
            lam = dark.astype(np.float64)
            lam.reshape(-1)[rts[0]] += rts[1]
            e = e + rng.poisson(lam)
        if s.cosmic_rate_cm2_s > 0:
            c_idx, c_e = cosmic_charge(cosmic_hits(scene, clean.shape, rng), clean.shape)
            e = np.array(e, dtype=np.float64)
            e.reshape(-1)[c_idx] += c_e
        e = _nonlinear(np.minimum(e, p["full_well"]), p["nl"], p["fw_nl"])
        dn = (e - p["clamp_e"]) / g + s.bias_dn
        if p["read_e"] > 0:
            dn += rng.standard_normal(clean.shape) * (p["read_e"] / g)
    elif nz.mode == "paper":
        # Sec. 5.1: Gaussian noise added to the clean frame on a black (0 DN) background.
        dn = clean / g + rng.standard_normal(clean.shape) * nz.sigma_dn
    else:
        dn = clean / g
    out = _finish(dn, scene)
    if defects:
        return out, _defect_table(scene, clean.shape, c_idx, c_e, rts)
    return out


def _finish(dn: np.ndarray, scene: Scene) -> np.ndarray:
    nz, s = scene.noise, scene.sensor
    if nz.quantize:
        dn = np.floor(dn + 0.5)
    if nz.saturate or nz.quantize:
        np.clip(dn, 0.0, s.adc_max_dn, out=dn)
    return dn.astype(np.float32)


# --------------------------------------------------------------------------- fast path
@lru_cache(maxsize=4)
def _dark_tables(classes: tuple[int, int], sky_e: float, clamp_e: float, read_e: float,
                 gain: float, bias: float, adc_max: int, full_well: float, nl: float = 0.0,
                 fw_nl: float = 1.0):
    """:func:`_compute_dark_tables`, kept in memory and on disk (sim/_diskcache.py): the
    tables take ~0.2 s to build and are the same for every frame of a sensor."""
    args = (tuple(int(q) for q in classes), float(sky_e), float(clamp_e), float(read_e),
            float(gain), float(bias), int(adc_max), float(full_well), float(nl), float(fw_nl))
    cdf, packed = cached_arrays(
        "dark", args, lambda: _compute_dark_tables(*args),
        code=(_compute_dark_tables, _nonlinear, build_alias, pack_alias))
    return cdf, packed


def _compute_dark_tables(classes: tuple[int, int], sky_e: float, clamp_e: float,
                         read_e: float, gain: float, bias: float, adc_max: int,
                         full_well: float, nl: float = 0.0, fw_nl: float = 1.0):
    """CDF of the output DN of a pixel without star signal, for each whole-e- dark class.

    DN = clip(floor((X + N - clamp)/gain + bias + 1/2), 0, adc_max) with
    X ~ Poisson(dark + sky) capped at full well (and compressed by the non-linearity,
    k -> k (1 - nl k / FW)) and N ~ Normal(0, read_e^2), so
    P(DN <= d) = sum_k P(X = k) Phi(((d + 1/2 - bias) gain + clamp - k) / read_e).
    Returns (cdf (n_class, adc_max + 1), the packed alias-method table).
    """
    from scipy import special  # only when a table is computed, not read from the cache

    qmin, qmax = classes
    lam = np.arange(qmin, qmax + 1, dtype=np.float64) + sky_e
    spread = 12.0 * math.sqrt(max(lam.max(), 1.0)) + 20.0
    kmin = int(max(0.0, math.floor(lam.min() - spread)))
    kmax = int(math.ceil(lam.max() + spread))
    k = np.arange(kmin, kmax + 1, dtype=np.float64)
    # Poisson pmf as scipy.stats.poisson computes it (the same bits), exp(k log lam - lam -
    # ln k!), without importing scipy.stats (0.3 s of every command's start-up)
    pmf = np.exp(special.xlogy(k[:, None], lam[None, :]) - special.gammaln(k[:, None] + 1)
                 - lam[None, :])  # (nk, nq)
    if math.isfinite(full_well) and kmax >= full_well:
        fw = int(math.floor(full_well))
        over = k >= fw
        pmf[k == fw] += pmf[over & (k > fw)].sum(axis=0)
        pmf[over & (k > fw)] = 0.0
    edges_e = (np.arange(adc_max, dtype=np.float64) + 0.5 - bias) * gain + clamp_e
    k = _nonlinear(k, nl, fw_nl)
    if read_e > 0:
        phi = special.ndtr((edges_e[:, None] - k[None, :]) / read_e)  # (n_edge, nk)
    else:
        phi = (k[None, :] < edges_e[:, None]).astype(np.float64)
    cdf = np.empty((lam.size, adc_max + 1))
    cdf[:, :adc_max] = (phi @ pmf).T
    cdf[:, adc_max] = 1.0
    np.clip(cdf, 0.0, 1.0, out=cdf)
    np.maximum.accumulate(cdf, axis=1, out=cdf)
    prob, alias = build_alias(cdf)
    return cdf, pack_alias(prob, alias)


#: at most this many whole-e- background classes get an alias table (2 x 8 MB for a 10-bit
#: ADC); pixels above the range (hot pixels, bright stray light) are drawn directly
MAX_CLASSES = 1024
assert MAX_CLASSES <= 2**16  # the layout sorts classes as uint16


@dataclass(frozen=True, eq=False)
class _Layout:
    background: np.ndarray  # int32 mean dark + (gradient) sky per pixel, whole e-
    sky_e: float  # uniform sky mean (e-) not folded into ``background``
    qmin: int
    qmax: int
    order: np.ndarray  # pixels sorted by class
    starts: np.ndarray  # where each class begins in ``order``
    special: np.ndarray  # flat indices drawn directly (hot pixels, out-of-table classes)


@lru_cache(maxsize=4)
def _layout(sensor, noise, shape: tuple[int, int]) -> _Layout:
    """The per-sensor constants of the fast sampler (cached per sensor and frame shape, in
    memory and on disk: sim/_diskcache.py, keyed by the sensor, the noise switches and the
    code that builds them)."""
    shape = tuple(int(n) for n in shape)
    arrays = cached_arrays(
        "layout", (repr(sensor), repr(noise), shape),
        lambda: _compute_layout(sensor, noise, shape),
        code=(_compute_layout, fixed_patterns, _compute_patterns, hot_pixel_mask, rts_pixels,
              _rts_pixels, sky_map, _sky_map))
    bg, sky_e, qmin, qmax, order, starts, special = arrays
    for a in (bg, order, starts, special):
        a.setflags(write=False)
    return _Layout(bg, float(sky_e), int(qmin), int(qmax), order, starts, special)


def _compute_layout(sensor, noise, shape: tuple[int, int]) -> tuple[np.ndarray, ...]:
    scene = Scene(sensor=sensor, noise=noise)
    _, dark = fixed_patterns(scene, shape)
    sky = sky_map(scene, shape)
    if isinstance(sky, np.ndarray):
        bg, sky_e = (dark + sky).astype(np.int32), 0.0
    else:
        bg, sky_e = dark, float(sky)
    flat = bg.reshape(-1)
    hot = hot_pixel_mask(scene, shape).reshape(-1)
    normal = flat[~hot] if (~hot).any() else flat
    qmin = int(normal.min())
    qmax = min(int(normal.max()), qmin + MAX_CLASSES - 1)
    special = np.flatnonzero(hot | (flat > qmax)).astype(np.int64)
    special = np.union1d(special, rts_pixels(scene, shape))
    cls = (np.minimum(flat, qmax) - qmin).astype(np.int64)
    # the same stable order, by numpy's radix sort on 16-bit keys (classes < MAX_CLASSES):
    # 4x faster than a stable sort of int64 for a 1024^2 frame
    order = np.argsort(cls.astype(np.uint16), kind="stable").astype(np.int64)
    counts = np.bincount(cls, minlength=qmax - qmin + 1)
    starts = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return (np.asarray(bg, dtype=np.int32), np.array(sky_e), np.array(qmin), np.array(qmax),
            order, starts, special)


#: star pixels whose mean star signal is below this (e-) are drawn by thinning (see
#: :func:`_lit_physical`); brighter ones by one Poisson draw of their whole mean
THIN_BELOW_E = 0.5


def apply_noise(clean_e, scene: Scene, rng=None, *, defects: bool = False):
    """Noisy frame in DN from the clean signal (e-), with the scene's noise model.

    physical: e = Poisson(PRNU * signal + sky_i) + Poisson(dark_i) + cosmic-ray charge
    (dark_i: the fixed DSNU map with its hot pixels, in whole e-; sky_i: a level or a
    stray-light ramp), capped at full well, compressed by the optional non-linearity, minus
    the mean dark level if ``dark_clamp``; DN = e / gain + bias + N(0, read/gain), rounded to
    whole DN and clipped to [0, 2^bits - 1]. paper: DN = signal / paper_gain +
    N(0, sigma_dn) on a black background, rounded and clipped the same way (Sec. 5.1).
    none: DN = signal / gain.

    Parameters
    ----------
    clean_e : array_like (H, W)
        Clean signal (e-, >= 0), e.g. ``render(scene).clean_e``.
    scene : starbench.scenes.Scene
        Sensor and noise settings.
    rng : int or numpy.random.Generator, optional
        The only source of randomness.
    defects : bool
        Also return the defects table.

    Returns
    -------
    ndarray (H, W), float32
        The frame in DN (whole numbers when quantised).
    pandas.DataFrame
        With ``defects=True`` only: one row per hot pixel and per pixel a cosmic ray hit
        (row, col, kind 'hot' | 'cosmic', charge_e: mean dark signal or deposited e-), so a
        detection on a defect can be attributed.
    """
    clean = check_frame(clean_e)
    nz, s = scene.noise, scene.sensor
    if not nz.quantize or nz.mode == "none":
        return apply_noise_direct(clean, scene, rng, defects=defects)
    rng = np.random.default_rng(rng)
    if nz.mode == "physical":
        p = _params(scene)
        lay = _layout(s, nz, tuple(clean.shape))
        _, packed = _dark_tables((lay.qmin, lay.qmax), lay.sky_e, p["clamp_e"], p["read_e"],
                                  p["gain"], p["bias"], p["adc_max"], p["full_well"], p["nl"],
                                  p["fw_nl"])
        order, starts = lay.order, lay.starts
    else:  # paper: every pixel without signal has the same distribution
        g = _gain(scene)
        sig = float(nz.sigma_dn)
        _, packed = _dark_tables((0, 0), 0.0, 0.0, sig * g, g, 0.0, s.adc_max_dn, math.inf)
        order = np.arange(clean.size, dtype=np.int64)
        starts = np.array([0, clean.size], dtype=np.int64)
    out = np.empty(clean.shape, dtype=np.float32)
    flat = out.reshape(-1)
    if nz.mode == "physical":
        sample_dark_sfc(flat, sfc64_state(rng), order, starts, packed)
        if nz.shot:
            _lit_physical(clean, flat, scene, rng, lay)  # the usual case, compiled passes
        else:
            idx = np.flatnonzero(clean > 0)
            if idx.size:
                sel, dn = _lit_pixels(clean.reshape(-1)[idx], idx, scene, rng, lay)
                flat[sel] = dn
        c_idx, c_e, rts = _special_physical(clean, flat, scene, rng, lay)
        if defects:
            return out, _defect_table(scene, clean.shape, c_idx, c_e, rts)
        return out
    # paper mode draws its words from rng itself (Table 2's frames: the default_rng(seed)
    # stream)
    sample_dark(flat, rng.bit_generator.random_raw(clean.size), order, starts, packed)
    idx = np.flatnonzero(clean > 0)  # pixels with star signal (a bool mask is faster)
    if idx.size:
        sel, dn = _lit_pixels(clean.reshape(-1)[idx], idx, scene, rng, None)
        flat[sel] = dn
    if defects:
        return out, _defect_table(scene, clean.shape, np.zeros(0, np.int64), np.zeros(0))
    return out


def _special_physical(clean, out_flat, scene: Scene, rng, lay: _Layout):
    """Hot and RTS pixels, pixels beyond the alias table and pixels hit by cosmic rays,
    drawn by the direct model (their star signal included) over whatever the fast passes
    wrote. Returns the cosmic-ray pixels and their charge (e-), and the RTS pixels with their
    extra dark signal this frame."""
    s, nz = scene.sensor, scene.noise
    c_idx, c_e = np.zeros(0, np.int64), np.zeros(0)
    if s.cosmic_rate_cm2_s > 0:
        c_idx, c_e = cosmic_charge(cosmic_hits(scene, clean.shape, rng), clean.shape)
    rts = _rts_extra(scene, clean.shape, rng)
    if lay.special.size == 0 and c_idx.size == 0:
        return c_idx, c_e, rts
    idx = np.union1d(lay.special, c_idx)
    extra = np.zeros(idx.size)
    if c_idx.size:
        extra[np.searchsorted(idx, c_idx)] = c_e
    dark_extra = np.zeros(idx.size)
    if rts[0].size:
        dark_extra[np.searchsorted(idx, rts[0])] = rts[1]
    p = _params(scene)
    gain_map, _ = fixed_patterns(scene, clean.shape)
    star = clean.reshape(-1)[idx].astype(np.float64) * gain_map.reshape(-1)[idx]
    e = (rng.poisson(star + lay.sky_e).astype(np.float64) if nz.shot else star + lay.sky_e)
    e = e + rng.poisson(lay.background.reshape(-1)[idx] + dark_extra) + extra
    e = _nonlinear(np.minimum(e, p["full_well"]), p["nl"], p["fw_nl"])
    dn = (e - p["clamp_e"]) / p["gain"] + p["bias"]
    if p["read_e"] > 0:
        dn += rng.standard_normal(idx.size) * (p["read_e"] / p["gain"])
    out_flat[idx] = _finish(dn, scene)
    return c_idx, c_e, rts


@numba.njit(cache=True, nogil=True)
def _lit_prepare(clean, gain, dark, sky_e, thin_below_e):  # pragma: no cover
    """Star pixels in index order: (indices, Poisson mean to draw first, dark + sky mean,
    bright flag) for :func:`_lit_physical`."""
    n = 0
    for i in range(clean.size):
        if clean[i] > 0:
            n += 1
    idx = np.empty(n, np.int64)
    lam = np.empty(n)
    base = np.empty(n)
    bright = np.empty(n, np.bool_)
    k = 0
    for i in range(clean.size):
        if clean[i] > 0:
            star = np.float64(clean[i]) * np.float64(gain[i])
            b = np.float64(dark[i]) + sky_e
            br = star >= thin_below_e
            idx[k] = i
            base[k] = b
            bright[k] = br
            lam[k] = star + b if br else star
            k += 1
    return idx, lam, base, bright


@numba.njit(cache=True, nogil=True)
def _lit_write(out, idx, counts, bright, z, full_well, clamp_e, gain, bias, read_dn,
               adc_max, nl, fw_nl):  # pragma: no cover
    """DN of the star pixels that take the direct path (bright, or faint with star
    electrons), written into ``out``, with the direct model's arithmetic: min(e, full well),
    the non-linearity e (1 - nl e / FW), (e - clamp)/gain + bias + z read/gain, rounded to
    whole DN and clipped to the ADC range; z holds their read-noise draws in index order."""
    k = 0
    for i in range(idx.size):
        if bright[i] or counts[i] > 0:
            e = min(float(counts[i]), full_well)
            if nl != 0.0:
                e = e * (1.0 - nl * min(e, fw_nl) / fw_nl)
            dn = (e - clamp_e) / gain + bias
            dn += z[k] * read_dn
            k += 1
            dn = math.floor(dn + 0.5)
            out[idx[i]] = min(max(dn, 0.0), adc_max)


def _lit_physical(clean: np.ndarray, out_flat: np.ndarray, scene: Scene, rng,
                  lay: _Layout) -> None:
    """Star pixels in physical mode with shot noise, written into ``out_flat``: compiled
    passes around numpy's Poisson and normal draws.

    Poisson(star + dark + sky) = Poisson(dark + sky) + Poisson(star), independent. A faint
    pixel (mean star signal < ``THIN_BELOW_E``) first draws K ~ Poisson(star); when K = 0
    (most of them: the trails' far wings) its total is Poisson(dark + sky), whose DN
    distribution is exactly its dark class's, already drawn by the alias sampler, so it keeps
    that value; when K > 0 its total is K + Poisson(dark + sky). Bright pixels draw
    Poisson(star + dark + sky) at once. Either way each pixel's DN has exactly the direct
    model's distribution (tested). Hot and out-of-table pixels are drawn again afterwards
    (:func:`_special_physical`).
    """
    p = _params(scene)
    gain_map, _ = fixed_patterns(scene, clean.shape)
    idx, lam, base, bright = _lit_prepare(clean.reshape(-1), gain_map.reshape(-1),
                                          lay.background.reshape(-1), float(lay.sky_e),
                                          THIN_BELOW_E)
    if idx.size == 0:
        return
    counts = rng.poisson(lam)
    extra = ~bright & (counts > 0)
    counts[extra] += rng.poisson(base[extra])
    n_direct = int(np.count_nonzero(bright)) + int(np.count_nonzero(extra))
    z = rng.standard_normal(n_direct) if p["read_e"] > 0 else np.zeros(n_direct)
    g = float(p["gain"])
    _lit_write(out_flat, idx, counts, bright, z, float(p["full_well"]), float(p["clamp_e"]),
               g, float(p["bias"]), float(p["read_e"] / g), float(p["adc_max"]),
               float(p["nl"]), float(p["fw_nl"]))


def _lit_pixels(signal: np.ndarray, idx: np.ndarray, scene: Scene, rng, lay):
    """The direct model on the pixels that hold star signal, (pixel indices, their DN), for
    the modes :func:`_lit_physical` does not cover: physical without shot noise, and paper."""
    nz = scene.noise
    signal = signal.astype(np.float64)
    g = _gain(scene)
    if nz.mode == "physical":
        p = _params(scene)
        gain_map, _ = fixed_patterns(scene, tuple(lay.background.shape))
        star = signal * gain_map.reshape(-1)[idx]
        e = star + lay.sky_e + (rng.poisson(lay.background.reshape(-1)[idx]) if nz.dark
                                else 0.0)
        e = _nonlinear(np.minimum(e, p["full_well"]), p["nl"], p["fw_nl"])
        dn = (e - p["clamp_e"]) / g + p["bias"]
        if p["read_e"] > 0:
            dn += rng.standard_normal(idx.size) * (p["read_e"] / g)
    else:
        dn = signal / g + rng.standard_normal(signal.size) * nz.sigma_dn
    return idx, _finish(dn, scene)

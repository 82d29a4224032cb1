"""The paper's Table 2 regenerated: PSNR of every denoising method over sigma x omega.

Grid (paper §5.1): sigma in {70, 80, 90} DN x omega in {0.1, 1, 5} deg/s, the paper's noise
model (``mode="paper"``: additive Gaussian noise of ``sigma_dn`` on a black background,
rounded and clipped to the 10-bit range), every method of
:func:`starbench.processing.denoise`, mean PSNR over ``runs`` noise seeds with its standard
error, with and without the §5.1 fixed-threshold pre-segmentation.

Readings stated once (the paper leaves them open)
-------------------------------------------------
* Reference frame: the noiseless frame in DN, ``clip(clean_e / gain_e_per_dn, 0,
  adc_max_dn)``, not rounded (:func:`reference_dn`). PSNR uses ``data_range = adc_max_dn``
  (1023 DN for the STAR1000), Eq. ``10 log10(1023^2 / MSE)`` over all pixels
  (:func:`starbench.eval.psnr`). The paper does not give its peak value, so only orderings and
  trends compare with its numbers, not absolute dB.
* Pre-segmentation (§5.1: "The fixed threshold Th is used first to segment the background and
  the star object. Based on Th, different denoising methods are employed"), two readings:
  ``"mask"`` (default; the one :func:`starbench.processing.denoise` documents for its
  ``presegment_dn`` option): the method denoises the whole noisy frame and every pixel whose
  noisy value is below Th is set to 0 DN in its output; ``"input"``: the method denoises the
  segmented frame (background already set to 0 DN by the fixed threshold).
* Noise sigma given to the wavelet methods: ``"known"`` (default: the scene's ``sigma_dn``,
  the value the experiment sets, as denoising benchmarks usually do, and the same for every
  method) or ``"estimate"`` (each method's own estimate from the ``HH_1`` subband of its input,
  Eq. 5). On the clipped black background the Eq. 5 estimate is about 0.55 sigma (the clipped
  noise really has a smaller spread), and with it AdaptThr does not lead the baselines
  (docs/measurements.md gives both readings' tables).

Randomness: each frame is rendered once per omega (the renderer is deterministic) and reused
for every sigma, run and method; the noise of cell (omega, sigma) in run ``r`` comes from
``numpy.random.SeedSequence(seed, spawn_key=(round(1e6 omega), round(1e6 sigma), r))``
(:func:`noise_rng`), so a cell's noise does not depend on which other cells are computed, and
every method of a cell sees the same noisy frames (paired comparison).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from starbench.eval.paper._table2_options import (
    BASELINES,
    DEFAULT_METHODS,
    PAPER_METHODS,
    PAPER_THRESHOLD_DN,
    PRESEGMENT_CHOICES,
    SEGMENT_READINGS,
    SIGMA_SOURCES,
)

__all__ = [
    "BASELINES",
    "OMEGAS_DEG_S",
    "PAPER_METHODS",
    "PAPER_TABLE2_DB",
    "SIGMAS_DN",
    "Table2Config",
    "Table2Result",
    "advantage_shrinks",
    "mask_background",
    "noise_rng",
    "reference_dn",
    "run_table2",
    "summarize_runs",
    "table2_markdown",
    "verdict",
    "write_fig5",
]

#: Angular rates of Table 2, deg/s.
OMEGAS_DEG_S: tuple[float, ...] = (0.1, 1.0, 5.0)
#: Noise levels of Table 2, DN (paper mode).
SIGMAS_DN: tuple[float, ...] = (70.0, 80.0, 90.0)

_COLS = ("noisy", "fixed", "bayes", "sure", "lowpass", "adaptthr")
_PAPER_ROWS = {
    # (omega deg/s, sigma DN): Noise image, Fixed (Th = 128), BayesShrink, SureShrink,
    # Lowpass filter, AdaptThr -- PSNR in dB as printed.
    (0.1, 70.0): (22.15, 25.27, 28.56, 28.89, 30.15, 35.20),
    (0.1, 80.0): (17.57, 24.78, 27.78, 27.15, 28.53, 34.03),
    (0.1, 90.0): (15.20, 24.42, 27.43, 26.45, 27.85, 32.56),
    (1.0, 70.0): (17.52, 24.52, 26.15, 26.53, 26.34, 32.79),
    (1.0, 80.0): (16.13, 23.68, 25.42, 24.78, 25.89, 32.21),
    (1.0, 90.0): (14.00, 23.06, 24.77, 24.02, 25.09, 30.04),
    (5.0, 70.0): (15.73, 20.79, 20.46, 20.71, 21.16, 22.23),
    (5.0, 80.0): (14.08, 20.23, 18.58, 19.33, 19.54, 20.56),
    (5.0, 90.0): (12.42, 17.01, 17.17, 17.07, 18.12, 18.16),
}
#: Table 2 of the paper, transcribed: ``{(omega_deg_s, sigma_dn): {method: psnr_db}}``.
#: Source: "Blurred star image processing for star sensors under dynamic conditions",
#: Sensors 12(5) (2012) 6712, §5.1, Table 2 ("Comparison of PSNR for each method with various
#: sigma and w"; averages of four runs). The paper gives no PSNR peak value.
PAPER_TABLE2_DB: dict[tuple[float, float], dict[str, float]] = {
    key: dict(zip(_COLS, vals, strict=True)) for key, vals in _PAPER_ROWS.items()
}


# --------------------------------------------------------------------------- pure pieces
def reference_dn(clean_e: np.ndarray, *, gain_e_per_dn: float, adc_max_dn: float) -> np.ndarray:
    """The noiseless frame in DN that PSNR is measured against.

    ``clip(clean_e / gain_e_per_dn, 0, adc_max_dn)`` in float64: the paper-mode noise model
    without its noise (the same gain and the same saturation), but not rounded to whole DN, so
    that the reference carries no quantisation error of its own.

    Parameters
    ----------
    clean_e : ndarray
        Stars' signal in electrons (``Frame.clean_e``).
    gain_e_per_dn : float
        Conversion gain, e-/DN.
    adc_max_dn : float
        ADC full scale, DN.

    Returns
    -------
    ndarray
        Reference frame, DN, float64.
    """
    return np.clip(np.asarray(clean_e, dtype=np.float64) / gain_e_per_dn, 0.0, adc_max_dn)


def noise_rng(seed: int, omega_deg_s: float, sigma_dn: float, run: int) -> np.random.Generator:
    """Generator for the noise of cell (``omega_deg_s``, ``sigma_dn``) in run ``run``.

    ``SeedSequence(seed, spawn_key=(round(1e6 omega), round(1e6 sigma), run))``: the point is
    keyed by its values (to the micro-unit), so subsets of the grid reproduce the same frames.

    Parameters
    ----------
    seed : int
        The run's seed.
    omega_deg_s : float
        The cell's angular rate, deg/s.
    sigma_dn : float
        The cell's noise sigma, DN.
    run : int
        Run index within the cell.

    Returns
    -------
    numpy.random.Generator
        The cell's noise generator, the same whichever other cells are computed.
    """
    from starbench.eval._frame import noise_rng as frame_noise_rng

    key = (round(1e6 * float(omega_deg_s)), round(1e6 * float(sigma_dn)), int(run))
    return frame_noise_rng(int(seed), spawn_key=key)


def mask_background(denoised: np.ndarray, noisy: np.ndarray, *, threshold_dn: float):
    """§5.1 pre-segmentation, ``"mask"`` reading: 0 DN where the *noisy* frame is below
    ``threshold_dn``, the method's estimate elsewhere. The same rule as
    ``denoise(..., presegment_dn=threshold_dn)``, applied to an output already computed.

    Parameters
    ----------
    denoised : numpy.ndarray
        The method's output, DN.
    noisy : numpy.ndarray
        The noisy frame it was computed from, DN (same shape).
    threshold_dn : float
        The fixed threshold Th, DN.

    Returns
    -------
    numpy.ndarray
        ``denoised`` with the background set to 0, in ``denoised``'s dtype.
    """
    return np.where(noisy < threshold_dn, np.zeros((), dtype=denoised.dtype), denoised)


def summarize_runs(per_run: pd.DataFrame) -> pd.DataFrame:
    """Mean PSNR and its standard error over runs, one row per (omega, sigma, method, presegment).

    Parameters
    ----------
    per_run : DataFrame
        Columns ``omega_deg_s, sigma_dn, method, presegment, run, psnr_db``.

    Returns
    -------
    DataFrame
        Columns ``omega_deg_s, sigma_dn, method, presegment, psnr_db`` (mean over runs),
        ``psnr_se_db`` (sample standard deviation, ddof = 1, over sqrt(runs); NaN for one run)
        and ``runs``, in the order the groups first appear.
    """
    keys = ["omega_deg_s", "sigma_dn", "method", "presegment"]
    g = per_run.groupby(keys, sort=False)["psnr_db"]
    out = g.agg(psnr_db="mean", sd="std", runs="count").reset_index()
    out["psnr_se_db"] = out["sd"] / np.sqrt(out["runs"])
    return out[[*keys, "psnr_db", "psnr_se_db", "runs"]]


def verdict(per_run: pd.DataFrame, *, presegment: bool, method: str = "adaptthr",
            baselines: Sequence[str] = BASELINES) -> pd.DataFrame:
    """AdaptThr against its baselines, per cell: the paper's claim made testable.

    For every (omega, sigma) cell: ``margin_db`` = mean over runs of ``method``'s PSNR minus the
    best baseline's mean PSNR, ``best_baseline``, the paired standard error of that difference
    (``margin_se_db``; NaN for one run) and ``holds`` = ``margin_db >= 0`` (``method`` is at
    least as good as *each* baseline on the mean, the issue's criterion).

    Parameters
    ----------
    per_run : DataFrame
        As for :func:`summarize_runs`; must hold ``method`` and the baselines.
    presegment : bool
        Which half of the table to judge.
    method : str
        The method under test.
    baselines : sequence of str
        The methods it must match or beat.

    Returns
    -------
    DataFrame
        Columns ``omega_deg_s, sigma_dn, best_baseline, margin_db, margin_se_db, holds``.
    """
    need = {method, *baselines}
    sub = per_run[per_run["presegment"] == presegment]
    missing = sorted(need - set(sub["method"]))
    if missing:
        msg = f"verdict needs methods {sorted(need)}; missing {missing}"
        raise ValueError(msg)
    wide = sub.pivot_table(index=["omega_deg_s", "sigma_dn", "run"], columns="method",
                           values="psnr_db")
    rows = []
    for (omega, sigma), cell in wide.groupby(level=["omega_deg_s", "sigma_dn"]):
        means = cell[list(baselines)].mean()
        best = str(means.idxmax())
        diff = cell[method] - cell[best]
        n = int(diff.size)
        se = float(diff.std(ddof=1) / math.sqrt(n)) if n > 1 else math.nan
        margin = float(cell[method].mean() - means[best])
        rows.append({"omega_deg_s": float(omega), "sigma_dn": float(sigma),
                     "best_baseline": best, "margin_db": margin, "margin_se_db": se,
                     "holds": bool(margin >= 0.0)})
    return pd.DataFrame(rows)


def advantage_shrinks(v: pd.DataFrame, *, high_omega_deg_s: float = 5.0
                      ) -> dict[float, bool | None]:
    """Per sigma: is the margin at ``high_omega_deg_s`` below the smallest margin at the lower
    rates (the paper's "the advantage shrinks at omega = 5 deg/s")?

    Parameters
    ----------
    v : pandas.DataFrame
        A :func:`verdict` table (``sigma_dn``, ``omega_deg_s``, ``margin_db``).
    high_omega_deg_s : float
        The rate at which the advantage should have shrunk, deg/s.

    Returns
    -------
    dict
        sigma (DN) -> True or False; ``None`` where there is no advantage to shrink (a margin
        at a lower rate is negative) or the grid lacks ``high_omega_deg_s`` or a lower rate.
    """
    out: dict[float, bool | None] = {}
    for sigma, cells in v.groupby("sigma_dn"):
        hi = cells[np.isclose(cells["omega_deg_s"], high_omega_deg_s)]["margin_db"]
        lo = cells[cells["omega_deg_s"] < high_omega_deg_s]["margin_db"]
        if not (len(hi) and len(lo)) or float(lo.min()) < 0.0:
            out[float(sigma)] = None
        else:
            out[float(sigma)] = bool(float(hi.iloc[0]) < float(lo.min()))
    return out


# --------------------------------------------------------------------------- runner
@dataclass(frozen=True)
class Table2Config:
    """What :func:`run_table2` computes; every field is a CLI option of ``eval table2``.

    Attributes
    ----------
    scene : str
        Scene name or TOML path; run in the paper noise mode whatever it says.
    axis : str
        Rotation axis in the sensor frame (``x``, ``y``, ``z`` or ``X,Y,Z``).
    runs : int
        Noise seeds per cell (>= 1; the paper averages four).
    seed : int
        The run's seed (>= 0), keyed per cell by :func:`noise_rng`.
    methods : tuple of str
        Distinct names among ``"noisy"`` (the noisy frame itself) and
        :func:`starbench.processing.denoise`'s methods.
    presegment : {"both", "no", "yes"}
        The table with and without the §5.1 fixed-threshold pre-segmentation (default
        ``"both"``), or one of them.
    segment_reading : {"mask", "input"}
        How pre-segmentation is read (module notes): the output masked where the noisy
        frame is below ``threshold_dn``, or the method given the segmented frame.
    sigma_source : {"known", "estimate"}
        The noise sigma given to the wavelet methods: the scene's ``sigma_dn``, or each
        method's own Eq. 5 estimate (module notes).
    threshold_dn : float
        Pre-segmentation threshold Th, DN (> 0; the paper's 128).
    omegas_deg_s : tuple of float
        Angular rates of the grid, deg/s (each finite and >= 0).
    sigmas_dn : tuple of float
        Noise levels of the grid, DN (each finite and >= 0).

    Raises
    ------
    ValueError
        A field outside its rule, named with the rule and the value.
    """

    scene: str = "star1000"
    axis: str = "z"
    runs: int = 4
    seed: int = 0
    methods: tuple[str, ...] = DEFAULT_METHODS
    presegment: str = "both"
    segment_reading: str = "mask"
    sigma_source: str = "known"
    threshold_dn: float = PAPER_THRESHOLD_DN
    omegas_deg_s: tuple[float, ...] = OMEGAS_DEG_S
    sigmas_dn: tuple[float, ...] = SIGMAS_DN

    def __post_init__(self):
        from starbench.processing import DENOISE_METHODS

        if isinstance(self.runs, bool) or not isinstance(self.runs, int) or self.runs < 1:
            msg = f"runs must be an integer >= 1, got {self.runs!r}"
            raise ValueError(msg)
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            msg = f"seed must be an integer >= 0, got {self.seed!r}"
            raise ValueError(msg)
        valid = sorted({"noisy", *DENOISE_METHODS})
        bad = [m for m in self.methods if m not in valid]
        if bad or not self.methods or len(set(self.methods)) != len(self.methods):
            msg = (f"methods must be distinct names from {valid}, got {list(self.methods)!r}")
            raise ValueError(msg)
        for name, choices in (("presegment", PRESEGMENT_CHOICES),
                              ("segment_reading", SEGMENT_READINGS),
                              ("sigma_source", SIGMA_SOURCES)):
            if getattr(self, name) not in choices:
                msg = f"{name} must be one of {list(choices)}, got {getattr(self, name)!r}"
                raise ValueError(msg)
        if not (isinstance(self.threshold_dn, int | float) and math.isfinite(self.threshold_dn)
                and self.threshold_dn > 0):
            msg = f"threshold_dn must be a finite number > 0 DN, got {self.threshold_dn!r}"
            raise ValueError(msg)
        for name, unit in (("omegas_deg_s", "deg/s"), ("sigmas_dn", "DN")):
            vals = getattr(self, name)
            if not vals or any(not (math.isfinite(v) and v >= 0) for v in vals):
                msg = f"{name} must be a non-empty list of finite numbers >= 0 {unit}, got {vals!r}"
                raise ValueError(msg)

    @property
    def presegment_flags(self) -> tuple[bool, ...]:
        return {"both": (False, True), "no": (False,), "yes": (True,)}[self.presegment]


@dataclass
class Table2Result:
    """Output of :func:`run_table2`: per-run PSNRs, their summary and the Fig. 5 crops.

    Attributes
    ----------
    config : Table2Config
        What was computed.
    per_run : pandas.DataFrame
        One row per (omega, sigma, method, presegment, run): ``omega_deg_s``,
        ``sigma_dn``, ``method``, ``presegment`` (bool), ``run``, ``psnr_db``.
    rows : pandas.DataFrame
        :func:`summarize_runs` of ``per_run`` with ``paper_psnr_db`` (NaN where the paper
        has no number) and ``axis``.
    fig5 : dict
        The Fig. 5 crops, ``crops`` (``"clean"`` and ``(method, presegment)`` -> 2-D DN
        array), with the frame's ``omega_deg_s``, ``sigma_dn``, ``axis`` and the star's
        ``tyc_id``, ``v_mag``, ``x_px``, ``y_px``; empty when no star qualified or the
        figure was skipped.
    noise : pandas.DataFrame
        Eq. 5's noise estimate on each raw noisy frame: ``omega_deg_s``, ``sigma_dn``,
        ``run``, ``sigma_est_dn``.
    """

    config: Table2Config
    per_run: pd.DataFrame
    rows: pd.DataFrame
    fig5: dict = field(default_factory=dict)
    #: Eq. 5's noise estimate on each raw noisy frame: omega_deg_s, sigma_dn, run,
    #: sigma_est_dn.
    noise: pd.DataFrame = field(default_factory=pd.DataFrame)


def _method_options(method: str, scene, cfg: Table2Config) -> dict:
    from starbench.processing import WAVELET_METHODS

    opts: dict = {}
    if method == "fixed":
        opts["threshold_dn"] = float(cfg.threshold_dn)
    if method in WAVELET_METHODS and cfg.sigma_source == "known":
        opts["sigma_dn"] = float(scene.noise.sigma_dn)
    return opts


def _denoised_pair(noisy: np.ndarray, method: str, scene, cfg: Table2Config):
    """``{presegment_flag: denoised frame}`` for one method and one noisy frame."""
    from starbench.processing import denoise

    out: dict[bool, np.ndarray] = {}
    flags = cfg.presegment_flags
    if method == "noisy":
        if False in flags:
            out[False] = noisy
        return out  # the pre-segmented noisy frame is the "fixed" method itself
    opts = _method_options(method, scene, cfg)
    th = float(cfg.threshold_dn)
    plain = denoise(noisy, method, **opts) if (False in flags or cfg.segment_reading == "mask") \
        else None
    if False in flags:
        out[False] = plain
    if True in flags:
        if cfg.segment_reading == "mask":
            out[True] = mask_background(plain, noisy, threshold_dn=th)
        else:
            segmented = denoise(noisy, "fixed", threshold_dn=th)
            out[True] = denoise(segmented, method, **opts)
    return out


def _fig5_star(labels: pd.DataFrame, shape, *, half_px: int, gain: float) -> pd.Series | None:
    """The star Fig. 5 is cropped around: wholly in frame, its trail at least ``half_px`` from
    the edges, and its noiseless peak the median of such stars' peaks (a typical star, neither
    the saturated brightest nor one lost in the noise)."""
    h, w = shape
    lab = labels
    xs = lab[["x_start_px", "x_end_px"]]
    ys = lab[["y_start_px", "y_end_px"]]
    ok = ((lab["in_frame_fraction"] > 0.999) & (xs.min(axis=1) >= half_px)
          & (xs.max(axis=1) <= w - 1 - half_px) & (ys.min(axis=1) >= half_px)
          & (ys.max(axis=1) <= h - 1 - half_px))
    cand = lab[ok]
    if cand.empty:
        return None
    peak_dn = cand["peak_e"] / gain
    return cand.loc[(peak_dn - peak_dn.median()).abs().idxmin()]


def run_table2(cfg: Table2Config, *, progress: bool = True, fig5_omega_deg_s: float = 0.6,
               fig5_sigma_dn: float = 90.0, fig5_half_px: int = 24) -> Table2Result:
    """Compute Table 2 (and the Fig. 5 crops) for ``cfg``.

    Parameters
    ----------
    cfg : Table2Config
        Grid, methods, readings, runs and seed.
    progress : bool
        Show a tqdm bar (on stderr) over the noisy frames.
    fig5_omega_deg_s, fig5_sigma_dn : float
        The Fig. 5 frame: the paper shows sigma = 90 at w = 0.6 deg/s; rendered once more, noise
        from run 0. ``fig5_omega_deg_s=None`` skips the figure.
    fig5_half_px : int
        Half side of the Fig. 5 crop, px.

    Returns
    -------
    Table2Result
        ``per_run``: one row per (omega, sigma, method, presegment, run); ``rows``: the
        summary of :func:`summarize_runs` with ``paper_psnr_db`` (NaN where the paper has no
        number) and ``axis``.
    """
    import sys

    from tqdm import tqdm

    from starbench.eval import psnr
    from starbench.processing import estimate_noise_sigma
    from starbench.scenes import load_scene
    from starbench.sim import apply_noise, field_stars, render

    base = load_scene(cfg.scene, mode="paper", axis=cfg.axis)
    sensor = base.sensor
    gain, adc_max = base.gain_e_per_dn, float(sensor.adc_max_dn)  # the paper mode's gain
    stars = field_stars(base)  # the field does not depend on omega or sigma
    records = []
    noise_records = []
    total = len(cfg.omegas_deg_s) * len(cfg.sigmas_dn) * cfg.runs
    bar = tqdm(total=total, desc="table2 frames", unit="frame", file=sys.stderr,
               disable=not progress, leave=False)
    try:
        for omega in cfg.omegas_deg_s:
            frame = render(base.replace(omega_deg_s=float(omega)), stars)
            clean = reference_dn(frame.clean_e, gain_e_per_dn=gain, adc_max_dn=adc_max)
            for sigma in cfg.sigmas_dn:
                scene = base.replace(omega_deg_s=float(omega), sigma_dn=float(sigma))
                for run in range(cfg.runs):
                    noisy = apply_noise(frame.clean_e, scene,
                                        noise_rng(cfg.seed, omega, sigma, run))
                    noise_records.append({"omega_deg_s": float(omega), "sigma_dn": float(sigma),
                                          "run": run, "sigma_est_dn": estimate_noise_sigma(noisy)})
                    for method in cfg.methods:
                        for flag, img in _denoised_pair(noisy, method, scene, cfg).items():
                            records.append({
                                "omega_deg_s": float(omega), "sigma_dn": float(sigma),
                                "method": method, "presegment": flag, "run": run,
                                "psnr_db": psnr(clean, img, data_range=adc_max)})
                    bar.update(1)
    finally:
        bar.close()
    per_run = pd.DataFrame.from_records(records)
    rows = summarize_runs(per_run)
    rows["paper_psnr_db"] = [
        PAPER_TABLE2_DB.get((o, s), {}).get(m, math.nan)
        for o, s, m in zip(rows["omega_deg_s"], rows["sigma_dn"], rows["method"], strict=True)]
    rows["axis"] = base.motion.axis_name
    fig5: dict = {}
    if fig5_omega_deg_s is not None:
        scene = base.replace(omega_deg_s=float(fig5_omega_deg_s), sigma_dn=float(fig5_sigma_dn))
        frame = render(scene, stars)
        star = _fig5_star(frame.labels, frame.clean_e.shape, half_px=fig5_half_px, gain=gain)
        if star is not None:
            noisy = apply_noise(frame.clean_e, scene,
                                noise_rng(cfg.seed, fig5_omega_deg_s, fig5_sigma_dn, 0))
            cx, cy = round(float(star["x_mid_px"])), round(float(star["y_mid_px"]))
            sl = (slice(cy - fig5_half_px, cy + fig5_half_px + 1),
                  slice(cx - fig5_half_px, cx + fig5_half_px + 1))
            crops = {"clean": reference_dn(frame.clean_e, gain_e_per_dn=gain,
                                           adc_max_dn=adc_max)[sl]}
            for method in cfg.methods:
                for flag, img in _denoised_pair(noisy, method, scene, cfg).items():
                    crops[(method, flag)] = np.asarray(img)[sl]
            fig5 = {"crops": crops, "omega_deg_s": float(fig5_omega_deg_s),
                    "sigma_dn": float(fig5_sigma_dn), "tyc_id": str(star["tyc_id"]),
                    "v_mag": float(star["v_mag"]), "x_px": cx, "y_px": cy,
                    "axis": base.motion.axis_name}
    return Table2Result(config=cfg, per_run=per_run, rows=rows, fig5=fig5,
                        noise=pd.DataFrame.from_records(noise_records))


# --------------------------------------------------------------------------- reports
def _fmt(v: float, se: float | None = None) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "—"
    if math.isinf(v):
        return "inf"
    if se is None or math.isnan(se):
        return f"{v:.2f}"
    return f"{v:.2f} ± {se:.2f}"


def _readings_line(cfg: Table2Config, axis_name: str) -> str:
    return (f"scene `{cfg.scene}`, paper noise mode, axis {axis_name}, {cfg.runs} run(s), "
            f"seed {cfg.seed}; pre-segmentation Th = {cfg.threshold_dn:g} DN, reading "
            f"`{cfg.segment_reading}`; wavelet sigma `{cfg.sigma_source}`; PSNR against "
            "clip(clean_e / gain, 0, 1023) DN with data_range 1023 DN")


def table2_markdown(result: Table2Result) -> str:
    """Markdown report: one table per pre-segmentation setting (ours ± SE, the paper's number
    in brackets), then, when AdaptThr and the baselines were run, the verdict on the paper's
    claims (AdaptThr ahead at omega <= 1 deg/s; its margin shrinking at 5 deg/s).

    Parameters
    ----------
    result : Table2Result
        The output of :func:`run_table2`.

    Returns
    -------
    str
        The report, with the readings used and the Eq. 5 noise estimates stated at the top.
    """
    cfg, rows = result.config, result.rows
    axis_name = str(rows["axis"].iloc[0]) if len(rows) else cfg.axis
    methods = list(cfg.methods)
    lines = ["# Table 2 regenerated", "", _readings_line(cfg, axis_name), "",
             "Cells: our mean PSNR ± standard error (dB) [the paper's Table 2]. The paper's "
             "peak value is unknown: compare orderings and trends, not absolute dB.", ""]
    if len(result.noise):
        est = result.noise.groupby("sigma_dn")["sigma_est_dn"].mean()
        lines += ["Eq. 5 noise estimate on the raw noisy frames (mean over omega and runs): "
                  + ", ".join(f"σ {s:g} DN → {e:.1f} DN" for s, e in est.items())
                  + " (the black background clips the noise at 0 DN, which narrows it).", ""]
    for flag in cfg.presegment_flags:
        sub = rows[rows["presegment"] == flag]
        shown = [m for m in methods if not (flag and m == "noisy")]
        title = ("with the §5.1 fixed-threshold pre-segmentation" if flag
                 else "without pre-segmentation")
        lines += [f"## {title}", "",
                  "| ω (°/s) | σ (DN) | " + " | ".join(shown) + " |",
                  "|---|---|" + "---|" * len(shown)]
        for (omega, sigma), cell in sub.groupby(["omega_deg_s", "sigma_dn"], sort=False):
            by = cell.set_index("method")
            vals = []
            for m in shown:
                r = by.loc[m]
                txt = _fmt(float(r["psnr_db"]), float(r["psnr_se_db"]))
                if not math.isnan(float(r["paper_psnr_db"])):
                    txt += f" [{float(r['paper_psnr_db']):.2f}]"
                vals.append(txt)
            lines.append(f"| {omega:g} | {sigma:g} | " + " | ".join(vals) + " |")
        lines.append("")
        if {"adaptthr", *BASELINES} <= set(methods):
            v = verdict(result.per_run, presegment=flag)
            low = v[v["omega_deg_s"] <= 1.0]
            lines.append("AdaptThr minus the best of fixed/bayes/sure/lowpass (dB, paired SE): "
                         + "; ".join(
                             f"ω {r.omega_deg_s:g} σ {r.sigma_dn:g}: "
                             f"{_fmt(r.margin_db, r.margin_se_db)} vs {r.best_baseline}"
                             for r in v.itertuples()))
            lines.append("")
            ok = bool(low["holds"].all()) if len(low) else False
            lines.append(f"- AdaptThr ≥ each of fixed, bayes, sure, lowpass in every ω ≤ 1 °/s "
                         f"cell: **{'yes' if ok else 'no'}** "
                         f"({int(low['holds'].sum())} of {len(low)} cells)")
            sh = advantage_shrinks(v)
            if sh:
                word = {True: "yes", False: "no", None: "n/a (no advantage at ω ≤ 1)"}
                lines.append("- Its margin at ω = 5 °/s below its smallest margin at ω ≤ 1 °/s: "
                             + ", ".join(f"σ {s:g}: {word[b]}" for s, b in sh.items()))
            lines.append("")
    return "\n".join(lines)


def write_fig5(result: Table2Result, path) -> Path | None:
    """Fig. 5 of the paper: the noisy crop and each method's result around one star, one row
    per pre-segmentation setting, on one grey scale (0 to the clean crop's maximum, DN).

    Parameters
    ----------
    result : Table2Result
        The output of :func:`run_table2`, with its ``fig5`` crops.
    path : str or pathlib.Path
        The image file to write (folder created; the format from its suffix).

    Returns
    -------
    pathlib.Path or None
        ``path`` as written; None if no star qualified for the crop (nothing is written).
    """
    fig5 = result.fig5
    if not fig5:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    crops = fig5["crops"]
    flags = result.config.presegment_flags
    methods = list(result.config.methods)
    ncol = 1 + len(methods)
    fig, axes = plt.subplots(len(flags), ncol, figsize=(1.9 * ncol, 2.2 * len(flags) + 0.5),
                             squeeze=False, dpi=110)
    vmax = max(float(crops["clean"].max()), 1.0)
    for i, flag in enumerate(flags):
        panels = [("clean (reference)", crops["clean"])]
        for m in methods:
            img = crops.get((m, flag))
            if img is None and m == "noisy":
                img = crops.get(("noisy", False))
            panels.append((m, img))
        for ax, (name, img) in zip(axes[i], panels, strict=True):
            ax.set_xticks([])
            ax.set_yticks([])
            if img is None:
                ax.axis("off")
                continue
            ax.imshow(img, cmap="gray", vmin=0.0, vmax=vmax, interpolation="nearest")
            ax.set_title(name, fontsize=8)
        axes[i][0].set_ylabel("pre-segmented" if flag else "no pre-segmentation", fontsize=8)
    fig.suptitle(
        f"Fig. 5 regenerated: σ = {fig5['sigma_dn']:g} DN, ω = {fig5['omega_deg_s']:g} °/s "
        f"about {fig5['axis']}, TYC {fig5['tyc_id']} (V = {fig5['v_mag']:.2f}) at "
        f"x = {fig5['x_px']}, y = {fig5['y_px']} px; grey 0–{vmax:.0f} DN", fontsize=9)
    from starbench.eval.viz._plotting import save_figure

    return save_figure(fig, path)

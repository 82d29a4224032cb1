"""Global vs rolling-shutter frames, restored with and without knowing the read-out.

For each rotation axis, rate and run the same field is rendered twice -- with the scene's
sensor read out globally and row by row (``scene.sensor.readout``) -- and given the
same noise draw (``SeedSequence([seed, axis index, rate index, run])``). Each frame is
processed blurred (``method="none"``) and restored (``restore_method``); the rolling frame is
restored twice: rolling-aware (each star's PSF over its own rows' window) and rolling-unaware
(the frame treated as a global-shutter one). Scores are those of
the one scorer, :func:`starbench.eval.score`: mean |dx| + |dy| of the stars wholly in the
frame against the truth instant the method estimates (per star: when its rows opened, or
its light centre), lost and false detections, and the attitude error at the instant the
processing states (mid-frame for rolling-aware).

About x the stars run down the columns, along the read-out (``readout_direction='down'``):
trails are stretched to v T / (1 - v tau); about y they run along the rows, across it, and
are sheared by v tau.

Comparison convention (what "the same restoration on a global-shutter frame" means here):
the two frames have the same sensor, exposure T, sky and noise draw; each is scored against
its own truth -- a star's position when *its* rows opened (``x_start_px``/``y_start_px``:
t = 0 on the global frame, its ``t_first_s`` on the rolling one). The headline is
:func:`paired_errors`: the stars wholly in both frames and found in both (same catalogue id,
same run), because the pooled means (:func:`pooled_errors`) average different stars -- the
rolling frame has fewer stars wholly in frame (along the read-out its rows show a shorter strip
of sky) and finds others. At the scene's fixed pointing only two or three bright stars survive
restoration at 10 deg/s, the same in every run, so runs there are noise draws on those stars;
``attitudes='random'`` gives every run its own pointing, and the comparison is over many
stars. A rolling frame is not the same measurement as a global one: along the read-out each
star is exposed T / (1 - v tau) (flux and trail 5.9 % larger at 10 deg/s for star1000). With
``matched_exposure`` a control variant restores a global frame exposed that long
(:data:`MATCHED_VARIANT`), the physical twin of the rolling frame.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

__all__ = ["ATTITUDES", "MATCHED_VARIANT", "ROLLING_COLUMNS", "STAR_COLUMNS", "VARIANTS",
           "matched_exposure_s", "paired_errors", "plot_rolling", "pooled_errors",
           "rolling_rows"]

log = logging.getLogger("starbench")

#: (variant name, frame read-out, processing method key, readout_aware)
VARIANTS = (
    ("global blurred", "global", "none", True),
    ("global restored", "global", "restore", True),
    ("rolling blurred", "rolling", "none", True),
    ("rolling restored, rolling-aware", "rolling", "restore", True),
    ("rolling restored, rolling-unaware", "rolling", "restore", False),
)
#: where each run points: the scene's pointing, or one drawn per run
ATTITUDES = ("fixed", "random")
#: the control variant of ``matched_exposure``: a global frame exposed T / (1 - v_y tau), the
#: rolling frame's own per-star window at the principal point
MATCHED_VARIANT = ("global restored, exposure-matched", "global_matched", "restore", True)
STAR_COLUMNS = ["axis", "omega_deg_s", "run", "variant", "tyc_id", "abs_sum_px", "dx_px",
                "dy_px", "v_mag", "electrons", "truth_y_px"]
ROLLING_COLUMNS = ["axis", "omega_deg_s", "run", "variant", "readout", "readout_aware",
                   "centroid_err_px", "found", "lost", "false", "n_truth",
                   "attitude_err_arcsec"]


def matched_exposure_s(scene) -> float:
    """How long the star at the principal point of ``scene``'s rolling frame is exposed:
    T / (1 - (d t_row/dy) v_y), since the row under a star moving with the read-out closes
    later (and one moving against it earlier).

    v_y is the star's image velocity there, px/s, from a finite difference of the exact
    track over 1 ms.

    Parameters
    ----------
    scene : starbench.scenes.Scene
        A scene with a rolling read-out (a global one, or no rotation, gives T itself).

    Returns
    -------
    float
        The star's exposure window, s.
    """
    from starbench.sim import camera_for, rotate_about

    s = scene.sensor
    w = np.asarray(scene.motion.omega_rad_s, dtype=float)
    wmag = float(np.linalg.norm(w))
    if wmag == 0 or s.row_time_rate_s_px == 0:
        return float(s.exposure_s)
    cam = camera_for(scene)
    dt_s = 1e-3
    v = rotate_about(np.array([[0.0, 0.0, 1.0]] * 2), w / wmag, -wmag * np.array([0.0, dt_s]))
    _, y = cam.project(v)
    vy_px_s = float(y[1] - y[0]) / dt_s
    return float(s.exposure_s / (1.0 - s.row_time_rate_s_px * vy_px_s))


def rolling_rows(*, omegas_deg_s, axes=("x", "y"), runs: int = 2, seed: int = 0,
                 scene: str = "star1000_rolling", restore_method: str = "wiener",
                 progress: bool = True, star_rows: bool = False,
                 matched_exposure: bool = False, attitudes: str = "random"):
    """Score global against rolling-shutter frames, blurred and restored, over axes and rates.

    One row per (axis, rate, run, variant) of :data:`VARIANTS`; the global and rolling frames
    of a (axis, rate, run) share their field and noise draw (module notes). With
    ``star_rows`` also one row per found star wholly in the frame (:data:`STAR_COLUMNS`), for
    paired comparisons. ``matched_exposure`` adds :data:`MATCHED_VARIANT` where the rolling
    window differs from T by more than 0.1 %. ``attitudes='random'`` points run r at an
    attitude drawn uniformly on SO(3) (``random_pointing``, ``SeedSequence([seed, r, 1])``,
    the dataset recipe), the same for every axis and rate: the frames then hold different
    stars, where ``'fixed'`` (the scene's pointing) repeats the same few bright stars under
    new noise.

    Parameters
    ----------
    omegas_deg_s : iterable of float
        Angular rates, deg/s.
    axes : iterable of str
        Rotation axes (``x``: trails along the read-out, ``y``: across it).
    runs : int
        Frames per (axis, rate) and read-out (>= 1).
    seed : int
        The run's seed.
    scene : str
        Scene name or TOML path, its sensor read out both ways (a global-shutter scene is
        given a rolling read-out for the rolling frames).
    restore_method : str
        Processing method of the restored variants (``wiener``, ``richardson_lucy``).
    progress : bool
        Show a progress bar on stderr.
    star_rows : bool
        Also return the per-star table.
    matched_exposure : bool
        Add the exposure-matched global control variant.
    attitudes : {'random', 'fixed'}
        Where each run points (:data:`ATTITUDES`).

    Returns
    -------
    pandas.DataFrame or tuple of pandas.DataFrame
        The rows (:data:`ROLLING_COLUMNS`: ``centroid_err_px`` mean |dx| + |dy| of the stars
        wholly in frame, px; ``found``, ``lost``, ``false``, ``n_truth``;
        ``attitude_err_arcsec``); with ``star_rows`` (rows, stars).

    Raises
    ------
    ValueError
        ``runs`` not a whole number >= 1, or an unknown ``attitudes``.
    """
    import pandas as pd
    from tqdm import tqdm

    from starbench.eval._frame import make_frame
    from starbench.eval._score import score
    from starbench.processing import ProcessOptions, prepare_frame, process
    from starbench.scenes import load_scene
    from starbench.sim import calibration_for, field_stars, render

    if not (int(runs) == runs and runs >= 1):
        msg = f"runs must be an integer >= 1, got {runs!r}"
        raise ValueError(msg)
    if attitudes not in ATTITUDES:
        msg = f"attitudes only takes values from: {sorted(ATTITUDES)}, got {attitudes!r}"
        raise ValueError(msg)
    index = None
    if attitudes == "random":
        from starbench.catalog import star_index_for
        from starbench.eval._identify import random_pointing

        index = star_index_for(None)
    base = load_scene(scene)
    if base.sensor.readout != "rolling":
        base = base.replace(readout="rolling")
    variants = VARIANTS + ((MATCHED_VARIANT,) if matched_exposure else ())
    rows, stars_out = [], []
    jobs = [(a, ax, i, om, r) for a, ax in enumerate(axes) for i, om in enumerate(omegas_deg_s)
            for r in range(int(runs))]
    stars_cache: dict = {}
    for a, ax, i, om, r in tqdm(jobs, disable=not progress, desc="rolling", unit="point"):
        here = base
        if attitudes == "random":
            ra, dec, roll = random_pointing(int(seed), r)
            here = base.replace(ra_deg=ra, dec_deg=dec, roll_deg=roll)
        scenes = {ro: here.replace(axis=ax, omega_deg_s=float(om), readout=ro)
                  for ro in ("global", "rolling")}
        if matched_exposure:
            t_m = matched_exposure_s(scenes["rolling"])
            if abs(t_m / base.sensor.exposure_s - 1.0) > 1e-3:
                scenes["global_matched"] = scenes["global"].replace(exposure_s=t_m)
        key = (ax, float(om), r if attitudes == "random" else None)
        if key not in stars_cache:  # the rolling field covers the global one
            stars_cache = {key: field_stars(scenes["rolling"], index=index)}
        stars = stars_cache[key]
        ss = np.random.SeedSequence([int(seed), a, i, r])
        for ro, sc in scenes.items():
            # the same noise draw for every read-out (a paired design)
            frame = render(sc, stars, seed=int(ss.generate_state(1)[0]))
            draw = make_frame(sc, (int(seed), a, i, r), frame=frame)
            noisy = draw.noisy_dn
            prep = prepare_frame(noisy, noise=calibration_for(sc))
            for name, readout, key_m, aware in variants:
                if readout != ro:
                    continue
                method = "none" if key_m == "none" else restore_method
                res = process(noisy, sc.camera, sc.rate, method=method, prepared=prep,
                              options=ProcessOptions(readout_aware=aware))
                sco = score(res, draw, sc)
                m, st = sco.metrics, sco.stars
                if star_rows:
                    ok = (st["in_frame"] & st["found"]).to_numpy()
                    el = frame.labels["electrons"].to_numpy()
                    stars_out.extend(
                        {"axis": ax, "omega_deg_s": float(om), "run": r, "variant": name,
                         "tyc_id": st["tyc_id"].iloc[k],
                         "abs_sum_px": float(st["abs_sum_px"].iloc[k]),
                         "dx_px": float(st["dx_px"].iloc[k]),
                         "dy_px": float(st["dy_px"].iloc[k]),
                         "v_mag": float(st["v_mag"].iloc[k]), "electrons": float(el[k]),
                         "truth_y_px": float(st["truth_y_px"].iloc[k])}
                        for k in np.flatnonzero(ok))
                rows.append({"axis": ax, "omega_deg_s": float(om), "run": r, "variant": name,
                             "readout": readout, "readout_aware": bool(aware),
                             "centroid_err_px": m["centroid_err_px"], "found": m["found"],
                             "lost": m["lost"], "false": m["false"], "n_truth": m["n_truth"],
                             "attitude_err_arcsec": m["attitude_err_arcsec"]})
    table = pd.DataFrame(rows, columns=ROLLING_COLUMNS)
    if star_rows:
        return table, pd.DataFrame(stars_out, columns=STAR_COLUMNS)
    return table


def paired_errors(stars, a: str = "global restored",
                  b: str = "rolling restored, rolling-aware"):
    """Compare two variants on the very same stars: per (axis, rate), the stars found by both
    ``a`` and ``b`` in the same run (matched by catalogue id).

    The pooled means (:func:`pooled_errors`) average different stars, since the rolling frame
    holds and finds others; this pairing is the headline comparison. The runs (frame pairs)
    are the independent draws of the bootstrap.

    Parameters
    ----------
    stars : pandas.DataFrame
        The per-star rows of :func:`rolling_rows` (``star_rows=True``).
    a, b : str
        The variants compared (names from :data:`VARIANTS`); the difference and ratio are
        b - a and b / a.

    Returns
    -------
    pandas.DataFrame
        One row per (axis, rate) with both variants: ``pairs``, ``mean_a_px``,
        ``mean_b_px``, ``median_a_px``, ``median_b_px`` (|dx| + |dy|, px), ``mean_diff_px``
        and its standard error ``mean_diff_se_px``, ``ratio_b_a`` (ratio of the means) and its
        95 % bootstrap interval ``ratio_ci95_lo`` .. ``ratio_ci95_hi``.
    """
    import pandas as pd

    out = []
    for (ax, om), g in stars.groupby(["axis", "omega_deg_s"], sort=False):
        p = g.pivot_table(index=["run", "tyc_id"], columns="variant", values="abs_sum_px")
        if a not in p or b not in p:
            continue
        both = p[[a, b]].dropna()
        d = both[b] - both[a]
        n = len(both)
        per_run = both.groupby(level="run").agg(["sum", "count"])
        lo, hi = _bootstrap_ratio_ci95(per_run[(b, "sum")].to_numpy(float),
                                       per_run[(a, "sum")].to_numpy(float))
        out.append({"axis": ax, "omega_deg_s": om, "a": a, "b": b, "pairs": n,
                    "mean_a_px": float(both[a].mean()), "mean_b_px": float(both[b].mean()),
                    "median_a_px": float(both[a].median()),
                    "median_b_px": float(both[b].median()),
                    "mean_diff_px": float(d.mean()),
                    "mean_diff_se_px": float(d.std(ddof=1) / np.sqrt(n)) if n > 1
                    else float("nan"),
                    "ratio_b_a": float(both[b].sum() / both[a].sum()) if n else float("nan"),
                    "ratio_ci95_lo": lo, "ratio_ci95_hi": hi})
    return pd.DataFrame(out)


#: bootstrap resamples (over frames) for the pooled error's 95 % interval
BOOTSTRAP_RESAMPLES = 2000


def _bootstrap_ratio_ci95(num: np.ndarray, den: np.ndarray) -> tuple[float, float]:
    """95 % percentile interval of sum(num) / sum(den) over the rows (frames or runs: the
    independent draws, not stars) resampled with replacement; fixed seed. Used for the pooled
    mean error (per-frame error sums / stars found) and the paired ratio (per-run sums)."""
    if len(num) < 2 or den.sum() == 0:
        return float("nan"), float("nan")
    rng = np.random.default_rng(0)
    idx = rng.integers(0, len(num), size=(BOOTSTRAP_RESAMPLES, len(num)))
    with np.errstate(invalid="ignore", divide="ignore"):
        est = num[idx].sum(axis=1) / den[idx].sum(axis=1)
    lo, hi = np.nanpercentile(est, [2.5, 97.5])
    return float(lo), float(hi)


def pooled_errors(rows):
    """Pool each variant's frames: per (axis, rate, variant), the mean |dx| + |dy| over every
    found star of every run (frames weighted by their found stars), with a 95 % bootstrap
    interval over frames.

    Parameters
    ----------
    rows : pandas.DataFrame
        The rows of :func:`rolling_rows`.

    Returns
    -------
    pandas.DataFrame
        ``axis``, ``omega_deg_s``, ``variant``, ``mean_err_px`` with
        ``mean_err_ci95_lo_px`` .. ``mean_err_ci95_hi_px`` (px), ``stars_found``, the mean
        ``lost``, ``false`` and ``n_truth`` per frame, and ``attitude_median_arcsec``.
    """
    import pandas as pd

    d = rows.assign(err_sum=rows["centroid_err_px"].fillna(0.0) * rows["found"])
    out = []
    for (ax, om, var), g in d.groupby(["axis", "omega_deg_s", "variant"], sort=False):
        es, fo = g["err_sum"].to_numpy(float), g["found"].to_numpy(float)
        lo, hi = _bootstrap_ratio_ci95(es, fo)
        out.append({"axis": ax, "omega_deg_s": om, "variant": var,
                    "mean_err_px": es.sum() / fo.sum() if fo.sum() else float("nan"),
                    "mean_err_ci95_lo_px": lo, "mean_err_ci95_hi_px": hi,
                    "stars_found": int(fo.sum()), "lost": float(g["lost"].mean()),
                    "false": float(g["false"].mean()), "n_truth": float(g["n_truth"].mean()),
                    "attitude_median_arcsec": float(g["attitude_err_arcsec"].median())})
    return pd.DataFrame(out)


_STYLE = {
    "global blurred": ("tab:grey", "s--"),
    "global restored": ("tab:blue", "o-"),
    "rolling blurred": ("tab:orange", "s--"),
    "rolling restored, rolling-aware": ("tab:green", "o-"),
    "rolling restored, rolling-unaware": ("tab:red", "x:"),
    MATCHED_VARIANT[0]: ("tab:purple", "d-."),
}


def plot_rolling(rows, path) -> Path:
    """Plot the pooled results against omega: centroid error, lost stars and median attitude
    error, one row of panels per axis (about x: along the read-out; about y: across it), one
    line per variant.

    Parameters
    ----------
    rows : pandas.DataFrame
        The rows of :func:`rolling_rows` (pooled by :func:`pooled_errors`).
    path : str or pathlib.Path
        The image file to write (folder created; the format from its suffix).

    Returns
    -------
    pathlib.Path
        ``path`` as written.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g = pooled_errors(rows)
    axes = list(dict.fromkeys(rows["axis"]))
    fig, panels = plt.subplots(len(axes), 3, figsize=(15, 3.8 * len(axes)), dpi=100,
                               squeeze=False)
    what = {"x": "about x (trails along the read-out)", "y": "about y (trails across it)"}
    for row, ax in zip(panels, axes, strict=True):
        for name, (colour, style) in _STYLE.items():
            d = g[(g.axis == ax) & (g.variant == name)].sort_values("omega_deg_s")
            if not len(d):
                continue
            row[0].plot(d.omega_deg_s, d.mean_err_px, style, color=colour, label=name, ms=4)
            row[1].plot(d.omega_deg_s, d.lost, style, color=colour, label=name, ms=4)
            row[2].plot(d.omega_deg_s, d.attitude_median_arcsec, style, color=colour,
                        label=name, ms=4)
        n = float(g[g.axis == ax]["n_truth"].max()) if len(g) else 0.0
        row[0].set_ylabel("mean |dx| + |dy| [px]")
        row[0].set_yscale("log")
        row[0].set_title(f"{what.get(ax, 'about ' + ax)}: centroid error", fontsize=9)
        row[1].set_ylabel(f"lost stars per frame (of ~{n:.0f})")
        row[1].set_title(f"{what.get(ax, 'about ' + ax)}: lost stars", fontsize=9)
        row[2].set_ylabel("median attitude error [arcsec]")
        row[2].set_yscale("log")
        row[2].set_title(f"{what.get(ax, 'about ' + ax)}: attitude", fontsize=9)
        for p in row:
            p.set_xlabel("angular rate omega [deg/s]")
        row[0].legend(fontsize=7)
    runs = int(rows["run"].max()) + 1 if len(rows) else 0
    fig.suptitle(f"global vs rolling shutter (star1000, 88 us line time), {runs} runs per "
                 "point; centroids against each star's own truth instant, attitude at the "
                 "instant the processing states (rolling-aware: mid-frame)", fontsize=9)
    from starbench.eval.viz._plotting import save_figure

    return save_figure(fig, path)

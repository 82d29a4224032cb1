"""The paper's Fig. 10 regenerated: centroid error and lost stars vs angular rate.

For each rate on the grid and each run, one frame of the scene (its default noise) is
rendered, processed blurred (``method="none"``) and restored (``"wiener"``), and scored with
the one scorer, :func:`starbench.eval.score` (the conventions of Table 3 and every sweep: errors
against the exposure start, the paper's convention, and against mid-exposure, for both
methods). Noise seeds: the frame named ``(seed, point index, run index)`` (eval/_frame.py).
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

__all__ = ["fig10", "parse_omega_grid", "plot_fig10"]

log = logging.getLogger("starbench")

FIG10_COLUMNS = [
    "omega_deg_s", "run", "seed", "method", "mean_err_px", "mean_err_mid_px", "lost",
    "lost_v_le_6", "false", "n_stars",
]


#: most rates ``--omega`` may name (each is ``runs`` full frames)
MAX_OMEGA_POINTS = 1_000


def parse_omega_grid(text: str) -> list[float]:
    """Rates in deg/s from ``"A..B"`` (inclusive integer steps), ``"A..B:S"`` (step S) or
    ``"a,b,c"`` (a list); ``"10"`` is one rate.

    Examples: ``"0..10"`` -> 0, 1, ..., 10; ``"0..10:2"`` -> 0, 2, ..., 10.

    Every number must be finite and the grid at most ``MAX_OMEGA_POINTS`` rates, checked
    before the list is built (``0..1e9`` is refused at once, not built).

    Parameters
    ----------
    text : str
        The value of ``--omega``.

    Returns
    -------
    list of float
        The rates, deg/s, in order (a range's values rounded to 12 decimals).

    Raises
    ------
    ValueError
        Not of the grammar, a non-finite number, a step <= 0, a reversed range, no rate, or
        more than ``MAX_OMEGA_POINTS`` rates; the message names ``--omega``.
    """
    s = str(text).strip()
    try:
        if ".." in s:
            rng, _, step = s.partition(":")
            lo, hi = (float(v) for v in rng.split("..", 1))
            d = float(step) if step else 1.0
            _finite(s, lo, hi, d)
            if not d > 0:
                msg = f"--omega step must be > 0 deg/s, got {step!r}"
                raise ValueError(msg)
            if hi < lo:
                msg = f"--omega range must run low..high in deg/s, got {s!r}"
                raise ValueError(msg)
            n = int(np.floor((hi - lo) / d + 1e-9))
            if n + 1 > MAX_OMEGA_POINTS:
                msg = (f"--omega {s!r} has {n + 1} rates; at most {MAX_OMEGA_POINTS} rates "
                       f"(deg/s) are allowed")
                raise ValueError(msg)
            return [round(lo + k * d, 12) for k in range(n + 1)]
        if s.count(",") >= MAX_OMEGA_POINTS:
            msg = (f"--omega has {s.count(',') + 1} rates; at most {MAX_OMEGA_POINTS} rates "
                   f"(deg/s) are allowed")
            raise ValueError(msg)
        vals = [float(v) for v in s.split(",") if v.strip()]
        _finite(s, *vals)
    except ValueError as exc:
        if "--omega" in str(exc):
            raise
        msg = f"--omega must be A..B, A..B:STEP or a comma list of deg/s, got {s!r}"
        raise ValueError(msg) from exc
    if not vals:
        msg = f"--omega must name at least one rate in deg/s, got {s!r}"
        raise ValueError(msg)
    return vals


def _finite(text: str, *values: float) -> None:
    if not all(np.isfinite(v) for v in values):
        msg = f"--omega must be finite numbers of deg/s, got {text!r}"
        raise ValueError(msg)


def fig10(*, omegas_deg_s, runs: int = 2, seed: int = 0, axis="z", scene: str = "star1000",
          restore_method: str = "wiener", progress: bool = True,
          calibration: str | None = None):
    """Regenerate the rows of the paper's Fig. 10: blurred against restored centroid errors
    and lost stars over the angular rate.

    For each rate and run one frame is rendered (noise from frame ``(seed, rate index,
    run)``), processed as it is (``"none"``, "blurred") and restored (``restore_method``),
    both from the same prepared frame, and scored by :func:`starbench.eval.score`.

    Parameters
    ----------
    omegas_deg_s : iterable of float
        Angular rates, deg/s.
    runs : int
        Frames per rate (>= 1).
    seed : int
        The run's seed.
    axis : str
        Rotation axis in the sensor frame: ``x``, ``y``, ``z`` (roll) or ``X,Y,Z``.
    scene : str
        Scene name or TOML path.
    restore_method : str
        Processing method of the "restored" rows (``wiener``, ``richardson_lucy`` ...).
    progress : bool
        Show a progress bar on stderr.
    calibration : {'none', 'dark', 'dark+flat'}, optional
        Frame calibration before processing; None: ``'dark'`` in physical noise mode, else
        ``'none'``.

    Returns
    -------
    pandas.DataFrame
        Columns :data:`FIG10_COLUMNS`, two rows (``blurred``, ``restored``) per frame:
        ``mean_err_px`` (mean |dx| + |dy| against the exposure start, px),
        ``mean_err_mid_px`` (against mid-exposure), ``lost``, ``lost_v_le_6`` (lost stars of
        V <= 6), ``false``, ``n_stars`` (true stars scored) and the renderer's ``seed``.

    Raises
    ------
    ValueError
        ``runs`` not a whole number >= 1.
    """
    import pandas as pd
    from tqdm import tqdm

    from starbench.eval._frame import make_frame
    from starbench.eval._score import score
    from starbench.processing import prepare_frame, process
    from starbench.scenes import load_scene
    from starbench.sim import calibration_for, field_stars, render

    if not (int(runs) == runs and runs >= 1):
        msg = f"runs must be an integer >= 1, got {runs!r}"
        raise ValueError(msg)
    rows = []
    base = load_scene(scene, axis=axis)
    stars = field_stars(base)
    jobs = [(i, om, r) for i, om in enumerate(omegas_deg_s) for r in range(int(runs))]
    for i, om, r in tqdm(jobs, disable=not progress, desc="fig10", unit="frame"):
        sc = base.replace(omega_deg_s=float(om))
        ss = np.random.SeedSequence([int(seed), i, r])
        frame_seed = int(ss.generate_state(1)[0])
        frame = render(sc, stars, seed=frame_seed)
        draw = make_frame(sc, (int(seed), i, r), frame=frame)
        noisy = draw.noisy_dn
        prep = prepare_frame(noisy, noise=calibration_for(sc, calibration))
        for name, method in (("blurred", "none"), ("restored", restore_method)):
            res = process(noisy, sc.camera, sc.rate, method=method, prepared=prep)
            s = score(res, draw, sc).metrics
            rows.append({"omega_deg_s": float(om), "run": r, "seed": frame_seed,
                         "method": name, "mean_err_px": s["err_start_mean_px"],
                         "mean_err_mid_px": s["err_mid_mean_px"], "lost": s["lost"],
                         "lost_v_le_6": s["lost_bright"], "false": s["false"],
                         "n_stars": s["n_truth"]})
    return pd.DataFrame(rows, columns=FIG10_COLUMNS)


def plot_fig10(rows, path) -> Path:
    """Plot :func:`fig10`'s rows as the figure: mean |dx| + |dy| against the exposure start
    (solid) and mid-exposure (dashed), and lost and false stars per frame, over omega, each
    the mean over runs.

    Parameters
    ----------
    rows : pandas.DataFrame
        The rows of :func:`fig10`.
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

    g = rows.groupby(["method", "omega_deg_s"]).mean(numeric_only=True).reset_index()
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4), dpi=110)
    for name, colour in (("blurred", "tab:red"), ("restored", "tab:blue")):
        d = g[g.method == name]
        a1.plot(d.omega_deg_s, d.mean_err_px, "o-", color=colour,
                label=f"{name} vs exposure start")
        a1.plot(d.omega_deg_s, d.mean_err_mid_px, "s--", color=colour, alpha=0.6,
                label=f"{name} vs mid-exposure")
        a2.plot(d.omega_deg_s, d.lost, "o-", color=colour, label=f"{name}: lost")
        a2.plot(d.omega_deg_s, d["false"], "x:", color=colour, label=f"{name}: false")
    a1.axhline(1.0, color="grey", lw=0.8)
    a1.set_xlabel("angular rate omega [deg/s]")
    a1.set_ylabel("mean |dx| + |dy| [px]")
    a1.set_yscale("log")
    a1.legend(fontsize=7)
    a2.set_xlabel("angular rate omega [deg/s]")
    a2.set_ylabel("stars per frame")
    a2.legend(fontsize=7)
    n = int(rows["n_stars"].max()) if len(rows) else 0
    fig.suptitle(f"Fig. 10 regenerated ({n} stars wholly in frame, mean of "
                 f"{int(rows['run'].max()) + 1 if len(rows) else 0} runs)", fontsize=9)
    from starbench.eval.viz._plotting import save_figure

    return save_figure(fig, path)

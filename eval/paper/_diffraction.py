"""Where the paper's Gaussian PSF (Table 1: "Radius of Gaussian PSF 1 sigma_PSF") stops
describing the optics of its own sensor: the Airy pattern of the 40 mm aperture ⊛ the thin
lens' defocus disk (:mod:`starbench.sim.optics._airy`), against the scene's Gaussian, vs the
detector's defocus.

Per defocus, for a static star sampled by the pixels (the analytic renderer's
:func:`~starbench.sim.start_frame_e`, noise-free):

- ``sigma_px``: the second-moment radius per axis of the pixel values of a star centred on
  a pixel (a Gaussian of sigma >~ 0.5 px gives sqrt(sigma^2 + 1/12), Sheppard; a PSF much
  smaller than a pixel gives ~0), and ``sigma_table_px`` the continuous PSF's over its table
  (the Airy's <r^2> grows with the radius it is taken over, here the 99 % radius);
- ``peak_fraction``: the brightest pixel's share of the light, star centred on a pixel;
- ``cog_rms_px`` / ``cog_max_px``: the paper's thresholded centre of gravity
  (:func:`starbench.processing.centroid`, ``'cog_threshold'``, T = background + 3 rms with the
  scene's dark-calibrated noise rms) on a star of ``v_mag`` at an n x n grid of sub-pixel
  offsets: its systematic error (no noise), rms and largest, in px.

Each is compared with the same number for the scene's Gaussian (``psf_sigma_px``); a
relative difference beyond ``BREAK_FRACTION`` (10 %) marks where the approximation breaks.
"""

from __future__ import annotations

import math

import numpy as np
import pandas as pd

__all__ = ["BREAK_FRACTION", "DEFAULT_DEFOCUS_UM", "diffraction_study", "plot_diffraction",
           "parse_defocus_list"]

#: relative difference from the Gaussian's number that counts as a break
BREAK_FRACTION = 0.10
DEFAULT_DEFOCUS_UM = (0.0, 10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0, 90.0, 100.0, 120.0)
#: stars of the centroid grid are this far apart (px) and own a window of +-HALF_BOX_PX
SPACING_PX = 24
HALF_BOX_PX = 9
#: threshold of the paper's CoG, in noise rms above the background
THRESHOLD_SIGMA = 3.0


def parse_defocus_list(text: str) -> tuple[float, ...]:
    """Read ``--defocus-um``: ``"0,10,80"`` is (0.0, 10.0, 80.0).

    Parameters
    ----------
    text : str
        Comma-separated detector offsets behind focus, um.

    Returns
    -------
    tuple of float
        The offsets in the order given, um, each finite and >= 0.

    Raises
    ------
    ValueError
        A part that is not a finite number >= 0; the message names ``--defocus-um``.
    """
    out = []
    for part in str(text).split(","):
        try:
            v = float(part.strip())
        except ValueError:
            v = math.nan
        if not (math.isfinite(v) and v >= 0):
            msg = (f"--defocus-um must be a comma list of finite numbers >= 0 um, got "
                   f"{part.strip()!r} in {text!r}")
            raise ValueError(msg)
        out.append(v)
    return tuple(out)


def _star_grid(n_sub: int):
    """Star positions (x, y) px at the sub-pixel offsets (k / n_sub, l / n_sub), and the
    frame side that holds them."""
    k = np.arange(n_sub)
    ox, oy = np.meshgrid(k / n_sub, k / n_sub)
    base = SPACING_PX * (1 + np.arange(n_sub))
    bx, by = np.meshgrid(base, base)
    side = SPACING_PX * (n_sub + 1)
    return (bx + ox).ravel(), (by + oy).ravel(), side


def _measure(scene, electrons: float, rms_e: float, n_sub: int) -> dict:
    """Pixel-sampled numbers of ``scene``'s PSF (see the module docstring)."""
    from starbench.processing import centroid
    from starbench.sim import start_frame_e

    x, y, side = _star_grid(n_sub)
    sc = scene.replace(width_px=side, height_px=side)
    labels = pd.DataFrame({"x_start_px": x, "y_start_px": y,
                           "electrons": np.full(x.size, electrons)})
    img = start_frame_e(sc, labels).astype(np.float64)
    xi, yi = np.rint(x).astype(int), np.rint(y).astype(int)
    det = pd.DataFrame({"x": x, "y": y, "x_peak": xi, "y_peak": yi,
                        "x_min": xi - HALF_BOX_PX, "x_max": xi + HALF_BOX_PX,
                        "y_min": yi - HALF_BOX_PX, "y_max": yi + HALF_BOX_PX,
                        "background": 0.0, "rms": rms_e})
    c = centroid(img, det, "cog_threshold", threshold_sigma=THRESHOLD_SIGMA, margin_px=0)
    err = np.hypot(c["x"].to_numpy() - x, c["y"].to_numpy() - y)
    # the star at offset (0, 0): centred on a pixel
    w = img[yi[0] - HALF_BOX_PX:yi[0] + HALF_BOX_PX + 1,
            xi[0] - HALF_BOX_PX:xi[0] + HALF_BOX_PX + 1]
    jj = np.arange(-HALF_BOX_PX, HALF_BOX_PX + 1)
    sig = math.sqrt(float((w.sum(axis=0) * jj ** 2).sum() / w.sum()))
    return {"sigma_px": sig, "peak_fraction": float(w.max() / electrons),
            "cog_rms_px": float(np.sqrt(np.mean(err ** 2))), "cog_max_px": float(err.max()),
            "cog_lost": int(np.count_nonzero(~np.isfinite(err)))}


def _table_sigma_px(table) -> float:
    n = table.values.shape[0]
    c = (np.arange(n) + 0.5) / table.oversample - table.centre_px
    return math.sqrt(float((table.values.sum(axis=0) * c ** 2).sum()))


def diffraction_study(*, scene: str = "star1000", defocus_um=DEFAULT_DEFOCUS_UM,
                      wavelength_nm: float | None = None, v_mag: float = 5.0,
                      diffusion_sigma_px: float = 0.0, n_sub: int = 8) -> pd.DataFrame:
    """Where the scene's Gaussian PSF stops describing its diffraction-limited optics: one row
    per defocus comparing the Airy ⊛ defocus-disk PSF with the Gaussian.

    The numbers (module notes) are measured noise-free on pixel-sampled stars; each gets its
    relative difference from the Gaussian's, and ``breaks`` marks a row where any exceeds
    ``BREAK_FRACTION`` (10 %).

    Parameters
    ----------
    scene : str
        Scene name or TOML path (its sensor's aperture, focal length, pixels and noise).
    defocus_um : iterable of float
        Detector offsets behind focus, um (0: in focus, the Airy pattern alone).
    wavelength_nm : float, optional
        Diffraction wavelength, nm; None: the scene's ``psf_wavelength_nm``.
    v_mag : float
        Magnitude of the star the thresholded centre of gravity is measured on.
    diffusion_sigma_px : float
        Gaussian (charge diffusion) added to the diffraction PSF, px (0: the optics alone).
    n_sub : int
        The star is placed at an ``n_sub`` x ``n_sub`` grid of sub-pixel offsets.

    Returns
    -------
    pandas.DataFrame
        One row per defocus: ``defocus_um``, ``blur_radius_px`` (the disk's radius),
        ``wavelength_nm``, ``airy_scale_px``, ``airy_energy_outside``, ``sigma_table_px``;
        ``sigma_px``, ``peak_fraction``, ``cog_rms_px``, each with ``_gauss`` (the Gaussian's)
        and ``_rel`` (relative difference); ``cog_max_px`` and its ``_gauss``, ``cog_lost``
        and ``breaks``. ``attrs`` holds the inputs, the star's electrons and the noise rms
        (e-).
    """
    from starbench.scenes import load_scene
    from starbench.sim import MASTER_DARK_FRAMES, diffraction_psf_for, noise_sigma_e

    base = load_scene(scene)
    if wavelength_nm is not None:
        base = base.replace(psf_wavelength_nm=wavelength_nm)
    s = base.sensor
    gauss = base.replace(psf_kind="gaussian", defocus_um=0.0)
    electrons = float(s.electrons_for_mag(np.array([v_mag]), colour=False)[0])
    rms_e = float(noise_sigma_e(base, np.zeros(1), master_dark_frames=MASTER_DARK_FRAMES)[0])
    ref = _measure(gauss, electrons, rms_e, n_sub)
    rows = []
    for d in defocus_um:
        kind = "airy_pillbox" if d > 0 else "airy"
        sc = base.replace(psf_kind=kind, defocus_um=float(d), psf_sigma_px=diffusion_sigma_px)
        psf = diffraction_psf_for(sc.sensor)
        got = _measure(sc, electrons, rms_e, n_sub)
        row = {"defocus_um": float(d), "blur_radius_px": psf.pillbox_radius_px,
               "wavelength_nm": sc.sensor.psf_wavelength_nm,
               "airy_scale_px": psf.scale_px, "airy_energy_outside": psf.energy_outside,
               "sigma_table_px": _table_sigma_px(psf.table)}
        worst = 0.0
        for key in ("sigma_px", "peak_fraction", "cog_rms_px"):
            rel = got[key] / ref[key] - 1.0
            row[key] = got[key]
            row[f"{key}_gauss"] = ref[key]
            row[f"{key}_rel"] = rel
            worst = max(worst, abs(rel))
        row["cog_max_px"] = got["cog_max_px"]
        row["cog_max_px_gauss"] = ref["cog_max_px"]
        row["cog_lost"] = got["cog_lost"]
        row["breaks"] = bool(worst > BREAK_FRACTION)
        rows.append(row)
    out = pd.DataFrame(rows)
    out.attrs.update({"scene": scene, "v_mag": v_mag, "electrons": electrons,
                      "noise_rms_e": rms_e, "threshold_sigma": THRESHOLD_SIGMA,
                      "psf_sigma_px_gauss": s.psf_sigma_px,
                      "diffusion_sigma_px": diffusion_sigma_px, "n_sub": n_sub})
    return out


def plot_diffraction(rows: pd.DataFrame, path) -> str:
    """Plot a :func:`diffraction_study` against defocus in three panels (second-moment sigma,
    peak fraction, thresholded-CoG rms error), the Gaussian's value dashed and the
    +-10 % band around it shaded.

    Parameters
    ----------
    rows : pandas.DataFrame
        The study's table.
    path : str or pathlib.Path
        The image file to write (the format from its suffix).

    Returns
    -------
    str
        ``path``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = rows["defocus_um"].to_numpy()
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.6), constrained_layout=True)
    for ax, key, label in zip(axes, ("sigma_px", "peak_fraction", "cog_rms_px"),
                              ("second-moment sigma, px (pixel-integrated)",
                               "brightest pixel's fraction (centred star)",
                               "thresholded CoG error rms, px"), strict=True):
        g = float(rows[f"{key}_gauss"].iloc[0])
        ax.axhspan(g * (1 - BREAK_FRACTION), g * (1 + BREAK_FRACTION), color="0.9")
        ax.axhline(g, color="k", ls="--", lw=1, label="Gaussian (Table 1)")
        ax.plot(d, rows[key], "o-", label="Airy ⊛ defocus disk")
        ax.set_xlabel("defocus, um")
        ax.set_title(label, fontsize=9)
    axes[0].legend(fontsize=8)
    lam = rows["wavelength_nm"].iloc[0]
    fig.suptitle(f"Gaussian PSF vs diffraction at {lam:g} nm (grey: within 10 %)", fontsize=10)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return str(path)

"""CLI: ``starbench eval diffraction`` -- the paper's Gaussian PSF against Airy ⊛ defocus disk
vs defocus (:mod:`starbench.eval.paper._diffraction`)."""

from __future__ import annotations

import logging
from pathlib import Path

from starbench.eval.cli._argtypes import count, finite

__all__ = ["register"]

log = logging.getLogger("starbench")


def _cmd_diffraction(args) -> int:
    from starbench.eval._errors import UsageError
    from starbench.eval.cli._json import emit_json
    from starbench.eval.paper._diffraction import (
        BREAK_FRACTION,
        diffraction_study,
        parse_defocus_list,
        plot_diffraction,
    )
    from starbench.eval.sweep._outdir import check_folder, claim_folder

    out = Path(args.out)
    check_folder(out, "eval-diffraction")  # before the study: a foreign folder is refused
    try:
        defocus = parse_defocus_list(args.defocus_um)
    except ValueError as exc:
        raise UsageError(str(exc)) from exc
    if not -2.0 <= args.v_mag <= 12.0:  # the CoG needs a star above its threshold
        raise UsageError(f"--v-mag must be within -2 <= v_mag <= 12 mag, got {args.v_mag}")
    if args.n_sub > 32:  # (n_sub + 1) x 24 px frames
        raise UsageError(f"--n-sub must be a whole number <= 32, got {args.n_sub}")
    if args.diffusion_sigma_px < 0:
        raise UsageError(f"--diffusion-sigma-px must be >= 0 px, got {args.diffusion_sigma_px}")
    rows = diffraction_study(scene=args.scene, defocus_um=defocus,
                             wavelength_nm=args.wavelength_nm, v_mag=args.v_mag,
                             diffusion_sigma_px=args.diffusion_sigma_px, n_sub=args.n_sub)
    claim_folder(out, "eval-diffraction")
    csv = out / "diffraction.csv"
    rows.to_csv(csv, index=False, float_format="%.6g")
    png = plot_diffraction(rows, out / "diffraction.png")
    log.info("wrote %s and %s", csv, png)
    within = rows.loc[~rows["breaks"], "defocus_um"].tolist()
    summary = {"csv": str(csv), "png": png, **rows.attrs, "break_fraction": BREAK_FRACTION,
               "defocus_um_within_10pct": within,
               "rows": [{k: (None if v != v else v) for k, v in r.items()}
                        for r in rows.to_dict("records")]}
    if args.json:
        emit_json(summary)
    else:
        cols = ["defocus_um", "blur_radius_px", "sigma_px", "sigma_px_rel", "peak_fraction",
                "peak_fraction_rel", "cog_rms_px", "cog_rms_px_rel", "breaks"]
        print(rows[cols].to_string(index=False, float_format=lambda v: f"{v:.3f}"))
        g = rows.iloc[0]
        print(f"Gaussian (psf_sigma_px = {rows.attrs['psf_sigma_px_gauss']:g}): sigma "
              f"{g['sigma_px_gauss']:.3f} px, peak fraction {g['peak_fraction_gauss']:.3f}, "
              f"CoG rms {g['cog_rms_px_gauss']:.4f} px")
        print(f"within {BREAK_FRACTION:.0%} on all three at defocus (um): {within or 'none'}")
        print(f"wrote {csv} and {png}")
    return 0


def register(esub) -> None:
    """Add ``starbench eval diffraction`` (the Gaussian PSF against Airy convolved with
    the defocus disk, over defocus) and its options.

    Parameters
    ----------
    esub : argparse._SubParsersAction
        The sub-commands of ``starbench eval``.
    """
    p = esub.add_parser("diffraction", help="the paper's Gaussian PSF vs Airy ⊛ defocus disk: "
                        "sigma, peak fraction and thresholded-CoG error vs defocus")
    p.add_argument("--scene", default="star1000", help="scene (its sensor's optics)")
    p.add_argument("--defocus-um", default=",".join(
        f"{d:g}" for d in (0, 10, 20, 30, 40, 50, 60, 70, 80, 90, 100, 120)),
        help="comma list of detector offsets behind focus, um")
    p.add_argument("--wavelength-nm", type=finite("--wavelength-nm", gt=0),
                   help="diffraction wavelength, nm (default: the scene's psf_wavelength_nm)")
    p.add_argument("--v-mag", type=finite("--v-mag"), default=5.0,
                   help="star magnitude for the thresholded CoG (5)")
    p.add_argument("--diffusion-sigma-px", type=finite("--diffusion-sigma-px"), default=0.0,
                   help="Gaussian added to the diffraction PSF, px (0: the optics alone)")
    p.add_argument("--n-sub", type=count("--n-sub"), default=8,
                   help="sub-pixel offsets per axis for the CoG error (8: 64 stars)")
    p.add_argument("--out", default="out/diffraction",
                   help="folder for diffraction.csv and diffraction.png")
    p.add_argument("--json", action="store_true", help="one JSON object on stdout")
    p.set_defaults(func=_cmd_diffraction)

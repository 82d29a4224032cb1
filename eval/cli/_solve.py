"""CLI: ``starbench solve IMAGE`` — plate-solve one frame (EXR, FITS, PNG, 16-bit TIFF)."""

from __future__ import annotations

import logging
import math
from pathlib import Path

from starbench.eval.cli._argtypes import finite

__all__ = ["register", "read_image", "solve_file"]

log = logging.getLogger("starbench")

_SUFFIXES = {".exr": "exr", ".fits": "fits", ".fit": "fits", ".fts": "fits", ".png": "png",
             ".tif": "tiff", ".tiff": "tiff"}
#: a field of view given without an error gets this relative tolerance for the database
DB_FOV_MARGIN = 0.02


def read_image(path) -> tuple:
    """(2-D array, metadata dict) of an image file; colour images are averaged to grey.

    EXR: starbench frames (``noisy_dn``, else ``clean_e``; the scene comes with the metadata);
    FITS: the first HDU with a 2-D image (astropy.io.fits); PNG: imageio; TIFF: tifffile.
    """
    import numpy as np

    p = Path(path)
    if not p.exists():
        msg = f"image file not found: {p}"
        raise FileNotFoundError(msg)
    kind = _SUFFIXES.get(p.suffix.lower())
    if kind is None:
        msg = f"IMAGE must end in one of {sorted(_SUFFIXES)}, got {p.name!r}"
        raise ValueError(msg)
    meta: dict = {"format": kind}
    if kind == "exr":
        from starbench.sim._io import read_frame

        frame, noisy = read_frame(p)
        img = noisy if noisy is not None else frame.clean_e
        meta["scene"] = frame.meta.get("scene")
    elif kind == "fits":
        from astropy.io import fits

        img = None
        with fits.open(p) as hdul:
            for hdu in hdul:
                if hdu.data is not None and np.ndim(hdu.data) >= 2:
                    img = np.asarray(hdu.data)
                    break
        if img is None:
            msg = f"{p}: no HDU with a 2-D image"
            raise ValueError(msg)
    elif kind == "png":
        import imageio.v3 as iio

        img = np.asarray(iio.imread(p))
    else:
        import tifffile

        img = np.asarray(tifffile.imread(p))
    if img.ndim == 3:
        if img.shape[-1] in (3, 4):
            img = img[..., :3].mean(axis=-1)
        else:
            img = img[0]
    if img.ndim != 2:
        msg = f"{p}: expected a 2-D image, got shape {img.shape}"
        raise ValueError(msg)
    return img, meta


def _scene_fov(meta) -> tuple[float | None, float | None]:
    sc = meta.get("scene")
    if not isinstance(sc, dict):
        return None, None
    s = sc.get("sensor", {})
    try:
        half = s["width_px"] * s["pixel_pitch_um"] * 1e-3 / 2.0
        fov = math.degrees(2 * math.atan(half / s["focal_length_mm"]))
    except (KeyError, TypeError):
        fov = None
    mag = sc.get("mag_limit")
    return fov, (float(mag) if mag is not None else None)


def solve_file(path, *, fov_deg=None, fov_max_error_deg=None, pixel_aspect=1.0,
               mag_limit=None, catalog=None) -> dict:
    """The ``starbench solve`` result object of one image file."""
    import time

    from starbench.catalog._patterndb import load_pattern_db
    from starbench.processing._identify import solve_image
    from starbench.scenes import pointing_from_rotation

    t0 = time.perf_counter()
    img, meta = read_image(path)
    scene_fov, scene_mag = _scene_fov(meta)
    if fov_deg is None:
        fov_deg = scene_fov
    if fov_deg is None:
        msg = f"{path}: give --fov-deg (the image carries no starbench scene)"
        raise ValueError(msg)
    if not (math.isfinite(fov_deg) and 0.5 <= fov_deg <= 90):
        msg = f"--fov-deg must be within 0.5 <= F <= 90 deg, got {fov_deg!r}"
        raise ValueError(msg)
    err = 0.0 if fov_max_error_deg is None else float(fov_max_error_deg)
    if not (math.isfinite(err) and 0 <= err < 0.5 * fov_deg):
        msg = f"--fov-max-error-deg must be within 0 <= E < F/2 deg, got {fov_max_error_deg!r}"
        raise ValueError(msg)
    if not (math.isfinite(pixel_aspect) and pixel_aspect > 0):
        msg = f"--pixel-aspect must be > 0 (pixel height / width), got {pixel_aspect!r}"
        raise ValueError(msg)
    mag = mag_limit if mag_limit is not None else (scene_mag if scene_mag is not None else
                                                    6.95)
    h, w = img.shape
    # the field along the width; the database serves the smaller and the larger side
    fy = math.degrees(2 * math.atan(math.tan(math.radians(fov_deg) / 2) * h * pixel_aspect / w))
    lo = min(fov_deg - err, fy * (fov_deg - err) / fov_deg) * (1 - DB_FOV_MARGIN)
    hi = max(fov_deg + err, fy * (fov_deg + err) / fov_deg) * (1 + DB_FOV_MARGIN)
    db = load_pattern_db(catalog, fov_min_deg=round(lo, 2), fov_max_deg=round(hi, 2),
                         mag_limit=float(mag))
    f_px = (w / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
    t1 = time.perf_counter()
    idn, det = solve_image(img, db, focal_length_px=f_px, fov_max_error=err / fov_deg,
                           pixel_aspect=pixel_aspect, parity=None)
    t2 = time.perf_counter()
    out = {"status": idn.status, "ra_deg": None, "dec_deg": None, "roll_deg": None,
           "fov_deg": None, "n_identified": idn.n_identified, "rms_residual_arcsec": None,
           "solve_ms": round(1e3 * (t2 - t1), 2), "parity": None,
           "n_detections": int(len(det)), "false_match_probability": None,
           "total_ms": round(1e3 * (t2 - t0), 2), "mag_limit": float(mag),
           "image": str(path)}
    if idn.status == "solved":
        ra, dec, roll = pointing_from_rotation(idn.matrix)
        out.update(ra_deg=ra, dec_deg=dec, roll_deg=roll,
                   fov_deg=math.degrees(2 * math.atan(w / 2.0 / idn.focal_length_px)),
                   rms_residual_arcsec=idn.rms_residual_arcsec, parity=idn.parity,
                   false_match_probability=idn.false_match_probability,
                   sigma_cross_arcsec=idn.info.get("sigma_cross_arcsec"),
                   sigma_roll_arcsec=idn.info.get("sigma_roll_arcsec"))
    return out


def _cmd_solve(args) -> int:
    from starbench.eval.cli._json import emit_json

    res = solve_file(args.image, fov_deg=args.fov_deg, fov_max_error_deg=args.fov_max_error_deg,
                     pixel_aspect=args.pixel_aspect, mag_limit=args.mag_limit,
                     catalog=args.catalog)
    if args.json:
        emit_json(res)
    elif res["status"] == "solved":
        print(f"solved: RA {res['ra_deg']:.5f} deg, Dec {res['dec_deg']:.5f} deg, roll "
              f"{res['roll_deg']:.4f} deg, fov {res['fov_deg']:.4f} deg, parity "
              f"{res['parity']:+d}; {res['n_identified']} stars, rms "
              f"{res['rms_residual_arcsec']:.2f} arcsec, {res['solve_ms']:.1f} ms")
    else:
        print(f"no match ({res['n_detections']} detections, {res['solve_ms']:.1f} ms)")
    return 0


def register(sub) -> None:
    p = sub.add_parser("solve", help="identify the stars of an image and give its attitude")
    p.add_argument("image", help="EXR, FITS, PNG or 16-bit TIFF frame")
    p.add_argument("--fov-deg", type=finite("--fov-deg"), default=None,
                   help="field of view along the image width, deg (EXR: from its scene)")
    p.add_argument("--fov-max-error-deg", type=finite("--fov-max-error-deg"), default=None,
                   help="the field of view is known only within +- E deg")
    p.add_argument("--pixel-aspect", type=finite("--pixel-aspect"), default=1.0,
                   help="pixel height / pixel width")
    p.add_argument("--mag-limit", type=finite("--mag-limit"), default=None,
                   help="catalogue stars with V < M (default: the EXR's scene, else 6.95)")
    p.add_argument("--catalog", default=None)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_solve)

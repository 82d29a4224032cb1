"""CLI: ``starbench solve IMAGE`` — plate-solve one frame (EXR, FITS, PNG, TIFF).

Any image: 8- or 16-bit integer or float, grey, grey + alpha, RGB or RGBA (colour averaged to
grey, alpha dropped); the saturation level is read from the image's histogram unless
``--saturation`` gives it. Static frames are detected by :func:`starbench.processing.detect`;
with ``--omega-deg-s`` (a gyro reading, sensor frame) and ``--exposure-s`` blurred frames by
the matched-filter trail detector; without a rate, a frame the static solve cannot match is
tried again with the rate estimated from its own trails (``--blind auto``, the default). The
parity is +1 unless ``--parity`` says otherwise (a star tracker's optics do not mirror;
``any`` for scanned photos or mirror optics). ``--wcs`` / ``--fits`` write the solution as a
FITS TAN WCS (:mod:`starbench.sim.io._fits`).
"""

from __future__ import annotations

import errno
import logging
import math
from pathlib import Path

from starbench.eval.cli._argtypes import finite

__all__ = ["register", "read_image", "solve_file", "parse_omega", "no_match_reason",
           "keep_freed_memory", "MIN_SIDE_PX", "MAX_PIXELS"]

log = logging.getLogger("starbench")

_SUFFIXES = {".exr": "exr", ".fits": "fits", ".fit": "fits", ".fts": "fits", ".png": "png",
             ".tif": "tiff", ".tiff": "tiff"}
#: a field of view given without an error gets this relative tolerance for the database
DB_FOV_MARGIN = 0.02
#: smallest image side (px): a 4-star pattern and a background mesh need room
MIN_SIDE_PX = 32
#: largest image (pixels): about 1 GiB of float32 working arrays in detection
MAX_PIXELS = 64 * 1024 * 1024
#: the rates --omega-deg-s accepts (deg/s per component)
MAX_OMEGA_DEG_S = 1000.0
_PARITY = {"+1": 1, "1": 1, "-1": -1, "any": None}


def _unreadable(p: Path, kind: str, exc: BaseException) -> OSError:
    first = (str(exc).strip().splitlines() or [type(exc).__name__])[0]
    return OSError(errno.EIO, f"{p}: not a readable {kind.upper()} image ({first})")


def _read_exr(p: Path) -> tuple:
    """noisy_dn (else clean_e, else the first channel) and the header's starbench metadata,
    read without the labels beside it (a damaged .parquet does not stop a solve)."""
    import json

    import numpy as np
    import OpenEXR

    with OpenEXR.File(str(p), separate_channels=True) as f:
        meta_text = str(f.header().get("starbench_meta", "{}"))
        ch = f.channels()
        name = next((c for c in ("noisy_dn", "clean_e") if c in ch), None)
        if name is None:
            name = sorted(ch)[0] if ch else None
        if name is None:
            msg = "no channels"
            raise ValueError(msg)
        img = np.array(ch[name].pixels)
    try:
        meta = json.loads(meta_text)
    except ValueError:
        meta = None
    if not isinstance(meta, dict):
        if meta_text.strip() not in ("", "{}"):
            log.warning("%s: the starbench_meta header is not a JSON object; ignored", p)
        meta = {}
    return img, meta


#: PNG modes Pillow decodes to the stored values as they are (grey 8/16/32-bit, float, grey
#: + alpha, RGB, RGBA): read with Pillow alone, which imports in a tenth of imageio's time
_PIL_MODES = {"L", "I;16", "I;16L", "I;16B", "I", "F", "LA", "RGB", "RGBA"}


def _read_png(p: Path):
    """A PNG's pixels: Pillow directly for :data:`_PIL_MODES`, imageio (its conversions, e.g.
    of palettes) otherwise."""
    import numpy as np
    from PIL import Image, PngImagePlugin  # noqa: F401 - the PNG decoder alone

    with Image.open(p, formats=["PNG"]) as im:
        if im.mode in _PIL_MODES:
            im.load()
            return np.asarray(im)
    import imageio.v3 as iio

    return np.asarray(iio.imread(p, extension=".png"))


def keep_freed_memory() -> None:
    """Ask glibc's allocator to keep freed memory for reuse (no trimming below 1 GiB, no
    separate mappings below 256 MiB) for the rest of this process.

    A solve of a 1024^2 frame makes ~30 full-frame float32 temporaries; with the default
    settings each comes from fresh, page-faulting memory (about 1 ms per 4 MiB on a loaded
    machine, more than the arithmetic). ``starbench solve`` is a short process, so keeping
    what it freed costs nothing; elsewhere (other C libraries) this is not called."""
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):  # not glibc (musl, macOS): nothing to set
        return
    m_trim_threshold, m_mmap_threshold = -1, -3  # <malloc.h>
    mallopt(m_trim_threshold, 1 << 30)
    mallopt(m_mmap_threshold, 1 << 28)


def read_image(path) -> tuple:
    """(2-D array, metadata dict) of an image file.

    EXR: ``noisy_dn`` (else ``clean_e``; the scene comes with the header's metadata, the
    labels are not read); FITS: the first HDU with a 2-D or larger image (astropy.io.fits);
    PNG: imageio; TIFF: tifffile. Grey + alpha keeps the grey channel, RGB(A) is averaged
    over R, G, B; a stack of planes keeps the first. Non-finite pixels are set to the median
    of the others. Refused: empty or unreadable files (OSError, naming the file), sides under
    :data:`MIN_SIDE_PX`, more than :data:`MAX_PIXELS` pixels, non-numeric pixels (ValueError).

    Parameters
    ----------
    path : str or Path
        The image file (``.exr``, ``.fits``/``.fit``/``.fts``, ``.png``, ``.tif``/``.tiff``).

    Returns
    -------
    image : ndarray, 2-D
        The grey frame, in the file's units.
    meta : dict
        The EXR's starbench metadata (its ``scene``), else empty.

    Raises
    ------
    ValueError
        An unknown suffix, a refused size or non-numeric pixels.
    FileNotFoundError
        No such file.
    OSError
        A folder, an empty or an unreadable file.
    """
    import numpy as np

    p = Path(path)
    kind = _SUFFIXES.get(p.suffix.lower())
    if kind is None:
        msg = f"IMAGE must end in one of {sorted(_SUFFIXES)}, got {p.name!r}"
        raise ValueError(msg)
    if not p.exists():
        msg = f"image file not found: {p}"
        raise FileNotFoundError(msg)
    if p.is_dir():
        raise OSError(errno.EISDIR, f"{p}: is a directory, not an image file")
    if p.stat().st_size == 0:
        raise OSError(errno.EIO, f"{p}: empty file (0 bytes), not a {kind.upper()} image")
    meta: dict = {"format": kind}
    try:
        if kind == "exr":
            img, m = _read_exr(p)
            meta["scene"] = m.get("scene")
        elif kind == "fits":
            from astropy.io import fits

            img = None
            # our own file object: astropy leaves its own open when a truncated file fails
            with open(p, "rb") as fh, fits.open(fh, memmap=False) as hdul:
                for hdu in hdul:
                    if getattr(hdu, "is_image", False) and hdu.data is not None and \
                            np.ndim(hdu.data) >= 2:
                        img = np.array(hdu.data)
                        break
            if img is None:
                msg = "no HDU with a 2-D image"
                raise ValueError(msg)
        elif kind == "png":
            img = _read_png(p)
        else:
            import tifffile

            img = np.asarray(tifffile.imread(p))
    except Exception as exc:  # noqa: BLE001 - the readers raise anything on a bad file
        # (Pillow a SyntaxError for a broken PNG chunk, OpenEXR a RuntimeError, tifffile a
        # ValueError or struct.error): whatever the library, the file is unreadable
        raise _unreadable(p, kind, exc) from None
    return _to_grey(p, img), meta


def _to_grey(p: Path, img):
    import numpy as np

    if img.dtype.kind not in "uif":
        msg = f"{p}: pixels must be integer or float, got dtype {img.dtype}"
        raise ValueError(msg)
    if img.ndim == 3:
        if img.shape[-1] in (2, 3, 4) and img.shape[0] > 4:  # interleaved channels
            img = img[..., 0] if img.shape[-1] == 2 else img[..., :3].astype(
                np.float32).mean(axis=-1)
        else:  # planes first (FITS cubes, multi-page TIFF)
            img = img[0]
    while img.ndim > 2:
        img = img[0]
    if img.ndim != 2:
        msg = f"{p}: expected a 2-D image, got shape {img.shape}"
        raise ValueError(msg)
    h, w = img.shape
    if min(h, w) < MIN_SIDE_PX:
        msg = f"{p}: image sides must be >= {MIN_SIDE_PX} px, got {h} x {w} px (rows x columns)"
        raise ValueError(msg)
    if h * w > MAX_PIXELS:
        msg = f"{p}: image must have <= {MAX_PIXELS} pixels, got {h} x {w} = {h * w}"
        raise ValueError(msg)
    if img.dtype.kind == "f":
        bad = ~np.isfinite(img)
        if bad.all():
            msg = f"{p}: every pixel is NaN or infinite"
            raise ValueError(msg)
        if bad.any():
            log.warning("%s: %d non-finite pixels set to the median", p, int(bad.sum()))
            img = np.where(bad, np.median(img[~bad]), img)
    return img


def parse_omega(text: str) -> tuple[float, float, float]:
    """Parse ``--omega-deg-s WX,WY,WZ``.

    Parameters
    ----------
    text : str
        Three comma-separated rates, deg/s, sensor frame.

    Returns
    -------
    tuple of float
        (wx, wy, wz), deg/s.

    Raises
    ------
    ValueError
        Not three numbers, or one not finite or beyond +-:data:`MAX_OMEGA_DEG_S`.
    """
    parts = [t.strip() for t in str(text).split(",")]
    try:
        vals = [float(t) for t in parts]
    except ValueError:
        vals = []
    if len(vals) != 3 or not all(math.isfinite(v) and abs(v) <= MAX_OMEGA_DEG_S for v in vals):
        msg = (f"--omega-deg-s must be three comma-separated rates WX,WY,WZ within "
               f"+-{MAX_OMEGA_DEG_S:g} deg/s, got {text!r}")
        raise ValueError(msg)
    return vals[0], vals[1], vals[2]


def no_match_reason(info: dict, n_detections: int, parity) -> str:
    """Why a solve found no match, from the identification's counters.

    Parameters
    ----------
    info : dict
        ``Identification.info`` (``queries``, ``candidates``, ``pattern_fits``).
    n_detections : int
        Detections the solve had.
    parity : int or None
        The parity tried (+1 adds a hint about mirrored images).

    Returns
    -------
    str
        One sentence for the result's ``reason``.
    """
    if n_detections < 4:
        return f"too few detections ({n_detections}; a 4-star pattern needs 4)"
    if info.get("queries", 0) == 0:
        return ("no 4 detections are spaced like a database pattern (wrong --fov-deg, or "
                "not stars)")
    if info.get("candidates", 0) == 0:
        return "no pattern of the detections matches the catalogue's shapes and scale"
    if info.get("pattern_fits", 0) == 0:
        hint = " (a mirrored image? --parity any)" if parity == 1 else ""
        return f"no catalogue pattern fits the detections' geometry{hint}"
    return ("candidate attitudes found, none verified: the other detections do not match the "
            "catalogue beyond chance (false-match probability above the limit)")


def _scene_info(meta) -> dict:
    sc = meta.get("scene")
    out = {"fov_deg": None, "mag_limit": None, "exposure_s": None}
    if not isinstance(sc, dict):
        return out
    s = sc.get("sensor", {})
    if not isinstance(s, dict):
        return out
    try:
        half = float(s["width_px"]) * float(s["pixel_pitch_um"]) * 1e-3 / 2.0
        out["fov_deg"] = math.degrees(2 * math.atan(half / float(s["focal_length_mm"])))
    except (KeyError, TypeError, ValueError, ZeroDivisionError):
        pass
    try:
        out["exposure_s"] = float(s["exposure_s"])
    except (KeyError, TypeError, ValueError):
        pass
    try:
        out["mag_limit"] = float(sc["mag_limit"])
    except (KeyError, TypeError, ValueError):
        pass
    for k in ("fov_deg", "exposure_s", "mag_limit"):
        if out[k] is not None and not math.isfinite(out[k]):
            out[k] = None
    return out


def solve_file(path, *, fov_deg=None, fov_max_error_deg=None, pixel_aspect=1.0,
               mag_limit=None, catalog=None, parity="+1", saturation=None,
               omega_deg_s=None, exposure_s=None, blind="auto", wcs_out=None,
               fits_out=None, distortion=None) -> dict:
    """The ``starbench solve`` result object of one image file (module notes).

    The options are the command's (``starbench solve --help``); ``None`` takes the value
    from the EXR's scene where it has one.

    Parameters
    ----------
    path : str or Path
        The image (:func:`read_image`).
    fov_deg : float, optional
        Field of view along the image width, deg, within [0.5, 90].
    fov_max_error_deg : float, optional
        The field of view is known within +- this, deg (< fov_deg / 2).
    pixel_aspect : float
        Pixel height / width, within [0.1, 10].
    mag_limit : float, optional
        Catalogue stars brighter than this V, mag.
    catalog : str or Path, optional
        The catalogue file (default: the shipped one).
    parity : {'+1', '-1', 'any'}
        Image parity.
    saturation : float, optional
        Saturation level, image units (default: from the histogram).
    omega_deg_s : tuple of float, optional
        Angular rate during the exposure, deg/s, sensor frame (needs an exposure).
    exposure_s : float, optional
        Exposure, s, within (0, 3600].
    blind : {'auto', 'off'}
        ``auto``: a failed static solve is tried again with the rate estimated from the
        image's trails.
    wcs_out, fits_out : str or Path, optional
        Where to write the solution's TAN WCS header / the image with it.
    distortion : 'fit' or tuple of float, optional
        Brown-Conrady (k1, k2, p1, p2) (:func:`parse_distortion`), or fitted.

    Returns
    -------
    dict
        The JSON result: ``status``, ``ra_deg``, ``dec_deg``, ``roll_deg``, ``fov_deg``,
        ``n_identified``, ``n_detections``, ``rms_residual_arcsec``, ``parity``,
        ``false_match_probability``, ``solve_ms``, ``total_ms``, ``mag_limit``, ``detector``,
        ``reason`` (no match), ``rate``, ``image``, ``wcs``, ``fits``, ``distortion``.

    Raises
    ------
    ValueError
        An option out of its range (the message names it, its rule and unit), a missing
        field of view or exposure, or an image too small for the field of view.
    """
    import time

    import numpy as np

    t0 = time.perf_counter()
    if parity not in _PARITY:
        msg = f"--parity only takes values from: {sorted(_PARITY)}, got {parity!r}"
        raise ValueError(msg)
    if blind not in ("auto", "off"):
        msg = f"--blind only takes values from: ['auto', 'off'], got {blind!r}"
        raise ValueError(msg)
    if saturation is not None and not math.isfinite(saturation):
        msg = f"--saturation must be finite (image units), got {saturation!r}"
        raise ValueError(msg)
    for opt, out_path in (("--wcs", wcs_out), ("--fits", fits_out)):
        if out_path is not None:
            op = Path(out_path)
            if opt == "--fits" and op.suffix.lower() not in (".fits", ".fit", ".fts"):
                msg = f"--fits must end in .fits, .fit or .fts, got {op.name!r}"
                raise ValueError(msg)
            if op.is_dir() or not op.parent.is_dir():
                msg = f"{opt} must name a file in an existing folder, got {str(op)!r}"
                raise ValueError(msg)
    img, meta = read_image(path)
    sc = _scene_info(meta)
    if fov_deg is None:
        fov_deg = sc["fov_deg"]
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
    if not (math.isfinite(pixel_aspect) and 0.1 <= pixel_aspect <= 10):
        msg = f"--pixel-aspect must be within 0.1 <= A <= 10 (pixel height / width), got " \
              f"{pixel_aspect!r}"
        raise ValueError(msg)
    if exposure_s is None:
        exposure_s = sc["exposure_s"]
    if exposure_s is not None and not (math.isfinite(exposure_s) and 0 < exposure_s <= 3600):
        msg = f"--exposure-s must be within 0 < T <= 3600 s, got {exposure_s!r}"
        raise ValueError(msg)
    if omega_deg_s is not None and exposure_s is None:
        msg = "--omega-deg-s needs --exposure-s (the image carries no starbench scene)"
        raise ValueError(msg)
    mag = mag_limit if mag_limit is not None else (sc["mag_limit"] if sc["mag_limit"]
                                                    is not None else 6.95)
    h, w = img.shape
    # the field along the width; the database serves the smaller and the larger side
    fy = math.degrees(2 * math.atan(math.tan(math.radians(fov_deg) / 2) * h * pixel_aspect / w))
    lo = min(fov_deg - err, fy * (fov_deg - err) / fov_deg) * (1 - DB_FOV_MARGIN)
    hi = max(fov_deg + err, fy * (fov_deg + err) / fov_deg) * (1 + DB_FOV_MARGIN)
    if not (lo >= 0.5 and hi <= 90):
        msg = (f"the image's {w} x {h} px at --fov-deg {fov_deg:g} (+- {err:g}) spans "
               f"{lo:.3g}..{hi:.3g} deg across its sides; both must be within 0.5..90 deg")
        raise ValueError(msg)
    from starbench.catalog import load_pattern_db
    from starbench.processing import solve_image
    from starbench.scenes import pointing_from_rotation

    db = load_pattern_db(catalog, fov_min_deg=round(lo, 2), fov_max_deg=round(hi, 2),
                         mag_limit=float(mag))
    f_px = (w / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
    t1 = time.perf_counter()
    omega = None if omega_deg_s is None else np.radians(np.asarray(omega_deg_s, float))
    # blind solving without a known exposure: the rate per 1 s stands for the rotation
    t_exp = exposure_s if exposure_s is not None else 1.0
    fit = distortion == "fit"

    def run(dist):
        return solve_image(img, db, focal_length_px=f_px, fov_max_error=err / fov_deg,
                           pixel_aspect=pixel_aspect, parity=_PARITY[parity],
                           saturation_level=saturation, omega_rad_s=omega,
                           exposure_s=t_exp if (omega is not None or blind == "auto") else None,
                           blind=blind == "auto", distortion=dist, table=False)

    dist = None if fit else _distortion(distortion)
    idn, det = run(dist)
    fitted = None
    if fit and idn.status == "solved":
        # the distortion from the identified stars (their image positions), then solved again
        # through it
        from starbench.processing import fit_distortion

        # refitted from each solve's stars: through the distortion more stars match (16 ->
        # 54 on the README lens's frame), so the second fit is the better one
        for _ in range(DISTORTION_REFITS):
            use = idn.used if idn.used is not None else np.ones(len(idn.detection_index), bool)
            xy = np.column_stack([det["x_px"], det["y_px"]])[idn.detection_index][use]
            fitted = fit_distortion(xy, db.star_xyz[idn.star_index][use], idn.matrix,
                                    focal_length_px=idn.focal_length_px,
                                    principal_point_px=((w - 1) / 2.0, (h - 1) / 2.0))
            dist = fitted.distortion
            idn2, det2 = run(dist)
            if idn2.status != "solved":
                break
            idn, det = idn2, det2
    t2 = time.perf_counter()
    out = {"status": idn.status, "ra_deg": None, "dec_deg": None, "roll_deg": None,
           "fov_deg": None, "n_identified": idn.n_identified, "rms_residual_arcsec": None,
           "solve_ms": round(1e3 * (t2 - t1), 2), "parity": None,
           "n_detections": int(len(det["flux"])), "false_match_probability": None,
           "total_ms": round(1e3 * (t2 - t0), 2), "mag_limit": float(mag),
           "detector": idn.info.get("detector"), "reason": None, "rate": None,
           "image": str(path), "wcs": None, "fits": None,
           "distortion": None}
    if fitted is not None:
        out["distortion"] = {"source": "fitted", **fitted.to_dict()}
    elif dist is not None:
        out["distortion"] = {"source": "given", "model": "brown_conrady",
                             **{k: float(getattr(dist, k)) for k in ("k1", "k2", "p1", "p2")}}
    rate = idn.info.get("rate")
    if rate is not None:
        rate = dict(rate)
        if exposure_s is None:  # only the rotation over the exposure is known
            rot = rate.pop("omega_deg_s")
            sig = rate.pop("sigma_deg_s", None)
            rate["rotation_deg"] = rot
            if sig is not None:
                rate["rotation_sigma_deg"] = sig
        out["rate"] = rate
    if idn.info.get("rate_candidates"):
        out["rate_candidates_tried"] = len(idn.info["rate_candidates"])
    if idn.status != "solved":
        out["reason"] = no_match_reason(idn.info, len(det["flux"]), _PARITY[parity])
        return out
    ra, dec, roll = pointing_from_rotation(idn.matrix)
    out.update(ra_deg=ra, dec_deg=dec, roll_deg=roll,
               fov_deg=math.degrees(2 * math.atan(w / 2.0 / idn.focal_length_px)),
               rms_residual_arcsec=idn.rms_residual_arcsec, parity=idn.parity,
               false_match_probability=idn.false_match_probability,
               sigma_cross_arcsec=idn.info.get("sigma_cross_arcsec"),
               sigma_roll_arcsec=idn.info.get("sigma_roll_arcsec"))
    if wcs_out is not None or fits_out is not None:
        from starbench.sim import tan_wcs, write_fits_image, write_hdu

        if dist is not None and idn.parity == 1 and pixel_aspect == 1.0:
            # TAN with SIP terms fitted to the distorted camera (sim.io._fits.camera_wcs)
            from starbench.scenes import Camera
            from starbench.sim import camera_wcs

            wcs = camera_wcs(Camera(w, h, idn.focal_length_px, dist), idn.matrix)
        else:
            wcs = tan_wcs(idn.matrix, focal_length_px=idn.focal_length_px, width_px=w,
                          height_px=h, parity=idn.parity, pixel_aspect=pixel_aspect)
        cards = {"SB_NID": idn.n_identified, "SB_PFAL": float(idn.false_match_probability),
                 "SB_RMSAS": float(idn.rms_residual_arcsec)}
        if wcs_out is not None:
            from astropy.io import fits

            hdr = wcs.to_header(relax=True)
            hdr["IMAGEW"], hdr["IMAGEH"] = w, h  # astrometry.net's .wcs: the image size
            for k, v in cards.items():
                hdr[k] = v
            write_hdu(wcs_out, fits.PrimaryHDU(header=hdr))
            out["wcs"] = str(wcs_out)
        if fits_out is not None:
            write_fits_image(fits_out, img, wcs, header_cards=cards)
            out["fits"] = str(fits_out)
    return out


#: fits of the distortion in `solve --distortion fit`, each from the previous solve's stars
DISTORTION_REFITS = 2


def parse_distortion(text: str):
    """``--distortion K1,K2[,P1,P2]``: Brown-Conrady coefficients (dimensionless, OpenCV
    convention, on the normalised coordinates of the solve's focal length and the image
    centre); ``fit``: fitted from the identified stars.

    Parameters
    ----------
    text : str
        ``fit``, ``K1,K2`` or ``K1,K2,P1,P2``.

    Returns
    -------
    'fit' or tuple of float
        ``"fit"``, or (k1, k2, p1, p2) with P1, P2 = 0 when not given.

    Raises
    ------
    ValueError
        Not 2 or 4 finite numbers.
    """
    if str(text).strip().lower() == "fit":
        return "fit"
    try:
        vals = tuple(float(p) for p in str(text).split(","))
    except ValueError:
        vals = ()
    if len(vals) not in (2, 4) or not all(map(math.isfinite, vals)):
        msg = (f"--distortion must be 'fit', K1,K2 or K1,K2,P1,P2 (finite, dimensionless), "
               f"got {text!r}")
        raise ValueError(msg)
    return vals + (0.0,) * (4 - len(vals))


def _distortion(coef):
    """The BrownConrady of ``--distortion`` coefficients (None: a pinhole)."""
    if coef is None:
        return None
    from starbench.scenes import BrownConrady

    return BrownConrady(*coef)


def _cmd_solve(args) -> int:
    from starbench.eval.cli._json import emit_json

    keep_freed_memory()

    omega = None if args.omega_deg_s is None else parse_omega(args.omega_deg_s)
    dist = None if args.distortion is None else parse_distortion(args.distortion)
    res = solve_file(args.image, fov_deg=args.fov_deg, fov_max_error_deg=args.fov_max_error_deg,
                     pixel_aspect=args.pixel_aspect, mag_limit=args.mag_limit,
                     catalog=args.catalog, parity=args.parity, saturation=args.saturation,
                     omega_deg_s=omega, exposure_s=args.exposure_s, blind=args.blind,
                     wcs_out=args.wcs, fits_out=args.fits, distortion=dist)
    if args.json:
        emit_json(res)
    elif res["status"] == "solved":
        print(f"solved: RA {res['ra_deg']:.5f} deg, Dec {res['dec_deg']:.5f} deg, roll "
              f"{res['roll_deg']:.4f} deg, fov {res['fov_deg']:.4f} deg, parity "
              f"{res['parity']:+d}; {res['n_identified']} stars, rms "
              f"{res['rms_residual_arcsec']:.2f} arcsec, {res['solve_ms']:.1f} ms")
        rate = res.get("rate") or {}
        if rate.get("source") == "estimated":
            key = "omega_deg_s" if "omega_deg_s" in rate else "rotation_deg"
            unit = "deg/s" if key == "omega_deg_s" else "deg over the exposure"
            sig = rate.get("sigma_deg_s", rate.get("rotation_sigma_deg"))
            print("rate estimated from the image: " + ", ".join(
                f"{v:.3f} +- {e:.3f}" for v, e in zip(rate[key], sig, strict=True))
                + f" {unit} (sensor x, y, z; the sign is not observable)")
    else:
        print(f"no match ({res['n_detections']} detections, {res['solve_ms']:.1f} ms): "
              f"{res['reason']}")
    return 0


def register(sub) -> None:
    """Add the ``solve`` command and its options to the CLI.

    Parameters
    ----------
    sub : argparse._SubParsersAction
        The ``starbench`` parser's subcommands.
    """
    p = sub.add_parser("solve", help="identify the stars of an image and give its attitude")
    p.add_argument("image", help="EXR, FITS, PNG or TIFF frame (8/16-bit or float; grey, "
                                 "grey+alpha, RGB)")
    p.add_argument("--fov-deg", type=finite("--fov-deg"), default=None,
                   help="field of view along the image width, deg (EXR: from its scene)")
    p.add_argument("--fov-max-error-deg", type=finite("--fov-max-error-deg"), default=None,
                   help="the field of view is known only within +- E deg")
    p.add_argument("--pixel-aspect", type=finite("--pixel-aspect"), default=1.0,
                   help="pixel height / pixel width")
    p.add_argument("--mag-limit", type=finite("--mag-limit"), default=None,
                   help="catalogue stars with V < M (default: the EXR's scene, else 6.95)")
    p.add_argument("--parity", choices=sorted(_PARITY), default="+1",
                   help="image parity: +1 (default: optics do not mirror), -1, or any")
    p.add_argument("--saturation", type=finite("--saturation"), default=None,
                   help="pixel value at which the sensor saturates (default: the top of the "
                        "image's histogram when pixels pile up there)")
    p.add_argument("--omega-deg-s", default=None, metavar="WX,WY,WZ",
                   help="angular rate during the exposure, deg/s, sensor frame (a gyro)")
    p.add_argument("--exposure-s", type=finite("--exposure-s"), default=None,
                   help="exposure time, s (EXR: from its scene)")
    p.add_argument("--blind", choices=["auto", "off"], default="auto",
                   help="auto: when the static solve fails, estimate the rate from the "
                        "image's trails and try again (default)")
    p.add_argument("--wcs", default=None, metavar="OUT.wcs",
                   help="write the solution as a FITS WCS header (TAN)")
    p.add_argument("--fits", default=None, metavar="OUT.fits",
                   help="write the image with the solution's WCS")
    p.add_argument("--distortion", default=None, metavar="K1,K2[,P1,P2] | fit",
                   help="the lens's Brown-Conrady distortion (dimensionless, OpenCV "
                        "convention, on the normalised coordinates of --fov-deg's focal "
                        "length about the image centre), or 'fit': fitted with the attitude "
                        "from the first identification's stars, then solved again through "
                        "it; default a pinhole")
    p.add_argument("--catalog", default=None)
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=_cmd_solve)

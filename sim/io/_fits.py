"""FITS world coordinates for a frame: a TAN (gnomonic) WCS from an attitude, and FITS files.

starbench's camera is a pinhole: a sensor-frame direction ``b = A r`` (``A`` the
sensor-from-ICRS matrix, ``r`` an ICRS unit vector) lands at ``x = cx + p f b_x / b_z``,
``y = cy + f b_y / (a b_z)`` (``p`` the parity, +1 or -1 for a mirrored image, ``a`` the
pixel aspect height / width, principal point ``(cx, cy) = ((W - 1) / 2, (H - 1) / 2)``,
0-based pixel centres). The gnomonic standard coordinates about the boresight ``A[2]``
(Calabretta & Greisen 2002, A&A 395, 1077, Sec. 5.1.3; the FITS ``TAN`` projection) are
``xi = r.e / r.b``, ``eta = r.n / r.b`` with e, n the east and north unit vectors there, and
rows 0 and 1 of ``A`` lie in that tangent plane, so ``b_x / b_z`` and ``b_y / b_z`` are a
linear map of (xi, eta): the pinhole *is* a TAN projection with the CD matrix the inverse of
``f diag(p, 1 / a) M`` (``M`` the rows' east and north components), in degrees. A frame with
lens distortion gets SIP terms (Shupe et al. 2005, ASP Conf. Ser. 347, 491) fitted to the
true direction of a grid of pixels by :func:`astropy.wcs.utils.fit_wcs_from_points`.

FITS pixel indices are 1-based: ``CRPIX = (cx + 1, cy + 1)``.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import numpy as np

__all__ = ["FITS_SUFFIXES", "camera_wcs", "tan_wcs", "wcs_from_directions", "write_fits_frame",
           "write_fits_image", "write_hdu"]

FITS_SUFFIXES = (".fits", ".fit", ".fts")
#: polynomial degree of the SIP terms fitted to a distorted camera
SIP_DEGREE = 4
#: pixels per side of the grid the SIP terms are fitted to
SIP_GRID = 24


def tan_wcs(matrix, *, focal_length_px: float, width_px: int, height_px: int,
            parity: int = 1, pixel_aspect: float = 1.0):
    """The exact TAN :class:`astropy.wcs.WCS` of a pinhole camera at attitude ``matrix``.

    Parameters
    ----------
    matrix : array_like (3, 3)
        Sensor-from-ICRS attitude (``b = A r``; rows the sensor axes in ICRS).
    focal_length_px : float
        Focal length in pixel widths.
    width_px, height_px : int
        Frame size.
    parity : {1, -1}
        -1 for a mirrored image (x flipped), as :func:`starbench.processing.identify` returns.
    pixel_aspect : float
        Pixel height / pixel width.

    Returns
    -------
    astropy.wcs.WCS
    """
    from astropy.wcs import WCS

    a = np.asarray(matrix, dtype=float).reshape(3, 3)
    if parity not in (1, -1):
        msg = f"parity must be one of [-1, 1], got {parity!r}"
        raise ValueError(msg)
    for name, v in (("focal_length_px", focal_length_px), ("pixel_aspect", pixel_aspect)):
        if not (math.isfinite(v) and v > 0):
            msg = f"{name} must be > 0, got {v!r}"
            raise ValueError(msg)
    b = a[2] / np.linalg.norm(a[2])
    ra = math.atan2(b[1], b[0])
    dec = math.asin(max(-1.0, min(1.0, b[2])))
    e = np.array([-math.sin(ra), math.cos(ra), 0.0])
    n = np.cross(b, e)
    m = np.array([[a[0] @ e, a[0] @ n], [a[1] @ e, a[1] @ n]])
    pix_per_rad = float(focal_length_px) * np.diag([float(parity), 1.0 / pixel_aspect]) @ m
    cd = np.degrees(np.linalg.inv(pix_per_rad))
    w = WCS(naxis=2)
    w.wcs.ctype = ["RA---TAN", "DEC--TAN"]
    w.wcs.cunit = ["deg", "deg"]
    w.wcs.crval = [math.degrees(ra) % 360.0, math.degrees(dec)]
    w.wcs.crpix = [(width_px - 1) / 2.0 + 1.0, (height_px - 1) / 2.0 + 1.0]
    w.wcs.cd = cd
    w.wcs.radesys = "ICRS"
    w.wcs.equinox = 2000.0
    w.pixel_shape = (int(width_px), int(height_px))
    return w


def wcs_from_directions(x_px, y_px, icrs_xyz, *, width_px: int, height_px: int,
                        sip_degree: int | None = SIP_DEGREE):
    """A TAN(-SIP) WCS fitted to pixels (0-based) and their ICRS unit vectors
    (:func:`astropy.wcs.utils.fit_wcs_from_points`, reference pixel the frame centre).

    Parameters
    ----------
    x_px, y_px : array_like
        Shape (n,): pixel positions, px, 0-based.
    icrs_xyz : array_like
        Shape (n, 3): the ICRS unit vectors seen at those pixels.
    width_px, height_px : int
        The frame size, px (the WCS's ``pixel_shape``).
    sip_degree : int or None
        Degree of the SIP distortion polynomials; None: a plain TAN projection.

    Returns
    -------
    astropy.wcs.WCS
        The fitted celestial WCS.
    """
    import astropy.units as u
    from astropy.coordinates import SkyCoord
    from astropy.wcs.utils import fit_wcs_from_points

    v = np.asarray(icrs_xyz, float)
    sky = SkyCoord(x=v[:, 0], y=v[:, 1], z=v[:, 2], representation_type="cartesian",
                   frame="icrs")
    sky = SkyCoord(ra=sky.spherical.lon.to(u.deg), dec=sky.spherical.lat.to(u.deg),
                   frame="icrs")
    w = fit_wcs_from_points((np.asarray(x_px, float), np.asarray(y_px, float)), sky,
                            proj_point="center", projection="TAN", sip_degree=sip_degree)
    w.pixel_shape = (int(width_px), int(height_px))
    return w


def camera_wcs(camera, matrix):
    """The WCS of a camera at attitude ``matrix``.

    Exact TAN for an ideal pinhole; for a distorted camera, TAN-SIP (degree 4) fitted to a
    24 x 24 grid of its true directions.

    Parameters
    ----------
    camera : starbench.scenes.Camera
        The camera (intrinsics and distortion).
    matrix : array_like, shape (3, 3)
        Sensor-from-ICRS attitude (``b = A r``).

    Returns
    -------
    astropy.wcs.WCS
    """
    w, h = camera.width_px, camera.height_px
    if not camera.is_distorted:
        return tan_wcs(matrix, focal_length_px=camera.focal_length_px, width_px=w,
                       height_px=h)
    gx, gy = np.meshgrid(np.linspace(0, w - 1, SIP_GRID), np.linspace(0, h - 1, SIP_GRID))
    body = camera.unproject(gx.ravel(), gy.ravel())
    icrs = body @ np.asarray(matrix, float)  # r = A^T b
    return wcs_from_directions(gx.ravel(), gy.ravel(), icrs, width_px=w, height_px=h)


def write_fits_image(path, image, wcs=None, *, header_cards: dict | None = None) -> Path:
    """Write ``image`` as a FITS primary HDU with ``wcs`` (and SIP) in its header, atomically.

    Parameters
    ----------
    path : str or os.PathLike
        Ends in ``.fits``, ``.fit`` or ``.fts``.
    image : array_like
        The image data.
    wcs : astropy.wcs.WCS, optional
        Written into the header (relaxed: SIP kept).
    header_cards : dict, optional
        Extra keywords (8 characters; values str, int, float or bool).

    Returns
    -------
    pathlib.Path

    Raises
    ------
    ValueError
        The path has no FITS suffix.
    """
    from astropy.io import fits

    path = Path(path)
    if path.suffix.lower() not in FITS_SUFFIXES:
        msg = f"FITS path must end in one of {sorted(FITS_SUFFIXES)}, got {str(path)!r}"
        raise ValueError(msg)
    hdr = fits.Header() if wcs is None else wcs.to_header(relax=True)
    for k, v in (header_cards or {}).items():
        hdr[k] = v
    return write_hdu(path, fits.PrimaryHDU(np.asarray(image), header=hdr))


def write_hdu(path, hdu) -> Path:
    """Write one FITS HDU atomically: to a temporary name in the same folder, then renamed.

    Parameters
    ----------
    path : str or os.PathLike
        The target file.
    hdu : astropy.io.fits HDU
        An image, or a header only (astrometry.net's ``.wcs``).

    Returns
    -------
    pathlib.Path
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.starbench-tmp.{os.getpid()}")
    try:
        hdu.writeto(tmp, overwrite=True)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def write_fits_frame(path, frame, noisy_dn, scene, *, extra_meta: dict | None = None):
    """Write a rendered frame as FITS (``starbench render --out F.fits``) with its labels beside it.

    The noisy frame (DN, float32) gets its true WCS at the frame's reference instant
    (``q_icrs_from_sensor_ref``: mid-exposure, mid-frame for a rolling read-out), TAN for an
    ideal pinhole and TAN-SIP for a distorted lens (:func:`camera_wcs`); the labels go to
    Parquet with the same stem.

    Parameters
    ----------
    path : str or os.PathLike
        The FITS file.
    frame : Frame
        The rendered frame (its labels and metadata).
    noisy_dn : numpy.ndarray
        The noisy read-out, DN.
    scene : starbench.scenes.Scene
        The scene rendered (for the camera).
    extra_meta : dict, optional
        Added to the metadata stored in the header.

    Returns
    -------
    fits_path : pathlib.Path
        The FITS frame.
    labels_path : pathlib.Path
        The labels (``.parquet``).
    """
    import json

    import pandas as pd
    from scipy.spatial.transform import Rotation

    from ..renderers._field import camera_for
    from ._frame_files import jsonable, labels_path

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)  # as write_frame does
    q = frame.meta.get("q_icrs_from_sensor_ref", frame.meta.get("q_icrs_from_sensor_mid"))
    matrix = Rotation.from_quat(q).as_matrix().T  # sensor from ICRS
    wcs = camera_wcs(camera_for(scene), matrix)
    meta = {**frame.meta, **(extra_meta or {})}
    cards = {"BUNIT": "adu", "EXPTIME": float(scene.sensor.exposure_s),
             "SB_SCENE": str(meta.get("scene_name", ""))[:60],
             "SB_SEED": int(meta["seed"]) if isinstance(meta.get("seed"), int) else -1,
             "SB_TREF": float(meta.get("row_timing", {}).get("reference_time_s", 0.0)),
             "SB_VERS": str(meta.get("starbench_version", ""))}
    lpath = labels_path(path)
    ltmp = lpath.with_name(f".{lpath.name}.tmp{os.getpid()}")
    labels = frame.labels if isinstance(frame.labels, pd.DataFrame) else pd.DataFrame()
    labels.attrs = {}
    labels.to_parquet(ltmp, index=False)
    import pyarrow.parquet as pq

    table = pq.read_table(ltmp)
    table = table.replace_schema_metadata({**(table.schema.metadata or {}),
                                           b"starbench_meta": json.dumps(
                                               meta, default=jsonable).encode()})
    pq.write_table(table, ltmp)
    os.replace(ltmp, lpath)
    write_fits_image(path, np.asarray(noisy_dn, np.float32), wcs, header_cards=cards)
    return path, lpath

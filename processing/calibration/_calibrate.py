"""On-board frame calibration: master dark (and flat) subtraction, as star trackers do.

A frame in DN carries, besides the stars, the sensor's fixed patterns: the bias, each pixel's
mean dark signal (its DSNU share and the hot pixels) and, under illumination, the PRNU. A
*master dark*, the mean of N dark exposures of the same sensor at the same exposure time,
holds the fixed part of the dark signal; subtracting it leaves the temporal noise (shot,
read, quantisation) plus the master dark's own, 1/N of a frame's variance. A *master flat*
(N uniformly lit frames, dark subtracted, normalised to mean 1) divides out the PRNU.

``calibrate(frame, dark=..., flat=...)`` applies them; a :class:`starbench.scenes.Calibration`
carries a sensor's master frames to :func:`~starbench.processing.process`
(:func:`apply_calibration`). A simulated sensor's are built by ``starbench.sim.master_dark``,
``master_flat`` and ``calibration_for``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["apply_calibration", "calibrate"]


def _as_frame(a, name: str, shape=None) -> np.ndarray:
    arr = np.asarray(a)
    if arr.ndim != 2 or arr.size == 0:
        msg = f"{name} must be a non-empty 2-D array, got shape {arr.shape}"
        raise ValueError(msg)
    if not np.issubdtype(arr.dtype, np.number) or np.iscomplexobj(arr):
        msg = f"{name} must be a real numeric array, got dtype {arr.dtype}"
        raise ValueError(msg)
    if shape is not None and arr.shape != shape:
        msg = f"{name} must have the frame's shape {shape}, got {arr.shape}"
        raise ValueError(msg)
    if not np.all(np.isfinite(arr)):
        msg = f"{name} must be finite everywhere, got {int((~np.isfinite(arr)).sum())} NaN/inf"
        raise ValueError(msg)
    return arr


def calibrate(frame, dark=None, flat=None, *, pedestal_dn: float = 0.0) -> np.ndarray:
    """Dark- (and flat-) corrected frame: (frame - dark) / flat + pedestal_dn, float32 DN.

    Parameters
    ----------
    frame : array_like (H, W)
        Raw frame in DN.
    dark : array_like (H, W) or None
        Master dark in DN (bias included), e.g. :func:`master_dark`; None subtracts nothing.
    flat : array_like (H, W) or None
        Master flat, relative response with mean ~1 (> 0 everywhere), e.g. :func:`master_flat`.
    pedestal_dn : float
        Added back after the subtraction (e.g. the bias, to keep the frame's DN scale).

    Returns
    -------
    numpy.ndarray of float32
        The calibrated frame, DN (a new array: ``frame`` is not changed).

    Raises
    ------
    ValueError
        A frame that is not 2-D and finite, a dark or flat of another shape, or a flat that is not
        > 0 everywhere.
    """
    raw = _as_frame(frame, "frame")
    if dark is not None:
        img = np.subtract(raw, _as_frame(dark, "dark", raw.shape), dtype=np.float32)
    else:
        img = raw.astype(np.float32)  # a copy: the caller's frame is never changed
    if flat is not None:
        f = _as_frame(flat, "flat", img.shape)
        if not np.all(f > 0):
            msg = f"flat must be > 0 everywhere (relative response), got minimum {f.min()}"
            raise ValueError(msg)
        np.divide(img, f, out=img, casting="unsafe")
    if pedestal_dn:
        img += np.float32(pedestal_dn)
    return img


def apply_calibration(frame, noise) -> np.ndarray:
    """A frame calibrated as a :class:`starbench.scenes.Calibration` says.

    Parameters
    ----------
    frame : array_like (H, W)
        Raw frame in DN.
    noise : starbench.scenes.Calibration or None
        The master dark (and flat) to apply with :func:`calibrate`; None or kind 'none':
        the frame as it is.

    Returns
    -------
    ndarray (H, W)
        The calibrated frame in DN (float32 when calibrated).
    """
    if noise is None or noise.kind == "none":
        return frame
    return calibrate(frame, dark=noise.dark_dn, flat=noise.flat, pedestal_dn=noise.pedestal_dn)

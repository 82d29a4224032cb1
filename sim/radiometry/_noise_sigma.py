"""The per-pixel noise of a scene's frame in electrons and the peak SNR it gives a star, the
figures the labels carry (``peak_snr``) and the calibration frames count on
(``MASTER_DARK_FRAMES``).
"""

from __future__ import annotations

import numpy as np

from starbench.scenes import (
    Scene,
)

__all__ = ["MASTER_DARK_FRAMES", "noise_sigma_e", "peak_snr"]


MASTER_DARK_FRAMES = 16
"""Dark frames averaged into the master dark of the default calibration
(:func:`~starbench.sim.master_dark`); its temporal noise adds 1/N of a frame's dark variance.
"""


def noise_sigma_e(scene: Scene, signal_e, *, dsnu: bool = True,
                  master_dark_frames: int | None = None) -> np.ndarray:
    """Total noise standard deviation at a pixel holding ``signal_e`` of star signal.

    Physical mode: shot (signal + sky), dark shot, read and quantisation noise, plus the
    DSNU's spatial rms (dark current non-uniformity x exposure) when ``dsnu``; with
    ``master_dark_frames=N`` (a dark-calibrated frame) the DSNU is removed and the master
    dark's own temporal noise, 1/N of the dark-frame variance, is added instead. Paper mode:
    the paper's sigma in e-.

    Parameters
    ----------
    scene : starbench.scenes.Scene
        Sensor and noise model.
    signal_e : float or array_like
        Mean star signal in the pixel, e-.
    dsnu : bool
        Include the DSNU's spatial rms (an uncalibrated frame).
    master_dark_frames : int, optional
        Frames of the master dark subtracted (replaces the DSNU term).

    Returns
    -------
    numpy.ndarray
        sigma, e- (NaN for noise mode 'none').
    """
    s, nz = scene.sensor, scene.noise
    signal_e = np.asarray(signal_e, dtype=float)
    if nz.mode == "paper":
        return np.full_like(signal_e, nz.sigma_dn * scene.gain_e_per_dn)
    if nz.mode == "none":
        return np.full_like(signal_e, np.nan)
    g = s.conversion_gain_e_per_dn
    var = np.zeros_like(signal_e)
    dark_var = 0.0
    if nz.shot:
        var = var + signal_e
        dark_var += s.sky_background_e_s * s.exposure_s
    if nz.dark:
        dark_var += s.dark_current_e_s * s.exposure_s
    if nz.read:
        dark_var += s.read_noise_e ** 2
    if nz.quantize:
        dark_var += g ** 2 / 12.0
    if master_dark_frames:
        dark_var *= 1.0 + 1.0 / master_dark_frames
    elif dsnu and nz.dark and nz.dsnu:
        dark_var += (s.dsnu_e_s * s.exposure_s) ** 2
    return np.sqrt(var + dark_var)


def peak_snr(scene: Scene, peak_e) -> np.ndarray:
    """Peak SNR: clean peak signal over the noise at that pixel, on the frame the default pipeline
    sees.

    That is a dark-calibrated frame (``MASTER_DARK_FRAMES`` dark frames) in physical mode, the
    paper's sigma in paper mode.

    Parameters
    ----------
    scene : starbench.scenes.Scene
        Sensor and noise model.
    peak_e : float or array_like
        Clean peak-pixel signal, e-.

    Returns
    -------
    numpy.ndarray
        SNR (NaN when the noise mode is 'none').
    """
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.asarray(peak_e, dtype=float) / noise_sigma_e(
            scene, peak_e, master_dark_frames=MASTER_DARK_FRAMES)

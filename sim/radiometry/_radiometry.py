"""Radiometry summaries: a static star's peak signal and SNR, saturation, the magnitude at an
SNR, and the read-out chain's derived figures (``starbench scene info``)."""

from __future__ import annotations

import math

import numpy as np
from scipy import optimize, special

from starbench.scenes import Scene

from ._noise_sigma import MASTER_DARK_FRAMES, noise_sigma_e

__all__ = ["peak_fraction_centred", "peak_snr_static", "mag_for_peak_snr", "radiometry_summary",
           "saturation_signal_e", "saturation_v_mag", "dark_clip_fraction"]


def peak_fraction_centred(sigma_px: float) -> float:
    """Fraction of a Gaussian PSF's flux in the pixel it is centred on: erf(1/(2 sqrt2 sigma))^2.

    Parameters
    ----------
    sigma_px : float
        Gaussian sigma, px.

    Returns
    -------
    float
    """
    return special.erf(0.5 / (math.sqrt(2.0) * sigma_px)) ** 2


def _peak_e(scene: Scene, v_mag: float, bv_mag: float = 0.0) -> float:
    return float(scene.sensor.electrons_for_mag(v_mag, np.asarray(bv_mag))) * \
        peak_fraction_centred(scene.sensor.psf_sigma_px)


def peak_snr_static(scene: Scene, v_mag: float, *, calibration: str = "dark",
                    bv_mag: float = 0.0) -> float:
    """Peak-pixel SNR of a static star centred on a pixel (the best case), for the scene's noise.

    Temporal noise (shot, dark shot, read, quantisation) plus, per ``calibration``: 'none' the
    DSNU's spatial rms, 'dark' the master dark's temporal noise (1/``MASTER_DARK_FRAMES`` of a
    frame's), 'temporal' nothing.

    Parameters
    ----------
    scene : starbench.scenes.Scene
        Sensor and noise model.
    v_mag : float
        Johnson V magnitude.
    calibration : {"dark", "none", "temporal"}
        What the frame's fixed pattern is left as (above).
    bv_mag : float
        B-V colour (0: A0V).

    Returns
    -------
    float
    """
    peak = _peak_e(scene, v_mag, bv_mag)
    kw = {"none": {"dsnu": True}, "temporal": {"dsnu": False},
          "dark": {"master_dark_frames": MASTER_DARK_FRAMES}}[calibration]
    return peak / float(noise_sigma_e(scene, peak, **kw))


def mag_for_peak_snr(scene: Scene, snr: float, *, calibration: str = "dark") -> float:
    """V magnitude (A0V) whose static, pixel-centred peak SNR equals ``snr``.

    Parameters
    ----------
    scene : starbench.scenes.Scene
        Sensor and noise model.
    snr : float
        Target peak SNR.
    calibration : {"dark", "none", "temporal"}
        As for :func:`peak_snr_static`.

    Returns
    -------
    float
        V magnitude; NaN when no V in -5 .. 25 reaches it (a sensor too noisy or too insensitive
        for that SNR).
    """
    def f(m):
        return peak_snr_static(scene, m, calibration=calibration) - snr

    if not (f(-5.0) > 0 > f(25.0)):
        return math.nan
    return optimize.brentq(f, -5.0, 25.0, xtol=1e-6)


def saturation_signal_e(scene: Scene) -> float:
    """Star signal that saturates a pixel of mean dark signal.

    The full well (less the dark signal) or the ADC top, (2^bits - 1/2 - bias) gain + the clamped
    dark level, whichever comes first; with a non-linear response the ADC top is inverted
    through it.

    Parameters
    ----------
    scene : starbench.scenes.Scene

    Returns
    -------
    float
        Signal, e- (may be <= 0 when the dark signal alone saturates; inf when the ADC never
        clips).
    """
    s, nz = scene.sensor, scene.noise
    dark_e = s.dark_current_e_s * s.exposure_s if nz.dark else 0.0
    clamp_e = dark_e if (nz.dark and nz.dark_clamp) else 0.0
    adc_e = (s.adc_max_dn - 0.5 - s.bias_dn) * s.conversion_gain_e_per_dn + clamp_e - dark_e
    fw_e = s.full_well_e - dark_e
    if s.nonlinearity_frac > 0:  # the ADC top in output e-, inverted through e (1 - b e / FW)
        b, fw = s.nonlinearity_frac, s.full_well_e
        tgt = adc_e + dark_e
        if tgt < fw * (1 - b):
            adc_e = (fw - math.sqrt(fw * fw - 4 * b * fw * tgt)) / (2 * b) - dark_e
        else:
            adc_e = math.inf
    return float(min(adc_e, fw_e))


def saturation_v_mag(scene: Scene) -> float:
    """V magnitude (A0V) of a pixel-centred static star whose peak pixel's mean reaches saturation.

    Parameters
    ----------
    scene : starbench.scenes.Scene

    Returns
    -------
    float
        V magnitude; -inf when the dark signal alone already saturates (every star does).
    """
    peak_v0 = _peak_e(scene, 0.0)
    room_e = saturation_signal_e(scene)
    if not room_e > 0:
        return -math.inf
    return float(-2.5 * math.log10(room_e / peak_v0))


def dark_clip_fraction(scene: Scene, seed: int = 0) -> float:
    """Fraction of the pixels of one dark frame that read 0 DN (the read-out clips them).

    Parameters
    ----------
    scene : starbench.scenes.Scene
    seed : int
        Seed of the dark frame's noise.

    Returns
    -------
    float
    """
    from ..noise._noise import apply_noise

    s = scene.sensor
    dark = apply_noise(np.zeros((s.height_px, s.width_px), np.float32), scene,
                       np.random.default_rng(seed))
    return float(np.mean(dark <= 0))


def radiometry_summary(scene: Scene) -> dict:
    """The field, radiometry and read-out chain's derived figures (``starbench scene info``).

    Physical mode adds saturation, the dark frame's clipped fraction, hot pixels, cosmic rays and
    the peak SNR at V = 6.95 raw / without DSNU / dark-calibrated; figures that do not exist in a
    mode (the paper mode has no bias or fixed patterns, 'none' no noise) are null.

    Parameters
    ----------
    scene : starbench.scenes.Scene

    Returns
    -------
    dict
        JSON-serialisable figures, units in the keys.
    """
    from ..noise._noise import hot_pixel_mask

    s, nz = scene.sensor, scene.noise
    physical = nz.mode == "physical"
    out = {
        "scene": scene.name,
        "fov_deg": round(s.derived_fov_deg, 4),
        "focal_length_px": round(s.focal_length_px, 4),
        "electrons_v0": float(s.electrons_for_mag(0.0, np.asarray(0.0))),
        "electrons_at_mag_limit": float(s.electrons_for_mag(scene.mag_limit, np.asarray(0.0))),
        "peak_fraction_centred": float(peak_fraction_centred(s.psf_sigma_px)),
        "mag_limit": scene.mag_limit,
        "noise_mode": nz.mode,
        "conversion_gain_e_per_dn": float(scene.gain_e_per_dn),
        "analog_gain": s.analog_gain if physical else None,
        "bias_dn": s.bias_dn if physical else 0.0,
        "adc_max_dn": s.adc_max_dn,
    }
    if nz.mode == "none":
        out.update(peak_snr_v695=None, peak_snr_at_mag_limit=None, mag_at_peak_snr_5_5=None)
        return out
    if not physical:
        sig_e = float(noise_sigma_e(scene, 0.0))
        out["noise_rms_e"] = {"paper_sigma": sig_e}
        snr = float(peak_snr_static(scene, 6.95, calibration="none"))
        out["peak_snr_v695"] = {"paper_sigma": snr}
        out["peak_snr_at_mag_limit"] = float(peak_snr_static(scene, scene.mag_limit,
                                                             calibration="none"))
        out["mag_at_peak_snr_5_5"] = float(mag_for_peak_snr(scene, 5.5, calibration="none"))
        return out
    temporal_e = float(noise_sigma_e(scene, 0.0, dsnu=False))
    with_dsnu_e = float(noise_sigma_e(scene, 0.0))
    out["noise_rms_e"] = {"temporal": temporal_e, "with_dsnu": with_dsnu_e}
    out["bias_over_noise_rms"] = float(s.bias_dn * scene.gain_e_per_dn / with_dsnu_e)
    out["saturation_signal_e"] = saturation_signal_e(scene)
    out["saturation_v_mag"] = saturation_v_mag(scene)
    out["dark_clip_fraction"] = dark_clip_fraction(scene)
    out["hot_pixel_fraction"] = float(hot_pixel_mask(scene).mean())
    out["peak_snr_v695"] = {
        "with_dsnu": float(peak_snr_static(scene, 6.95, calibration="none")),
        "without_dsnu": float(peak_snr_static(scene, 6.95, calibration="temporal")),
        "dark_calibrated": float(peak_snr_static(scene, 6.95, calibration="dark")),
    }
    out["peak_snr_at_mag_limit"] = float(peak_snr_static(scene, scene.mag_limit))
    out["mag_at_peak_snr_5_5"] = float(mag_for_peak_snr(scene, 5.5))
    out["mag_at_peak_snr_5_5_uncalibrated"] = float(mag_for_peak_snr(scene, 5.5,
                                                                     calibration="none"))
    out["cosmic_rate_cm2_s"] = s.cosmic_rate_cm2_s
    out["cosmic_hits_per_frame"] = s.cosmic_rate_cm2_s * s.area_cm2 * s.exposure_s
    out["master_dark_frames"] = MASTER_DARK_FRAMES
    return out

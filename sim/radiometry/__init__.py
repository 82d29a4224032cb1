"""Radiometry: photo-electrons from star magnitudes, and the signal-to-noise, saturation and
dark-clipping figures of a scene."""

# Names load on first use (SPEC 1, lazy_loader), as in the stage's __init__.
import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submod_attrs={
        "_noise_sigma": ["MASTER_DARK_FRAMES", "noise_sigma_e", "peak_snr"],
        "_radiometry": [
            "dark_clip_fraction", "mag_for_peak_snr", "peak_fraction_centred", "peak_snr_static",
            "radiometry_summary", "saturation_signal_e", "saturation_v_mag",
        ],
    },
)

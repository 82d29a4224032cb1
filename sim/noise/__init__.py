"""Noise: the sensor's noise and defects applied to a clean frame (shot, read, dark current, DSNU,
PRNU, hot pixels, sky, cosmic rays), and the master dark and flat calibration frames built from
it."""

# Names load on first use (SPEC 1, lazy_loader), as in the stage's __init__.
import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submod_attrs={
        "_master_frames": [
            "CALIBRATIONS", "calibration_for", "dark_scale", "master_dark", "master_dark_cached",
            "master_flat",
        ],
        "_noise": ["apply_noise", "check_frame", "fixed_patterns", "hot_pixel_mask", "sky_map"],
        "_cosmic": ["cosmic_charge", "cosmic_hits"],
    },
)

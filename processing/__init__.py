"""starbench.processing."""

# Names load on first use (SPEC 1, lazy_loader): `import starbench.X` and the CLI's
# --help stay free of numpy, scipy, pandas and numba until a command needs them.
import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submod_attrs={
        "_attitude": ["AttitudeSolution", "attitude_error_arcsec", "solve_attitude"],
        "_cachectl": ["cache_info", "clear_caches"],
        "_calibrate": ["CALIBRATIONS", "calibrate", "dark_scale", "master_dark", "master_flat"],
        "_centroid": ["centroid", "fit_gaussian"],
        "_denoise": ["DENOISE_METHODS", "denoise", "estimate_noise_sigma"],
        "_detect": ["Background", "NoStarsFoundWarning", "background_mesh", "detect"],
        "_identify": [
            "FALSE_MATCH_PROBABILITY", "Identification", "TrackingPrior", "attitude_crlb",
            "identify",
        ],
        "_process": [
            "PROCESS_METHODS", "PreparedFrame", "ProcessResult", "motion_blur_for", "prepare_frame",
            "process",
        ],
        "_psf": ["MotionBlur", "MotionPSF", "motion_psf"],
        "_candidates": ["find_candidates"],
        "_restore": ["WienerFilter", "restore"],
        "_trail_detect": ["detect_trails"],
        "_windows": ["WindowRestore", "restore_windows"],
    },
)

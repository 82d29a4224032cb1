"""starbench.processing."""

# Names load on first use (SPEC 1, lazy_loader): `import starbench.X` and the CLI's
# --help stay free of numpy, scipy, pandas and numba until a command needs them.
import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submod_attrs={
        "_rolling": [
            "body_at_reference", "detection_times_s", "directions_at", "reference_time_s",
            "undistorted_xy", "xy_at_reference"
        ],
        "_psffit": ["gaussian_fisher"],
        "_trail_crlb": [
            "attitude_crlb_px", "linear_track", "marginal_covariance", "matched_filter_snr",
            "pixel_fisher", "trail_model", "trail_window"
        ],
        "_attitude": ["AttitudeSolution", "attitude_error_arcsec", "solve_attitude"],
        "_attitude_cov": ["refine_attitude_cov"],
        "_trail_fit": ["TrailFit", "fit_trails", "trail_track"],
        "_cachectl": ["cache_info", "clear_caches"],
        "_calibrate": ["apply_calibration", "calibrate"],
        "_centroid": ["centroid", "centroid_detections", "fit_gaussian"],
        "_denoise": ["DENOISE_METHODS", "WAVELET_METHODS", "denoise", "estimate_noise_sigma"],
        "_detect": ["Background", "NoStarsFoundWarning", "background_mesh", "detect"],
        "_identify": [
            "FALSE_MATCH_PROBABILITY", "Identification", "TrackingPrior", "attitude_crlb",
            "identify", "refine", "sigma_from_fisher", "solve_image"
        ],
        "_process": [
            "PROCESS_METHODS", "PreparedFrame", "ProcessOptions", "ProcessResult",
            "motion_blur_for", "prepare_frame", "process", "solve",
        ],
        "_psf": ["MotionBlur", "MotionPSF", "motion_psf"],
        "_candidates": ["find_candidates"],
        "_restore": ["WienerFilter", "restore"],
        "_trail_detect": [
            "FALSE_ALARMS_PER_FRAME", "detect_trails", "position_sigma_px",
            "threshold_for_false_alarms"
        ],
        "_windows": ["WindowRestore", "restore_windows"],
    },
)

"""starbench.processing."""

# Names load on first use (SPEC 1, lazy_loader): `import starbench.X` and the CLI's
# --help stay free of numpy, scipy, pandas and numba until a command needs them.
import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submod_attrs={
        "attitude": [
            "body_at_reference", "detection_times_s", "directions_at", "reference_time_s",
            "undistorted_xy", "xy_at_reference", "AttitudeSolution", "attitude_error_arcsec",
            "solve_attitude", "refine_attitude_cov",
        ],
        "centroids": [
            "gaussian_fisher", "attitude_crlb_px", "linear_track", "marginal_covariance",
            "matched_filter_snr", "pixel_fisher", "TrailModel", "trail_model", "trail_window",
            "TrailFit", "fit_trails", "trail_track", "centroid", "centroid_detections",
            "fit_gaussian", "CENTROID_METHODS", "fit_psf_grid", "pixel_psf",
        ],
        "_cachectl": ["cache_info", "clear_caches"],
        "calibration": ["apply_calibration", "calibrate"],
        "denoising": ["DENOISE_METHODS", "WAVELET_METHODS", "denoise", "estimate_noise_sigma"],
        "detection": [
            "Background", "NoStarsFoundWarning", "background_mesh", "detect", "find_candidates",
            "FALSE_ALARMS_PER_FRAME", "detect_trails", "position_sigma_px",
            "threshold_for_false_alarms",
        ],
        "identification": [
            "FALSE_MATCH_PROBABILITY", "Identification", "TrackingPrior", "attitude_crlb",
            "identify", "refine", "sigma_from_fisher", "solve_image", "DistortionFit",
            "fit_distortion", "GUIDE_FALSE_ALARMS_PER_FRAME", "recover_stars",
        ],
        "_process": [
            "PROCESS_METHODS", "PreparedFrame", "ProcessOptions", "ProcessResult",
            "motion_blur_for", "prepare_frame", "process", "solve",
        ],
        "restoration": [
            "MotionBlur", "MotionPSF", "local_psf_trail", "motion_psf", "WienerFilter",
            "restore", "WindowRestore", "restore_windows", "track_pixels",
        ],
    },
)

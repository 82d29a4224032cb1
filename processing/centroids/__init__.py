"""Centroids: sub-pixel star positions (centre of gravity, thresholded CoG, Gaussian fit, SEP
windowed, the camera's local PSF fit), the Gaussian PSF fit with its Fisher information, and
the Cramér-Rao bound of a trailed star's position."""

# Names load on first use (SPEC 1, lazy_loader), as in the stage's __init__.
import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submod_attrs={
        "_psffit": ["gaussian_fisher"],
        "_psf_grid_fit": ["fit_psf_grid", "pixel_psf"],
        "_trail_crlb": [
            "TrailModel", "attitude_crlb_px", "linear_track", "marginal_covariance",
            "matched_filter_snr", "pixel_fisher", "trail_model", "trail_window",
        ],
        "_centroid": ["CENTROID_METHODS", "centroid", "centroid_detections", "fit_gaussian"],
        "_trail_fit": ["TrailFit", "fit_trails", "trail_track"],
    },
)

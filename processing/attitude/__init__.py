"""Attitude: Wahba's problem solved by SVD from matched star vectors, and the rolling-shutter time
helpers that bring each detection to the reference time."""

# Names load on first use (SPEC 1, lazy_loader), as in the stage's __init__.
import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submod_attrs={
        "_rolling_shutter": [
            "body_at_reference", "detection_times_s", "directions_at", "reference_time_s",
            "undistorted_xy", "xy_at_reference",
        ],
        "_wahba": ["AttitudeSolution", "attitude_error_arcsec", "solve_attitude"],
        "_attitude_cov": ["refine_attitude_cov"],
    },
)

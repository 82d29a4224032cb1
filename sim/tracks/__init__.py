"""Tracks: where each star is on the detector over the exposure (the rotation from the angular
rate, the exact pixel track through the camera), and the gyro model that measures that rate."""

# Names load on first use (SPEC 1, lazy_loader), as in the stage's __init__.
import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submod_attrs={
        "_tracks": ["star_rotation", "track_px"],
        "_exact_tracks": ["rotate_about"],
        "_gyro": ["GYRO_PARAMS", "gyro_rate", "processing_rate"],
    },
)

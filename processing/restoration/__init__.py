"""Restoration: the motion PSF of a trailed frame (from the rate, exposure and read-out), and
deconvolution by it (Wiener, Richardson-Lucy) over the whole frame or in windows around each
candidate, with the kernel and OTF caches."""

# Names load on first use (SPEC 1, lazy_loader), as in the stage's __init__.
import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submod_attrs={
        "_motion_psf": ["MotionBlur", "MotionPSF", "local_psf_trail", "motion_psf",
                        "track_pixels"],
        "_restore": ["WienerFilter", "restore"],
        "_windowed": ["WindowRestore", "restore_windows"],
    },
)

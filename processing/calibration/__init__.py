"""Calibration: subtract the master dark and divide by the master flat before any other step, so
that fixed-pattern noise (DSNU, PRNU, hot pixels) does not reach detection."""

# Names load on first use (SPEC 1, lazy_loader), as in the stage's __init__.
import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submod_attrs={
        "_calibrate": ["apply_calibration", "calibrate"],
    },
)

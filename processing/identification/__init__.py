"""Identification: lost-in-space star identification by pattern (quad) matching against the
catalogue, the tracking refinement with a prior attitude, the estimate of the angular rate from
trails, and the whole image solve."""

# Names load on first use (SPEC 1, lazy_loader), as in the stage's __init__.
import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submod_attrs={
        "_star_id": [
            "FALSE_MATCH_PROBABILITY", "Identification", "TrackingPrior", "attitude_crlb",
            "identify", "refine", "sigma_from_fisher", "solve_image",
        ],
        "_distortion_fit": ["DistortionFit", "fit_distortion"],
        "_guide": ["GUIDE_FALSE_ALARMS_PER_FRAME", "recover_stars"],
    },
)

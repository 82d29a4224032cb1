"""Detection: the background mesh and threshold-and-label detector of point sources, the candidate
finder that seeds windowed restoration, and the matched-filter detector of star trails at a set
false-alarm rate."""

# Names load on first use (SPEC 1, lazy_loader), as in the stage's __init__.
import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submod_attrs={
        "_detect": ["Background", "NoStarsFoundWarning", "background_mesh", "detect"],
        "_candidates": ["find_candidates"],
        "_trail_detect": [
            "FALSE_ALARMS_PER_FRAME", "detect_trails", "position_sigma_px",
            "threshold_for_false_alarms",
        ],
    },
)

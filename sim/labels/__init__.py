"""Labels: the truth a frame is scored against, one row per star (catalogue entry, signal,
start / mid / end and pixel-sampled centroid positions, trail length, in-frame fraction,
peak), and the frame's metadata (attitude quaternions, row timing, renderer, seed)."""

# Names load on first use (SPEC 1, lazy_loader), as in the stage's __init__.
import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submod_attrs={
        "_labels": ["LABEL_COLUMNS"],
        "_frame_meta": ["frame_meta"],
    },
)

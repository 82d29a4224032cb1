"""Renderers: the exact analytic renderer, the lens-atlas renderer, what both take from a scene
(camera, field stars, PSF model, colours), and ``render``, which dispatches a scene to one of
them (or to ``starbench.sim.mitsuba``)."""

# Names load on first use (SPEC 1, lazy_loader), as in the stage's __init__.
import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submod_attrs={
        "_lens_atlas": [
            "LensAtlas", "atlas_for", "band_weights", "build_atlas", "dithered", "render_lens",
            "spectral_bands",
        ],
        "_choices": ["RENDERERS"],
        "_dispatch": ["render"],
        "_analytic": ["Frame", "render_analytic", "start_frame_e"],
        "_field": ["SKY_DEPTH_MAG", "camera_for", "distortion_margin_deg", "field_stars"],
    },
)

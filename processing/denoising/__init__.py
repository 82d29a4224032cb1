"""Denoising: the registry of denoisers ``process`` can run before detection (wavelet shrinkage:
VisuShrink, SureShrink, BayesShrink, AdaptThr; spatial filters: fixed, low-pass, matched) and
the noise-sigma estimate they share (MAD of the finest diagonal wavelet band)."""

# Names load on first use (SPEC 1, lazy_loader), as in the stage's __init__.
import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submod_attrs={
        "_denoise": ["DENOISE_METHODS", "WAVELET_METHODS", "denoise", "estimate_noise_sigma"],
    },
)

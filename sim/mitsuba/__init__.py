"""starbench.sim.mitsuba: a physically based Mitsuba 3 renderer of star-sensor frames.

Imported only when asked for (``render(scene, renderer="mitsuba")``). It returns the same
``Frame`` as the analytic renderer: clean signal in e-, the same label columns.

Mitsuba renders the optics and the motion itself: Mitsuba's particle tracer
(``ptracer``) emits light from the stars and connects each particle to ``starbench_thinlens``,
a sensor plugin written in Python (``_lens``): a thin lens with the scene's aperture whose
detector lies ``defocus_um`` behind focus, so the defocus disk comes out of the ray geometry,
and whose pose turns with the time Mitsuba samples over the exposure (shutter_open = 0,
shutter_close = T), so a trailed frame is one Mitsuba render. Stars are plane waves from
infinity, entering through an area emitter that is the pupil (why, in ``_lens``); the
detector-side Gaussian (``psf_sigma_px``: charge diffusion, residual aberration) displaces
each particle's landing point. Each star's particles land in its own window of one atlas
film (``_windows``: the track's bounding box plus the blur, a pure cropping), which the host
copies into the frame. No PSF texture is drawn.

The estimate is Monte Carlo (a scrambled low-discrepancy sampler): the frame is the mean of
``replicas`` independent renders, and their spread gives each star's centroid error,
reported as ``meta['mitsuba']['mc_error_px']``. The same seed gives the same frame up to the
order of the film's float32 atomic adds (up to ~2e-5 of a pixel). Rolling read-out is the
row-dependent shutter window of the same sensor.

Path tracing (``path``) was measured against this and is not used: see ``_lens``.
"""

from ._glass import LENS_REPLICAS, RAYS_PER_STAR, render_lens
from ._lens import PLUGIN
from ._render import FALLOFFS, REPLICAS, SAMPLES_PER_PX, render_mitsuba
from ._variant import (
    LLVM_ENV,
    SUPPORTED_VARIANTS,
    VARIANT_ENV,
    choose_variant,
    find_libllvm,
    load_mitsuba,
)
from ._windows import Atlas, plan_atlas

__all__ = [
    "Atlas",
    "FALLOFFS",
    "LENS_REPLICAS",
    "LLVM_ENV",
    "PLUGIN",
    "RAYS_PER_STAR",
    "REPLICAS",
    "SAMPLES_PER_PX",
    "SUPPORTED_VARIANTS",
    "VARIANT_ENV",
    "choose_variant",
    "find_libllvm",
    "load_mitsuba",
    "plan_atlas",
    "render_lens",
    "render_mitsuba",
]

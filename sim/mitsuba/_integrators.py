"""Measurement: particle tracing (``ptracer``) against path tracing (``path``) for a
defocused star, at equal Monte Carlo error (the faster one is kept).

Both integrators render the same Mitsuba scene: the built-in ``thinlens`` sensor (the
paper's plate scale, a blur disk of the scene's radius) looking at a small disk emitter
1 km away (angular radius ``STAR_RADIUS_PX``: path tracing needs an area it can hit; a
point source is a delta that camera rays never find). For each integrator and sample count
the centroid of K seeds' frames is measured; its spread over the seeds (the Monte Carlo
error of one frame) and the median render time give, per integrator, the time needed for
a target error (error ~ time^-p fitted on the measured points).

``python -m starbench.sim.mitsuba._integrators`` prints the JSON.
"""

from __future__ import annotations

import json
import math
import sys
import time

import numpy as np

__all__ = ["compare_integrators", "STAR_RADIUS_PX"]

STAR_RADIUS_PX = 0.1
_SIDE_PX = 16
_DIST = 1000.0


def _scene(mi, integrator: str, spp: int, *, f_px: float, blur_px: float, aperture_m: float,
           x0_px: float, y0_px: float):
    tf = mi.ScalarTransform4f
    fov = 2.0 * math.degrees(math.atan(0.5 * _SIDE_PX / f_px))
    # the focus plane: R = f A / d_f (a star far beyond it)
    d_f = f_px * aperture_m / blur_px
    c = (_SIDE_PX - 1) / 2.0
    # Mitsuba's camera looks along +z with +x to the left of the image: place the star
    d = np.array([-(x0_px - c) / f_px, -(y0_px - c) / f_px, 1.0])
    d = d / np.linalg.norm(d)
    rho = STAR_RADIUS_PX / f_px * _DIST
    return mi.load_dict({
        "type": "scene",
        "integrator": {"type": integrator, "max_depth": 2},
        "sensor": {"type": "thinlens", "fov": fov, "fov_axis": "x", "aperture_radius": aperture_m,
                   "focus_distance": d_f, "near_clip": 1e-3, "far_clip": 1e5,
                   "to_world": tf().look_at(origin=[0, 0, 0], target=[0, 0, 1], up=[0, -1, 0]),
                   "film": {"type": "hdrfilm", "width": _SIDE_PX, "height": _SIDE_PX,
                            "rfilter": {"type": "box"}, "pixel_format": "luminance",
                            "sample_border": False},
                   "sampler": {"type": "multijitter", "sample_count": spp}},
        "star": {"type": "disk", "emitter": {"type": "area", "radiance": 1.0},
                 "to_world": tf().look_at(origin=(d * _DIST).tolist(), target=[0, 0, 0],
                                          up=[0, 1, 0]) @ tf().scale([rho, rho, 1.0])},
    })


def compare_integrators(*, seeds: int = 8, target_error_px: float = 0.003,
                        variant: str | None = None) -> dict:
    """Centroid MC error and render time of ``ptracer`` and ``path`` on one defocused star.

    The module notes' measurement: the ``star1000`` scene's plate scale with an 80 um
    defocus (pillbox), a 16 px film, three sample counts per integrator.

    Parameters
    ----------
    seeds : int
        Renders per sample count (the error is their centroids' spread).
    target_error_px : float
        The centroid error whose render time is reported, px.
    variant : str, optional
        Mitsuba variant.

    Returns
    -------
    dict
        ``variant``, ``blur_radius_px``, ``star_radius_px``, ``seeds``, ``target_error_px``
        and ``integrators``: per integrator its ``runs`` (``spp``, ``rms_error_px``,
        ``render_s``), ``error_time_slope`` and ``time_for_target_s`` (None when the error
        does not fall with time).
    """
    from starbench.scenes import load_scene

    from ._variant import load_mitsuba

    mi, _, name = load_mitsuba(variant)
    sc = load_scene("star1000", psf_kind="pillbox", defocus_um=80.0, psf_sigma_px=0.0)
    s = sc.sensor
    f_px = s.focal_length_px
    blur = s.pillbox_radius_px
    a_m = s.aperture_mm / 2 * 1e-3
    x0 = y0 = 7.3
    out = {"variant": name, "blur_radius_px": blur, "star_radius_px": STAR_RADIUS_PX,
           "seeds": seeds, "target_error_px": target_error_px, "integrators": {}}
    yy, xx = np.mgrid[:_SIDE_PX, :_SIDE_PX]
    for integ, spps in (("ptracer", (16, 64, 256)), ("path", (256, 1024, 4096))):
        rows = []
        for spp in spps:
            sc_m = _scene(mi, integ, spp, f_px=f_px, blur_px=blur, aperture_m=a_m, x0_px=x0,
                          y0_px=y0)
            mi.render(sc_m, spp=spp, seed=10_000)  # compile
            errs, times = [], []
            for k in range(seeds):
                t0 = time.perf_counter()
                img = np.asarray(mi.render(sc_m, spp=spp, seed=k), float).reshape(
                    _SIDE_PX, _SIDE_PX)
                times.append(time.perf_counter() - t0)
                tot = img.sum()
                errs.append(((img * xx).sum() / tot, (img * yy).sum() / tot))
            c = np.asarray(errs)
            # the MC error of one frame's centroid: the spread over the seeds
            sd = float(math.sqrt(c.var(axis=0, ddof=1).sum()))
            rows.append({"spp": spp, "rms_error_px": sd, "render_s": float(np.median(times))})
        t = np.log([r["render_s"] for r in rows])
        e = np.log([r["rms_error_px"] for r in rows])
        slope, icpt = np.polyfit(t, e, 1)  # log error = slope log time + icpt
        need = float(math.exp((math.log(target_error_px) - icpt) / slope)) if slope < 0 \
            else None
        out["integrators"][integ] = {"runs": rows, "error_time_slope": float(slope),
                                     "time_for_target_s": need}
    p, q = (out["integrators"][k]["time_for_target_s"] for k in ("ptracer", "path"))
    out["faster"] = "ptracer" if (p is not None and (q is None or p < q)) else "path"
    return out


if __name__ == "__main__":
    res = compare_integrators()
    sys.stdout.write(json.dumps(res) + "\n")

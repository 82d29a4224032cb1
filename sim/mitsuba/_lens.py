"""The Mitsuba side: a thin-lens star-sensor camera written in Python, and its scene.

``starbench_thinlens`` (registered with ``mi.register_sensor``) is a thin lens of aperture
radius A = D / 2 whose detector lies behind focus. A photon of a star at infinity arriving
along the sensor-frame direction v (|v| = 1) through the pupil point A u (|u| <= 1) lands at

    x = cx + f v_x / v_z + R u_x + g_x,     y = cy + f v_y / v_z + R u_y + g_y,

the pinhole image of v (through the lens distortion, below) shifted by R u: with the
detector a distance behind focus the ray through A u crosses the axis of the focused
bundle and arrives R u away from the chief ray,
R = f A / d_f px (d_f the plane conjugate to the detector). So the pupil maps onto the blur
disk, radius R = (D/2) delta / f to first order in delta / f; we take R =
``Sensor.pillbox_radius_px``, the scene's (D/2) delta / (f + delta), 0.15 % smaller at 80 um,
so both renderers share one geometric defocus. g is the detector-side Gaussian
(``psf_sigma_px``: charge diffusion, residual aberration) as a displacement of each
photo-electron, g = sigma sqrt(-2 ln(1 - s1)) (cos 2 pi s2, sin 2 pi s2) (Box-Muller) from the
sensor's 2-D sample s; none with ``psf_sigma_px = 0``.

Lens distortion (``Sensor.distortion_k1/k2/p1/p2``): the chief ray's image f v_x / v_z is
replaced by f x_d with (x_d, y_d) the Brown-Conrady map of the normalised (v_x / v_z,
v_y / v_z) (``starbench.scenes.BrownConrady``, the same equations in float32). The distortion
moves the chief ray; the blur disk and the Gaussian are laid around it unchanged (the
distortion's change of scale across a blur disk of R px is ~ 3 |k1| r^2 R, below 1e-3 px
for R = 2 px and |k1| r^2 <= 0.01).

The pose turns with the time Mitsuba samples: a particle at time t sees star k along
v(t) = R(-|omega| t) v_k(0) (Rodrigues about the unit rate axis). ``shutter_open`` /
``shutter_close`` are set in the sensor's properties (the C++ integrator reads those fields,
not a Python override), so every particle carries its own time in [0, T]. Rolling read-out:
Mitsuba's times span the whole read-out, [0, T + (H - 1) x line time], mapped per star
(affinely) onto the span when some row of its window is open; a particle counts only if it
lands on a row while that row is open (row i: [t_i, t_i + T], t_i = line time x (i -
first row)), the row-dependent shutter window of the same sensor.

Stars, and why this emitter: a star is a plane wave arriving along one direction. Mitsuba's
``directional`` emitter is a delta in direction and the particle tracer does not connect
delta emitters to a sensor (nor do camera rays of ``path`` ever hit one). What a plane wave
does at the camera is fill the pupil uniformly, with power E cos(theta) (the pupil seen
obliquely). So the emitter is the pupil itself: an area light on the unit disk (the pupil in
units of A) whose uniformly sampled point is where the photon crosses the pupil, u, and the
lens knows the wave's direction v(t). Its radiance is 1 / pi, so each particle carries unit
power. All stars share this one emitter (light adds linearly); which star a particle belongs
to is fixed by its sample group (the integrator's wavefront is ``spp`` samples per film
pixel; group g = lane // spp), so each star's particles are whole groups of the
low-discrepancy sampler, stratified in time, pupil point and Gaussian offset.

Each particle is splatted (box filter: the pixel integral) into its star's window of an
atlas film (``_windows``) with weight E_k / g_k x cos(theta(t)) (E_k the star's e- over the
exposure, g_k its number of groups; the film's normalisation makes the window sum E_k
<cos theta>), or without the cos with ``falloff='none'``. No PSF or texture is drawn
anywhere: the image is where the particles land.

Integrators: ``ptracer`` is used. ``path`` traces from the film and would have to find the
pupil-and-star pair by chance (a point source seen from a pixel is a delta), so its error at
equal cost is not comparable; see the README section for the measurement.
"""

from __future__ import annotations

import math
import threading

import numpy as np

__all__ = ["PLUGIN", "render_atlas"]

PLUGIN = "starbench_thinlens"
#: Mitsuba sampler of the particles (times, pupil points, Gaussian offsets)
SAMPLER = "multijitter"

_registered: set[str] = set()
_plans: dict[int, dict] = {}
_lock = threading.Lock()
_next_key = [0]


def _sensor_class(mi, dr):
    """The sensor class for the loaded variant (mi.Sensor is per variant)."""

    class StarThinLens(mi.Sensor):
        """Thin lens + rotating pose; per-star data from the plan registered under
        ``plan_key`` (see :func:`render_atlas`)."""

        def __init__(self, props):
            super().__init__(props)
            p = _plans[int(props.get("plan_key"))]
            self._s = {k: dr.opaque(mi.Float, float(v)) for k, v in p["scalars"].items()}
            self._spp = dr.opaque(mi.UInt32, int(p["spp"]))
            self._owner = mi.UInt32(p["owner"])
            self._f = {k: mi.Float(np.asarray(v, np.float32)) for k, v in p["arrays"].items()}
            self._cos = bool(p["cos"])
            self._gauss = bool(p["gauss"])
            self._dist = bool(p.get("dist", False))

        def _g(self, name, k):
            return dr.gather(mi.Float, self._f[name], k)

        def _pose(self, k, t):
            """Sensor-frame direction of star k at time t: R(-|omega| t) v_k(0)."""
            g = self._g
            v = mi.Vector3f(g("vx", k), g("vy", k), g("vz", k))
            s = self._s
            axis = mi.Vector3f(s["ax"], s["ay"], s["az"])
            ang = -s["omega"] * t
            c, sn = dr.cos(ang), dr.sin(ang)
            # Rodrigues: v c + (a x v) s + a (a . v)(1 - c)
            return v * c + dr.cross(axis, v) * sn + axis * (dr.dot(axis, v) * (1.0 - c))

        def sample_direction(self, it, sample, active=True):
            s = self._s
            lane = dr.arange(mi.UInt32, dr.width(sample.x))
            k = dr.gather(mi.UInt32, self._owner, lane // self._spp)
            # Mitsuba's time in [0, span] mapped onto the star's own span [t0, t0 + dt]
            # (the whole exposure for a global shutter; rolling: when rows under it are open)
            t = self._g("t0", k) + it.time * (self._g("dt", k) * s["inv_span"])
            v = self._pose(k, t)
            inv_z = dr.rcp(v.z)
            # it.p: the emitter's sampled point, the pupil point u (the unit disk at z = 0)
            if self._dist:
                # Brown-Conrady on the chief ray's normalised coordinates (module notes)
                xn, yn = v.x * inv_z, v.y * inv_z
                r2 = xn * xn + yn * yn
                radial = 1.0 + r2 * (s["k1"] + s["k2"] * r2)
                xd = (xn * radial + 2.0 * s["p1"] * xn * yn
                      + s["p2"] * (r2 + 2.0 * xn * xn))
                yd = (yn * radial + s["p1"] * (r2 + 2.0 * yn * yn)
                      + 2.0 * s["p2"] * xn * yn)
                x = s["cx"] + s["f"] * xd + s["blur"] * it.p.x
                y = s["cy"] + s["f"] * yd + s["blur"] * it.p.y
                # beyond the polynomial's range (BrownConrady.valid_radius) nothing is imaged
                x = dr.select(r2 <= s["r2max"], x, -1e30)
            else:
                x = s["cx"] + s["f"] * v.x * inv_z + s["blur"] * it.p.x
                y = s["cy"] + s["f"] * v.y * inv_z + s["blur"] * it.p.y
            if self._gauss:
                rad = s["sigma"] * dr.sqrt(-2.0 * dr.log(dr.maximum(1.0 - sample.x, 1e-30)))
                sn, cs = dr.sincos(2.0 * dr.pi * sample.y)
                x = x + rad * cs
                y = y + rad * sn
            g = self._g
            fx = x - g("j0", k) + 0.5
            fy = y - g("i0", k) + 0.5
            inside = ((v.z > 0.0) & (fx >= 0.0) & (fy >= 0.0) & (fx < g("wf", k))
                      & (fy < g("hf", k)))
            # the row's shutter window (rolling read-out): row i integrates over [t_i, t_i + T],
            # t_i = rate (i - first row); a global shutter has rate 0 and t in [0, T)
            t_row = s["rate"] * (dr.floor(y + 0.5) - s["first_row"])
            inside &= (t >= t_row) & (t < t_row + s["T"])
            ds = dr.zeros(mi.DirectionSample3f)
            # the lens, one unit in front of the pupil disk along its normal (the connection's
            # cosine at the emitter is then 1; nothing in the scene occludes it)
            ds.p = mi.Point3f(it.p.x, it.p.y, 1.0)
            ds.n = mi.Normal3f(0.0, 0.0, -1.0)
            ds.uv = mi.Point2f(fx + g("ax", k), fy + g("ay", k))
            ds.time = t
            ds.pdf = dr.select(inside, 1.0, 0.0)
            ds.delta = mi.Bool(False)
            ds.d = mi.Vector3f(0.0, 0.0, 1.0)
            ds.dist = mi.Float(1.0)
            w = g("w", k)
            if self._cos:
                w = w * v.z
            return ds, mi.Spectrum(dr.select(inside, w, 0.0))

        def sample_ray(self, time, sample1, sample2, sample3, active=True):
            return dr.zeros(mi.Ray3f), mi.Spectrum(0.0)  # particle tracing only

        def sample_ray_differential(self, time, sample1, sample2, sample3, active=True):
            return dr.zeros(mi.RayDifferential3f), mi.Spectrum(0.0)

        def bbox(self):
            return mi.ScalarBoundingBox3f(mi.ScalarPoint3f(0.0, 0.0, 0.0))

        def to_string(self):
            return "StarThinLens[]"

    return StarThinLens


def _register(mi, dr, variant: str) -> None:
    if variant in _registered:
        return
    cls = _sensor_class(mi, dr)
    mi.register_sensor(PLUGIN, lambda props: cls(props))
    _registered.add(variant)


def render_atlas(*, variant: str, atlas, owner, groups, v0, electrons_e, falloff_cos: bool,
                 focal_length_px: float, cx: float, cy: float, blur_radius_px: float,
                 sigma_px: float, axis, omega_rad_s: float, exposure_s: float, span_s: float,
                 row_rate_s_px: float, first_row: int, t0_s, dt_s, spp: int, seed: int,
                 distortion=(0.0, 0.0, 0.0, 0.0, math.inf)):
    """Render the atlas film (fine px, float64 array (height, width)) with ``ptracer``.

    ``owner``: the window each sample group serves; ``groups``: groups per window; ``v0``:
    (n, 3) the windows' stars' unit sensor-frame directions at t = 0; ``electrons_e``: their
    e- over the exposure T. Mitsuba samples times over [0, span_s]; star k's are mapped onto
    its own span [t0_s, t0_s + dt_s] (all of [0, T] for a global shutter), each row keeping
    those within its window. ``distortion``: the lens' Brown-Conrady (k1, k2, p1, p2[,
    valid radius^2]), applied to each chief ray (all 0: the pinhole).

    Parameters
    ----------
    variant : str
        Mitsuba variant.
    atlas : Atlas
        The windows and their places in the film (``_windows.plan_atlas``).
    owner, groups : ndarray of int
        The window each sample group serves and the groups per window
        (``_windows.group_owners``).
    v0 : ndarray, shape (n, 3)
        The windows' stars' sensor-frame directions at t = 0.
    electrons_e : ndarray, shape (n,)
        Their e- over the exposure.
    falloff_cos : bool
        Scale each star by cos(theta) (the pupil seen obliquely).
    focal_length_px, cx, cy : float
        Focal length and principal point, px.
    blur_radius_px : float
        The thin lens's blur-disk radius, px.
    sigma_px : float
        Detector-side Gaussian sigma, px.
    axis : array_like, shape (3,)
        Unit rotation axis, sensor frame.
    omega_rad_s : float
        Rotation rate, rad/s.
    exposure_s, span_s : float
        Exposure T and the span Mitsuba samples times over, s.
    row_rate_s_px : float
        Rolling read-out: row delay, s per row (0: global shutter).
    first_row : int
        The first row of the read-out.
    t0_s, dt_s : ndarray, shape (n,)
        Each star's own time span (start, length), s.
    spp : int
        Samples per film pixel.
    seed : int
        Sampler seed.
    distortion : tuple of float
        (k1, k2, p1, p2[, valid radius^2]).

    Returns
    -------
    ndarray, float64, shape (atlas.height, atlas.width)
        The film, e- per fine px.
    """
    from ._variant import load_mitsuba

    mi, dr, _ = load_mitsuba(variant)
    _register(mi, dr, variant)
    f = float(focal_length_px)
    v = np.asarray(v0, float)
    v = v / np.linalg.norm(v, axis=1, keepdims=True)
    arrays = {"vx": v[:, 0], "vy": v[:, 1], "vz": v[:, 2],
              "j0": atlas.j0.astype(float), "i0": atlas.i0.astype(float),
              "wf": atlas.w.astype(float), "hf": atlas.h.astype(float),
              "ax": atlas.ax.astype(float), "ay": atlas.ay.astype(float),
              # e- per exposure T -> per particle over the sampled span
              "w": np.asarray(electrons_e, float) * (np.asarray(dt_s, float) / exposure_s) / groups,
              "t0": np.asarray(t0_s, float), "dt": np.asarray(dt_s, float)}
    scalars = {"f": f, "cx": cx, "cy": cy, "blur": float(blur_radius_px),
               "sigma": float(sigma_px), "omega": float(omega_rad_s),
               "rate": float(row_rate_s_px), "first_row": float(first_row),
               "T": float(exposure_s), "inv_span": 1.0 / float(span_s),
               "ax": float(axis[0]), "ay": float(axis[1]), "az": float(axis[2])}
    k1, k2, p1, p2 = (float(c) for c in distortion[:4])
    r2max = float(distortion[4]) if len(distortion) > 4 else math.inf
    scalars.update(k1=k1, k2=k2, p1=p1, p2=p2, r2max=min(r2max, 1e30))
    with _lock:
        key = _next_key[0]
        _next_key[0] += 1
    _plans[key] = {"scalars": scalars, "arrays": arrays, "owner": owner.astype(np.uint32),
                   "spp": spp, "cos": falloff_cos, "gauss": sigma_px > 0,
                   "dist": any((k1, k2, p1, p2))}
    try:
        scene = mi.load_dict({
            "type": "scene",
            "integrator": {"type": "ptracer", "max_depth": 1},
            "sensor": {
                "type": PLUGIN, "plan_key": key,
                "shutter_open": 0.0, "shutter_close": float(span_s),
                "film": {"type": "hdrfilm", "width": int(atlas.width),
                         "height": int(atlas.height), "rfilter": {"type": "box"},
                         "pixel_format": "luminance", "component_format": "float32",
                         "sample_border": False},
                "sampler": {"type": SAMPLER, "sample_count": int(spp)},
            },
            # the pupil (unit disk, normal +z) through which the stars' plane waves enter;
            # radiance 1 / pi: unit power per particle (area pi, cosine 1 to the lens)
            "pupil": {"type": "disk", "emitter": {"type": "area", "radiance": 1.0 / math.pi}},
        })
        img = _render_deterministic(mi, dr, scene, spp=int(spp), seed=int(seed))
        return np.asarray(img, dtype=np.float64).reshape(atlas.height, atlas.width)
    finally:
        _plans.pop(key, None)


def _render_deterministic(mi, dr, scene, *, spp: int, seed: int) -> np.ndarray:
    """``mi.render`` on one Dr.Jit thread: the particles' splats are float32 atomic adds
    into the film, whose sum depends on the order threads reach a pixel (two renders of one
    seed differed by up to 3e-3 e- here, 0.35 e- on the full frame); one thread adds them in
    one order, so a seed gives the same bytes every time. The LLVM kernels stay
    vectorised (SIMD): on this shared 2-core machine (load ~4) a 1024 x 1024 frame at 5 deg/s
    took 0.34 s on one thread against 0.96 s on the default pool (medians of 3)."""
    with _lock:  # the thread count is global to Dr.Jit
        before = dr.thread_count()
        dr.set_thread_count(1)
        try:
            img = mi.render(scene, spp=spp, seed=seed)
            return np.array(img, dtype=np.float64)  # evaluated while on one thread
        finally:
            dr.set_thread_count(before)

"""Mitsuba traces a real lens: the prescription's surfaces as glass in a Mitsuba scene.

For scenes with ``optics = "lens:<name>"`` (``scenes/lenses/<name>.toml``) the light of each
star is traced through the lens by Mitsuba's own ray intersections and ``dielectric`` BSDF
interactions and lands where the rays hit the detector plane; nothing here computes a landing
point in closed form. What is in the scene (lens coordinates: z along the axis toward the
image, the first vertex at z = 0, mm):

- each refracting surface: a triangle mesh of its spherical cap out to the semi-diameter
  (``RINGS`` concentric rings, 6 k vertices on ring k, exact sphere vertex normals; the
  notes/mitsuba-glass.md measurement: N = 48 rings puts the facet error at <= 0.1 um), with a
  ``dielectric`` BSDF, ``ext_ior`` the medium before it (object side, where its normals point)
  and ``int_ior`` the medium after it, the Sellmeier index at the traced wavelength;
- around every surface (the stop's included, an air-air surface being only that) an
  absorbing annulus in the plane of its rim, from the clear aperture out to the barrel: with
  the cap it closes the tube, so a ray passes the surface exactly when it meets the sphere
  within the semi-diameter (the sequential tracer's vignetting rule); the barrel, an
  absorbing cylinder around it all;
- the detector: a rectangle ``detector_distance_mm`` behind the last vertex (the scene's best
  focus + ``defocus_um``, ``starbench.sim.best_focus_mm`` at the lens's design wavelength).

The facets alone are not enough for the RMS radius: at 80 um defocus the double Gauss's
on-axis RMS radius comes out 6.2 / 1.41 / 0.34 / 0.054 % small with 24 / 48 / 96 / 192 rings
(centroids within 0.002 px from 48 on). So the mesh says which surface a ray meets and where
roughly; before the dielectric acts the hit point and shading normal are put on the exact
sphere (the ray's intersection with it, Welford's form as ``sim.optics._raytrace``): then 48 rings
give
0.1 % (``GlassScene(refine=False)`` keeps the facets). A ray must meet the refracting
surfaces in order; one that skipped one (through a crack between triangles: seen once, a
29 % RMS outlier at 96 rings without this) is dropped.

A star is a plane wave: its rays start on a disk in a plane ahead of the first surface
(``launch_plane``) that holds every ray that can pass (the first surface's clear aperture
seen along the ray, or the overfilled paraxial entrance pupil if smaller), with the
star's direction at the ray's time t (the sensor's rotation over the exposure, Rodrigues
about the rate axis) and a power E cos(theta) x (disk area) / N: the flux that crosses the
launch disk. Rays that miss an aperture are absorbed, so vignetting (relative illumination)
is an output. The sensor frame's direction v (z toward the sky) is the lens frame's
propagation direction (the positive-image convention of the pinhole model: a star at
(v_x/v_z, v_y/v_z) images near (cx, cy) + f (v_x/v_z, v_y/v_z) / pitch).

Reflections: every refraction is forced (the dielectric sampled with u1 = 1, Importance
transport mode); what a surface reflects is absorbed, total internal reflection included.
By default no Fresnel loss is applied (the lens is taken as anti-reflection coated: its
transmission is the scene's ``optics_transmission`` and transmission curve, in the star's
electrons); ``fresnel=True`` weights each ray by the uncoated Fresnel transmittance of each
surface (``mi.fresnel``). Spawned rays are offset along their new direction by
``SPAWN_OFFSET_MM`` (``si.spawn_ray`` offsets along the normal and biases the centroid:
notes/mitsuba-glass.md).

Wavelengths: ``Sensor.wavelength_nm`` set traces that one wavelength; None traces
``N_BANDS`` bands of the sensor's response (QE x transmission curves, split into bands of
equal A0V response), each band at its response-weighted mean wavelength with the glasses'
index there, a star's rays shared among the bands by its blackbody photon spectrum at its
B-V (Ballesteros 2012, the analytic renderer's colour model, ``scenes._colour``).

Rolling read-out: a ray counts when the row it lands on is open at its time (row i:
[t_i, t_i + T]); times are sampled over the whole read-out span.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import time

import numpy as np

log = logging.getLogger("starbench")

__all__ = ["GlassScene", "LENS_REPLICAS", "N_BANDS", "RAYS_PER_STAR", "RINGS", "SPAWN_OFFSET_MM",
           "annulus_mesh", "cap_mesh", "fibonacci_lattice", "glass_scene_for", "launch_plane",
           "render_lens", "spectral_bands"]

#: rings per spherical cap (the facets locate the hit, refined onto the sphere: module notes)
RINGS = 48
#: segments of the stop's (and every air-air surface's) circular aperture edge
STOP_SEGMENTS = 4096
#: spawned rays start this far along their new direction (mm): past float32's precision of a
#: point ~100 mm from the origin (~1e-5 mm), far below any gap between surfaces
SPAWN_OFFSET_MM = 5e-3
#: wavelength bands of a star's spectrum when the scene states no ``wavelength_nm``
N_BANDS = 5
#: rays per star per replica (a power of two: the scrambled Sobol sequence's balance)
RAYS_PER_STAR = 2 ** 15
#: independent renders averaged (each its own scramble of the samples); their spread gives each
#: star's centroid MC error (8: the error estimated from 8, not 2 or 4)
LENS_REPLICAS = 8
#: rays traced per Mitsuba launch (memory: ~100 bytes per ray in flight)
_CHUNK = 2 ** 21


# --------------------------------------------------------------------------- geometry (numpy)

def _sag(c, r):
    r2 = np.asarray(r, float) ** 2
    return c * r2 / (1.0 + np.sqrt(np.maximum(1.0 - c * c * r2, 0.0)))


def cap_mesh(curvature_per_mm: float, semi_diameter_mm: float, vertex_z_mm: float, *,
             rings: int = RINGS):
    """A spherical cap as a triangle mesh: (positions (V, 3), faces (F, 3), normals (V, 3)).

    Ring k (1..rings) has 6 k vertices at radius k/rings x the semi-diameter, uniformly in
    angle (the outer ring: the rim, ``6 rings`` vertices), on the exact sphere; normals are
    the sphere's, unit, toward the object side (-z); faces are wound so that their geometric
    normals point the same way. Triangulated by Delaunay in the (x, y) plane.

    Parameters
    ----------
    curvature_per_mm : float
        The surface's curvature 1/R, per mm (0: flat).
    semi_diameter_mm : float
        Its clear semi-diameter, mm.
    vertex_z_mm : float
        Its vertex on the axis, mm (lens frame).
    rings : int
        Rings of vertices.

    Returns
    -------
    positions : ndarray, shape (V, 3)
        Vertices, mm.
    faces : ndarray of int, shape (F, 3)
        Triangles.
    normals : ndarray, shape (V, 3)
        Unit vertex normals toward -z.
    """
    c = float(curvature_per_mm)
    unit, tri = _unit_disk_mesh(int(rings))
    xy = semi_diameter_mm * unit
    z_rel = _sag(c, np.hypot(xy[:, 0], xy[:, 1]))
    pos = np.column_stack([xy, vertex_z_mm + z_rel])
    nrm = np.column_stack([c * xy[:, 0], c * xy[:, 1], c * z_rel - 1.0])
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    return pos, _wind(pos, tri, -1.0), nrm


@functools.cache
def _unit_disk_mesh(rings: int):
    """The unit disk's ring points (6 k on ring k) and their Delaunay triangles (cached: every
    cap is this pattern scaled by its semi-diameter)."""
    from scipy.spatial import Delaunay

    pts = [np.zeros((1, 2))]
    for k in range(1, rings + 1):
        a = 2.0 * np.pi * np.arange(6 * k) / (6 * k)
        pts.append(np.stack([k / rings * np.cos(a), k / rings * np.sin(a)], axis=1))
    xy = np.concatenate(pts)
    return xy, Delaunay(xy).simplices.astype(np.int64)


def annulus_mesh(z_mm: float, inner_mm: float, outer_mm: float, segments: int):
    """A flat ring at z between two circles' inscribed ``segments``-gons.

    Faces are wound with their normals toward -z. The inner polygon's vertices are at the
    angles 2 pi j / segments (a cap's rim ring for ``segments = 6 RINGS``).

    Parameters
    ----------
    z_mm : float
        The ring's plane, mm (lens frame).
    inner_mm, outer_mm : float
        The circles' radii, mm.
    segments : int
        Polygon sides.

    Returns
    -------
    positions : ndarray, shape (V, 3)
        Vertices, mm.
    faces : ndarray of int, shape (F, 3)
        Triangles.
    """
    a = 2.0 * np.pi * np.arange(segments) / segments
    ring = np.stack([np.cos(a), np.sin(a)], axis=1)
    pos = np.concatenate([np.column_stack([inner_mm * ring, np.full(segments, z_mm)]),
                          np.column_stack([outer_mm * ring, np.full(segments, z_mm)])])
    j = np.arange(segments)
    jn = (j + 1) % segments
    tri = np.concatenate([np.stack([j, jn, segments + j], axis=1),
                          np.stack([jn, segments + jn, segments + j], axis=1)])
    return pos, _wind(pos, tri, -1.0)


def _wind(pos, tri, sign_z):
    """Faces reordered so that their geometric normals' z has the sign ``sign_z``."""
    e1 = pos[tri[:, 1]] - pos[tri[:, 0]]
    e2 = pos[tri[:, 2]] - pos[tri[:, 0]]
    nz = e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]
    flip = np.sign(nz) != np.sign(sign_z)
    tri = tri.copy()
    tri[flip, 1], tri[flip, 2] = tri[flip, 2].copy(), tri[flip, 1].copy()
    return tri


@dataclasses.dataclass(frozen=True)
class LaunchPlane:
    """Where a star's rays start: the plane z = ``z_mm``; the disk of ``radius_mm`` centred
    where the line of direction d through the axis point z = ``pivot_z_mm`` crosses it,
    (z - pivot_z) (d_x/d_z, d_y/d_z) (the pivot: the first surface's mid-sag, or the
    paraxial entrance pupil, :func:`launch_plane`).

    Attributes
    ----------
    z_mm : float
        The launch plane, mm (lens frame).
    radius_mm : float
        The launch disk's radius, mm.
    pivot_z_mm : float
        The axis point the disk's centre line passes through, mm.
    """

    z_mm: float
    radius_mm: float
    pivot_z_mm: float

    def centre(self, d):
        """The launch disk's centre for rays of direction ``d``.

        Parameters
        ----------
        d : array_like, shape (..., 3)
            Ray directions (d_z != 0).

        Returns
        -------
        x, y : ndarray
            The centre on the launch plane, mm.
        """
        d = np.asarray(d, float)
        s = (self.z_mm - self.pivot_z_mm) / d[..., 2]
        return d[..., 0] * s, d[..., 1] * s


def launch_plane(lens, wavelength_nm: float, *, max_field_deg: float) -> LaunchPlane:
    """The launch disk holding every ray that can pass the lens at fields up to
    ``max_field_deg``, the smaller of two:

    - the first surface's clear aperture seen along the ray: a passing ray meets that cap
      within its semi-diameter h at a depth z in [0, sag(h)] (or [sag(h), 0]), so on the
      launch plane it lies within h + |sag(h)| / 2 tan(theta) of the point where the line
      through the axis at z = sag(h) / 2 crosses it (geometry: nothing can pass outside);
    - the paraxial entrance pupil's disk, 1.25 pupil radii (``sim.optics._raytrace``'s lattice),
      doubled until no ray of a 101-across lattice near its rim passes.

    Either way it is checked: no lattice ray near its rim may pass at 0 .. ``max_field_deg``
    (8 fields, 0.1 deg beyond it). The first is the tighter for the double Gauss (21.3 vs
    25 mm: 1.4x fewer rays traced for the same passing ones).

    Parameters
    ----------
    lens : Lens
        The prescription.
    wavelength_nm : float
        Wavelength of the check's trace, nm.
    max_field_deg : float
        The largest field angle served, deg.

    Returns
    -------
    LaunchPlane
        The smaller of the two disks.

    Raises
    ------
    ValueError
        A ray outside the first surface's aperture passes (the walls are not sequential).
    """
    from ..optics._raytrace import paraxial, trace_rays

    px = paraxial(lens, wavelength_nm)
    curv = np.array([s.curvature_per_mm for s in lens.surfaces])
    sd = np.array([s.semi_diameter_mm for s in lens.surfaces])
    arr = (curv, lens.vertex_z_mm(), sd, lens.indices(wavelength_nm))
    fields = np.linspace(0.0, float(max_field_deg) + 0.1, 8)
    s0 = lens.surfaces[0]
    sag0 = float(_sag(s0.curvature_per_mm, s0.semi_diameter_mm))
    # sim.optics._raytrace's launch plane: 1 mm ahead of the first surface's vertex or rim
    z0 = float(lens.vertex_z_mm()[0]) - 1.0 - max(0.0, -sag0)

    def rim_passes(lp: LaunchPlane, at=(0.999, 0.99)) -> bool:
        a = 2.0 * np.pi * np.arange(720) / 720
        for f in fields:
            th = math.radians(float(f))
            d = np.tile([0.0, math.sin(th), math.cos(th)], (len(at) * len(a), 1))
            c = np.array(lp.centre(d[0]))
            rr = np.repeat(at, len(a)) * lp.radius_mm
            o = np.column_stack([c[0] + rr * np.tile(np.cos(a), len(at)),
                                 c[1] + rr * np.tile(np.sin(a), len(at)), np.full(len(d), z0)])
            _, _, alive = trace_rays(*arr, o, d)
            if alive.any():
                return True
        return False

    tan_max = math.tan(math.radians(float(max_field_deg) + 0.1))
    front = LaunchPlane(z_mm=z0, radius_mm=s0.semi_diameter_mm + abs(sag0) / 2.0 * tan_max
                        * 1.001 + 1e-3, pivot_z_mm=float(lens.vertex_z_mm()[0]) + sag0 / 2.0)
    overfill = 1.25
    for _ in range(6):
        pupil = LaunchPlane(z_mm=z0, radius_mm=overfill * px.entrance_pupil_radius_mm,
                            pivot_z_mm=px.entrance_pupil_z_mm)
        if not rim_passes(pupil):
            break
        overfill *= 2.0
    else:
        pupil = None
    # the front disk bounds the passing rays by geometry (rays just beyond it are checked);
    # the pupil's by the lattice rim test
    if rim_passes(front, at=(1.0005, 1.01)):
        msg = (f"lens {lens.name!r}: a ray outside the first surface's aperture passes "
               f"(up to {max_field_deg} deg): the surfaces' walls are not sequential")
        raise ValueError(msg)
    if pupil is None or front.radius_mm < pupil.radius_mm:
        return front
    return pupil


def _walls(lens):
    """Per surface: (vertex z, curvature, semi-diameter, rim z, refracts?)."""
    out = []
    mats = ["air"] + [s.material for s in lens.surfaces]
    for i, (s, z) in enumerate(zip(lens.surfaces, lens.vertex_z_mm(), strict=True)):
        c = s.curvature_per_mm
        rim = z + float(_sag(c, s.semi_diameter_mm))
        out.append((float(z), c, s.semi_diameter_mm, rim, mats[i] != mats[i + 1]))
    return out


def _check_walls(lens, walls, outer_mm):
    """Consecutive walls (cap within the semi-diameter, its rim plane beyond) must not
    cross: the sequential order of the surfaces is what the tube of walls encodes."""
    r = np.linspace(0.0, outer_mm, 2001)
    prev = None
    for i, (z, c, sd, rim, _) in enumerate(walls):
        prof = np.where(r <= sd, z + _sag(c, np.minimum(r, sd)), rim)
        if prev is not None and np.any(prof <= prev):
            msg = (f"lens {lens.name!r}: surface {i} (with its rim plane out to the barrel at "
                   f"{outer_mm:.4g} mm) meets surface {i - 1}'s: the scene's walls must not cross")
            raise ValueError(msg)
        prev = prof


def spectral_bands(sensor, n_bands: int = N_BANDS):
    """Bands of the sensor's response S = QE x transmission (1 nm grid): ``n_bands`` bands of
    equal A0V (B-V = 0) photon response (a sensor without curves: 400-700 nm).

    Parameters
    ----------
    sensor : Sensor
        The sensor (its spectral curves).
    n_bands : int
        Bands.

    Returns
    -------
    wavelengths_nm : ndarray, shape (B,)
        Each band's A0V response-weighted mean wavelength, nm.
    edges_nm : ndarray, shape (B + 1,)
        The bands' edges, nm.
    fractions : callable
        ``fractions(bv)`` -> (n, B): a star's photon response per band over its total, for
        colours B-V (mag).
    """
    from starbench.scenes import photon_radiance, temperature_for_bv

    lam = np.arange(300.0, 1101.0)

    def curve(nm, val):
        return np.interp(lam, nm, val, left=0.0, right=0.0) if nm else np.ones_like(lam)

    resp = curve(sensor.qe_curve_nm, sensor.qe_curve) * curve(sensor.transmission_curve_nm,
                                                                sensor.transmission_curve)
    if not sensor.qe_curve_nm and not sensor.transmission_curve_nm:
        resp = ((lam >= 400.0) & (lam <= 700.0)).astype(float)  # colour-blind: the V range
    a0 = photon_radiance(lam, temperature_for_bv(0.0)) * resp
    cum = np.cumsum(a0)
    cum /= cum[-1]
    cuts = np.searchsorted(cum, np.arange(1, n_bands) / n_bands)
    band = np.zeros(len(lam), int)
    for c in cuts:
        band[c:] += 1
    band[resp <= 0] = -1
    wl = np.array([np.sum(lam[band == b] * a0[band == b]) / np.sum(a0[band == b])
                   for b in range(n_bands)])
    edges = np.concatenate([[lam[resp > 0][0]], lam[cuts], [lam[resp > 0][-1]]])

    def fractions(bv):
        bv = np.atleast_1d(np.asarray(bv, float))
        rad = photon_radiance(lam[None, :], temperature_for_bv(bv)[:, None]) * resp
        per = np.stack([rad[:, band == b].sum(axis=1) for b in range(n_bands)], axis=1)
        return per / per.sum(axis=1, keepdims=True)

    return wl, edges, fractions


def fibonacci_lattice(n: int, rng) -> np.ndarray:
    """A randomly shifted Fibonacci lattice in the unit square, (F, 2) with F the largest
    Fibonacci number <= n: points ({i / F + s0}, {i F' / F + s1}), F' the Fibonacci number
    before F, s ~ U[0, 1)^2 from ``rng`` (a Cranley-Patterson rotation: unbiased, and a
    replica per shift). For a pupil it leaves 2-3x less centroid error than scrambled Sobol
    at equal rays (measured on the double Gauss at 11.3 deg).

    Parameters
    ----------
    n : int
        Points at most.
    rng : numpy.random.Generator or int
        Source of the shift (``numpy.random.default_rng``'s argument).

    Returns
    -------
    ndarray, shape (F, 2)
        Points in [0, 1)^2.
    """
    a, b = 1, 2
    while a + b <= n:
        a, b = b, a + b
    if b > n:
        a, b = b - a, a
    i = np.arange(b)
    s = np.random.default_rng(rng).random(2)
    return np.column_stack([(i / b + s[0]) % 1.0, (i * a % b / b + s[1]) % 1.0])


# --------------------------------------------------------------------------- the Mitsuba scene

class GlassScene:
    """A lens prescription as a Mitsuba scene (the module notes): caps, annuli, barrel and
    detector; :meth:`set_wavelength` sets each dielectric's index, :meth:`trace` follows rays
    to the detector."""

    def __init__(self, lens, *, detector_distance_mm: float, detector_half_mm: float,
                 launch: LaunchPlane, variant: str | None = None, rings: int = RINGS,
                 fresnel: bool = False, refine: bool = True):
        from ._variant import load_mitsuba

        mi, dr, name = load_mitsuba(variant)
        if name.startswith("scalar"):
            msg = (f"the lens renderer needs a vectorised Mitsuba variant (llvm_ad_mono or "
                   f"cuda_ad_mono), got {name!r} (install libllvm19 for llvm_ad_mono)")
            raise ImportError(msg)
        self.mi, self.dr, self.variant = mi, dr, name
        self.lens = lens
        self.launch = launch
        self.fresnel = bool(fresnel)
        self.refine = bool(refine)
        self.z_det_mm = float(lens.vertex_z_mm()[-1]) + float(detector_distance_mm)
        walls = _walls(lens)
        outer = 1.5 * max(max(w[2] for w in walls),
                          launch.radius_mm + abs(launch.z_mm - launch.pivot_z_mm))
        self.outer_mm = outer
        _check_walls(lens, walls, outer)
        absorber = {"type": "diffuse", "reflectance": {"type": "rgb", "value": 0.0}}
        shapes = {"type": "scene"}
        self._caps = []
        for i, (z, c, sd, rim, refracts) in enumerate(walls):
            if refracts:
                pos, faces, nrm = cap_mesh(c, sd, z, rings=rings)
                props = mi.Properties()
                props["bsdf"] = mi.load_dict({"type": "dielectric", "int_ior": 1.5,
                                              "ext_ior": 1.0})
                props["id"] = f"cap{i}"
                mesh = mi.Mesh(f"cap{i}", len(pos), len(faces), props=props,
                               has_vertex_normals=True)
                p = mi.traverse(mesh)
                p["vertex_positions"] = mi.Float(pos.astype(np.float32).ravel())
                p["faces"] = mi.UInt32(faces.astype(np.uint32).ravel())
                p["vertex_normals"] = mi.Float(nrm.astype(np.float32).ravel())
                p.update()
                shapes[f"cap{i}"] = mesh
                self._caps.append(i)
                seg = 6 * rings
            else:
                seg = STOP_SEGMENTS
            pos, faces = annulus_mesh(rim, sd, outer, seg)
            props = mi.Properties()
            props["bsdf"] = mi.load_dict(absorber)
            props["id"] = f"ring{i}"
            mesh = mi.Mesh(f"ring{i}", len(pos), len(faces), props=props)
            p = mi.traverse(mesh)
            p["vertex_positions"] = mi.Float(pos.astype(np.float32).ravel())
            p["faces"] = mi.UInt32(faces.astype(np.uint32).ravel())
            p.update()
            shapes[f"ring{i}"] = mesh
        T = mi.ScalarTransform4f
        shapes["barrel"] = {"type": "cylinder", "p0": [0.0, 0.0, launch.z_mm - 1.0],
                            "p1": [0.0, 0.0, self.z_det_mm + 1.0], "radius": outer,
                            "bsdf": absorber}
        det = mi.load_dict({"type": "rectangle", "bsdf": absorber,
                            "to_world": T().translate([0.0, 0.0, self.z_det_mm]).scale(
                                [detector_half_mm, detector_half_mm, 1.0])})
        shapes["detector"] = det
        self.scene = mi.load_dict(shapes)
        self._det = mi.ShapePtr(det)
        by_name = {sh.id(): sh for sh in self.scene.shapes()}
        # the refracting surfaces in order: their shapes and spheres (vertex z, curvature)
        self._cap_ptrs = [mi.ShapePtr(by_name[f"cap{i}"]) for i in self._caps]
        self._sphere = [(walls[i][0], walls[i][1]) for i in self._caps]
        self._params = mi.traverse(self.scene)
        self.wavelength_nm = None

    def set_wavelength(self, wavelength_nm: float) -> None:
        """Set each dielectric's relative index n_after / n_before at ``wavelength_nm``.

        Parameters
        ----------
        wavelength_nm : float
            Wavelength, nm.
        """
        n = self.lens.indices(float(wavelength_nm))
        for i in self._caps:
            self._params[f"cap{i}.bsdf.eta"] = float(n[i + 1] / n[i])
        self._params.update()
        self.wavelength_nm = float(wavelength_nm)

    def trace(self, origins, directions):
        """Follow rays through the scene to the detector.

        Parameters
        ----------
        origins, directions : array_like, shape (N, 3)
            Ray origins (mm) and directions, lens frame.

        Returns
        -------
        x, y : ndarray, float32, shape (N,)
            Landing points on the detector, mm.
        reached : ndarray of bool, shape (N,)
            Whether the ray reached it.
        transmittance : ndarray, float32, shape (N,)
            Its Fresnel transmittance (1 unless ``fresnel``).
        """
        mi, dr = self.mi, self.dr
        o = np.asarray(origins, np.float32)
        d = np.asarray(directions, np.float32)
        ray = mi.Ray3f(mi.Point3f(mi.Float(o[:, 0]), mi.Float(o[:, 1]), mi.Float(o[:, 2])),
                       mi.Vector3f(mi.Float(d[:, 0]), mi.Float(d[:, 1]), mi.Float(d[:, 2])))
        n = len(o)
        active = dr.full(mi.Bool, True, n)
        landed = dr.full(mi.Bool, False, n)
        px = dr.zeros(mi.Float, n)
        py = dr.zeros(mi.Float, n)
        w = dr.full(mi.Float, 1.0, n)
        ctx = mi.BSDFContext(mi.TransportMode.Importance)
        one = mi.Float(1.0)
        mid = mi.Point2f(0.5, 0.5)
        wall = dr.full(mi.Int32, -1, n)  # the last refracting surface passed (in order)
        for _ in range(len(self.lens.surfaces) + 2):
            si = self.scene.ray_intersect(ray, active)
            valid = active & si.is_valid()
            hit = dr.full(mi.Int32, -2, n)  # the refracting surface hit (-2: none)
            z_v = dr.zeros(mi.Float, n)
            c = dr.zeros(mi.Float, n)
            for i, ptr in enumerate(self._cap_ptrs):
                on = si.shape == ptr
                hit = dr.select(on, i, hit)
                z_v = dr.select(on, self._sphere[i][0], z_v)
                c = dr.select(on, self._sphere[i][1], c)
            det = valid & (si.shape == self._det) & (wall == len(self._cap_ptrs) - 1)
            landed |= det
            px = dr.select(det, si.p.x, px)
            py = dr.select(det, si.p.y, py)
            bsdf = si.bsdf(ray)
            # a ray must meet the refracting surfaces in order (an absorber ends it): one that
            # skipped one slipped through a crack between triangles and is dropped
            glass = (valid & (hit == wall + 1)
                     & mi.has_flag(bsdf.flags(), mi.BSDFFlags.DeltaTransmission))
            if self.refine:
                # the mesh found the surface; the point and normal are the exact sphere's:
                # the ray meets it at t = F / (G + sqrt(G^2 - c F)) past the vertex plane
                # (Welford 1986, as sim.optics._raytrace), its normal toward -z (c x, c y, c z - 1)
                o_, d_ = ray.o, ray.d
                t0 = (z_v - o_.z) / d_.z
                x0 = o_.x + t0 * d_.x
                y0 = o_.y + t0 * d_.y
                f_ = c * (x0 * x0 + y0 * y0)
                g_ = d_.z - c * (d_.x * x0 + d_.y * y0)
                disc = g_ * g_ - c * f_
                t1 = f_ / (g_ + dr.safe_sqrt(disc))
                p_ = mi.Point3f(x0 + t1 * d_.x, y0 + t1 * d_.y, z_v + t1 * d_.z)
                nrm = dr.normalize(mi.Vector3f(c * p_.x, c * p_.y, c * (p_.z - z_v) - 1.0))
                glass &= disc >= 0
                si.p = dr.select(glass, p_, si.p)
                si.sh_frame = dr.select(glass, mi.Frame3f(nrm), si.sh_frame)
                si.wi = dr.select(glass, si.to_local(-d_), si.wi)
            bs, _ = bsdf.sample(ctx, si, one, mid, glass)
            # u1 = 1 refracts unless the reflectance is 1 (total internal reflection: absorbed)
            refr = glass & mi.has_flag(bs.sampled_type, mi.BSDFFlags.DeltaTransmission)
            if self.fresnel:
                cos_i = mi.Frame3f.cos_theta(si.wi)
                eta_iface = dr.select(cos_i >= 0, bs.eta, dr.rcp(bs.eta))
                f_r = mi.fresnel(cos_i, eta_iface)[0]
                w = dr.select(refr, w * (1.0 - f_r), w)
            wo = si.to_world(bs.wo)
            ray = dr.select(refr, mi.Ray3f(si.p + wo * SPAWN_OFFSET_MM, wo), ray)
            wall = dr.select(refr, hit, wall)
            active = refr
            dr.eval(ray, active, landed, px, py, w, wall)
            if not dr.any(active):
                break
        return (np.array(px, np.float32), np.array(py, np.float32),
                np.array(landed, bool), np.array(w, np.float32))

    def launch_rays(self, d, u):
        """Origins on the launch disk (the area-uniform map r = R sqrt(u0), phi = 2 pi u1).

        Parameters
        ----------
        d : ndarray, shape (N, 3)
            Unit ray directions.
        u : ndarray, shape (N, 2)
            Uniform samples in [0, 1)^2.

        Returns
        -------
        ndarray, shape (N, 3)
            Origins, mm, lens frame.
        """
        lp = self.launch
        cx, cy = lp.centre(d)
        r = lp.radius_mm * np.sqrt(u[:, 0])
        a = 2.0 * np.pi * u[:, 1]
        return np.column_stack([cx + r * np.cos(a), cy + r * np.sin(a),
                                np.full(len(d), lp.z_mm)])

    def beams(self, fields_deg, n_rays: int, seeds, *, azimuth_deg: float = 90.0):
        """Collimated beams, one per (field, seed), traced in one launch: each a shifted
        Fibonacci lattice of <= ``n_rays`` points (:func:`fibonacci_lattice`, the shift from
        ``seed``) on the launch disk, direction (cos az sin th,
        sin az sin th, cos th) (az = 90 deg: the y-z plane, the sequential tracer's; its
        image at +y).

        Parameters
        ----------
        fields_deg : sequence of float
            Field angles theta, deg.
        n_rays : int
            Lattice points per beam at most.
        seeds : sequence of int
            One beam per seed and field (the lattice's shift).
        azimuth_deg : float
            The beams' azimuth az, deg.

        Returns
        -------
        dict
            {(field, seed): (landing (x, y) mm (M, 2) of the rays that reach the detector,
            their power weights (M,), the disk's area per ray x cos(theta) in mm^2)}; the
            sum of weights x that area is the lens's collecting area at that field.
        """
        keys = [(float(f), int(sd)) for f in fields_deg for sd in seeds]
        d_all, u_all = [], []
        for f, sd in keys:
            th, az = math.radians(f), math.radians(azimuth_deg)
            d_all.append(np.tile([math.cos(az) * math.sin(th), math.sin(az) * math.sin(th),
                                  math.cos(th)], (n_rays, 1)))
            u = fibonacci_lattice(n_rays, sd)
            d_all[-1] = d_all[-1][:len(u)]
            u_all.append(u)
        d = np.concatenate(d_all)
        x, y, ok, w = self.trace(self.launch_rays(d, np.concatenate(u_all)), d)
        out = {}
        m_rays = len(u_all[0])
        for k, (f, sd) in enumerate(keys):
            sl = slice(k * m_rays, (k + 1) * m_rays)
            m = ok[sl]
            cell = math.pi * self.launch.radius_mm ** 2 / m_rays * math.cos(math.radians(f))
            out[(f, sd)] = (np.column_stack([x[sl][m], y[sl][m]]).astype(float),
                            w[sl][m].astype(float), cell)
        return out


# --------------------------------------------------------------------------- the renderer

def _detector_distance_mm(scene) -> float:
    from ..optics._raytrace import best_focus_mm

    lens = scene.sensor.lens
    return best_focus_mm(lens, lens.design_wavelength_nm) + scene.sensor.defocus_um * 1e-3


def _samples(n: int, seed, static: bool) -> np.ndarray:
    """(t, pupil u, pupil v) in [0, 1)^3 for one star, about n of them. Static: the pupil a
    shifted Fibonacci lattice (:func:`fibonacci_lattice`), t = 0.5. Moving: scrambled Sobol
    in 3-D (n a power of two). Measured on two stars of star1000_lens at 10 deg/s about x,
    2^15 rays x 6 replicas: Sobol's centroid MC error 0.007 px; 4 / 16 / 64 time strata of a
    lattice each 0.035 / 0.013 / 0.014 px; a lattice paired with jittered times in random
    order 0.14 px (the pupil footprint that passes the lens moves with the field angle, so
    which times get the passing rays must be stratified jointly)."""
    rng = np.random.default_rng(seed)
    if static:
        uv = fibonacci_lattice(n, rng)
        return np.column_stack([np.full(len(uv), 0.5), uv])
    from scipy.stats import qmc

    return qmc.Sobol(3, scramble=True, seed=rng).random(n)


def _max_field_deg(sensor) -> float:
    """The field the launch disk must serve: 1.15 x the frame's corner (stars beyond it
    cannot reach the frame through a lens of focal length ~ the sensor's)."""
    half_diag = math.hypot(sensor.width_px, sensor.height_px) / 2.0 / sensor.focal_length_px
    return math.degrees(math.atan(1.15 * half_diag))


_scenes: dict = {}


def glass_scene_for(scene, launch_wavelength_nm: float | None = None, *,
                    variant: str | None = None, fresnel: bool = False) -> GlassScene:
    """The :class:`GlassScene` of ``scene``'s lens, detector distance and field (built once
    per process and kept: building takes ~1-4 s), the launch disk sized at
    ``launch_wavelength_nm`` (default: the scene's ``wavelength_nm`` or its lens's design
    wavelength).

    Parameters
    ----------
    scene : Scene
        A scene with ``optics = "lens:<name>"``.
    launch_wavelength_nm : float, optional
        Wavelength the launch disk is sized at, nm.
    variant : str, optional
        Mitsuba variant (:func:`~starbench.sim.mitsuba._variant.choose_variant`).
    fresnel : bool
        Weight rays by their Fresnel transmittance.

    Returns
    -------
    GlassScene
        The (kept) scene.
    """
    s = scene.sensor
    lens = s.lens
    wl = launch_wavelength_nm or s.wavelength_nm or lens.design_wavelength_nm
    det_mm = _detector_distance_mm(scene)
    half = 1.5 * max(s.width_px, s.height_px) / 2.0 * s.pixel_pitch_um * 1e-3
    key = (lens, det_mm, half, float(wl), _max_field_deg(s), variant, bool(fresnel))
    if key not in _scenes:
        launch = launch_plane(lens, float(wl), max_field_deg=_max_field_deg(s))
        _scenes.clear()  # one at a time: each holds its meshes
        _scenes[key] = GlassScene(lens, detector_distance_mm=det_mm, detector_half_mm=half,
                                  launch=launch, variant=variant, fresnel=fresnel)
    return _scenes[key]


def render_lens(scene, stars=None, *, catalog=None, seed: int | None = None,
                variant: str | None = None, rays_per_star: int = RAYS_PER_STAR,
                replicas: int = LENS_REPLICAS, fresnel: bool = False):
    """Render ``scene`` (``optics = "lens:<name>"``) by tracing each star's light through the
    lens in Mitsuba (module notes). Returns a :class:`~starbench.sim.Frame`: ``clean_e``
    (float32 H x W, e-), labels (the analytic renderer's columns: the light centroid's
    positions through ``scene.camera``'s lens distortion, with ``electrons`` the traced light
    on the detector and ``x/y_centroid_px`` the sequential numpy trace's light centre of a
    global-shutter frame, ``sim.optics._raytrace``), and
    ``meta['mitsuba']`` with the per-star MC error of the centroid over ``replicas``.

    Parameters
    ----------
    scene : Scene
        The scene, ``optics = "lens:<name>"``.
    stars : DataFrame, optional
        Catalogue rows; default: ``field_stars``.
    catalog : optional
        The catalogue ``field_stars`` queries.
    seed : int, optional
        Seed of the rays' lattices (None: 0).
    variant : str, optional
        Mitsuba variant (a vectorised one).
    rays_per_star : int
        Rays per star per replica, a power of two >= 64.
    replicas : int
        Independent renders averaged (>= 1).
    fresnel : bool
        Weight rays by their Fresnel transmittance.

    Returns
    -------
    Frame
        The clean frame (e-), labels and metadata.

    Raises
    ------
    ValueError
        ``rays_per_star`` or ``replicas`` out of their rules.
    """
    from ..labels._frame_meta import frame_meta
    from ..labels._labels import LABEL_COLUMNS, peak_pixels
    from ..radiometry._noise_sigma import peak_snr
    from ..renderers._analytic import Frame
    from ..renderers._field import field_stars, star_colours
    from ..renderers._lens_atlas import render_lens as render_atlas
    from ..tracks._exact_tracks import rotate_about, star_directions

    rays_per_star = int(rays_per_star)
    if rays_per_star < 64 or rays_per_star & (rays_per_star - 1):
        msg = f"rays_per_star must be a power of two >= 64, got {rays_per_star!r}"
        raise ValueError(msg)
    if int(replicas) != replicas or replicas < 1:
        msg = f"replicas must be a whole number >= 1, got {replicas!r}"
        raise ValueError(msg)
    s = scene.sensor
    lens = s.lens
    if stars is None:
        stars = field_stars(scene, catalog=catalog)
    stars = stars.reset_index(drop=True)
    seed0 = 0 if seed is None else int(seed)
    t_start = time.perf_counter()

    v0, axis, wmag = star_directions(scene, stars)
    span = s.readout_span_s
    T = s.exposure_s
    # the stars' largest field angle over the read-out (the launch disk must overfill there)
    tt = np.linspace(0.0, span, 17)
    vt = rotate_about(v0[:, None, :], axis, -wmag * tt[None, :])
    cos_min = np.clip(vt[..., 2], -1.0, 1.0)
    max_field = _max_field_deg(s)
    # stars that can reach the frame: ahead of the sensor and within the widened field
    reach = np.any(cos_min > math.cos(math.radians(max_field)), axis=1)
    det_mm = _detector_distance_mm(scene)
    if s.wavelength_nm is not None:
        wls = np.array([float(s.wavelength_nm)])
        frac = np.ones((len(stars), 1))
    else:
        wls, _, fractions = spectral_bands(s)
        bv = star_colours(stars)
        bv = np.full(len(stars), s.default_bv_mag) if bv is None else np.where(
            np.isnan(bv), s.default_bv_mag, bv)
        frac = fractions(bv)
    pitch_mm = s.pixel_pitch_um * 1e-3
    gs = glass_scene_for(scene, float(wls.min()), variant=variant, fresnel=fresnel)
    launch = gs.launch
    electrons = np.asarray(s.electrons_for_mag(stars["v_mag"].to_numpy(), star_colours(stars),
                                               colour=scene.noise.mode != "paper"), float)
    cx, cy = (s.width_px - 1) / 2.0, (s.height_px - 1) / 2.0
    h_px, w_px = s.height_px, s.width_px
    sel = np.flatnonzero(reach)
    n_b = len(wls)
    # a static global-shutter frame: every time sees the same image
    static = wmag == 0 and s.readout == "global"
    # rays per star and band, the bands sharing the rays: a Fibonacci number (static: the
    # pupil lattice) or a power of two (Sobol's balance)
    n_sub = max(64, rays_per_star // n_b)
    n_sub = len(fibonacci_lattice(n_sub, 0)) if static else 1 << int(math.log2(n_sub))
    # e- per ray before the band share: E / T x span x cos(theta) x (disk area / pupil area) / N
    area_ratio = (launch.radius_mm / (s.aperture_mm / 2.0)) ** 2
    image = np.zeros(h_px * w_px)
    on_det = np.zeros(len(stars))  # e- reaching the detector plane (in the frame or not)
    deposited = np.zeros(len(stars))  # e- in the frame
    cen = np.full((int(replicas), len(stars), 2), np.nan)
    per_star = max(1, _CHUNK // n_sub)
    n_rays = 0
    for r in range(int(replicas)):
        sums = np.zeros((len(stars), 3))  # per star: sum w, sum w x, sum w y (in the frame)
        od_r = np.zeros(len(stars))
        for b in range(n_b):
            gs.set_wavelength(wls[b])
            for c0 in range(0, len(sel), per_star):
                ks = sel[c0:c0 + per_star]
                kids = np.random.SeedSequence([seed0, r, b, int(ks[0])]).spawn(len(ks))
                u = np.concatenate([_samples(n_sub, kid, static) for kid in kids])
                star = np.repeat(ks, n_sub)
                t = u[:, 0] * span
                d = rotate_about(v0[star], axis, -wmag * t)
                d /= np.linalg.norm(d, axis=1, keepdims=True)
                ahead = d[:, 2] > 1e-6
                d[~ahead] = [0.0, 0.0, 1.0]
                x, y, ok, fw = gs.trace(gs.launch_rays(d, u[:, 1:]), d)
                n_rays += len(d)
                # e- per ray: E / T x span x cos(theta) x (disk area / pupil area) / N x share
                wgt = (electrons[star] / T * span * d[:, 2] * area_ratio / n_sub
                       * frac[star, b] * fw)
                j = np.floor(cx + x.astype(float) / pitch_mm + 0.5)
                i = np.floor(cy + y.astype(float) / pitch_mm + 0.5)
                # the row's shutter window (rolling): row i integrates over [t_i, t_i + T]
                # (rows beyond the frame by the same rule, for the star's electrons)
                t_row = s.row_time_rate_s_px * (i - s.first_row)
                keep = ok & ahead & (t >= t_row) & (t < t_row + T)
                od_r += np.bincount(star[keep], wgt[keep], len(stars))
                inf = keep & (j >= 0) & (j < w_px) & (i >= 0) & (i < h_px)
                image += np.bincount((i[inf] * w_px + j[inf]).astype(np.int64), wgt[inf],
                                     h_px * w_px) / replicas
                sums += np.stack([np.bincount(star[inf], wgt[inf], len(stars)),
                                  np.bincount(star[inf], wgt[inf] * j[inf], len(stars)),
                                  np.bincount(star[inf], wgt[inf] * i[inf], len(stars))],
                                 axis=1)
        deposited += sums[:, 0] / replicas
        on_det += od_r / replicas
        with np.errstate(invalid="ignore", divide="ignore"):
            c = sums[:, 1:] / sums[:, :1]
        # a star's replica centroid counts once at least half its light is in the frame
        half_in = sums[:, 0] > 0.5 * np.maximum(od_r, 1e-300)
        cen[r] = np.where(half_in[:, None], c, np.nan)
    render_s = time.perf_counter() - t_start
    img = image.reshape(h_px, w_px)

    # labels: the analytic lens renderer's columns (positions: the light centroid through
    # scene.camera's traced-lens distortion, sim/optics/_lens_camera.py); the traced light in e-
    n = len(stars)
    base = render_atlas(scene, stars).labels
    full = _label_frame(base, stars, LABEL_COLUMNS)
    full["electrons"] = on_det
    if s.readout == "global":
        lx, ly = traced_centroids(lens, v0[sel], axis, wmag, T, wls, frac[sel], det_mm,
                                  (cx, cy), pitch_mm)
        full.loc[sel, "x_centroid_px"] = lx
        full.loc[sel, "y_centroid_px"] = ly
    with np.errstate(invalid="ignore", divide="ignore"):
        full["in_frame_fraction"] = np.where(on_det > 0, deposited / on_det, 0.0)
    xs = full[["x_start_px", "x_mid_px", "x_end_px"]].to_numpy(float).ravel()
    ys = full[["y_start_px", "y_mid_px", "y_end_px"]].to_numpy(float).ravel()
    peak = peak_pixels(img, xs, ys, np.repeat(np.arange(n), 3), n)
    full["peak_e"] = peak
    full["peak_snr"] = peak_snr(scene, peak)
    for col in LABEL_COLUMNS[1:]:
        full[col] = full[col].astype(float)
    keep = full["in_frame_fraction"].to_numpy() > 0
    labels = full.loc[keep].reset_index(drop=True)

    meta = frame_meta(scene, seed=seed, renderer="mitsuba")
    meta["mitsuba"] = {
        "variant": gs.variant, "integrator": "light tracing through the lens (_glass)",
        "sensor": f"lens:{lens.name}", "wavelengths_nm": [float(w) for w in wls],
        "rays_per_star": rays_per_star, "replicas": int(replicas), "rays": int(n_rays),
        "detector_distance_mm": det_mm, "fresnel": bool(fresnel), "rings": RINGS,
        "mc_error_px": mc_error(cen) if replicas >= 2 else None,
        "render_s": round(render_s, 4),
    }
    log.info("mitsuba lens render: %d stars, %d rays, %.1f s", len(sel), n_rays, render_s)
    return Frame(img.astype(np.float32), labels, meta)


def mc_error(centroids: np.ndarray) -> dict:
    """Monte Carlo error of the averaged frame's per-star centroids (px) from ``centroids``
    (replicas, stars, 2; NaN: less than half the star in the frame): the standard error of
    the mean over the replicas, max and rms over the stars (``_render``'s definition).

    Parameters
    ----------
    centroids : ndarray, shape (replicas, stars, 2)
        Each replica's per-star centroids, px.

    Returns
    -------
    dict
        ``max`` and ``rms`` of the standard error, px (None when no star counts), and
        ``stars``, the stars counted.
    """
    ok = np.all(np.isfinite(centroids), axis=(0, 2))
    if not ok.any():
        return {"max": None, "rms": None, "stars": 0}
    c = centroids[:, ok, :]
    se = np.sqrt(c.var(axis=0, ddof=1).sum(axis=1) / c.shape[0])
    return {"max": float(se.max()), "rms": float(np.sqrt((se ** 2).mean())),
            "stars": int(ok.sum())}


def _label_frame(base, stars, columns):
    """The analytic labels spread over all of ``stars`` (NaN where it had no row)."""
    import pandas as pd

    n = len(stars)
    full = pd.DataFrame(np.nan, index=range(n), columns=columns)
    full = full.astype({"tyc_id": object})
    # the analytic renderer keeps the stars in order, dropping those with nothing in the frame
    pos: dict = {}
    for i, key in enumerate(zip(stars["tyc_id"], stars["ra_deg"], stars["dec_deg"],
                                strict=True)):
        pos.setdefault(key, []).append(i)
    rows = [pos[key].pop(0) for key in zip(base["tyc_id"], base["ra_deg"], base["dec_deg"],
                                            strict=True)]
    full.loc[np.asarray(rows, dtype=np.int64), columns] = base[columns].to_numpy()
    full["tyc_id"] = stars["tyc_id"].to_numpy()
    for col in ("ra_deg", "dec_deg", "v_mag"):
        full[col] = stars[col].to_numpy(dtype=float)
    return full


def traced_centroids(lens, v0, axis, wmag, exposure_s, wavelengths_nm, fractions,
                     detector_distance_mm, centre_px, pitch_mm, *, rays_across: int = 101,
                     times: int = 5, sub_steps: int = 64):
    """The stars' pixel-sampled light centres (px) by the sequential numpy trace
    (``sim.optics._raytrace.spot_rays``), the label's rule for the other renderers (the centroid of
    the
    noiseless pixel image, pixel centres at integers). Per star and band the spot at
    ``times`` midpoints of [0, T] (one when static), turned to the star's azimuth; the track
    of its centroid a quadratic through them; at ``sub_steps`` instants per time sample the
    nearest spot moved onto the track is binned into pixels; the bins' centroid, weighted by
    the band's share and the light that passes the lens.

    Parameters
    ----------
    lens : Lens
        The prescription.
    v0 : ndarray, shape (n, 3)
        The stars' unit sensor-frame directions at exposure start.
    axis : ndarray, shape (3,)
        The unit rotation axis.
    wmag : float
        The rotation rate, rad/s (0: static).
    exposure_s : float
        Exposure T, s.
    wavelengths_nm : sequence of float, shape (B,)
        The bands' wavelengths, nm.
    fractions : ndarray, shape (n, B)
        Each star's share per band.
    detector_distance_mm : float
        Last vertex to the detector, mm.
    centre_px : (float, float)
        The principal point (cx, cy), px.
    pitch_mm : float
        Pixel pitch, mm.
    rays_across : int
        Lattice rays across the pupil (``spot_rays``).
    times : int
        Spots traced along a moving star's exposure.
    sub_steps : int
        Instants binned per time sample.

    Returns
    -------
    x, y : ndarray, shape (n,)
        The light centres, px (NaN where none).
    """
    from ..optics._raytrace import spot_rays
    from ..tracks._exact_tracks import rotate_about

    n_t = 1 if wmag == 0 else int(times)
    tt = (np.arange(n_t) + 0.5) / n_t * exposure_s
    m_sub = 1 if n_t == 1 else int(sub_steps)
    tau = (np.arange(n_t * m_sub) + 0.5) / (n_t * m_sub) * exposure_s
    out = np.full((len(v0), 2), np.nan)
    for k in range(len(v0)):
        acc = np.zeros(3)
        for b, wl in enumerate(wavelengths_nm):
            if fractions[k, b] <= 0:
                continue
            spots = []
            for t in tt:
                d = rotate_about(v0[k], axis, -wmag * t)
                d = d / np.linalg.norm(d)
                th = math.degrees(math.acos(min(1.0, d[2])))
                a = math.atan2(d[1], d[0]) - math.pi / 2.0  # the tracer's image lies at +y
                xy, cell = spot_rays(lens, th, float(wl),
                                     detector_distance_mm=detector_distance_mm,
                                     rays_across=rays_across)
                px = np.column_stack([
                    centre_px[0] + (math.cos(a) * xy[:, 0] - math.sin(a) * xy[:, 1]) / pitch_mm,
                    centre_px[1] + (math.sin(a) * xy[:, 0] + math.cos(a) * xy[:, 1]) / pitch_mm])
                spots.append((px, len(xy) * cell))
            if any(len(p) == 0 for p, _ in spots):
                spots = [(p, w) for p, w in spots if len(p)]
                if not spots:
                    continue
                m_sub, tau_b, tt_b = 1, tt[:len(spots)], tt[:len(spots)]
            else:
                tau_b, tt_b = tau, tt
            cen = np.array([p.mean(axis=0) for p, _ in spots])
            flux = np.array([w for _, w in spots])
            if len(spots) > 2:
                track = np.stack([np.polyval(np.polyfit(tt_b, cen[:, i], 2), tau_b)
                                  for i in range(2)], axis=1)
                fl = np.polyval(np.polyfit(tt_b, flux, 2), tau_b)
            else:
                track = np.repeat(cen, len(tau_b) // len(cen), axis=0)
                fl = np.repeat(flux, len(tau_b) // len(cen))
            for m, c in enumerate(track):
                p, _ = spots[min(m // max(m_sub, 1), len(spots) - 1)]
                q = np.floor(p - p.mean(axis=0) + c + 0.5).mean(axis=0)
                w = fractions[k, b] * fl[m]
                acc += w * np.array([1.0, q[0], q[1]])
        if acc[0] > 0:
            out[k] = acc[1:] / acc[0]
    return out[:, 0], out[:, 1]

"""Sequential ray trace of a lens prescription (:class:`starbench.scenes.Lens`) in numpy.

Pure array functions: exact ray-sphere intersections, vector Snell refraction, the Sellmeier
index per wavelength, vignetting by every surface's semi-diameter (the stop's included). The
object is at infinity: a star is a collimated beam of direction (0, sin θ, cos θ) for a field
angle θ in the y-z plane (the lens is rotationally symmetric); its image lies at +y.

Coordinates: z along the axis toward the image, the first surface's vertex at z = 0, mm.

Definitions (what :func:`lens_summary` reports):

- EFL and BFD: paraxial (y-nu matrices), BFD from the last surface's vertex to the paraxial
  focus; the entrance pupil is the paraxial image of the stop in object space.
- Best focus: the detector distance from the last vertex that minimises the on-axis RMS spot
  radius of the real beam (closed form: the spread about the centroid is quadratic in z).
- Chief ray: the real ray of the field's direction through the centre of the stop (aimed by
  Newton's method to 1e-12 mm); its image height is its y on the detector.
- Spot: the beam is a square lattice of rays in a plane z = const in front of the lens,
  overfilling the entrance pupil; every ray carries the same power (the plane wave's flux
  through one lattice cell, E cos θ h²). Centroid and RMS radius (about the centroid) of the
  rays that pass every aperture, on the detector plane.
- Relative illumination: the power of a star at θ that reaches the detector over the on-axis
  star's, RI(θ) = cos θ · A(θ) / A(0), with A the area (in the axial-normal plane) of the
  collimated beam that passes every aperture: cos θ is the foreshortening of that area seen
  by the oblique plane wave (a star's flux through the lens, not the cos⁴ of an extended
  source's image irradiance), A(θ)/A(0) the vignetting.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["FieldTrace", "LensSummary", "Paraxial", "beam_launch", "best_focus_mm",
           "chief_ray_launch", "lens_summary", "paraxial", "spot_on_plane",
           "spot_rays", "trace_rays"]

#: Newton's tolerance on the chief ray's height at the stop, mm
CHIEF_RAY_TOL_MM = 1e-12
#: lattice rays across the entrance pupil's diameter in :func:`lens_summary`
DEFAULT_RAYS_ACROSS = 401
#: the lattice covers this multiple of the paraxial entrance pupil's radius (doubled until no
#: ray near its rim passes)
_OVERFILL = 1.25


@dataclass(frozen=True)
class Paraxial:
    """First-order properties of a lens at one wavelength.

    Attributes
    ----------
    efl_mm : float
        Effective focal length, mm.
    bfd_mm : float
        Back focal distance, last vertex to the paraxial focus, mm.
    entrance_pupil_z_mm : float
        Entrance-pupil position from the first vertex, mm.
    entrance_pupil_radius_mm : float
        Entrance-pupil radius, mm.
    """

    efl_mm: float
    bfd_mm: float  # last vertex to the paraxial focus
    entrance_pupil_z_mm: float  # from the first vertex
    entrance_pupil_radius_mm: float


@dataclass(frozen=True)
class FieldTrace:
    """One field angle's real-ray results on the detector plane (the image at y > 0).

    Attributes
    ----------
    field_deg : float
        Field angle, degrees.
    chief_ray_y_mm : float
        Image height of the chief ray, mm.
    centroid_x_mm, centroid_y_mm : float
        Centroid of the passing rays, mm.
    rms_radius_mm : float
        RMS spot radius about the centroid, mm.
    relative_illumination : float
        Power reaching the detector relative to the on-axis star's (module notes).
    rays_passed : int
        Lattice rays that passed every aperture.
    """

    field_deg: float
    chief_ray_y_mm: float
    centroid_x_mm: float
    centroid_y_mm: float
    rms_radius_mm: float
    relative_illumination: float
    rays_passed: int


@dataclass(frozen=True)
class LensSummary:
    """What :func:`lens_summary` measured.

    Attributes
    ----------
    wavelength_nm : float
        The wavelength traced, nm.
    efl_mm, bfd_mm : float
        Paraxial effective focal length and back focal distance, mm.
    best_focus_mm : float
        Detector distance from the last vertex minimising the on-axis RMS spot, mm.
    detector_distance_mm : float
        Best focus + defocus, mm.
    entrance_pupil_diameter_mm, entrance_pupil_z_mm : float
        Entrance pupil's diameter and position from the first vertex, mm.
    f_number : float
        EFL / entrance-pupil diameter.
    fields : tuple of FieldTrace
        Per field angle (the axis first).
    """

    wavelength_nm: float
    efl_mm: float
    bfd_mm: float
    best_focus_mm: float
    detector_distance_mm: float
    entrance_pupil_diameter_mm: float
    entrance_pupil_z_mm: float
    f_number: float
    fields: tuple[FieldTrace, ...]

    def to_dict(self) -> dict:
        """The summary as plain dicts and floats (for ``--json``).

        Returns
        -------
        dict
        """
        d = {k: getattr(self, k) for k in self.__dataclass_fields__ if k != "fields"}
        d["fields"] = [{k: getattr(f, k) for k in f.__dataclass_fields__} for f in self.fields]
        return d


def _arrays(lens, wavelength_nm):
    curv = np.array([s.curvature_per_mm for s in lens.surfaces])
    sd = np.array([s.semi_diameter_mm for s in lens.surfaces])
    return curv, lens.vertex_z_mm(), sd, lens.indices(wavelength_nm)


def paraxial(lens, wavelength_nm: float) -> Paraxial:
    """EFL, BFD and the entrance pupil from the paraxial (y, n·u) transfer matrices.

    Parameters
    ----------
    lens : starbench.scenes.Lens
        The prescription.
    wavelength_nm : float
        Wavelength, nm (the Sellmeier index of each glass).

    Returns
    -------
    Paraxial

    Raises
    ------
    ValueError
        The system has no power (C = 0).

    Notes
    -----
    Refraction at curvature c from index n to n': [[1, 0], [-(n' - n) c, 1]]; transfer by t
    in index n: [[1, t / n], [0, 1]] (Welford, *Aberrations of Optical Systems*, ch. 2). With
    the system matrix [[A, B], [C, D]] from the first vertex to the last, in air on both sides,
    EFL = -1/C, BFD = -A/C; the stop seen from object space: the chief ray (y_stop = 0) and
    marginal ray (u = 0) put the pupil at z = B_s/A_s with radius r_stop/A_s, where
    [[A_s, B_s], ...] maps the first vertex to the stop.
    """
    curv, zv, sd, n = _arrays(lens, wavelength_nm)
    m = np.eye(2)
    stop = lens.stop_index
    m_stop = None
    for i, c in enumerate(curv):
        if i > 0:
            t = zv[i] - zv[i - 1]
            m = np.array([[1.0, t / n[i]], [0.0, 1.0]]) @ m
        if i == stop:
            m_stop = m.copy()
        m = np.array([[1.0, 0.0], [-(n[i + 1] - n[i]) * c, 1.0]]) @ m
    a, c_ = m[0, 0], m[1, 0]
    if c_ == 0:
        msg = f"lens {lens.name!r} is afocal at {wavelength_nm} nm (no focal length)"
        raise ValueError(msg)
    a_s, b_s = m_stop[0, 0], m_stop[0, 1]
    return Paraxial(efl_mm=float(-1.0 / c_), bfd_mm=float(-a / c_),
                    entrance_pupil_z_mm=float(b_s / a_s),
                    entrance_pupil_radius_mm=float(sd[stop] / abs(a_s)))


def trace_rays(curvature, vertex_z, semi_diameter, index, origins, directions, *,
               upto: int | None = None, clip: bool = True):
    """Trace rays through the surfaces ``0..upto`` (default: all).

    Parameters
    ----------
    curvature, vertex_z, semi_diameter : (S,) arrays, 1/mm and mm
    index : (S + 1,) array, the medium before the first surface and after each one
    origins, directions : (N, 3) arrays, mm and unit vectors (directions with z > 0)
    upto : int, optional
        Last surface to trace (its refraction included).
    clip : bool
        Vignette at each semi-diameter (False: only rays that miss a sphere or totally
        reflect are lost; the chief-ray aiming uses it).

    Returns
    -------
    points, directions : (N, 3) arrays at the last traced surface, after refraction
    alive : (N,) bool, the rays that passed

    Notes
    -----
    Intersection (Welford 1986, §4.3): from the point P₀ where the ray crosses the vertex
    plane, t = F / (G + √(G² − c F)) with F = c (x₀² + y₀²), G = D_z − c (D_x x₀ + D_y y₀),
    exact for a sphere and stable as c → 0. Refraction: with the unit normal N = (−c x, −c y,
    1 − c z) and μ = n/n', D' = μ D + (√(1 − μ² (1 − (D·N)²)) − μ D·N) N.
    """
    p = np.array(origins, dtype=float, copy=True)
    d = np.array(directions, dtype=float, copy=True)
    alive = np.ones(len(p), dtype=bool)
    last = len(curvature) - 1 if upto is None else int(upto)
    for i in range(last + 1):
        c = curvature[i]
        # to the vertex plane, then to the sphere
        t0 = (vertex_z[i] - p[:, 2]) / d[:, 2]
        x0 = p[:, 0] + t0 * d[:, 0]
        y0 = p[:, 1] + t0 * d[:, 1]
        f = c * (x0 * x0 + y0 * y0)
        g = d[:, 2] - c * (d[:, 0] * x0 + d[:, 1] * y0)
        disc = g * g - c * f
        hit = disc >= 0
        with np.errstate(invalid="ignore", divide="ignore"):
            t1 = f / (g + np.sqrt(np.where(hit, disc, 0.0)))
        t1 = np.where(hit, t1, 0.0)
        x = x0 + t1 * d[:, 0]
        y = y0 + t1 * d[:, 1]
        z = t1 * d[:, 2]  # relative to the vertex
        alive &= hit & (np.abs(c) * np.sqrt(x * x + y * y) < 1.0 + 1e-15)
        if clip:
            alive &= x * x + y * y <= semi_diameter[i] ** 2
        nx, ny, nz = -c * x, -c * y, 1.0 - c * z
        mu = index[i] / index[i + 1]
        cos_i = d[:, 0] * nx + d[:, 1] * ny + d[:, 2] * nz
        k = 1.0 - mu * mu * (1.0 - cos_i * cos_i)
        alive &= k >= 0
        g2 = np.sqrt(np.where(k >= 0, k, 0.0)) - mu * cos_i
        d = np.stack([mu * d[:, 0] + g2 * nx, mu * d[:, 1] + g2 * ny, mu * d[:, 2] + g2 * nz],
                     axis=1)
        p = np.stack([x, y, z + vertex_z[i]], axis=1)
    return p, d, alive


def _direction(field_deg: float, n: int = 1) -> np.ndarray:
    th = math.radians(field_deg)
    return np.tile([0.0, math.sin(th), math.cos(th)], (n, 1))


def _launch_z(lens) -> float:
    s0 = lens.surfaces[0]
    return -1.0 - max(0.0, -float(s0.sag_mm(s0.semi_diameter_mm)))


def chief_ray_launch(lens, field_deg: float, wavelength_nm: float) -> np.ndarray:
    """Launch-plane origin of the real ray at ``field_deg`` through the stop's centre.

    Found by Newton's method on the ray's height at the stop (to 1e-12 mm), starting from the
    paraxial pupil's guess.

    Parameters
    ----------
    lens : starbench.scenes.Lens
        The prescription.
    field_deg : float
        Field angle in the y-z plane, degrees.
    wavelength_nm : float
        Wavelength, nm.

    Returns
    -------
    numpy.ndarray, shape (3,)
        The origin, mm.

    Raises
    ------
    ValueError
        The chief ray does not reach the stop, or Newton's method does not converge.
    """
    arr = _arrays(lens, wavelength_nm)
    px = paraxial(lens, wavelength_nm)
    z0 = _launch_z(lens)
    d = _direction(field_deg)
    y = (z0 - px.entrance_pupil_z_mm) * math.tan(math.radians(field_deg))
    stop = lens.stop_index

    def height(y_):
        pt, _, ok = trace_rays(*arr, np.array([[0.0, y_, z0]]), d, upto=stop, clip=False)
        if not ok[0]:
            msg = (f"lens {lens.name!r}: the chief ray at {field_deg} deg does not reach the "
                   f"stop (surface {stop}) at {wavelength_nm} nm")
            raise ValueError(msg)
        return pt[0, 1]

    step = 1e-4 * max(px.entrance_pupil_radius_mm, 1e-3)
    for _ in range(50):
        h = height(y)
        if abs(h) < CHIEF_RAY_TOL_MM:
            break
        slope = (height(y + step) - h) / step
        y -= h / slope
    else:
        msg = f"lens {lens.name!r}: chief-ray aiming at {field_deg} deg did not converge"
        raise ValueError(msg)
    return np.array([0.0, y, z0])


def beam_launch(lens, field_deg: float, wavelength_nm: float, *,
                rays_across: int = DEFAULT_RAYS_ACROSS, overfill: float = _OVERFILL):
    """A star's collimated beam as a square lattice of rays on the launch plane.

    ``rays_across`` rays per entrance-pupil diameter, over a disk of ``overfill`` pupil radii
    centred on the paraxial chief ray; every ray carries the same power.

    Parameters
    ----------
    lens : starbench.scenes.Lens
        The prescription.
    field_deg : float
        Field angle, degrees.
    wavelength_nm : float
        Wavelength, nm.
    rays_across : int
        Lattice rays across the entrance-pupil diameter.
    overfill : float
        Lattice disk radius in entrance-pupil radii.

    Returns
    -------
    origins : numpy.ndarray, shape (N, 3)
        Ray origins, mm.
    directions : numpy.ndarray, shape (N, 3)
        Unit directions.
    cell_mm2 : float
        The launch-plane area each ray stands for, mm^2.
    rim : numpy.ndarray of bool, shape (N,)
        The lattice's outer ring (a ray passing there means the lattice is too small).
    """
    px = paraxial(lens, wavelength_nm)
    z0 = _launch_z(lens)
    r_ep = px.entrance_pupil_radius_mm
    h = 2.0 * r_ep / rays_across
    yc = (z0 - px.entrance_pupil_z_mm) * math.tan(math.radians(field_deg))
    m = int(math.ceil(overfill * r_ep / h))
    u = (np.arange(-m, m) + 0.5) * h
    gx, gy = np.meshgrid(u, u, indexing="xy")
    rr = np.hypot(gx, gy)
    inside = rr <= overfill * r_ep
    rim = rr[inside] > overfill * r_ep - 2.0 * h
    o = np.stack([gx[inside], gy[inside] + yc, np.full(inside.sum(), z0)], axis=1)
    return o, _direction(field_deg, len(o)), h * h, rim


def spot_on_plane(points, directions, z_mm: float):
    """Where rays cross the plane z = ``z_mm``.

    Parameters
    ----------
    points : numpy.ndarray, shape (N, 3)
        Points on the rays, mm.
    directions : numpy.ndarray, shape (N, 3)
        Ray directions (z component non-zero).
    z_mm : float
        The plane, mm.

    Returns
    -------
    numpy.ndarray, shape (N, 2)
        (x, y), mm.
    """
    t = (z_mm - points[:, 2]) / directions[:, 2]
    return points[:, :2] + t[:, None] * directions[:, :2]


def _passing_beam(lens, field_deg, wavelength_nm, rays_across):
    arr = _arrays(lens, wavelength_nm)
    overfill = _OVERFILL
    for _ in range(6):
        o, d, cell, rim = beam_launch(lens, field_deg, wavelength_nm, rays_across=rays_across,
                                      overfill=overfill)
        p, dd, ok = trace_rays(*arr, o, d)
        if not np.any(ok & rim):
            return p[ok], dd[ok], cell
        overfill *= 2.0
    msg = f"lens {lens.name!r}: the beam at {field_deg} deg is not bounded by its apertures"
    raise ValueError(msg)


def spot_rays(lens, field_deg: float, wavelength_nm: float, *, detector_distance_mm: float,
              rays_across: int = DEFAULT_RAYS_ACROSS):
    """Where a star's beam at ``field_deg`` lands on a detector ``detector_distance_mm`` behind the
    last vertex: the building block of a PSF atlas.

    A star of irradiance E normal to its direction puts E times the returned area on the detector
    per ray; the sum over rays is the lens's effective collecting area. An atlas turns (x, y) by
    the star's azimuth about the axis.

    Parameters
    ----------
    lens : starbench.scenes.Lens
        The prescription.
    field_deg : float
        Field angle, degrees.
    wavelength_nm : float
        Wavelength, nm.
    detector_distance_mm : float
        Detector distance behind the last vertex, mm.
    rays_across : int
        Lattice rays across the entrance-pupil diameter.

    Returns
    -------
    xy_mm : numpy.ndarray, shape (N, 2)
        Landing points of the passing rays, mm.
    area_mm2 : float
        Collecting area each ray stands for, cos θ · h², mm^2.
    """
    p, d, cell = _passing_beam(lens, field_deg, wavelength_nm, rays_across)
    z_det = float(lens.vertex_z_mm()[-1]) + float(detector_distance_mm)
    return spot_on_plane(p, d, z_det), math.cos(math.radians(field_deg)) * cell


def best_focus_mm(lens, wavelength_nm: float, *, fields_deg=(0.0,),
                  rays_across: int = DEFAULT_RAYS_ACROSS) -> float:
    """Detector distance from the last vertex minimising the mean square spot radius over
    ``fields_deg``.

    Parameters
    ----------
    lens : starbench.scenes.Lens
        The prescription.
    wavelength_nm : float
        Wavelength, nm.
    fields_deg : sequence of float
        Field angles averaged over, degrees (default: on axis).
    rays_across : int
        Lattice rays across the entrance-pupil diameter.

    Returns
    -------
    float
        Distance, mm.

    Notes
    -----
    On a plane z each ray is at a + b z (a = p − p_z D/D_z, b = D/D_z per component), so the
    spread about the centroid, Σ Var(a) + 2 z Cov(a, b) + z² Var(b), is least at
    z* = −Σ Cov(a, b) / Σ Var(b).
    """
    num = den = 0.0
    for f in fields_deg:
        p, d, _ = _passing_beam(lens, f, wavelength_nm, rays_across)
        b = d[:, :2] / d[:, 2:3]
        a = p[:, :2] - p[:, 2:3] * b
        a -= a.mean(axis=0)
        b -= b.mean(axis=0)
        num += float(np.sum(a * b)) / len(a)
        den += float(np.sum(b * b)) / len(a)
    z_last = float(lens.vertex_z_mm()[-1])
    return -num / den - z_last


def lens_summary(lens, *, wavelength_nm: float | None = None,
                 fields_deg=(0.0, 4.0, 8.0, 11.3), defocus_mm: float = 0.0,
                 rays_across: int = DEFAULT_RAYS_ACROSS) -> LensSummary:
    """Trace ``lens`` at one wavelength: first-order data, best focus, and per field the chief ray,
    the spot and the relative illumination (the module notes state each definition).

    Parameters
    ----------
    lens : starbench.scenes.Lens
        The prescription.
    wavelength_nm : float, optional
        Wavelength, nm; None: the lens's design wavelength.
    fields_deg : sequence of float
        Field angles traced besides the axis, degrees.
    defocus_mm : float
        Detector distance behind best focus, mm.
    rays_across : int
        Lattice rays across the entrance-pupil diameter.

    Returns
    -------
    LensSummary
    """
    wl = lens.design_wavelength_nm if wavelength_nm is None else float(wavelength_nm)
    px = paraxial(lens, wl)
    arr = _arrays(lens, wl)
    best = best_focus_mm(lens, wl, rays_across=rays_across)
    det = best + float(defocus_mm)
    z_det = float(lens.vertex_z_mm()[-1]) + det
    cell = beam_launch(lens, 0.0, wl, rays_across=rays_across)[2]
    area0 = None
    out = []
    for f in (0.0, *[float(x) for x in fields_deg]):
        o = chief_ray_launch(lens, f, wl)
        pc, dc, _ = trace_rays(*arr, o[None, :], _direction(f), clip=False)
        chief = spot_on_plane(pc, dc, z_det)[0]
        xy, _ = spot_rays(lens, f, wl, detector_distance_mm=det, rays_across=rays_across)
        cen = xy.mean(axis=0)
        rms = float(np.sqrt(np.mean(np.sum((xy - cen) ** 2, axis=1))))
        area = len(xy) * cell
        if area0 is None:
            area0 = area
        ri = math.cos(math.radians(f)) * area / area0
        out.append(FieldTrace(field_deg=f, chief_ray_y_mm=float(chief[1]),
                              centroid_x_mm=float(cen[0]), centroid_y_mm=float(cen[1]),
                              rms_radius_mm=rms, relative_illumination=float(ri),
                              rays_passed=len(xy)))
    return LensSummary(wavelength_nm=wl, efl_mm=px.efl_mm, bfd_mm=px.bfd_mm, best_focus_mm=best,
                       detector_distance_mm=det,
                       entrance_pupil_diameter_mm=2.0 * px.entrance_pupil_radius_mm,
                       entrance_pupil_z_mm=px.entrance_pupil_z_mm,
                       f_number=px.efl_mm / (2.0 * px.entrance_pupil_radius_mm),
                       fields=tuple(out[1:]))


"""A field- and wavelength-dependent PSF atlas of a traced lens, and the analytic renderer's
path through it (``optics = "lens:<name>"``).

The atlas is built from :func:`starbench.sim.spot_rays` (the sequential trace of
``sim/optics/_raytrace.py``) on a detector ``detector_distance_mm`` behind the last vertex (best
focus at
the lens's design wavelength + ``defocus_um``, as ``starbench scene info`` prints it):

- **Grid.** Nodes at pinhole radii rho_i = i * spacing px from the principal point, 0 to past
  the frame's corner (field angle theta_i = atan(rho_i / f_px)); the prescription is
  rotationally symmetric, so one radial line serves the whole field: the PSF at radius rho is
  turned to the star's azimuth (its radial axis along the star's direction from the principal
  point; it is mirror-symmetric about that axis).
- **Each node, each band**: the passing rays' landing points (equal power per ray), in px,
  binned into square cells of ``cell_px`` that keep their mass and the mean position of their
  rays (so the binned PSF has the rays' centroid exactly and their second moment to within
  the cell's), **centred on the PSF's centroid**; the node stores the centroid's radial
  position minus rho (the *offset*: distortion and lateral colour, out of the trace, not
  Brown-Conrady) and the collecting area, the sum of spot_rays' cos(theta) h^2 per ray (mm^2).
- **Bands.** ``sensor.wavelength_nm`` set: that wavelength alone. Otherwise the sensor's
  response QE(lambda) x transmission(lambda) on 1 nm, cut into :data:`N_BANDS` bands holding
  equal shares of an A0V star's electrons (blackbody at T(B-V = 0), scenes/_colour.py), each
  traced at its A0V-weighted mean wavelength; a star of colour B-V weights band b by
  w_b = int_b N(lambda, T) QE tau / int N(lambda, T) QE tau (the renderer's colour model).
- **Between nodes** (along rho): the PSF is the linear blend of the two nodes' centroid-centred
  PSFs (its second moment is then the linear interpolation of theirs; in the first interval
  the blend is linear in rho^2, as the spot's second moment is near the axis), its offset and
  area cubic (4-point Lagrange) through the nodes, per band, then combined with the star's band
  weights and areas.

Rendering: each star's exact pinhole track (``track_samples``, as the Gaussian path) at steps
of at most :data:`TIME_STEP_PX`; at each sample the star's light centre is the pinhole point
moved radially by its offset, its flux the star's electrons (``Sensor.electrons_for_mag``, which
assumes the paraxial pupil pi (D/2)^2) times A(rho) / (pi (D/2)^2), i.e. the traced collecting
area (on axis 3.8 % more than the 40 mm pupil of star1000_lens) including the vignetting and
the cos(theta) of the oblique beam: the relative illumination of ``sim/optics/_raytrace.py``. Each
cell
is laid on the pixels as a rectangle integrated over their areas (exact overlaps):
:data:`CELL_PX` cells (and time steps) for stars whose track is shorter than
:data:`FINE_TRAIL_PX`, so that a static star is the rays' own pixel image with its
sub-pixel-phase bias; longer trails (1 px time steps) lay strips of those cells
(:func:`trail_strips`: the PSF turned to the star's azimuth in 1 deg buckets, merged 1 px
along the track's main pixel axis, a cloud-in-cell tent there where the motion averages the
phase, and CELL_PX across it, where the phase and its bias stay), their samples each laying
one node's PSF, the blend between nodes dithered along the track (:func:`dithered`; the
centroid and flux of every sample stay exact). ``fine=False``: 1 px cells (cloud in cell,
which keeps each cell's centroid and drops that bias) for every star, 6-8x faster on trails.

The collecting area of each node is :func:`collecting_area_mm2`, the passing footprint's
boundary found by bisection (a lattice's count of passing rays is +-4e-4 noisy from node to
node, which moved a 128 px trail's centroid by up to 0.008 px along it).

Rolling read-out: as render_analytic, each star is sampled over the span when some row its
PSF reaches is open, and each row's share is gated by that row's window (``row_gate``).

Labels: start, mid and end are the traced light centres at t = 0, T/2 and T (rolling: at the
star's own window's start, middle and end, as render_analytic): the camera's projection
(``scene.camera`` carries the lens's light-centroid distortion, sim/optics/_lens_camera.py) plus the
star's lateral colour against the camera's reference colour (0 at one wavelength);
``x/y_centroid_px`` is the centroid of the star's noiseless pixel image (all its samples'
deposits, inside the frame or not), so it equals the rendered centroid; ``electrons`` is what
the lens delivers (the time average of the area factor along the track; rolling: over the
star's window).

The atlas is cached on disk (``sim/_diskcache.py``) keyed by the prescription, the detector
distance, the pitch and focal length, the grid, the wavelengths, the rays and the code.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from dataclasses import dataclass
from functools import cached_property, lru_cache

import numba
import numpy as np

from .._diskcache import cached_arrays
from .._kernels import row_gate
from ..optics._raytrace import best_focus_mm, chief_ray_launch, paraxial, spot_rays, trace_rays

__all__ = ["LensAtlas", "N_BANDS", "TIME_STEP_PX", "atlas_for", "band_weights", "build_atlas",
           "dithered", "render_lens", "spectral_bands", "trail_strips"]

#: spectral bands of a star's light when the sensor names no single wavelength_nm
N_BANDS = 5
#: node spacing along the pinhole radius, px: halfway between nodes the linear blend's RMS
#: radius is within 0.6 % of a direct trace at 550 nm for the double Gauss at 80 um
#: (1.2 % at 32 px; tests/test_lens_atlas.py)
NODE_SPACING_PX = 16.0
#: the grid reaches this far past the frame's corner (stars just outside still shed light in;
#: field_stars queries that margin for a lens scene)
GRID_MARGIN_PX = 48.0
#: lattice rays across the entrance pupil per node (spot_rays' ``rays_across``): RMS radii
#: within 0.05 % of 401 rays across at 0 and 11.3 deg
RAYS_ACROSS = 201
#: azimuths of the footprint's boundary for a node's collecting area (collecting_area_mm2)
AREA_AZIMUTHS = 720
#: side of the square cells the landing points are binned into, px; each cell is laid on the
#: pixels as a square of that side (exact overlaps). 0.125 px: the pixel image of the rays
#: themselves (each ray in the pixel it lands in), including its sub-pixel-phase bias (the
#: pixel centroid up to 0.031 px from the rays' on axis): on the 14 isolated stars of a
#: 256 px crop of star1000_lens (550 nm) within 0.0039 px of 801 rays across (0.25 px
#: cells: 0.0084 px, the renderer comparison's largest term; 0.0625 px: 0.0030 px; static
#: render 1.8x the 0.25 px cells' time). 1 px (COARSE_CELL_PX,
#: ~10x faster on trails): the cloud-in-cell tent, whose pixel centroid is the rays' centroid
#: exactly, i.e. without that bias (RMS radius up to 3.9 % off the rays' pixel image on axis)
CELL_PX = 0.125
#: the coarse cells, px (see CELL_PX)
COARSE_CELL_PX = 1.0
#: stars whose track is shorter than this (px) are laid with CELL_PX cells, longer trails with
#: COARSE_CELL_PX ones (the sub-pixel-phase bias is then not rendered)
FINE_TRAIL_PX = 4.0
#: the strip cells' level (trail_strips): after the atlas's CELL_PX and COARSE_CELL_PX ones
STRIP_LEVEL = 2
#: azimuth buckets of a long trail's strips, deg: within a bucket the PSF is turned to the
#: bucket's centre, so its cells are off their own azimuth by <= 0.5 deg (0.07 px at 8 px
#: from the centroid: the caustic edges' blur damps the pixel-phase bias by < 1 %)
STRIP_AZIMUTH_DEG = 1.0
#: long-trail stars whose strips are built and held at once
STRIP_CHUNK_STARS = 16
#: largest focal-plane step between time samples of a long trail (1 px cells), px: the cells'
#: 1 px tent has no response at the 1 px sampling frequency along a row or column, and the
#: PSFs (>= 0.7 px RMS) damp it along other directions; short tracks step by a fine cell
TIME_STEP_PX = 1.0


@dataclass(frozen=True, eq=False)
class LensAtlas:
    """The PSF atlas of one lens, detector and pixel geometry (module notes).

    N nodes along the pinhole radius, B wavelength bands; built by :func:`build_atlas` (per
    sensor: :func:`atlas_for`).

    Attributes
    ----------
    lens_name : str
        The traced lens's name.
    detector_distance_mm : float
        Last vertex to the detector, mm.
    pixel_pitch_um : float
        Pixel pitch, um.
    focal_length_px : float
        Focal length, px (node radius rho <-> field angle atan(rho / f)).
    cell_px : tuple of float
        The cell side of each level of cells, px (level 0 finest).
    radii_px : ndarray, shape (N,)
        Node pinhole radii from the principal point, px (evenly spaced from 0).
    wavelengths_nm : ndarray, shape (B,)
        The bands' traced wavelengths, nm.
    offset_px : ndarray, shape (B, N)
        The PSF centroid's radial position minus the node's pinhole radius, px (distortion
        and lateral colour, from the trace).
    area_mm2 : ndarray, shape (B, N)
        The collecting area, mm^2 (:func:`collecting_area_mm2`).
    rms_px : ndarray, shape (B, N)
        The rays' RMS radius about their centroid, px.
    cells : tuple of ndarray
        Per level, the flat float32 cells of every node: node i's block (B, 3, n_r, n_t) is
        ``cells[level][box[level][i, 0]:][:B * 3 * n_r * n_t]``, per cell the rays' mass (a
        band's sum to 1), mass x tangential and mass x radial position (px, from the node's
        pinhole point), over the node's own bounding box.
    box : tuple of ndarray
        Per level, (N, 3) int64: each node's start in ``cells`` and its (n_r, n_t).
    reach_px : float
        The farthest ray from its band's centroid + the spread of the bands' centroids + a
        cell + 1 px: no PSF cell lies farther from the light centre.
    """

    lens_name: str
    detector_distance_mm: float
    pixel_pitch_um: float
    focal_length_px: float
    cell_px: tuple
    radii_px: np.ndarray
    wavelengths_nm: np.ndarray
    offset_px: np.ndarray
    area_mm2: np.ndarray
    rms_px: np.ndarray
    cells: tuple
    box: tuple
    reach_px: float

    @property
    def spacing_px(self) -> float:
        """The node spacing along the pinhole radius, px."""
        return float(self.radii_px[1] - self.radii_px[0])

    def node_cells(self, node: int, level: int = 0) -> np.ndarray:
        """Node ``node``'s block of cells of side ``cell_px[level]``.

        Parameters
        ----------
        node : int
            Node index along ``radii_px``.
        level : int
            Cell level (index into ``cell_px``).

        Returns
        -------
        ndarray, shape (B, 3, n_r, n_t), float32
            Per band and cell: mass, mass x tangential, mass x radial position (px); a view
            into ``cells``.
        """
        a, n_r, n_t = (int(v) for v in self.box[level][node])
        nb = self.wavelengths_nm.size
        return self.cells[level][a:a + nb * 3 * n_r * n_t].reshape(nb, 3, n_r, n_t)

    @cached_property
    def _occupied_cells(self) -> dict:
        return {}

    def _occupied(self, node: int, level: int) -> np.ndarray:
        """(B, 3, K) float64: node ``node``'s cells that any band's rays reach (memoised)."""
        key = (node, level)
        got = self._occupied_cells.get(key)
        if got is None:
            block = self.node_cells(node, level)
            keep = (block[:, 0] > 0).any(axis=0).ravel()
            got = block.reshape(block.shape[0], 3, -1)[:, :, keep].astype(np.float64)
            self._occupied_cells[key] = got
        return got

    def psf_cells(self, node: int, band_weights=None, level: int = 0) -> np.ndarray:
        """The PSF at node ``node`` for a star of given band weights, centred on its centroid.

        The bands enter in proportion to weight x collecting area; each cell keeps the mean
        position of all its rays, so the centroid is the rays' (zero here) and the second
        moment theirs to within the cells'.

        Parameters
        ----------
        node : int
            Node index along ``radii_px``.
        band_weights : array_like, shape (B,), optional
            The star's share of its photo-electrons per band (:func:`band_weights`); default
            the first band alone.
        level : int
            Cell level (index into ``cell_px``).

        Returns
        -------
        ndarray, shape (K, 3), float64
            The occupied cells' (tangential px, radial px, mass), masses summing to 1.
        """
        if band_weights is None:
            band_weights = np.eye(self.wavelengths_nm.size)[0]
        w = np.asarray(band_weights, dtype=float) * self.area_mm2[:, node]
        return _combine_cells(self._occupied(node, level), w / w.sum())

    def offset_at(self, rho_px) -> np.ndarray:
        """Per band, the PSF centroid's radial offset from the pinhole point.

        Cubic (4-point Lagrange) through the nodes, odd in the signed radius.

        Parameters
        ----------
        rho_px : array_like
            Pinhole radii, px (clipped to the grid).

        Returns
        -------
        ndarray, shape (B, ...)
            The offset, px, per band and radius.
        """
        return _cubic(self.offset_px, self.spacing_px, rho_px, odd=True)

    def centroid_offset(self, rho_px, band_weights) -> np.ndarray:
        """The light centroid's radial offset from the pinhole point for a star's colour.

        The bands are weighted by the star's share and their collecting area (the
        renderer's rule).

        Parameters
        ----------
        rho_px : array_like
            Pinhole radii, px.
        band_weights : array_like, shape (B, ...)
            The star's band shares, broadcast against ``rho_px``.

        Returns
        -------
        ndarray
            The offset, px, shaped as ``rho_px`` broadcast with ``band_weights[0]``.
        """
        a = self.area_at(rho_px) * np.asarray(band_weights, dtype=float)
        return (self.offset_at(rho_px) * a).sum(axis=0) / np.maximum(a.sum(axis=0), 1e-300)

    def area_at(self, rho_px) -> np.ndarray:
        """Per band, the collecting area at pinhole radii ``rho_px``.

        Parameters
        ----------
        rho_px : array_like
            Pinhole radii, px (clipped to the grid).

        Returns
        -------
        ndarray, shape (B, ...)
            The area, mm^2 (cubic through the nodes).
        """
        return _cubic(self.area_mm2, self.spacing_px, rho_px)


@numba.njit(cache=True, nogil=True)
def _combine_cells(occ, w):  # pragma: no cover
    """(K', 3) of (t, r, mass) of the cells ``occ`` (B, 3, K: mass, mass t, mass r per band)
    summed with band weights ``w`` (summing to 1), empty cells dropped, centred on their
    centroid, masses normalised to 1."""
    nb, _, k = occ.shape
    out = np.empty((k, 3))
    n = 0
    total = 0.0
    st = 0.0
    sr = 0.0
    for j in range(k):
        m = 0.0
        mt = 0.0
        mr = 0.0
        for b in range(nb):
            m += w[b] * occ[b, 0, j]
            mt += w[b] * occ[b, 1, j]
            mr += w[b] * occ[b, 2, j]
        if m > 0.0:
            out[n, 0] = mt / m
            out[n, 1] = mr / m
            out[n, 2] = m
            total += m
            st += mt
            sr += mr
            n += 1
    out = out[:n]
    out[:, 0] -= st / total
    out[:, 1] -= sr / total
    out[:, 2] /= total
    return out


def _cubic(values, spacing_px: float, rho_px, *, odd: bool = False) -> np.ndarray:
    """Cubic (4-point Lagrange) interpolation of ``values`` (B, N) on nodes 0, h, 2h, ... at
    ``rho_px`` (clipped to the grid). The lens is rotationally symmetric, so node -h mirrors
    node h: the same value (an area, even in rho) or its negative (``odd``: the radial offset
    of the image, odd in the signed radius)."""
    mirror = -values[:, 1:2] if odd else values[:, 1:2]
    v = np.concatenate([mirror, values], axis=1)  # index k + 1 holds node k
    n = values.shape[1]
    u = np.clip(np.asarray(rho_px, dtype=float), 0.0, (n - 1) * spacing_px) / spacing_px
    i = np.clip(np.floor(u).astype(np.int64), 0, n - 3)
    t = u - i
    w = (-t * (t - 1) * (t - 2) / 6, (t + 1) * (t - 1) * (t - 2) / 2,
         -(t + 1) * t * (t - 2) / 2, (t + 1) * t * (t - 1) / 6)
    return sum(wk * v[:, i + k] for k, wk in enumerate(w))


def _node_rays(lens, field_deg, wavelength_nm, det_mm, pitch_mm, rays_across):
    """(landing points (n, 2) px, tangential and radial; collecting area mm^2 per ray)."""
    xy, area = spot_rays(lens, field_deg, wavelength_nm, detector_distance_mm=det_mm,
                         rays_across=rays_across)
    return xy / pitch_mm, area


def build_atlas(lens, *, detector_distance_mm: float, pixel_pitch_um: float,
                focal_length_px: float, radii_px, wavelengths_nm, rays_across: int = RAYS_ACROSS,
                cell_px=(CELL_PX, COARSE_CELL_PX)) -> LensAtlas:
    """Trace ``lens`` at every node radius and wavelength into a :class:`LensAtlas`.

    Disk-cached: the same prescription, detector, geometry, grid and wavelengths are traced
    once.

    Parameters
    ----------
    lens : Lens
        The prescription (``starbench.scenes.Lens``).
    detector_distance_mm : float
        Last vertex to the detector, mm.
    pixel_pitch_um : float
        Pixel pitch, um.
    focal_length_px : float
        Focal length, px: node radius rho is traced at field angle atan(rho / f).
    radii_px : array_like, shape (N,)
        Node pinhole radii, px, evenly spaced from 0.
    wavelengths_nm : array_like, shape (B,)
        The bands' wavelengths, nm.
    rays_across : int
        Lattice rays across the entrance pupil per node (``spot_rays``).
    cell_px : float or tuple of float
        The cell side of each level, px, each within (0, 1].

    Returns
    -------
    LensAtlas
        The atlas.

    Raises
    ------
    ValueError
        A cell side outside (0, 1] px.
    """
    radii = np.asarray(radii_px, dtype=float)
    wls = np.atleast_1d(np.asarray(wavelengths_nm, dtype=float))
    pitch_mm = pixel_pitch_um * 1e-3
    det = float(detector_distance_mm)
    sizes = tuple(float(c) for c in np.atleast_1d(cell_px))
    if not all(0 < c <= 1 for c in sizes):
        msg = f"cell_px must be within (0, 1] px, got {cell_px!r}"
        raise ValueError(msg)

    def compute():
        nb, nn = len(wls), len(radii)
        off = np.empty((nb, nn))
        area = np.empty_like(off)
        rms = np.empty_like(off)
        rays = []
        far = 0.0  # the farthest ray from its band's centroid
        for b, wl in enumerate(wls):
            for i, rho in enumerate(radii):
                field = math.degrees(math.atan(rho / focal_length_px))
                xy, a = _node_rays(lens, field, float(wl), det, pitch_mm, rays_across)
                xy[:, 1] -= rho
                cen = xy.mean(axis=0)
                d = xy - cen
                off[b, i] = cen[1]
                # the lattice's count of passing rays is noisy (+-4e-4 from node to node at
                # 201 across: 0.008 px along a 128 px trail); the footprint's boundary is not
                area[b, i] = collecting_area_mm2(lens, field, float(wl))
                rms[b, i] = np.sqrt(np.mean(np.sum(d * d, axis=1)))
                far = max(far, float(np.sqrt(np.max(np.sum(d * d, axis=1)))))
                rays.append(xy)
        out = [off, area, rms]
        for cell in sizes:
            out.extend(_cell_blocks(rays, nb, nn, cell))
        # a star's centroid lies between its bands' (lateral colour)
        reach = far + float(np.max(off.max(axis=0) - off.min(axis=0))) + max(sizes) + 1.0
        return (*out, np.array([reach]))

    inputs = (repr(lens), det, float(pixel_pitch_um), float(focal_length_px),
              tuple(radii.tolist()), tuple(wls.tolist()), int(rays_across), sizes)
    off, area, rms, *levels, reach = cached_arrays(
        "lens_atlas", inputs, compute,
        code=(build_atlas, _cell_blocks, _node_rays, collecting_area_mm2,
              sys.modules[spot_rays.__module__]))
    return LensAtlas(lens_name=lens.name, detector_distance_mm=det,
                     pixel_pitch_um=float(pixel_pitch_um), focal_length_px=float(focal_length_px),
                     cell_px=sizes, radii_px=radii, wavelengths_nm=wls, offset_px=off,
                     area_mm2=area, rms_px=rms,
                     cells=tuple(levels[0::2]),
                     box=tuple(levels[1::2]), reach_px=float(reach[0]))


def collecting_area_mm2(lens, field_deg: float, wavelength_nm: float, *,
                        azimuths: int = AREA_AZIMUTHS, steps: int = 36) -> float:
    """The lens's collecting area for a star at ``field_deg``.

    cos(theta) x the area, on the sequential trace's launch plane, of the collimated beam
    that passes every aperture (what ``spot_rays`` counts on its lattice, without the
    lattice's counting noise). The footprint's boundary r(phi) is found by bisection along
    ``azimuths`` rays from the real chief ray's launch point (the footprint, an intersection
    of the apertures' images, is taken as star-shaped about it), its area by the trapezoid
    rule on r(phi)^2 / 2 (periodic: spectrally accurate away from the corners where two
    apertures' edges meet).

    Parameters
    ----------
    lens : Lens
        The prescription.
    field_deg : float
        Field angle of the star, deg.
    wavelength_nm : float
        Wavelength, nm.
    azimuths : int
        Directions of the boundary search.
    steps : int
        Bisection steps per direction.

    Returns
    -------
    float
        The collecting area, mm^2.

    Raises
    ------
    ValueError
        The chief ray itself is vignetted at ``field_deg``.
    """
    cv = np.array([q.curvature_per_mm for q in lens.surfaces])
    sd = np.array([q.semi_diameter_mm for q in lens.surfaces])
    arr = (cv, lens.vertex_z_mm(), sd, lens.indices(float(wavelength_nm)))
    th = math.radians(float(field_deg))
    c = chief_ray_launch(lens, float(field_deg), float(wavelength_nm))
    phi = 2.0 * math.pi * np.arange(int(azimuths)) / int(azimuths)
    u = np.stack([np.cos(phi), np.sin(phi)], axis=1)
    d = np.tile([0.0, math.sin(th), math.cos(th)], (len(phi), 1))

    def passes(r):
        o = np.column_stack([c[0] + r * u[:, 0], c[1] + r * u[:, 1], np.full(len(r), c[2])])
        return trace_rays(*arr, o, d)[2]

    if not passes(np.zeros(len(phi)))[0]:
        msg = f"lens {lens.name!r}: the chief ray at {field_deg} deg is vignetted"
        raise ValueError(msg)
    hi = np.full(len(phi), 2.0 * paraxial(lens, float(wavelength_nm)).entrance_pupil_radius_mm)
    for _ in range(8):
        if not passes(hi).any():
            break
        hi *= 2.0
    lo = np.zeros(len(phi))
    for _ in range(int(steps)):
        mid = 0.5 * (lo + hi)
        ok = passes(mid)
        lo = np.where(ok, mid, lo)
        hi = np.where(ok, hi, mid)
    r = 0.5 * (lo + hi)
    return float(math.cos(th) * 0.5 * np.sum(r * r) * (2.0 * math.pi / len(phi)))


def _cell_blocks(rays, nb, nn, cell):
    """(cells, box) of :class:`LensAtlas` for cells of side ``cell`` from the landing points
    ``rays`` (band-major: rays[b * nn + i])."""
    blocks = []
    box = np.zeros((nn, 3), dtype=np.int64)
    at = 0
    for i in range(nn):
        node_rays = [rays[b * nn + i] for b in range(nb)]
        allxy = np.concatenate(node_rays)
        lo = np.floor(allxy.min(axis=0) / cell + 0.5).astype(np.int64)
        n_t, n_r = (np.floor(allxy.max(axis=0) / cell + 0.5).astype(np.int64) - lo + 1).tolist()
        block = np.zeros((nb, 3, n_r, n_t))
        for b, xy in enumerate(node_rays):
            jt = np.floor(xy[:, 0] / cell + 0.5).astype(np.int64) - lo[0]
            jr = np.floor(xy[:, 1] / cell + 0.5).astype(np.int64) - lo[1]
            flat = jr * n_t + jt
            m = 1.0 / len(xy)
            for q, wgt in enumerate((None, xy[:, 0], xy[:, 1])):
                block[b, q] = np.bincount(flat, weights=wgt,
                                          minlength=n_r * n_t).reshape(n_r, n_t) * m
        box[i] = (at, n_r, n_t)
        at += block.size
        blocks.append(block.ravel().astype(np.float32))  # 7 digits: 1e-6 px in a position
    return np.concatenate(blocks), box


# ------------------------------------------------------------------------------ spectrum

def _response(sensor):
    """QE x transmission on 300..1100 nm by 1 nm (as scenes/_colour.py: 0 outside a curve, 1
    without one)."""
    lam = np.arange(300.0, 1101.0, 1.0)
    resp = np.ones_like(lam)
    for nm, val in ((sensor.qe_curve_nm, sensor.qe_curve),
                    (sensor.transmission_curve_nm, sensor.transmission_curve)):
        if nm:
            resp = resp * np.interp(lam, nm, val, left=0.0, right=0.0)
    return lam, resp


def spectral_bands(sensor, n_bands: int = N_BANDS) -> tuple[np.ndarray, np.ndarray]:
    """The bands a star's light is traced in.

    ``sensor.wavelength_nm`` set: that one wavelength (edges NaN). A sensor without spectral
    curves: its ``psf_wavelength_nm``. Otherwise ``n_bands`` bands of the response QE x
    transmission holding equal shares of an A0V star's photo-electrons, each traced at its
    A0V-weighted mean wavelength.

    Parameters
    ----------
    sensor : Sensor
        The sensor (its wavelength, spectral curves).
    n_bands : int
        Bands when the sensor has spectral curves.

    Returns
    -------
    wavelengths_nm : ndarray, shape (B,)
        Each band's traced wavelength, nm.
    edges_nm : ndarray, shape (B + 1,)
        The bands' edges, nm (two NaN for a single wavelength).
    """
    if sensor.wavelength_nm is not None:
        return np.array([float(sensor.wavelength_nm)]), np.array([np.nan, np.nan])
    if not sensor.qe_curve and not sensor.transmission_curve:
        return np.array([float(sensor.psf_wavelength_nm)]), np.array([np.nan, np.nan])
    from starbench.scenes import photon_radiance, temperature_for_bv

    lam, resp = _response(sensor)
    s = photon_radiance(lam, temperature_for_bv(0.0)) * resp
    cum = np.concatenate([[0.0], np.cumsum(0.5 * (s[1:] + s[:-1]))])
    cum /= cum[-1]
    edges = np.interp(np.linspace(0.0, 1.0, n_bands + 1), cum, lam)
    edges[0], edges[-1] = lam[np.nonzero(s > 0)[0][[0, -1]]]
    centres = np.empty(n_bands)
    for b in range(n_bands):
        sel = (lam >= edges[b]) & (lam <= edges[b + 1])
        centres[b] = float(np.sum(lam[sel] * s[sel]) / np.sum(s[sel]))
    return centres, edges


def band_weights(sensor, bv_mag, edges_nm) -> np.ndarray:
    """Each star's share of its photo-electrons in each band (blackbody at T(B-V)).

    Parameters
    ----------
    sensor : Sensor
        The sensor (spectral response, ``default_bv_mag`` for a NaN colour).
    bv_mag : array_like, shape (n,)
        The stars' B-V colours, mag (clipped to ``scenes.BV_RANGE``).
    edges_nm : array_like, shape (B + 1,)
        Band edges, nm, from :func:`spectral_bands`.

    Returns
    -------
    ndarray, shape (n, B)
        The shares; rows sum to 1 (a single band: all ones).
    """
    bv = np.atleast_1d(np.asarray(bv_mag, dtype=float))
    bv = np.where(np.isnan(bv), sensor.default_bv_mag, bv)
    if len(edges_nm) == 2 and np.isnan(edges_nm[0]):
        return np.ones((len(bv), 1))
    from starbench.scenes import BV_RANGE, photon_radiance, temperature_for_bv

    lam, resp = _response(sensor)
    grid = np.round(np.linspace(BV_RANGE[0], BV_RANGE[1], 241), 10)
    rad = photon_radiance(lam[None, :], temperature_for_bv(grid)[:, None]) * resp[None, :]
    band = np.clip(np.searchsorted(edges_nm, lam, side="right") - 1, 0, len(edges_nm) - 2)
    w = np.stack([rad[:, band == b].sum(axis=1) for b in range(len(edges_nm) - 1)], axis=1)
    w /= w.sum(axis=1, keepdims=True)
    bvc = np.clip(bv, *BV_RANGE)
    return np.stack([np.interp(bvc, grid, w[:, b]) for b in range(w.shape[1])], axis=1)


# ------------------------------------------------------------------------------ per scene

@lru_cache(maxsize=8)
def _detector_distance_mm(lens, defocus_um: float) -> float:
    """Last vertex to the detector: best focus at the design wavelength + defocus (as ``scene
    info``'s ``detector_distance_mm``)."""
    return best_focus_mm(lens, lens.design_wavelength_nm) + defocus_um * 1e-3


@lru_cache(maxsize=8)
def _atlas_cached(lens, det, pitch, f_px, radii, wls) -> LensAtlas:
    return build_atlas(lens, detector_distance_mm=det, pixel_pitch_um=pitch,
                       focal_length_px=f_px, radii_px=radii, wavelengths_nm=wls)


def atlas_for(sensor) -> LensAtlas:
    """The atlas of ``sensor``'s traced lens, built once per process and cached on disk.

    Nodes every ``NODE_SPACING_PX`` to ``GRID_MARGIN_PX`` past the frame's corner, the
    detector at best focus + ``defocus_um``, the bands of :func:`spectral_bands`.

    Parameters
    ----------
    sensor : Sensor
        A sensor with ``optics = "lens:<name>"``.

    Returns
    -------
    LensAtlas
        The atlas.

    Raises
    ------
    ValueError
        The sensor has no traced lens.
    """
    lens = sensor.lens
    if lens is None:
        msg = f"atlas_for needs optics = 'lens:<name>', got optics={sensor.optics!r}"
        raise ValueError(msg)
    det = _detector_distance_mm(lens, float(sensor.defocus_um))
    reach = math.hypot(sensor.width_px / 2.0, sensor.height_px / 2.0) + GRID_MARGIN_PX
    n = int(math.ceil(reach / NODE_SPACING_PX)) + 1
    radii = tuple(float(NODE_SPACING_PX * i) for i in range(n))
    wls, _ = spectral_bands(sensor)
    return _atlas_cached(lens, det, float(sensor.pixel_pitch_um), float(sensor.focal_length_px),
                         radii, tuple(wls.tolist()))


def blend_weight(rho_px, spacing_px: float, node) -> np.ndarray:
    """Weight of node ``node + 1`` in the PSF blended between nodes ``node`` and ``node + 1``.

    Linear in rho; in the first interval linear in rho^2, as the spot's second moment grows
    near the axis.

    Parameters
    ----------
    rho_px : array_like
        Pinhole radii, px.
    spacing_px : float
        Node spacing, px.
    node : array_like of int
        The lower node of each radius.

    Returns
    -------
    ndarray
        Weights in [0, 1].
    """
    u = np.clip(np.asarray(rho_px, dtype=float) / spacing_px - node, 0.0, 1.0)
    return np.where(node == 0, u * u, u)


def trail_strips(cells, cos_a: float, sin_a: float, along_y: bool,
                 cross_px: float) -> np.ndarray:
    """A long trail's cells at one node and azimuth, merged into strips.

    The fine cells, turned so that their radial axis is (cos_a, sin_a) in pixel axes, are
    merged into strips 1 px long along the track's main pixel axis and ``cross_px`` wide
    across it, each keeping its mass and its cells' mean position. Why: the track sweeps the
    PSF along that axis, averaging its sub-pixel phase there (the 1 px cloud-in-cell tent
    does the same in one sample); across it the phase stays nearly fixed over the trail, and
    the rays' pixel image keeps its sub-pixel-phase bias, which the strips' ``cross_px``
    resolution renders (1 px cells leave it out).

    Parameters
    ----------
    cells : array_like, shape (K, 3)
        (tangential px, radial px, mass), as :meth:`LensAtlas.psf_cells`.
    cos_a, sin_a : float
        The direction of the PSF's radial axis in pixel axes (x, y).
    along_y : bool
        The track's main pixel axis is y (else x).
    cross_px : float
        Strip width across the track, px.

    Returns
    -------
    ndarray, shape (K', 3)
        (y, x, mass) offsets from the light centre, px (the kernel's (t, r) with cos = 1,
        sin = 0).
    """
    return _strips(np.ascontiguousarray(cells, dtype=np.float64), float(cos_a), float(sin_a),
                   bool(along_y), float(cross_px))


@numba.njit(cache=True, nogil=True)
def _strips(cells, cos_a, sin_a, along_y, cross_px):  # pragma: no cover
    """trail_strips on a dense grid of strips (the cells' bounding box)."""
    k = cells.shape[0]
    xs = np.empty(k)
    ys = np.empty(k)
    ia = np.empty(k, dtype=np.int64)
    ic = np.empty(k, dtype=np.int64)
    for j in range(k):
        x = cells[j, 1] * cos_a - cells[j, 0] * sin_a
        y = cells[j, 1] * sin_a + cells[j, 0] * cos_a
        xs[j] = x
        ys[j] = y
        a, c = (y, x) if along_y else (x, y)
        ia[j] = int(math.floor(a + 0.5))
        ic[j] = int(math.floor(c / cross_px + 0.5))
    a0 = ia.min()
    c0 = ic.min()
    na = ia.max() - a0 + 1
    nc = ic.max() - c0 + 1
    acc = np.zeros((na * nc, 3))
    for j in range(k):
        q = (ia[j] - a0) * nc + ic[j] - c0
        m = cells[j, 2]
        acc[q, 0] += m
        acc[q, 1] += m * xs[j]
        acc[q, 2] += m * ys[j]
    n = 0
    for q in range(na * nc):
        if acc[q, 0] > 0.0:
            n += 1
    out = np.empty((n, 3))
    n = 0
    for q in range(na * nc):
        if acc[q, 0] > 0.0:
            out[n, 0] = acc[q, 2] / acc[q, 0]
            out[n, 1] = acc[q, 1] / acc[q, 0]
            out[n, 2] = acc[q, 0]
            n += 1
    return out


def dithered(frac, star_idx) -> np.ndarray:
    """Blend weights along each star's track replaced by 0 or 1, by error diffusion.

    Over any run of a star's samples the ones sum to the weights' sum within 1/2: a long
    trail then lays one node's PSF per sample (half the work) and the blend in its time
    average.

    Parameters
    ----------
    frac : ndarray, shape (k,)
        Blend weights in [0, 1], samples grouped by star.
    star_idx : ndarray, shape (k,)
        Each sample's star (contiguous runs).

    Returns
    -------
    ndarray, shape (k,)
        0.0 or 1.0 per sample.
    """
    c = np.cumsum(frac)
    start = np.flatnonzero(np.r_[True, star_idx[1:] != star_idx[:-1]])
    first = np.repeat(c[start] - frac[start], np.diff(np.r_[start, len(frac)]))
    c = c - first  # each star's own running sum
    return np.floor(c + 0.5) - np.floor(c - frac + 0.5)


def star_point_sets(atlas: LensAtlas, weights: np.ndarray, node_lo: np.ndarray,
                    node_hi: np.ndarray, level: np.ndarray):
    """Each star's PSF at each of its nodes, packed as point sets for :func:`splat_cells`.

    Parameters
    ----------
    atlas : LensAtlas
        The atlas.
    weights : ndarray, shape (n, B)
        The stars' band weights.
    node_lo, node_hi : ndarray of int, shape (n,)
        The first and last node each star's track reaches.
    level : ndarray of int, shape (n,)
        Each star's cell level.

    Returns
    -------
    points : ndarray, shape (P, 3)
        All sets' (tangential px, radial px, mass) (:meth:`LensAtlas.psf_cells`).
    start, count : ndarray of int64, shape (S,)
        Each set's first row in ``points`` and its length.
    base : ndarray of int64, shape (n,)
        Set ``base[s] + (i - node_lo[s])`` is star s at node i.
    """
    sets = []
    base = np.zeros(len(weights), dtype=np.int64)
    memo = {}
    for s in range(len(weights)):
        base[s] = len(sets)
        key_w = weights[s].tobytes()
        for i in range(int(node_lo[s]), int(node_hi[s]) + 1):
            key = (key_w, i, int(level[s]))
            if key not in memo:
                memo[key] = atlas.psf_cells(i, weights[s], int(level[s]))
            sets.append(memo[key])
    count = np.array([len(p) for p in sets], dtype=np.int64)
    start = np.concatenate([[0], np.cumsum(count)[:-1]]).astype(np.int64)
    pts = np.ascontiguousarray(np.concatenate(sets)) if sets else np.zeros((0, 3))
    return pts, start, count, base


@numba.njit(cache=True, nogil=True)
def splat_cells(image, xc, yc, cosp, sinp, wk, set_a, frac_b, star, pt, pr, pm, set_start,
                set_count, star_cell_x, star_cell_y, reach_px, deposited, moments, ts, half_dt,
                rate_s_px, first_row, exposure_s):  # pragma: no cover
    """Lay each time sample's PSF cells on the image, in place (numba).

    For each sample k: the cells of point set ``set_a[k]`` (weight 1 - frac_b[k]) and
    ``set_a[k] + 1`` (weight frac_b[k]), turned so that their radial axis is (cosp, sinp), laid
    around (xc, yc) as rectangles of ``star_cell_x[star[k]]`` x ``star_cell_y[star[k]]``
    (each <= 1 px) integrated over the pixels (pixel (i, j) spans [j - 1/2, j + 1/2) x
    [i - 1/2, i + 1/2)): at most 4 pixels each, by their exact overlaps (for a 1 px side: the
    cloud-in-cell weights along that axis), times wk[k].
    No cell is farther than ``reach_px`` from the centre (the bounds checks are skipped for
    samples that far inside the frame). ``deposited[s]``: what landed in the frame;
    ``moments[s]``: (sum v, sum v x, sum v y) of every deposit over the pixels' centres, in
    the frame or not (the pixel image's centroid). Rolling read-out (``ts`` not empty): a
    row's share is multiplied by the fraction of the sample's interval [ts[k] - half_dt[k],
    ts[k] + half_dt[k]] during which that row is open (``row_gate``).

    Parameters
    ----------
    image : ndarray, shape (h, w)
        The frame, e- (float32 in :func:`render_lens`), added to.
    xc, yc, cosp, sinp, wk : ndarray, shape (k,)
        Per sample: light centre (px), the radial axis's direction, the sample's e-.
    set_a, frac_b, star : ndarray, shape (k,)
        Per sample: the lower node's point set, the upper node's blend weight, the star.
    pt, pr, pm : ndarray, shape (P,)
        The point sets' tangential, radial offsets (px) and masses
        (:func:`star_point_sets`).
    set_start, set_count : ndarray of int64, shape (S,)
        Each point set's first point and length.
    star_cell_x, star_cell_y : ndarray, shape (n,)
        Each star's cell sides, px.
    reach_px : float
        The farthest cell from the light centre, px.
    deposited : ndarray, shape (n,)
        Added to: each star's e- landed in the frame.
    moments : ndarray, shape (n, 3)
        Added to: each star's (sum v, sum v x, sum v y) over every deposit.
    ts, half_dt : ndarray, shape (k,) or (0,)
        Rolling read-out: each sample's time and half interval, s; empty for a global
        shutter.
    rate_s_px, first_row, exposure_s : float
        The rows' read-out rate (s per row), the first row's index and the exposure, s.
    """
    rolling = ts.shape[0] > 0
    h, w = image.shape
    for k in range(xc.shape[0]):
        x0 = xc[k]
        y0 = yc[k]
        if not (math.isfinite(x0) and math.isfinite(y0)):
            continue
        if (x0 + reach_px < -1.0 or x0 - reach_px > w or y0 + reach_px < -1.0
                or y0 - reach_px > h):
            continue
        inside = (x0 - reach_px >= 1.0 and x0 + reach_px <= w - 2.0
                  and y0 - reach_px >= 1.0 and y0 + reach_px <= h - 2.0)
        c = cosp[k]
        s = sinp[k]
        st = star[k]
        cell_x = star_cell_x[st]
        cell_y = star_cell_y[st]
        half_x = 0.5 * cell_x
        half_y = 0.5 * cell_y
        acc = 0.0
        m0 = 0.0
        mx = 0.0
        my = 0.0
        for side in range(2):
            sw = wk[k] * (frac_b[k] if side == 1 else 1.0 - frac_b[k])
            if sw == 0.0:
                continue
            q = set_a[k] + side
            a0 = set_start[q]
            for p in range(a0, a0 + set_count[q]):
                t = pt[p]
                r = pr[p]
                v = sw * pm[p]
                x = x0 + r * c - t * s
                y = y0 + r * s + t * c
                lo = x - half_x
                j0 = int(math.floor(lo + 0.5))
                ax = 1.0 - (j0 + 0.5 - lo) / cell_x  # the share of pixel j0 + 1
                if ax < 0.0:
                    ax = 0.0
                lo = y - half_y
                i0 = int(math.floor(lo + 0.5))
                ay = 1.0 - (i0 + 0.5 - lo) / cell_y
                if ay < 0.0:
                    ay = 0.0
                v0 = v
                v1 = v
                if rolling:
                    v0 = v * row_gate(i0, ts[k], half_dt[k], rate_s_px, first_row, exposure_s)
                    v1 = v * row_gate(i0 + 1, ts[k], half_dt[k], rate_s_px, first_row,
                                      exposure_s)
                v00 = v0 * (1.0 - ax) * (1.0 - ay)
                v01 = v0 * ax * (1.0 - ay)
                v10 = v1 * (1.0 - ax) * ay
                v11 = v1 * ax * ay
                mass = v00 + v01 + v10 + v11
                m0 += mass
                mx += (v00 + v10) * j0 + (v01 + v11) * (j0 + 1)
                my += (v00 + v01) * i0 + (v10 + v11) * (i0 + 1)
                if inside:
                    image[i0, j0] += v00
                    image[i0, j0 + 1] += v01
                    image[i0 + 1, j0] += v10
                    image[i0 + 1, j0 + 1] += v11
                    acc += mass
                    continue
                if 0 <= i0 < h:
                    if 0 <= j0 < w:
                        image[i0, j0] += v00
                        acc += v00
                    if 0 <= j0 + 1 < w:
                        image[i0, j0 + 1] += v01
                        acc += v01
                if 0 <= i0 + 1 < h:
                    if 0 <= j0 < w:
                        image[i0 + 1, j0] += v10
                        acc += v10
                    if 0 <= j0 + 1 < w:
                        image[i0 + 1, j0 + 1] += v11
                        acc += v11
        deposited[st] += acc
        moments[st, 0] += m0
        moments[st, 1] += mx
        moments[st, 2] += my


def render_lens(scene, stars=None, *, catalog=None, time_step_px: float | None = None,
                fine: bool | None = None, seed: int | None = None):
    """Render the clean frame (e-) and labels of ``scene`` through its traced lens's atlas.

    The analytic renderer's path for ``optics = "lens:<name>"`` (module notes).

    Parameters
    ----------
    scene : Scene
        The scene; its sensor has a traced lens and no Brown-Conrady distortion.
    stars : DataFrame, optional
        Catalogue rows; default: ``field_stars(scene, catalog=catalog)``.
    catalog : optional
        The catalogue ``field_stars`` queries when ``stars`` is not given.
    time_step_px : float, optional
        Largest focal-plane step between time samples of a long trail, px (default
        :data:`TIME_STEP_PX`; short tracks step by a fine cell).
    fine : bool, optional
        None: fine cells for tracks shorter than ``FINE_TRAIL_PX``, strips for longer ones;
        True: fine cells for every star; False: 1 px cells (no sub-pixel-phase bias).
    seed : int, optional
        Recorded in the metadata (the clean frame is deterministic).

    Returns
    -------
    Frame
        The clean signal (e-), the labels and the metadata (``meta["optics"]`` describes
        the atlas).

    Raises
    ------
    ValueError
        Brown-Conrady distortion set on a traced lens, or ``time_step_px`` not > 0.
    """
    from .._kernels import NO_DISTORTION
    from ..labels._frame_meta import frame_meta
    from ..labels._labels import label_table, peak_pixels
    from ..tracks._exact_tracks import (
        coarse_tracks,
        rolling_spans,
        rotate_about,
        sample_tracks,
        star_directions,
        track_xy,
    )
    from ._analytic import Frame, check_frame_memory
    from ._field import camera_for, field_stars, star_colours

    s = scene.sensor
    if s.has_distortion:
        msg = (f"optics={s.optics!r} takes its distortion from the trace: distortion_k1, "
               "distortion_k2, distortion_p1 and distortion_p2 must be 0")
        raise ValueError(msg)
    check_frame_memory(scene)
    if stars is None:
        stars = field_stars(scene, catalog=catalog)
    atlas = atlas_for(s)
    _, edges = spectral_bands(s)
    cam = camera_for(scene)
    T = s.exposure_s
    step = TIME_STEP_PX if time_step_px is None else float(time_step_px)
    if not (step > 0 and math.isfinite(step)):
        msg = f"time_step_px must be > 0 px, got {time_step_px!r}"
        raise ValueError(msg)
    n = len(stars)
    v0, axis, wmag = star_directions(scene, stars)
    colours = star_colours(stars)
    paper = scene.noise.mode == "paper"
    electrons = s.electrons_for_mag(stars["v_mag"].to_numpy(), colours, colour=not paper)
    bv = np.full(n, np.nan) if colours is None or paper else colours
    if paper:
        bv = np.zeros(n)  # the paper's colour-blind stars: A0V's band shares
    weights = band_weights(s, bv, edges)  # (n, B)

    reach_px = atlas.reach_px
    reach = reach_px + 2.0
    rolling = s.readout == "rolling"
    if rolling:
        # each star's window (the row under it opens / closes) and its span: the times when
        # any row its PSF reaches is open, within the frame's read-out (as render_analytic)
        win, t_lo, t_hi, tc = rolling_spans(scene, cam, v0, axis, wmag, reach)
        xc9, yc9 = cam.project(rotate_about(v0[:, None, :], axis, -wmag * tc))
        length = np.nansum(np.hypot(np.diff(xc9, axis=1), np.diff(yc9, axis=1)), axis=1)
        ok9 = np.isfinite(xc9) & np.isfinite(yc9)
        near = ok9 & (xc9 > -reach) & (xc9 < s.width_px + reach) & (yc9 > -reach) & (
            yc9 < s.height_px + reach)
        visible = (near.any(axis=1) & np.all(np.isfinite(win[:, :2]), axis=1)
                   & (t_hi > t_lo))
    else:
        length, visible = coarse_tracks(cam, v0, axis, wmag, T, reach)
    # static and slowly trailing stars: fine cells (their pixel image's sub-pixel-phase
    # bias) and time steps of a fine cell; long trails: strips of the fine cells (level 2,
    # STRIP_LEVEL) in 1 px time steps; fine=False: 1 px cells for every star (no bias)
    level = np.where(length < FINE_TRAIL_PX, 0, STRIP_LEVEL) if fine is None else np.full(
        n, 0 if fine else 1)
    star_step = np.where(level == 0, min(step, atlas.cell_px[0]), step)
    nsamp = np.maximum(1, np.ceil(1.02 * length / star_step).astype(np.int64))
    nsamp[~visible] = 0
    n_total = int(nsamp.sum())
    star_idx = np.repeat(np.arange(n), nsamp)
    xk, yk, e_sample, gate = sample_tracks(v0, axis, wmag, nsamp, electrons, cam, s,
                                           t_lo if rolling else None,
                                           t_hi if rolling else None, NO_DISTORTION)
    dx = xk - cam.cx
    dy = yk - cam.cy
    rho = np.hypot(dx, dy)
    fin = np.isfinite(rho)
    rho_c = np.where(fin, np.clip(rho, 0.0, atlas.radii_px[-1]), 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        cosp = np.where(rho > 0, dx / rho, 1.0)
        sinp = np.where(rho > 0, dy / rho, 0.0)
    # the star's light centre and flux factor at each sample (band-weighted, traced areas)
    wb = weights[star_idx].T  # (B, K)
    area_b = atlas.area_at(rho_c) * wb
    area = area_b.sum(axis=0)
    offset = (atlas.offset_at(rho_c) * area_b).sum(axis=0) / np.where(area > 0, area, 1.0)
    pupil_mm2 = math.pi * (s.aperture_mm / 2.0) ** 2
    factor = area / pupil_mm2
    xc = np.where(fin, xk + offset * cosp, np.nan)
    yc = np.where(fin, yk + offset * sinp, np.nan)
    # node interval of each sample, and each star's range of nodes
    last = atlas.radii_px.size - 2
    node = np.minimum(np.floor(rho_c / atlas.spacing_px).astype(np.int64), last)
    frac_b = blend_weight(rho_c, atlas.spacing_px, node)
    if n_total:
        frac_b = np.where(level[star_idx] >= 1, dithered(frac_b, star_idx), frac_b)
    lo = np.full(n, np.iinfo(np.int64).max, dtype=np.int64)
    node_hi = np.full(n, -1, dtype=np.int64)
    np.minimum.at(lo, star_idx, node)
    np.maximum.at(node_hi, star_idx, node + 1)
    node_lo = np.where(node_hi >= 0, lo, 0)
    strip = level == STRIP_LEVEL
    # per star the cells' sides along x and y (px); strips: below
    cell_x = np.array(atlas.cell_px + (1.0,))[level]
    cell_y = cell_x.copy()
    pts, set_start, set_count, base = star_point_sets(
        atlas, weights, node_lo, np.where(strip, node_lo - 1, node_hi), level)
    set_a = base[star_idx] + node - node_lo[star_idx]
    wk = e_sample * factor

    image = np.zeros((s.height_px, s.width_px), dtype=np.float32)
    deposited = np.zeros(n)
    moments = np.zeros((n, 3))
    xc = np.ascontiguousarray(xc)
    yc = np.ascontiguousarray(yc)

    def splat(k, pts, set_start, set_count, set_a, frac_b, cosp, sinp):
        g = gate if not rolling else (np.ascontiguousarray(gate[0][k]),
                                      np.ascontiguousarray(gate[1][k]), *gate[2:])
        splat_cells(image, xc[k], yc[k], np.ascontiguousarray(cosp), np.ascontiguousarray(sinp),
                    wk[k], np.ascontiguousarray(set_a, dtype=np.int64),
                    np.ascontiguousarray(frac_b), star_idx[k],
                    np.ascontiguousarray(pts[:, 0]), np.ascontiguousarray(pts[:, 1]),
                    np.ascontiguousarray(pts[:, 2]), set_start, set_count, cell_x, cell_y,
                    reach_px, deposited, moments, *g)

    plain = np.flatnonzero(~strip[star_idx])
    if plain.size:
        splat(plain, pts, set_start, set_count, set_a[plain], frac_b[plain], cosp[plain],
              sinp[plain])
    if strip.any():
        # each long trail's samples lay, per (node, azimuth bucket), the node's fine cells
        # turned to the bucket's azimuth and merged into strips along the track's main pixel
        # axis (trail_strips); the sample's node is the dithered blend's choice
        ks = np.flatnonzero(strip[star_idx])
        st = star_idx[ks]
        first = np.full(n, np.iinfo(np.int64).max, dtype=np.int64)
        last_k = np.full(n, -1, dtype=np.int64)
        np.minimum.at(first, st, ks)
        np.maximum.at(last_k, st, ks)
        sel = np.flatnonzero(strip & (last_k >= 0))
        dx_t = np.abs(xc[last_k[sel]] - xc[first[sel]])
        dy_t = np.abs(yc[last_k[sel]] - yc[first[sel]])
        along_y = np.zeros(n, dtype=bool)
        along_y[sel] = dy_t >= dx_t
        # the cross-track pixel axis's motion per sample widens that side (the union of
        # the samples' boxes covers the cross-axis motion)
        cross = np.zeros(n)
        cross[sel] = np.where(along_y[sel], dx_t, dy_t) / np.maximum(nsamp[sel] - 1, 1)
        cw = np.maximum(atlas.cell_px[0], np.minimum(cross, 1.0))
        cell_x[sel] = np.where(along_y[sel], cw[sel], 1.0)
        cell_y[sel] = np.where(along_y[sel], 1.0, cw[sel])
        az = np.round(np.degrees(np.arctan2(sinp[ks], cosp[ks])) / STRIP_AZIMUTH_DEG)
        chosen = node[ks] + (frac_b[ks] > 0.5)
        memo: dict = {}
        psf_memo: dict = {}
        # stars in chunks: the strips of a chunk's (node, azimuth) pairs are held at once
        stars_s = np.unique(st)
        for c0 in range(0, len(stars_s), STRIP_CHUNK_STARS):
            group = stars_s[c0:c0 + STRIP_CHUNK_STARS]
            m = np.isin(st, group)
            kk, ss, nn, aa = ks[m], st[m], chosen[m], az[m]
            keys = np.stack([ss, nn, aa.astype(np.int64)], axis=1)
            uniq, inv = np.unique(keys, axis=0, return_inverse=True)
            sets = []
            for q, nd, b in uniq:
                wkey = weights[q].tobytes()
                key = (wkey, int(nd), int(b), bool(along_y[q]))
                got = memo.get(key)
                if got is None:
                    psf = psf_memo.get((wkey, int(nd)))
                    if psf is None:
                        psf = psf_memo[(wkey, int(nd))] = atlas.psf_cells(int(nd), weights[q], 0)
                    a = math.radians(b * STRIP_AZIMUTH_DEG)
                    got = trail_strips(psf, math.cos(a), math.sin(a), bool(along_y[q]),
                                       atlas.cell_px[0])
                    memo[key] = got
                sets.append(got)
            cnt = np.array([len(p) for p in sets], dtype=np.int64)
            stt = np.concatenate([[0], np.cumsum(cnt)[:-1]]).astype(np.int64)
            one = np.ones(len(kk))
            splat(kk, np.concatenate(sets), stt, cnt, inv.ravel(), np.zeros(len(kk)), one,
                  0.0 * one)
            if len(memo) > 64 * STRIP_CHUNK_STARS:
                memo.clear()
                psf_memo.clear()

    # labels: the traced light centres at t = 0, T/2, T (rolling: the star's own window,
    # when the row under it opens, the middle, when it closes)
    if rolling:
        t_first, t_last = win[:, 0], win[:, 1]
        times = np.nan_to_num(np.stack([t_first, 0.5 * (t_first + t_last), t_last], axis=1))
    else:
        t_first, t_last = np.zeros(n), np.full(n, T)
        times = np.broadcast_to(np.array([0.0, T / 2, T]), (n, 3))
    # the camera's map (scene.camera carries the lens's light-centroid distortion for the
    # sensor's default_bv_mag colour, sim/optics/_lens_camera.py) plus the star's lateral colour
    xe, ye = track_xy(cam, v0, axis, wmag, times)
    xp, yp = track_xy(dataclasses.replace(cam, distortion=None), v0, axis, wmag, times)
    ex, ey = xp - cam.cx, yp - cam.cy
    er = np.hypot(ex, ey)
    er_c = np.clip(np.nan_to_num(er), 0.0, atlas.radii_px[-1])
    ref_w = band_weights(s, [s.default_bv_mag], edges)[0][:, None, None]
    off_e = (atlas.centroid_offset(er_c, weights.T[:, :, None])
             - atlas.centroid_offset(er_c, ref_w))
    with np.errstate(invalid="ignore", divide="ignore"):
        ux = np.where(er > 0, ex / er, 0.0)
        uy = np.where(er > 0, ey / er, 0.0)
        xe = xe + off_e * ux
        ye = ye + off_e * uy
        delivered = np.bincount(star_idx, weights=wk, minlength=n)
        if rolling:  # what the lens delivers in the star's window (as render_analytic)
            mean_factor = delivered / np.bincount(star_idx, weights=e_sample, minlength=n)
            delivered = np.where(nsamp > 0, electrons / T * np.nan_to_num(t_last - t_first)
                                 * np.nan_to_num(mean_factor), 0.0)
        xcen = np.where(moments[:, 0] > 0, moments[:, 1] / moments[:, 0], np.nan)
        ycen = np.where(moments[:, 0] > 0, moments[:, 2] / moments[:, 0], np.nan)
        frac = np.where(delivered > 0, deposited / delivered, 0.0)
    same = star_idx[1:] == star_idx[:-1]
    tl = np.bincount(star_idx[1:][same], weights=np.hypot(np.diff(xc), np.diff(yc))[same],
                     minlength=n)
    tl = tl * (nsamp / np.maximum(nsamp - 1, 1))
    tl = np.where(nsamp > 1, tl, length)
    if rolling:  # the trail over the star's window: 64 chords of the exact track
        u = np.linspace(0.0, 1.0, 65)[None, :]
        xt, yt = track_xy(cam, v0, axis, wmag,
                          np.nan_to_num(t_first[:, None] + (t_last - t_first)[:, None] * u))
        tl = np.nansum(np.hypot(np.diff(xt, axis=1), np.diff(yt, axis=1)), axis=1)
    peak = peak_pixels(image, xc, yc, star_idx, n)
    labels = label_table(scene, stars, delivered, xe, ye, xcen, ycen, tl, frac, peak,
                         t_first, t_last)
    labels = labels.loc[frac > 0].reset_index(drop=True)
    meta = frame_meta(scene, seed=seed, renderer="analytic")
    meta["optics"] = {"lens": atlas.lens_name, "detector_distance_mm": atlas.detector_distance_mm,
                      "wavelengths_nm": [float(w) for w in atlas.wavelengths_nm],
                      "atlas_nodes": int(atlas.radii_px.size),
                      "atlas_spacing_px": atlas.spacing_px,
                      "cell_px": [float(c) for c in atlas.cell_px],
                      "fine_cell_stars": int(np.sum(level == 0)),
                      "strip_stars": int(np.sum(level == STRIP_LEVEL))}
    return Frame(image, labels, meta)

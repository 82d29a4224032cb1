"""The camera model of a traced lens: its distortion as the map from the pinhole image to the
light centroid (``optics = "lens:<name>"``).

Definition (the labels' truth): a star's position on a lens frame is the **centroid of its
light** on the detector -- the centroid of the traced rays that pass every aperture, over the
pupil, at the scene's wavelength or band-weighted over its spectral bands -- not the chief
ray (on star1000_lens at 80 um defocus the two differ by 0.1 px at 16 px from the axis and
1.2 px at the corner: coma and vignetting move the light off the chief ray). The scorer
compares measured centroids with the labels, so the light centroid is what they must hold.

The lens is rotationally symmetric, so that centroid lies on the star's azimuth at a radius
g(rho) of its pinhole radius rho = f_px tan(theta). g is read from the scene's PSF atlas
(:func:`starbench.sim.atlas_for`, the same sequential trace the analytic renderer images
with: per node the rays' centroid radius rho + offset), weighted over the bands by the
collecting area and the band shares of a star of the sensor's ``default_bv_mag`` colour (one
wavelength: that wavelength alone), and carried by the camera as a
:class:`~starbench.scenes.RadialDistortion` (a cubic spline through the nodes). Stars of
another colour land up to the lens's lateral colour away from it; the renderers add that
radial difference to their labels (``LensAtlas.centroid_offset`` of the star's bands minus the
reference's).
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from starbench.scenes import RadialDistortion

__all__ = ["PSF_SAMPLE_PX", "lens_distortion", "lens_psf", "reference_offset_px"]


def _reference_weights(sensor, atlas) -> np.ndarray:
    from ..renderers._lens_atlas import band_weights, spectral_bands

    _, edges = spectral_bands(sensor)
    w = band_weights(sensor, [sensor.default_bv_mag], edges)[0]
    assert w.size == atlas.wavelengths_nm.size
    return w


def _offset(atlas, weights, rho_px) -> np.ndarray:
    """The band-weighted light-centroid offset (px, radial) at pinhole radii ``rho_px`` for
    band weights (B,) (the analytic renderer's rule, ``LensAtlas.centroid_offset``)."""
    w = np.asarray(weights, dtype=float)
    if w.ndim == 1:
        w = w.reshape((-1,) + (1,) * np.ndim(rho_px))
    return atlas.centroid_offset(rho_px, w)


def reference_offset_px(sensor, rho_px) -> np.ndarray:
    """The light centroid's radial offset from the pinhole image, g(rho) - rho, for a star of the
    sensor's ``default_bv_mag`` colour.

    Parameters
    ----------
    sensor : starbench.scenes.Sensor
        A sensor with a traced lens.
    rho_px : float or array_like
        Pinhole image radii, px.

    Returns
    -------
    numpy.ndarray
        Offsets, px (positive: outward).
    """
    from ..renderers._lens_atlas import atlas_for

    atlas = atlas_for(sensor)
    return _offset(atlas, _reference_weights(sensor, atlas), np.asarray(rho_px, dtype=float))


@lru_cache(maxsize=16)
def _lens_distortion(sensor) -> RadialDistortion:
    from ..renderers._lens_atlas import atlas_for

    atlas = atlas_for(sensor)
    rho = np.asarray(atlas.radii_px, dtype=float)
    off = _offset(atlas, _reference_weights(sensor, atlas), rho)
    off[rho == 0] = 0.0  # on the axis by symmetry (the trace leaves ~1e-16 px)
    f = float(sensor.focal_length_px)
    # valid over the whole traced table (the atlas's nodes reach GRID_MARGIN_PX past the
    # frame's corner): a trail's ends beyond the corner (63 px at 10 deg/s) keep their
    # positions; beyond the last node the table is extrapolated by nothing
    valid = float(rho[-1]) / f
    wl = ", ".join(f"{w:g}" for w in atlas.wavelengths_nm)
    return RadialDistortion(tuple(rho / f), tuple((rho + off) / f), valid_radius=valid,
                            source=f"lens:{atlas.lens_name} light centroid, "
                                   f"detector {atlas.detector_distance_mm:.6f} mm, {wl} nm")


def lens_distortion(sensor) -> RadialDistortion | None:
    """The distortion of ``sensor``'s traced lens (module notes), built from the scene's PSF atlas.

    The atlas is traced once and cached on disk.

    Parameters
    ----------
    sensor : starbench.scenes.Sensor

    Returns
    -------
    starbench.scenes.RadialDistortion or None
        None for ``optics = "psf"`` (no lens).
    """
    if sensor.lens is None:
        return None
    return _lens_distortion(sensor)


#: sample spacing of the lens's PSF grid (px): the atlas's fine cells (CELL_PX)
PSF_SAMPLE_PX = 0.125


def _deposit_cic(t, r, m, sample_px: float, half: int) -> np.ndarray:
    """(2 half + 1)^2 stamp (rows radial, columns tangential) of point masses at (t, r) px by
    cloud in cell on a ``sample_px`` lattice centred on 0: each mass shared bilinearly among
    its 4 nearest samples, which keeps the mass and the first moment exactly."""
    n = 2 * half + 1
    out = np.zeros((n, n))
    u = t / sample_px + half
    v = r / sample_px + half
    j0 = np.floor(u).astype(np.int64)
    i0 = np.floor(v).astype(np.int64)
    fu = u - j0
    fv = v - i0
    for di, wi in ((0, 1.0 - fv), (1, fv)):
        for dj, wj in ((0, 1.0 - fu), (1, fu)):
            np.add.at(out, (i0 + di, j0 + dj), m * wi * wj)
    return out


@lru_cache(maxsize=16)
def _lens_psf(sensor):
    from starbench.scenes import PSFGrid

    from ..renderers._lens_atlas import atlas_for

    atlas = atlas_for(sensor)
    w = _reference_weights(sensor, atlas)
    rho = np.asarray(atlas.radii_px, dtype=float)
    off = _offset(atlas, w, rho)
    off[rho == 0] = 0.0
    cells = [atlas.psf_cells(i, w, 0) for i in range(rho.size)]
    far = max(float(np.max(np.abs(c[:, :2]))) for c in cells)
    half = int(math.ceil(far / PSF_SAMPLE_PX)) + 2
    stamps = np.stack([_deposit_cic(c[:, 0], c[:, 1], c[:, 2], PSF_SAMPLE_PX, half)
                       for c in cells])
    wl = ", ".join(f"{v:g}" for v in atlas.wavelengths_nm)
    band = (f"lens:{atlas.lens_name} traced PSF, {wl} nm, bands weighted for B-V = "
            f"{sensor.default_bv_mag:g}" if atlas.wavelengths_nm.size > 1
            else f"lens:{atlas.lens_name} traced PSF, {wl} nm")
    cam_pp = ((sensor.width_px - 1) / 2.0, (sensor.height_px - 1) / 2.0)
    return PSFGrid(rho + off, stamps, PSF_SAMPLE_PX, cam_pp, band=band)


def lens_psf(sensor):
    """The local PSF of ``sensor``'s traced lens as a :class:`~starbench.scenes.PSFGrid`, None
    for ``optics = "psf"``.

    One stamp per atlas node (:func:`starbench.sim.atlas_for`, the renderer's own sequential
    trace): the node's rays binned in the atlas's fine cells, bands weighted as for the
    camera's distortion (the sensor's ``default_bv_mag`` colour), laid on a
    :data:`PSF_SAMPLE_PX` lattice by cloud in cell (mass and centroid kept exactly), centred on
    the rays' centroid; the node's field position is its light centroid's image radius
    rho + offset(rho) (the distortion's g(rho)).

    Parameters
    ----------
    sensor : starbench.scenes.Sensor

    Returns
    -------
    starbench.scenes.PSFGrid or None
    """
    if sensor.lens is None:
        return None
    return _lens_psf(sensor)

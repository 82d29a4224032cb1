"""The values processing takes, built by a Scene or by hand: :class:`Camera`, :class:`Rate`,
:class:`Calibration`, and the :class:`BrownConrady` lens distortion a camera carries.

Conventions (docs/conventions.md):

- Sensor frame: z along the boresight (out of the lens, towards the sky), x towards the right
  of the displayed image (+column), y towards its bottom (+row); right-handed.
- Pixel coordinates: the centre of pixel (row i, column j) is at (x = j, y = i). The
  principal point defaults to the image centre ((W - 1)/2, (H - 1)/2).
- Projection: x = cx + f_px X/Z, y = cy + f_px Y/Z with f_px = focal length / pixel pitch.
- Lens distortion (optional): Brown-Conrady (Brown 1966, the OpenCV convention) on the
  normalised image coordinates (x, y) = (X/Z, Y/Z), r^2 = x^2 + y^2:

      x_d = x (1 + k1 r^2 + k2 r^4) + 2 p1 x y + p2 (r^2 + 2 x^2)
      y_d = y (1 + k1 r^2 + k2 r^4) + p1 (r^2 + 2 y^2) + 2 p2 x y

  then x = cx + f_px x_d, y = cy + f_px y_d. The inverse has no closed form: Newton's method
  on the map above, to ``UNDISTORT_TOL`` in normalised coordinates.
- Or a tabulated radial distortion (:class:`RadialDistortion`, a traced lens's: the image of
  a star's light centroid at undistorted radius r lies at radius g(r) in the same azimuth,
  g a cubic spline through nodes), for maps that a low-order polynomial does not follow.
- Read-out: global (every row integrates over [0, T]) or rolling (row y over
  [t_row(y), t_row(y) + T], t_row(y) = line time x (y - first row), the first row 0 reading
  "down", H - 1 reading "up").
- Angular rate: rad/s, sensor frame, everywhere inside the code; deg/s only at the edges
  (:meth:`Rate.from_deg_s`, configs, the CLI).
"""

from __future__ import annotations

import math
from dataclasses import KW_ONLY, dataclass

import numpy as np

from ._errors import ConfigError
from ._psf_grid import PSFGrid

__all__ = ["AXES", "BrownConrady", "Calibration", "Camera", "RadialDistortion", "Rate",
           "UNDISTORT_TOL", "parse_axis"]

#: the inversion's tolerance on the distorted normalised coordinates (|residual| of the
#: forward map, dimensionless; 1e-12 x f_px = 4e-9 px for star1000)
UNDISTORT_TOL = 1e-12
_UNDISTORT_ITERATIONS = 50
#: points on the segment from the axis to a root where the Jacobian must be > 0
_FOLD_CHECKS = 16


@dataclass(frozen=True)
class BrownConrady:
    """Brown-Conrady lens distortion (Brown 1966, "Decentering distortion of lenses",
    Photogramm. Eng. 32:444; the OpenCV convention): radial k1, k2 and tangential
    (decentering) p1, p2 on normalised image coordinates (module notes for the equations).
    All dimensionless.

    ``valid_radius``: the undistorted normalised radius up to which the polynomial stands
    for the lens (``Sensor.distortion_field_radius``: one-to-one, its image covering the
    frame); beyond it :meth:`distort` gives NaN, so that sky folded back by the polynomial
    outside its range is not imaged."""

    k1: float = 0.0
    k2: float = 0.0
    p1: float = 0.0
    p2: float = 0.0
    valid_radius: float = math.inf

    @property
    def is_identity(self) -> bool:
        return self.k1 == 0.0 and self.k2 == 0.0 and self.p1 == 0.0 and self.p2 == 0.0

    def distort(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """Undistorted normalised (x, y) -> distorted (x_d, y_d) (module notes).

        Parameters
        ----------
        x, y : array_like
            Undistorted normalised image coordinates (X/Z, Y/Z), broadcast together.

        Returns
        -------
        x_d : numpy.ndarray
        y_d : numpy.ndarray
            Distorted normalised coordinates.
        """
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        r2 = x * x + y * y
        radial = 1.0 + r2 * (self.k1 + self.k2 * r2)
        xd = x * radial + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x)
        yd = y * radial + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y
        if math.isfinite(self.valid_radius):
            out = r2 > self.valid_radius ** 2
            xd = np.where(out, np.nan, xd)
            yd = np.where(out, np.nan, yd)
        return xd, yd

    def jacobian(self, x, y) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The Jacobian of :meth:`distort` at (x, y).

        Parameters
        ----------
        x, y : array_like
            Undistorted normalised image coordinates (X/Z, Y/Z), broadcast together.

        Returns
        -------
        dxd_dx, dxd_dy, dyd_dx, dyd_dy : numpy.ndarray
            Its four entries, row by row.
        """
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        k1, k2, p1, p2 = self.k1, self.k2, self.p1, self.p2
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + k2 * r2)
        dradial = 2.0 * k1 + 4.0 * k2 * r2  # d radial / d(x) = x dradial
        a = radial + x * x * dradial + 2.0 * p1 * y + 6.0 * p2 * x
        b = x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
        c = x * y * dradial + 2.0 * p1 * x + 2.0 * p2 * y
        d = radial + y * y * dradial + 6.0 * p1 * y + 2.0 * p2 * x
        return a, b, c, d

    def undistort(self, xd, yd) -> tuple[np.ndarray, np.ndarray]:
        """Distorted normalised (x_d, y_d) -> undistorted (x, y).

        Newton's method on :meth:`distort` from x = x_d, until the forward map's residual is below
        ``UNDISTORT_TOL``. Points where it does not converge, or converges to a root beyond the
        map's fold (the Jacobian determinant <= 0 somewhere on 16 points from the axis to the
        root: outside the region where the map is one-to-one), give NaN.

        Parameters
        ----------
        xd, yd : array_like
            Distorted normalised coordinates.

        Returns
        -------
        x : numpy.ndarray
        y : numpy.ndarray
            Undistorted normalised coordinates (NaN where not invertible).
        """
        xd = np.asarray(xd, dtype=float)
        yd = np.asarray(yd, dtype=float)
        xd, yd = np.broadcast_arrays(xd, yd)
        x = xd.copy()
        y = yd.copy()
        if self.is_identity:
            return x, y
        for _ in range(_UNDISTORT_ITERATIONS):
            fx, fy = self.distort(x, y)
            ex, ey = fx - xd, fy - yd
            with np.errstate(invalid="ignore"):
                if not np.any(np.hypot(ex, ey) > UNDISTORT_TOL):
                    break
            a, b, c, d = self.jacobian(x, y)
            with np.errstate(divide="ignore", invalid="ignore"):
                det = a * d - b * c
                x = x - (d * ex - b * ey) / det
                y = y - (a * ey - c * ex) / det
        fx, fy = self.distort(x, y)
        with np.errstate(invalid="ignore"):
            bad = ~(np.hypot(fx - xd, fy - yd) <= UNDISTORT_TOL)
            # a root beyond the map's fold is not the lens' inverse: the Jacobian determinant
            # must stay > 0 on the way out from the axis to it
            for frac in np.linspace(1.0 / _FOLD_CHECKS, 1.0, _FOLD_CHECKS):
                a, b, c, d = self.jacobian(frac * x, frac * y)
                bad |= ~(a * d - b * c > 0)
        x = np.where(bad, np.nan, x)
        y = np.where(bad, np.nan, y)
        return x, y


#: Newton steps of the radial inversion (the spline's map is monotone: converges in a few)
_RADIAL_ITERATIONS = 60


@dataclass(frozen=True)
class RadialDistortion:
    """A rotationally symmetric distortion given as a table: a direction at undistorted
    normalised radius r = |(X/Z, Y/Z)| images at normalised radius g(r) in the same azimuth,
    g the cubic spline (scipy ``CubicSpline``, not-a-knot) through ``(radius[i],
    distorted_radius[i])`` continued as an odd function through 0 (g(-r) = -g(r), so g is
    smooth on the axis). A traced lens's camera carries one (``starbench.sim.lens_distortion``:
    the nodes are its PSF atlas's, the values its traced light centroids), because its
    distortion has a kink where vignetting sets in that no few-term polynomial follows to
    0.01 px (Brown-Conrady k1, k2 leave 0.1 px on the double Gauss of star1000_lens).

    Parameters
    ----------
    radius : tuple of float
        Undistorted normalised node radii, increasing, the first 0.
    distorted_radius : tuple of float
        g at the nodes (the first 0); g must increase (one-to-one).
    valid_radius : float, optional
        Beyond this undistorted radius :meth:`distort` gives NaN; default the last node.
    source : str
        Where the table came from (for the record).
    """

    radius: tuple
    distorted_radius: tuple
    valid_radius: float = math.nan
    source: str = ""

    def __post_init__(self):
        r = np.asarray(self.radius, dtype=float).ravel()
        g = np.asarray(self.distorted_radius, dtype=float).ravel()
        if (r.size < 4 or r.shape != g.shape or not np.all(np.isfinite(r))
                or not np.all(np.isfinite(g)) or r[0] != 0 or g[0] != 0
                or np.any(np.diff(r) <= 0) or np.any(np.diff(g) <= 0)):
            msg = ("RadialDistortion: radius and distorted_radius must be >= 4 finite, "
                   "increasing nodes starting at (0, 0) (dimensionless), got "
                   f"{r.size} radii from {r[:1]} and {g.size} values from {g[:1]}")
            raise ValueError(msg)
        object.__setattr__(self, "radius", tuple(float(v) for v in r))
        object.__setattr__(self, "distorted_radius", tuple(float(v) for v in g))
        vr = float(r[-1]) if math.isnan(self.valid_radius) else float(self.valid_radius)
        if not 0 < vr <= r[-1]:
            msg = f"RadialDistortion: valid_radius must be in (0, {r[-1]:g}], got {vr!r}"
            raise ValueError(msg)
        object.__setattr__(self, "valid_radius", vr)

    @property
    def is_identity(self) -> bool:
        return self.radius == self.distorted_radius

    @property
    def _spline(self):
        from scipy.interpolate import CubicSpline

        spl = self.__dict__.get("_spl")
        if spl is None:
            r = np.asarray(self.radius)
            g = np.asarray(self.distorted_radius)
            spl = CubicSpline(np.r_[-r[:0:-1], r], np.r_[-g[:0:-1], g])
            self.__dict__["_spl"] = spl
        return spl

    def radial(self, r) -> np.ndarray:
        """g(r): the distorted normalised radius of undistorted radius ``r``.

        Parameters
        ----------
        r : array_like
            Undistorted normalised radius (tan of the field angle).

        Returns
        -------
        numpy.ndarray
            g(r); NaN beyond ``valid_radius``.
        """
        r = np.asarray(r, dtype=float)
        return np.where(np.abs(r) <= self.valid_radius, self._spline(r), np.nan)

    def _scale(self, r):
        """(g(r)/r, g'(r)) with the limit g'(0) on the axis."""
        spl = self._spline
        d1 = spl(r, 1)
        with np.errstate(invalid="ignore", divide="ignore"):
            s = np.where(r > 0, spl(r) / np.where(r > 0, r, 1.0), d1)
        return s, d1

    def distort(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """Undistorted normalised (x, y) -> distorted (x_d, y_d) = (x, y) g(r) / r.

        Parameters
        ----------
        x, y : array_like
            Undistorted normalised image coordinates (X/Z, Y/Z), broadcast together.

        Returns
        -------
        x_d : numpy.ndarray
        y_d : numpy.ndarray
            Distorted normalised coordinates.
        """
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        r = np.hypot(x, y)
        s, _ = self._scale(r)
        s = np.where(r <= self.valid_radius, s, np.nan)
        return x * s, y * s

    def jacobian(self, x, y) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The Jacobian of :meth:`distort`: s I + (g' - s) u u^T with s = g/r and u the unit radial
        direction.

        Parameters
        ----------
        x, y : array_like
            Undistorted normalised image coordinates (X/Z, Y/Z), broadcast together.

        Returns
        -------
        dxd_dx, dxd_dy, dyd_dx, dyd_dy : numpy.ndarray
            Its four entries, row by row.
        """
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        r = np.hypot(x, y)
        s, d1 = self._scale(r)
        with np.errstate(invalid="ignore", divide="ignore"):
            ux = np.where(r > 0, x / np.where(r > 0, r, 1.0), 1.0)
            uy = np.where(r > 0, y / np.where(r > 0, r, 1.0), 0.0)
        e = d1 - s
        return s + e * ux * ux, e * ux * uy, e * ux * uy, s + e * uy * uy

    def undistort(self, xd, yd) -> tuple[np.ndarray, np.ndarray]:
        """Distorted normalised (x_d, y_d) -> undistorted (x, y).

        Newton's method on g(r) = |(x_d, y_d)| to ``UNDISTORT_TOL``.

        Parameters
        ----------
        xd, yd : array_like
            Distorted normalised coordinates.

        Returns
        -------
        x : numpy.ndarray
        y : numpy.ndarray
            Undistorted normalised coordinates (NaN beyond g(``valid_radius``)).
        """
        xd, yd = np.broadcast_arrays(np.asarray(xd, dtype=float), np.asarray(yd, dtype=float))
        rd = np.hypot(xd, yd)
        spl = self._spline
        r = rd / float(spl(0.0, 1))
        for _ in range(_RADIAL_ITERATIONS):
            e = spl(r) - rd
            with np.errstate(invalid="ignore"):
                if not np.any(np.abs(e) > UNDISTORT_TOL):
                    break
            r = r - e / spl(r, 1)
        with np.errstate(invalid="ignore", divide="ignore"):
            bad = ~(np.abs(spl(r) - rd) <= UNDISTORT_TOL) | ~(r <= self.valid_radius)
            s = np.where(rd > 0, r / np.where(rd > 0, rd, 1.0), 1.0 / float(spl(0.0, 1)))
        s = np.where(bad, np.nan, s)
        return xd * s, yd * s


#: the named rotation axes of the sensor frame
AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}


def parse_axis(axis) -> tuple[float, float, float]:
    """The one parser of a rotation axis (sensor frame).

    Parameters
    ----------
    axis : str or array_like (3,)
        ``'x'``, ``'y'``, ``'z'``, ``'X,Y,Z'`` or a 3-vector (not zero).

    Returns
    -------
    tuple of float
        The unit 3-vector.

    Raises
    ------
    ConfigError
        Anything else (a ``ValueError``; the message names the allowed values).
    """
    if isinstance(axis, str):
        key = axis.strip().lower()
        if key in AXES:
            return AXES[key]
        try:
            axis = [float(p) for p in key.split(",")]
        except ValueError:
            msg = f"axis must be one of ['x', 'y', 'z'] or 'X,Y,Z', got {axis!r}"
            raise ConfigError(msg) from None
    try:
        vec = np.asarray(axis, dtype=float).reshape(-1)
    except (TypeError, ValueError):
        msg = f"axis must be one of ['x', 'y', 'z'], 'X,Y,Z' or a 3-vector, got {axis!r}"
        raise ConfigError(msg) from None
    if vec.size != 3 or not np.all(np.isfinite(vec)) or not np.any(vec):
        msg = f"axis must be a finite, non-zero 3-vector, got {axis!r}"
        raise ConfigError(msg)
    with np.errstate(over="ignore", under="ignore"):
        norm = np.linalg.norm(vec)
    if not 1e-150 < norm < 1e150:  # (1e308, 1e308, 0): the norm overflows; scale to ~1 first
        vec = vec / np.abs(vec).max()
        norm = np.linalg.norm(vec)
    vec = vec / norm
    return (float(vec[0]), float(vec[1]), float(vec[2]))


_READOUTS = ("global", "rolling")
_READOUT_DIRECTIONS = ("down", "up")


def _positive(name: str, value, unit: str, *, allow_zero: bool = False) -> float:
    v = float(value) if isinstance(value, int | float | np.integer | np.floating) else math.nan
    if isinstance(value, bool) or not math.isfinite(v) or v < 0 or (v == 0 and not allow_zero):
        op = ">=" if allow_zero else ">"
        msg = f"{name} must be {op} 0 {unit}, got {value!r}"
        raise ValueError(msg)
    return v


class RowTiming:
    """Row timing of a read-out, for any class with ``height_px``, ``line_time_s`` (0 for a
    global shutter) and ``readout_direction`` ('down' | 'up'): the Camera and the Sensor."""

    @property
    def first_row(self) -> int:
        """The row read first (its window is [0, T]): 0 reading down, H - 1 reading up."""
        return 0 if self.readout_direction == "down" else self.height_px - 1

    @property
    def row_time_rate_s_px(self) -> float:
        """d t_row / d y (s per px of row): +line time reading down, -line time up."""
        return self.line_time_s if self.readout_direction == "down" else -self.line_time_s

    def row_start_s(self, y_px):
        """When the row at (continuous) row coordinate ``y_px`` starts integrating, in s
        after the first row: line time x (y - first row) reading down, x (first row - y)
        reading up; 0 for a global shutter. Its window is [row_start_s, row_start_s + T]."""
        return self.row_time_rate_s_px * (np.asarray(y_px, dtype=float) - self.first_row)


@dataclass(frozen=True)
class Camera(RowTiming):
    """A star sensor's camera as processing sees it: intrinsics, lens distortion, read-out.

    Parameters
    ----------
    width_px, height_px : int
        Frame size.
    focal_length_px : float
        Focal length over pixel pitch (> 0).
    distortion : BrownConrady or RadialDistortion, optional
        Lens distortion; None (or the identity) is the ideal pinhole.
    principal_point_px : (float, float), optional
        (cx, cy); default the frame centre ((W - 1)/2, (H - 1)/2).
    pixel_pitch_um : float, optional
        Pixel pitch, for ``focal_length_mm``.
    exposure_s : float, optional
        Exposure time T (needed for motion blur).
    readout : {'global', 'rolling'}
        Shutter; with 'rolling' row y opens ``line_time_s`` per row after the first.
    line_time_s : float
        Row-to-row delay of a rolling read-out (0 for a global shutter).
    readout_direction : {'down', 'up'}
        The row read first: 0 ('down') or H - 1 ('up').
    psf_sigma_px : float
        Gaussian sigma of the static optical PSF (the matched trail filter's width).
    dynamic_range_deg_s : float
        The rate up to which the sensor's blurred frames are processed as they are (Table 1:
        2 deg/s; the paper's ``auto`` rule restores above it).
    psf : PSFGrid, optional
        The local PSF over the field (a traced lens's, ``starbench.sim.lens_psf``, or one
        built from measured PSFs); with it the static frames' centroids are the PSF fit's
        light centroids (centroid method ``psf_fit``).
    """

    width_px: int
    height_px: int
    focal_length_px: float
    distortion: BrownConrady | RadialDistortion | None = None
    _: KW_ONLY
    principal_point_px: tuple[float, float] | None = None
    pixel_pitch_um: float | None = None
    exposure_s: float | None = None
    readout: str = "global"
    line_time_s: float = 0.0
    readout_direction: str = "down"
    psf_sigma_px: float = 1.0
    dynamic_range_deg_s: float = 2.0
    psf: PSFGrid | None = None

    def __post_init__(self):
        for name in ("width_px", "height_px"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
                msg = f"{name} must be a whole number >= 1 px, got {v!r}"
                raise ValueError(msg)
            object.__setattr__(self, name, int(v))
        object.__setattr__(self, "focal_length_px",
                           _positive("focal_length_px", self.focal_length_px, "px"))
        if self.principal_point_px is None:
            pp = ((self.width_px - 1) / 2.0, (self.height_px - 1) / 2.0)
        else:
            try:
                pp = tuple(float(v) for v in self.principal_point_px)
            except (TypeError, ValueError):
                pp = ()
            if len(pp) != 2 or not all(map(math.isfinite, pp)):
                msg = (f"principal_point_px must be two finite numbers (cx, cy) px, got "
                       f"{self.principal_point_px!r}")
                raise ValueError(msg)
        object.__setattr__(self, "principal_point_px", pp)
        if self.pixel_pitch_um is not None:
            object.__setattr__(self, "pixel_pitch_um",
                               _positive("pixel_pitch_um", self.pixel_pitch_um, "um"))
        if self.exposure_s is not None:
            object.__setattr__(self, "exposure_s", _positive("exposure_s", self.exposure_s, "s"))
        if self.readout not in _READOUTS:
            msg = f"readout must be one of {sorted(_READOUTS)}, got {self.readout!r}"
            raise ValueError(msg)
        if self.readout_direction not in _READOUT_DIRECTIONS:
            msg = (f"readout_direction must be one of {sorted(_READOUT_DIRECTIONS)}, "
                   f"got {self.readout_direction!r}")
            raise ValueError(msg)
        lt = _positive("line_time_s", self.line_time_s, "s", allow_zero=True)
        if self.readout == "global" and lt != 0:
            msg = f"line_time_s must be 0 s for readout='global', got {self.line_time_s!r}"
            raise ValueError(msg)
        object.__setattr__(self, "line_time_s", lt)
        object.__setattr__(self, "psf_sigma_px",
                           _positive("psf_sigma_px", self.psf_sigma_px, "px", allow_zero=True))
        object.__setattr__(self, "dynamic_range_deg_s",
                           _positive("dynamic_range_deg_s", self.dynamic_range_deg_s, "deg/s"))
        if self.psf is not None and not isinstance(self.psf, PSFGrid):
            msg = f"psf must be a starbench.scenes.PSFGrid or None, got {type(self.psf).__name__}"
            raise ValueError(msg)

    # ------------------------------------------------------------------ geometry
    @property
    def cx(self) -> float:
        return self.principal_point_px[0]

    @property
    def cy(self) -> float:
        return self.principal_point_px[1]

    @property
    def focal_length_mm(self) -> float | None:
        """Focal length in mm (None without ``pixel_pitch_um``)."""
        if self.pixel_pitch_um is None:
            return None
        return self.focal_length_px * self.pixel_pitch_um / 1000.0

    @property
    def is_distorted(self) -> bool:
        return self.distortion is not None and not self.distortion.is_identity

    def project(self, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Sensor-frame directions -> pixel (x, y), through the distortion when the camera has one.

        Parameters
        ----------
        v : numpy.ndarray, shape (..., 3)
            Directions in the sensor frame (need not be unit vectors).

        Returns
        -------
        x_px : numpy.ndarray
        y_px : numpy.ndarray
            Pixel coordinates (NaN where Z <= 0: behind the camera).
        """
        v = np.asarray(v, dtype=float)
        z = v[..., 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = np.where(z > 0, 1.0 / z, np.nan)
        if self.is_distorted:
            xd, yd = self.distortion.distort(v[..., 0] * inv, v[..., 1] * inv)
            return self.cx + self.focal_length_px * xd, self.cy + self.focal_length_px * yd
        return self.cx + self.focal_length_px * v[..., 0] * inv, (
            self.cy + self.focal_length_px * v[..., 1] * inv
        )

    def normalised(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """Pixel (x, y) -> undistorted normalised image coordinates (X/Z, Y/Z).

        Parameters
        ----------
        x, y : array_like
            Pixel coordinates.

        Returns
        -------
        xn : numpy.ndarray
        yn : numpy.ndarray
            Normalised coordinates (NaN where the distortion's inversion does not converge).
        """
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        xn = (x - self.cx) / self.focal_length_px
        yn = (y - self.cy) / self.focal_length_px
        if self.is_distorted:
            return self.distortion.undistort(xn, yn)
        return np.broadcast_arrays(xn, yn)

    def unproject(self, x, y) -> np.ndarray:
        """Pixel (x, y) -> unit sensor-frame directions, the distortion inverted
        (:meth:`BrownConrady.undistort`, to ``UNDISTORT_TOL``).

        Parameters
        ----------
        x, y : array_like
            Pixel coordinates.

        Returns
        -------
        numpy.ndarray, shape (..., 3)
            Unit directions.
        """
        xn, yn = self.normalised(x, y)
        v = np.stack([xn, yn, np.ones(np.shape(xn))], axis=-1)
        return v / np.linalg.norm(v, axis=-1, keepdims=True)

    def undistort_px(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """Pixel (x, y) -> where the ideal pinhole of this focal length images the same direction.

        Parameters
        ----------
        x, y : array_like
            Pixel coordinates (distorted, as in the image).

        Returns
        -------
        x_px : numpy.ndarray
        y_px : numpy.ndarray
            Pinhole pixel coordinates (unchanged without a distortion).
        """
        if not self.is_distorted:
            return (np.array(x, dtype=float, copy=True), np.array(y, dtype=float, copy=True))
        xn, yn = self.normalised(x, y)
        return self.cx + self.focal_length_px * xn, self.cy + self.focal_length_px * yn

    # ------------------------------------------------------------------ read-out timing
    def exposure(self) -> float:
        """``exposure_s``, or a ValueError naming it when the camera has none."""
        if self.exposure_s is None:
            msg = "camera.exposure_s must be given (s) for motion blur and read-out timing"
            raise ValueError(msg)
        return self.exposure_s

    @property
    def reference_time_s(self) -> float:
        """The frame's reference instant (mid-frame): the middle of T + (H - 1) x line time."""
        return 0.5 * (self.exposure() + (self.height_px - 1) * self.line_time_s)


@dataclass(frozen=True)
class Rate:
    """The sensor's angular velocity over one exposure, in the sensor frame, with its 1-sigma
    uncertainty (e.g. a gyro's). Build it in rad/s, or with :meth:`from_deg_s`.

    Parameters
    ----------
    omega_rad_s : (float, float, float)
        Angular-velocity vector, rad/s (``axis='z'`` is roll about the boresight).
    sigma_rad_s : float
        1-sigma uncertainty of each component, rad/s (0: known exactly).
    """

    omega_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    sigma_rad_s: float = 0.0

    def __post_init__(self):
        try:
            w = np.asarray(self.omega_rad_s, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            w = np.full(0, np.nan)
        if w.size != 3 or not np.all(np.isfinite(w)):
            msg = (f"omega_rad_s must be a finite 3-vector (rad/s, sensor frame), got "
                   f"{self.omega_rad_s!r}")
            raise ValueError(msg)
        object.__setattr__(self, "omega_rad_s", (float(w[0]), float(w[1]), float(w[2])))
        object.__setattr__(self, "sigma_rad_s",
                           _positive("sigma_rad_s", self.sigma_rad_s, "rad/s", allow_zero=True))

    @classmethod
    def from_deg_s(cls, omega_deg_s: float, axis="z", *, sigma_deg_s: float = 0.0) -> Rate:
        """A rate of ``omega_deg_s`` about ``axis``, in the code's unit (rad/s).

        Parameters
        ----------
        omega_deg_s : float
            Angular speed, deg/s.
        axis : str or array_like
            'x', 'y', 'z', 'X,Y,Z' or a 3-vector (:func:`starbench.scenes.parse_axis`).
        sigma_deg_s : float
            1-sigma uncertainty per component, deg/s.

        Returns
        -------
        Rate
        """
        w = float(omega_deg_s)
        if not math.isfinite(w):
            msg = f"omega_deg_s must be finite (deg/s), got {omega_deg_s!r}"
            raise ValueError(msg)
        s = float(sigma_deg_s)
        if not (math.isfinite(s) and s >= 0):
            msg = f"sigma_deg_s must be >= 0 deg/s, got {sigma_deg_s!r}"
            raise ValueError(msg)
        return cls(np.radians(w) * np.asarray(parse_axis(axis)), math.radians(s))

    @property
    def vector(self) -> np.ndarray:
        """``omega_rad_s`` as an array (3,)."""
        return np.asarray(self.omega_rad_s, dtype=float)

    @property
    def magnitude_rad_s(self) -> float:
        return float(np.linalg.norm(self.vector))

    @property
    def magnitude_deg_s(self) -> float:
        return math.degrees(self.magnitude_rad_s)


@dataclass(frozen=True, eq=False)
class Calibration:
    """The on-board calibration frames of a sensor (:func:`starbench.processing.calibrate`):
    ``(frame - dark_dn) / flat + pedestal_dn``. A scene's come from
    :func:`starbench.sim.calibration_for`; a real sensor's are its own master frames.

    Parameters
    ----------
    dark_dn : ndarray (H, W), optional
        Master dark in DN (bias included).
    flat : ndarray (H, W), optional
        Master flat, relative response with mean ~1 (> 0).
    pedestal_dn : float
        Added back after the subtraction (the bias, to keep the frame's DN scale).
    """

    dark_dn: np.ndarray | None = None
    flat: np.ndarray | None = None
    pedestal_dn: float = 0.0

    def __post_init__(self):
        object.__setattr__(self, "pedestal_dn",
                           _positive("pedestal_dn", self.pedestal_dn, "DN", allow_zero=True))

    @property
    def kind(self) -> str:
        """'none', 'dark', 'flat' or 'dark+flat': which frames are applied."""
        parts = [n for n, a in (("dark", self.dark_dn), ("flat", self.flat)) if a is not None]
        return "+".join(parts) or "none"

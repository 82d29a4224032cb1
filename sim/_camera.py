"""Pinhole camera model and star tracks over the exposure.

Conventions (README, "Conventions"):

- Sensor frame: z along the boresight (out of the lens, towards the sky), x towards the right
  of the displayed image (+column), y towards its bottom (+row); right-handed.
- Pixel coordinates: the centre of pixel (row i, column j) is at (x = j, y = i); pixel (i, j)
  covers [j - 0.5, j + 0.5) x [i - 0.5, i + 0.5). The principal point is the image centre
  ((W - 1)/2, (H - 1)/2).
- Projection: x = cx + f_px X/Z, y = cy + f_px Y/Z with f_px = focal length / pixel pitch.
  The image is the sky as seen (not mirrored): at roll 0 north is up, east is left.
- Lens distortion (optional, ``Sensor.distortion_*``): Brown-Conrady (Brown 1966, the OpenCV
  convention) on the normalised image coordinates (x, y) = (X/Z, Y/Z), r^2 = x^2 + y^2:

      x_d = x (1 + k1 r^2 + k2 r^4) + 2 p1 x y + p2 (r^2 + 2 x^2)
      y_d = y (1 + k1 r^2 + k2 r^4) + p1 (r^2 + 2 y^2) + 2 p2 x y

  then x = cx + f_px x_d, y = cy + f_px y_d. The inverse (``unproject``) has no closed form:
  Newton's method on the map above, to ``UNDISTORT_TOL`` in normalised coordinates.
- Motion: the sensor turns with a constant angular velocity omega (rad/s, sensor frame). A fixed
  star's direction in the sensor frame then obeys dv/dt = -omega x v, so
  v(t) = R(-omega t) v(0): stars move opposite to the sensor's turn (paper, Sec. 4.1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["BrownConrady", "PinholeCamera", "UNDISTORT_TOL", "star_rotation", "track_px"]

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
        """Undistorted normalised (x, y) -> distorted (x_d, y_d) (module notes)."""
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
        """(d x_d/dx, d x_d/dy, d y_d/dx, d y_d/dy) of :meth:`distort` at (x, y)."""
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
        """Distorted normalised (x_d, y_d) -> undistorted (x, y): Newton's method on
        :meth:`distort` from x = x_d, until the forward map's residual is below
        ``UNDISTORT_TOL``. Points where it does not converge, or converges to a root beyond
        the map's fold (the Jacobian determinant <= 0 somewhere on 16 points from the axis to
        the root: outside the region where the map is one-to-one), give NaN."""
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


@dataclass(frozen=True)
class PinholeCamera:
    """A pinhole camera in pixel units, with optional Brown-Conrady lens distortion
    (``distortion``: None or the identity is the ideal pinhole; module notes)."""

    width_px: int
    height_px: int
    focal_length_px: float
    distortion: BrownConrady | None = None

    @property
    def is_distorted(self) -> bool:
        return self.distortion is not None and not self.distortion.is_identity

    @property
    def cx(self) -> float:
        return (self.width_px - 1) / 2.0

    @property
    def cy(self) -> float:
        return (self.height_px - 1) / 2.0

    def project(self, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Sensor-frame directions (..., 3) -> pixel (x, y), distorted when the camera has a
        distortion. Z <= 0 gives NaN."""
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
        """Pixel (x, y) -> undistorted normalised image coordinates (X/Z, Y/Z) (NaN where the
        distortion's inversion does not converge)."""
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        xn = (x - self.cx) / self.focal_length_px
        yn = (y - self.cy) / self.focal_length_px
        if self.is_distorted:
            return self.distortion.undistort(xn, yn)
        return np.broadcast_arrays(xn, yn)

    def unproject(self, x, y) -> np.ndarray:
        """Pixel (x, y) -> unit sensor-frame directions (..., 3), the distortion inverted
        (:meth:`BrownConrady.undistort`, to ``UNDISTORT_TOL``)."""
        xn, yn = self.normalised(x, y)
        v = np.stack([xn, yn, np.ones(np.shape(xn))], axis=-1)
        return v / np.linalg.norm(v, axis=-1, keepdims=True)

    def undistort_px(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """Pixel (x, y) -> where the ideal pinhole of this focal length would image the same
        direction (the distortion removed; unchanged without one)."""
        if not self.is_distorted:
            return (np.array(x, dtype=float, copy=True), np.array(y, dtype=float, copy=True))
        xn, yn = self.normalised(x, y)
        return self.cx + self.focal_length_px * xn, self.cy + self.focal_length_px * yn


def star_rotation(omega_rad_s: np.ndarray, t_s):
    """Rotation taking a fixed star's sensor-frame direction at t = 0 to time t: R(-omega t)
    (a scipy ``Rotation``, imported here: rendering itself does not need scipy.spatial)."""
    from scipy.spatial.transform import Rotation

    omega = np.asarray(omega_rad_s, dtype=float).reshape(3)
    t = np.atleast_1d(np.asarray(t_s, dtype=float))
    return Rotation.from_rotvec(-t[:, None] * omega[None, :])


def track_px(camera: PinholeCamera, v0: np.ndarray, omega_rad_s: np.ndarray, t_s) -> tuple[
        np.ndarray, np.ndarray]:
    """Exact focal-plane track of stars v0 (n, 3) at times t (m,): arrays (n, m) of x, y."""
    v0 = np.atleast_2d(np.asarray(v0, dtype=float))
    mats = star_rotation(omega_rad_s, t_s).as_matrix()  # (m, 3, 3)
    v = np.einsum("mij,nj->nmi", mats, v0)
    return camera.project(v)

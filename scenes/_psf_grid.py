"""The local PSF of a rotationally symmetric camera as plain data (:class:`PSFGrid`): what a
PSF-fitting centroid needs to measure a star's light centroid where the PSF is not a Gaussian
(coma, vignetting; issue 27, deliverable 4).

The grid is one radial line of the field: node k sits at image radius ``radii_px[k]`` from the
principal point (the radius of the star's light centroid on the detector, where a detection
lands), and its stamp is the PSF there in the star's own frame: columns along the tangential
direction, rows along the radial one (outward), sampled every ``sample_px`` px (a fraction of
a pixel: the PSF before the pixels integrate it), normalised to unit sum, and with its light
centroid at the stamp's centre ``((n - 1) / 2, (n - 1) / 2)`` samples. A star at azimuth phi
about the principal point sees the stamp turned by phi: the radial axis along (cos phi,
sin phi), the tangential one along (-sin phi, cos phi). Between nodes the PSF is the linear
blend of the two neighbours' (centroid-centred, so the blend keeps the centroid).

A lens scene's camera carries the grid traced from its PSF atlas (``starbench.sim.lens_psf``);
a real camera's can be built from measured PSFs (stacked, centred stars at a few radii).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["PSFGrid"]


@dataclass(frozen=True, eq=False)
class PSFGrid:
    """Local PSF stamps along one radius of a rotationally symmetric camera (module notes).

    Parameters
    ----------
    radii_px : array_like (N,)
        Image radii of the nodes (px from the principal point, the light centroid's radius),
        increasing, N >= 1.
    stamps : array_like (N, n, n)
        The PSF at each node: rows radial (outward), columns tangential, sample spacing
        ``sample_px``; each is normalised here to unit sum and must have its centroid at the
        centre sample (within 1e-3 of a sample; recentre a measured PSF before).
    sample_px : float
        Sample spacing (px), in (0, 1].
    principal_point_px : (float, float)
        (cx, cy), the centre of the radial symmetry.
    band : str
        What light the stamps hold (a wavelength, or the band weighting: e.g. the star colour
        the bands were weighted for).
    """

    radii_px: np.ndarray
    stamps: np.ndarray
    sample_px: float
    principal_point_px: tuple[float, float]
    band: str = ""

    def __post_init__(self):
        r = np.asarray(self.radii_px, dtype=float).reshape(-1)
        st = np.array(self.stamps, dtype=float)
        if st.ndim == 2:
            st = st[None]
        if r.size < 1 or not np.all(np.isfinite(r)) or np.any(np.diff(r) <= 0) or r[0] < 0:
            msg = f"radii_px must be finite, >= 0 px and increasing, got {self.radii_px!r}"
            raise ValueError(msg)
        if st.ndim != 3 or st.shape[0] != r.size or st.shape[1] != st.shape[2] or st.shape[1] < 3:
            msg = (f"stamps must be (N, n, n) with N = len(radii_px) = {r.size} and n >= 3, got "
                   f"shape {st.shape}")
            raise ValueError(msg)
        if not np.all(np.isfinite(st)):
            msg = "stamps must be finite"
            raise ValueError(msg)
        s = float(self.sample_px)
        if not (math.isfinite(s) and 0 < s <= 1):
            msg = f"sample_px must be within (0, 1] px, got {self.sample_px!r}"
            raise ValueError(msg)
        tot = st.sum(axis=(1, 2))
        if np.any(tot <= 0):
            msg = "each stamp must hold positive light (sum > 0)"
            raise ValueError(msg)
        st = st / tot[:, None, None]
        n = st.shape[1]
        u = np.arange(n) - 0.5 * (n - 1)
        cr = np.einsum("kij,i->k", st, u)
        ct = np.einsum("kij,j->k", st, u)
        bad = np.hypot(cr, ct) > 1e-3
        if np.any(bad):
            k = int(np.flatnonzero(bad)[0])
            msg = (f"stamps must have their light centroid at the centre sample; stamp {k} is "
                   f"off by ({ct[k]:.4g}, {cr[k]:.4g}) samples (tangential, radial)")
            raise ValueError(msg)
        pp = tuple(float(v) for v in self.principal_point_px)
        if len(pp) != 2 or not all(map(math.isfinite, pp)):
            msg = f"principal_point_px must be two finite numbers (cx, cy) px, got {pp!r}"
            raise ValueError(msg)
        st.setflags(write=False)
        r.setflags(write=False)
        object.__setattr__(self, "radii_px", r)
        object.__setattr__(self, "stamps", st)
        object.__setattr__(self, "sample_px", s)
        object.__setattr__(self, "principal_point_px", pp)
        object.__setattr__(self, "band", str(self.band))

    def __repr__(self) -> str:
        n = self.stamps.shape[1]
        return (f"PSFGrid({self.radii_px.size} nodes at {self.radii_px[0]:g}..."
                f"{self.radii_px[-1]:g} px, {n}x{n} samples of {self.sample_px:g} px, "
                f"principal point {self.principal_point_px}, band {self.band!r})")

    def encircled_radius_px(self, radius_px: float, fraction: float = 0.95) -> float:
        """The radius holding ``fraction`` of the light about the light centroid: each
        node's, linear between nodes (memoised per fraction).

        Parameters
        ----------
        radius_px : float
            The star's image radius (px from the principal point).
        fraction : float
            The share of the light, in (0, 1].

        Returns
        -------
        float
            The radius (px).
        """
        memo = self.__dict__.setdefault("_encircled", {})
        f = float(fraction)
        if f not in memo:
            n = self.stamps.shape[1]
            u = (np.arange(n) - 0.5 * (n - 1)) * self.sample_px
            r = np.hypot(u[:, None], u[None, :]).ravel()
            order = np.argsort(r, kind="stable")
            rs = r[order]
            cum = np.cumsum(self.stamps.reshape(self.stamps.shape[0], -1)[:, order], axis=1)
            idx = [min(int(np.searchsorted(c, f * c[-1])), rs.size - 1) for c in cum]
            memo[f] = rs[idx]
        return float(np.interp(radius_px, self.radii_px, memo[f]))

    @property
    def half_width_px(self) -> float:
        """Half the stamps' side (px)."""
        return 0.5 * (self.stamps.shape[1] - 1) * self.sample_px

    def radial_stamp(self, radius_px: float) -> np.ndarray:
        """The PSF in the star's (radial, tangential) frame: the linear blend of the two
        neighbouring nodes (the end node beyond the grid).

        Parameters
        ----------
        radius_px : float
            The star's image radius (px from the principal point).

        Returns
        -------
        ndarray (n, n)
            Rows radial, columns tangential, unit sum, centroid at the centre sample.
        """
        return self._blend(self.stamps, radius_px)

    def _blend(self, arrays: np.ndarray, radius_px: float) -> np.ndarray:
        """The linear blend at ``radius_px`` of per-node ``arrays`` (N, ...)."""
        r = self.radii_px
        if r.size == 1:
            return arrays[0]
        u = float(np.clip(radius_px, r[0], r[-1]))
        k = int(np.clip(np.searchsorted(r, u, side="right") - 1, 0, r.size - 2))
        t = (u - r[k]) / (r[k + 1] - r[k])
        return (1.0 - t) * arrays[k] + t * arrays[k + 1]

    def stamp_at(self, x_px: float, y_px: float, half_px: float | None = None) -> np.ndarray:
        """The PSF of a star whose light centroid is at (x_px, y_px), turned to the image axes
        (cubic-spline resampling of :meth:`radial_stamp`).

        Parameters
        ----------
        x_px, y_px : float
            The star's light centroid (px).
        half_px : float, optional
            Only the samples within that many px of the centre (a square of
            2 ceil(half_px / sample_px) + 1 samples, at most the stamps' side).

        Returns
        -------
        ndarray
            Rows y, columns x, the spacing ``sample_px``, the centroid at the centre sample
            (the sum and centroid kept to ~1e-4 by the resampling).
        """
        from scipy.ndimage import map_coordinates

        cx, cy = self.principal_point_px
        dx, dy = float(x_px) - cx, float(y_px) - cy
        rho = math.hypot(dx, dy)
        c, s = (dx / rho, dy / rho) if rho > 0 else (1.0, 0.0)
        # the blend of the nodes' cubic-spline coefficients is the blend's (the prefilter is
        # linear), so each node is prefiltered once
        coef = self._blend(self._spline_coefficients(), rho)
        n = coef.shape[0]
        m = (n - 1) // 2
        if half_px is not None:
            m = min(m, int(math.ceil(float(half_px) / self.sample_px)))
        u = np.arange(-m, m + 1) + (0.5 * (n - 1) - (n - 1) // 2)
        # image sample (row, col) at offset (X, Y) samples: radial r = X c + Y s,
        # tangential t = -X s + Y c (the renderer's x = r c - t s, y = r s + t c)
        Y, X = np.meshgrid(u, u, indexing="ij")
        rr = X * c + Y * s
        tt = -X * s + Y * c
        # a cubic spline through the samples (a linear one would blur the PSF by a tent of
        # one sample: +0.2 % in a 1 px Gaussian's variance, and its flux fit 0.1 % high)
        return map_coordinates(coef, [rr + 0.5 * (n - 1), tt + 0.5 * (n - 1)], order=3,
                               mode="grid-constant", cval=0.0, prefilter=False)

    def _spline_coefficients(self) -> np.ndarray:
        """The stamps' cubic-spline coefficients (zero beyond the stamps), memoised."""
        got = self.__dict__.get("_coef")
        if got is None:
            from scipy.ndimage import spline_filter

            got = np.stack([spline_filter(st, order=3, mode="grid-constant")
                            for st in self.stamps])
            self.__dict__["_coef"] = got
        return got

    @classmethod
    def gaussian(cls, sigma_px: float, *, principal_point_px=(0.0, 0.0), sample_px: float = 0.125,
                 half_width_px: float | None = None) -> PSFGrid:
        """A one-node grid of a circular Gaussian (e.g. to compare with the Gaussian fit):
        each sample the light in its cell.

        Parameters
        ----------
        sigma_px : float
            The Gaussian's sigma (px).
        principal_point_px : (float, float)
            The grid's centre (immaterial for one node).
        sample_px : float
            Sample spacing (px).
        half_width_px : float, optional
            Half the stamp's side (px); default 5 sigma.

        Returns
        -------
        PSFGrid
        """
        from scipy.special import erf

        hw = 5.0 * float(sigma_px) if half_width_px is None else float(half_width_px)
        m = int(math.ceil(hw / sample_px))
        u = np.arange(-m, m + 1) * sample_px
        # each sample holds the light of its cell of side sample_px (as the traced grid's
        # cloud-in-cell samples hold their rays)
        k = math.sqrt(2.0) * float(sigma_px)
        g = 0.5 * (erf((u + 0.5 * sample_px) / k) - erf((u - 0.5 * sample_px) / k))
        return cls(np.array([0.0]), np.outer(g, g)[None], sample_px, principal_point_px,
                   band=f"Gaussian sigma {sigma_px:g} px")

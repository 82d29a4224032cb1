"""Lens prescriptions as data: ``scenes/lenses/<name>.toml`` -> a frozen, validated :class:`Lens`.

A prescription lists its optical surfaces in order from the object side, one ``[[surface]]``
table each::

    [[surface]]
    radius_mm = 45.3         # vertex radius of curvature, 0 = flat; > 0: centre behind (+z)
    thickness_mm = 6.3       # vertex to the next surface's vertex along the axis
    material = "N-LAF2"      # the medium after the surface: "air" or a [glass.<name>]
    semi_diameter_mm = 20.6  # clear aperture (rays beyond it are vignetted)
    stop = true              # on exactly one surface: the aperture stop

and each glass once, with its Sellmeier coefficients (wavelengths in um)::

    [glass.N-LAF2]
    b1 = 1.80984227
    ...
    c3_um2 = 100.687748
    catalogue = "SCHOTT Zemax catalog 2017-01-20b"

n(lambda)^2 = 1 + sum_k b_k lambda^2 / (lambda^2 - c_k), the catalogue's index relative to
air; starbench takes air as n = 1. The last surface's ``thickness_mm`` is the source design's
back focus (kept for the record; the tracer, ``starbench.sim.lens_summary``, places the
detector itself). The object is at infinity.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import tomllib
from importlib import resources
from pathlib import Path

import numpy as np

from ._errors import ConfigError

__all__ = ["Glass", "Lens", "LensSurface", "lens_from_dict", "lens_names", "load_lens",
           "shipped_lens"]

#: medium that every prescription may name without a [glass] table
AIR = "air"
_SELLMEIER = ("b1", "b2", "b3", "c1_um2", "c2_um2", "c3_um2")
# one range for every length of a prescription (mm): beyond it the trace divides by ~0
_MAX_MM = 1e6


def _number(where: str, name: str, value, unit: str) -> float:
    u = f" {unit}" if unit else ""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        msg = f"{where}: {name} must be a number ({unit or 'dimensionless'}), got {value!r}"
        raise ConfigError(msg)
    value = float(value)
    if not math.isfinite(value) or abs(value) > _MAX_MM:
        msg = f"{where}: {name} must be finite and within +-{_MAX_MM:g}{u}, got {value!r}"
        raise ConfigError(msg)
    return value


@dataclasses.dataclass(frozen=True)
class Glass:
    """A glass's dispersion, Sellmeier form with wavelengths in um (the catalogues' form)."""

    name: str
    b1: float
    b2: float
    b3: float
    c1_um2: float
    c2_um2: float
    c3_um2: float
    catalogue: str = ""

    def __post_init__(self):
        where = f"glass {self.name!r}"
        for key in _SELLMEIER:
            value = _number(where, key, getattr(self, key), "um^2" if key[0] == "c" else "")
            if value < 0:
                msg = f"{where}: {key} must be >= 0, got {value!r}"
                raise ConfigError(msg)
            object.__setattr__(self, key, value)
        if not isinstance(self.catalogue, str) or not self.catalogue.strip():
            msg = f"{where}: catalogue must name the source of the coefficients, got " \
                  f"{self.catalogue!r}"
            raise ConfigError(msg)
        n = self.index(np.array([400.0, 550.0, 1000.0]))
        if not np.all(np.isfinite(n)) or np.any(n < 1.0) or np.any(n > 4.0):
            msg = f"{where}: the Sellmeier index must lie in [1, 4] over 400-1000 nm, got {n}"
            raise ConfigError(msg)

    def index(self, wavelength_nm):
        """Refractive index at ``wavelength_nm``.

        Parameters
        ----------
        wavelength_nm : float or array_like
            Vacuum wavelength, nm.

        Returns
        -------
        float or numpy.ndarray

        Notes
        -----
        n² = 1 + Σ_k B_k λ² / (λ² − C_k), λ in µm (Sellmeier 1871; the form of the SCHOTT and
        OHARA catalogues, C_k in µm²).
        """
        lam2 = (np.asarray(wavelength_nm, dtype=float) * 1e-3) ** 2
        n2 = 1.0 + (self.b1 * lam2 / (lam2 - self.c1_um2) + self.b2 * lam2 / (lam2 - self.c2_um2)
                    + self.b3 * lam2 / (lam2 - self.c3_um2))
        return np.sqrt(n2)


@dataclasses.dataclass(frozen=True)
class LensSurface:
    """One spherical (or flat) refracting surface and the medium after it."""

    radius_mm: float
    thickness_mm: float
    material: str
    semi_diameter_mm: float
    stop: bool = False
    #: where errors say this surface is ("surface 3" inside a lens); not part of its value
    where: str = dataclasses.field(default="surface", compare=False, repr=False)

    def __post_init__(self):
        here = self.where
        r = _number(here, "radius_mm", self.radius_mm, "mm")
        t = _number(here, "thickness_mm", self.thickness_mm, "mm")
        sd = _number(here, "semi_diameter_mm", self.semi_diameter_mm, "mm")
        if t < 0:
            msg = f"{here}: thickness_mm must be >= 0 mm, got {t!r}"
            raise ConfigError(msg)
        if sd <= 0:
            msg = f"{here}: semi_diameter_mm must be > 0 mm, got {sd!r}"
            raise ConfigError(msg)
        if r != 0 and sd >= abs(r):
            msg = (f"{here}: semi_diameter_mm must be < |radius_mm| = {abs(r):g} mm (a "
                   f"sphere's rim), got {sd!r}")
            raise ConfigError(msg)
        if not isinstance(self.material, str):
            msg = f"{here}: material must be a string (air or a glass name), got {self.material!r}"
            raise ConfigError(msg)
        if not isinstance(self.stop, bool):
            msg = f"{here}: stop must be true or false, got {self.stop!r}"
            raise ConfigError(msg)
        for key, value in (("radius_mm", r), ("thickness_mm", t), ("semi_diameter_mm", sd)):
            object.__setattr__(self, key, value)

    @property
    def curvature_per_mm(self) -> float:
        """1 / radius_mm, 0 for a flat surface (radius_mm = 0)."""
        return 0.0 if self.radius_mm == 0 else 1.0 / self.radius_mm

    def sag_mm(self, h_mm):
        """The surface's z at height ``h_mm`` from its vertex (exact sphere).

        Parameters
        ----------
        h_mm : float or array_like
            Height from the axis, mm.

        Returns
        -------
        float or numpy.ndarray
            Sag, mm (positive toward the image for a positive curvature).
        """
        c = self.curvature_per_mm
        h2 = np.asarray(h_mm, dtype=float) ** 2
        return c * h2 / (1.0 + np.sqrt(1.0 - c * c * h2))


@dataclasses.dataclass(frozen=True)
class Lens:
    """A rotationally symmetric lens prescription, object at infinity, surfaces from the object
    side; immutable and hashable (the glasses are a tuple)."""

    name: str
    surfaces: tuple[LensSurface, ...]
    glasses: tuple[Glass, ...] = ()
    #: wavelength at which the design is stated (its EFL, the pupil that sets its f-number)
    design_wavelength_nm: float = 550.0
    source: str = ""
    notes: str = ""

    def __post_init__(self):
        where = f"lens {self.name!r}"
        object.__setattr__(self, "surfaces", tuple(self.surfaces))
        object.__setattr__(self, "glasses", tuple(self.glasses))
        if not self.surfaces:
            msg = f"{where}: needs at least one [[surface]], got none"
            raise ConfigError(msg)
        names = [g.name for g in self.glasses]
        if len(set(names)) != len(names) or AIR in names:
            msg = f"{where}: glass names must be unique and not {AIR!r}, got {sorted(names)}"
            raise ConfigError(msg)
        dwl = _number(where, "design_wavelength_nm", self.design_wavelength_nm, "nm")
        if not 200.0 <= dwl <= 2500.0:
            msg = f"{where}: design_wavelength_nm must be within 200..2500 nm, got {dwl!r}"
            raise ConfigError(msg)
        object.__setattr__(self, "design_wavelength_nm", dwl)
        valid_materials = sorted([AIR, *names])
        stops = []
        for i, s in enumerate(self.surfaces):
            here = f"{where}: surface {i}"
            if not isinstance(s, LensSurface):
                msg = f"{here}: must be a LensSurface, got {type(s).__name__}"
                raise ConfigError(msg)
            if s.material not in valid_materials:
                msg = (f"{here}: material must be one of {valid_materials} (the [glass] tables "
                       f"and air), got {s.material!r}")
                raise ConfigError(msg)
            if s.stop:
                stops.append(i)
        if len(stops) != 1:
            msg = f"{where}: exactly one surface must have stop = true, got surfaces {stops}"
            raise ConfigError(msg)
        if self.surfaces[-1].material != AIR:
            msg = (f"{where}: surface {len(self.surfaces) - 1}: material must be {AIR!r} (the "
                   f"detector is in air), got {self.surfaces[-1].material!r}")
            raise ConfigError(msg)
        for i in range(len(self.surfaces) - 1):
            a, b = self.surfaces[i], self.surfaces[i + 1]
            h = min(a.semi_diameter_mm, b.semi_diameter_mm)
            gap = a.thickness_mm + float(b.sag_mm(h)) - float(a.sag_mm(h))
            if gap < 0:
                msg = (f"{where}: surface {i}: thickness_mm {a.thickness_mm:g} mm makes it cross "
                       f"surface {i + 1} within their common semi-diameter {h:g} mm (the gap "
                       f"there is {gap:.4g} mm)")
                raise ConfigError(msg)

    @property
    def stop_index(self) -> int:
        """Index of the aperture stop in :attr:`surfaces`."""
        return next(i for i, s in enumerate(self.surfaces) if s.stop)

    def glass(self, name: str) -> Glass:
        """The ``[glass.<name>]`` of this prescription.

        Parameters
        ----------
        name : str
            The glass's name in the prescription.

        Returns
        -------
        Glass

        Raises
        ------
        ConfigError
            The prescription has no such glass (the message lists those it has).
        """
        for g in self.glasses:
            if g.name == name:
                return g
        valid = sorted(g.name for g in self.glasses)
        msg = f"lens {self.name!r} has no glass {name!r}; valid: {valid}"
        raise ConfigError(msg)

    def indices(self, wavelength_nm: float) -> np.ndarray:
        """Refractive index of the medium after each surface, index 0 the object space (air).

        Parameters
        ----------
        wavelength_nm : float
            Wavelength, nm.

        Returns
        -------
        numpy.ndarray, shape (len(surfaces) + 1,)
        """
        out = [1.0]
        for s in self.surfaces:
            out.append(1.0 if s.material == AIR else float(self.glass(s.material).index(
                wavelength_nm)))
        return np.asarray(out)

    def vertex_z_mm(self) -> np.ndarray:
        """z of each surface's vertex, the first at 0, +z toward the image.

        Returns
        -------
        numpy.ndarray
            mm, one per surface.
        """
        return np.concatenate(([0.0], np.cumsum([s.thickness_mm for s in self.surfaces[:-1]])))


def lens_names() -> list[str]:
    """Names of the prescriptions shipped in ``starbench/scenes/lenses/*.toml``.

    Returns
    -------
    list of str
    """
    root = resources.files("starbench.scenes") / "lenses"
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


def lens_from_dict(d: dict, *, name: str = "custom") -> Lens:
    """Build a :class:`Lens` from a parsed prescription TOML (module docstring).

    Parameters
    ----------
    d : dict
        The parsed TOML (``surface`` and ``glass`` tables, ``design_wavelength_nm`` ...).
    name : str
        Name used when ``d`` has none.

    Returns
    -------
    Lens

    Raises
    ------
    ConfigError
        An unknown key, or a value out of range (the message names it).
    """
    where = f"lens {d.get('name', name)!r}"
    known = {"name", "source", "notes", "design_wavelength_nm", "surface", "glass"}
    extra = set(d) - known
    if extra:
        msg = f"{where}: unknown keys {sorted(extra)}; valid: {sorted(known)}"
        raise ConfigError(msg)
    surf_keys = {"radius_mm", "thickness_mm", "material", "semi_diameter_mm", "stop"}
    surfaces = []
    raw = d.get("surface", [])
    if not isinstance(raw, list):
        msg = f"{where}: surface must be an array of tables ([[surface]]), got {raw!r}"
        raise ConfigError(msg)
    for i, s in enumerate(raw):
        if not isinstance(s, dict):
            msg = f"{where}: surface {i}: must be a table, got {s!r}"
            raise ConfigError(msg)
        bad = set(s) - surf_keys
        missing = surf_keys - {"stop"} - set(s)
        if bad or missing:
            msg = (f"{where}: surface {i}: unknown keys {sorted(bad)}, missing keys "
                   f"{sorted(missing)}; valid: {sorted(surf_keys)}")
            raise ConfigError(msg)
        surfaces.append(LensSurface(**s, where=f"{where}: surface {i}"))
    glasses = []
    raw_g = d.get("glass", {})
    if not isinstance(raw_g, dict):
        msg = f"{where}: glass must be tables [glass.<name>], got {raw_g!r}"
        raise ConfigError(msg)
    glass_keys = {*_SELLMEIER, "catalogue"}
    for gname, g in raw_g.items():
        if not isinstance(g, dict) or set(g) != glass_keys:
            got = sorted(g) if isinstance(g, dict) else g
            msg = (f"{where}: glass {gname!r}: needs exactly the keys {sorted(glass_keys)}, "
                   f"got {got}")
            raise ConfigError(msg)
        glasses.append(Glass(name=gname, **g))
    return Lens(name=d.get("name", name), surfaces=tuple(surfaces), glasses=tuple(glasses),
                design_wavelength_nm=d.get("design_wavelength_nm", 550.0),
                source=d.get("source", ""), notes=d.get("notes", ""))


@functools.cache
def shipped_lens(name: str) -> Lens:
    """:func:`load_lens` of a shipped prescription, read once per process (a Lens is frozen).

    Parameters
    ----------
    name : str
        A name of :func:`lens_names` (``"double_gauss"``).

    Returns
    -------
    Lens
    """
    return load_lens(name)


def load_lens(name_or_path: str | os.PathLike[str]) -> Lens:
    """Load a shipped prescription by name (``double_gauss``) or a TOML file by path.

    Parameters
    ----------
    name_or_path : str or path-like
        A name of :func:`lens_names` or a path.

    Returns
    -------
    Lens
    """
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.exists():
            msg = f"lens file not found: {p}"
            raise ConfigError(msg)
        text, name = p.read_text(encoding="utf-8"), p.stem
    else:
        names = lens_names()
        if str(name_or_path) not in names:
            msg = f"unknown lens {str(name_or_path)!r}; valid: {names} or a path to a .toml"
            raise ConfigError(msg)
        name = str(name_or_path)
        text = (resources.files("starbench.scenes") / "lenses" / f"{name}.toml").read_text(
            encoding="utf-8")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        msg = f"lens {name}: invalid TOML ({exc})"
        raise ConfigError(msg) from None
    return lens_from_dict(data, name=name)

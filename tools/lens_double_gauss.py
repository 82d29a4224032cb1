"""Rebuild scenes/lenses/double_gauss.toml from its published prescription.

Source: W. J. Smith, *Modern Lens Design* (McGraw-Hill, 1992), p. 305, "F/1.35 13°
USP 2,601,805 Lowenthal": a six-element double Gauss, EFL 100.4 mm, BFL 55.07 mm, half field
12.95°, stated at the d line with Smith's tabulated glass (index, V): LAF2 1.744/44.7,
SK55 1.620/60.1, FN11 1.621/36.2, SF8 1.689/31.2. Smith's table is transcribed below
(radius, thickness, material after the surface, clear semi-aperture; surface 5 is the stop).

What this script changes, and why:

- Glass: Smith's names are old SCHOTT types, several withdrawn; each is replaced by the
  current SCHOTT glass nearest in (nd, vd), with that glass's published Sellmeier
  coefficients (SCHOTT Zemax catalogue schott_2017-01-20b.agf): LAF2 -> N-LAF2
  (1.74397/44.85), SK55 -> N-SK16 (1.62041/60.32), FN11 -> N-F2 (1.62004/36.37),
  SF8 -> N-SF8 (1.68894/31.31). The index changes are <= 0.001 and so is the aberration
  balance; the lens is re-focused by the trace (best focus), not by this script.
- Scale: every length times the one factor that makes the paraxial EFL at 550 nm (the
  scene's wavelength) 54.646 mm (the paper's Table 1); f/1.35 at 100.4 mm would give
  a 40.5 mm pupil, so the stop's semi-diameter is then set for a 40.000 mm entrance pupil
  (f/1.366), the paper's D = 40 mm.
- The last thickness is the paraxial back focus at 550 nm after scaling (Smith: 55.066 at
  the d line, unscaled).

Run: ``.venv/bin/python tools/lens_double_gauss.py > scenes/lenses/double_gauss.toml``; the
result is checked by tests/test_lens.py (EFL, EPD, the glass against optiland's copy of the
SCHOTT catalogue).
"""

from __future__ import annotations

import sys

from starbench.scenes import lens_from_dict
from starbench.sim import paraxial

EFL_MM = 54.646
EPD_MM = 40.0
WAVELENGTH_NM = 550.0

# Smith 1992, p. 305: radius, thickness, material after the surface, semi-aperture (mm)
SMITH = [
    (85.500, 11.600, "LAF2", 38.0),
    (408.330, 1.500, "air", 38.0),
    (40.350, 17.000, "SK55", 33.0),
    (156.050, 3.500, "FN11", 33.0),
    (25.050, 13.700, "air", 22.0),
    (0.0, 8.300, "air", 21.3),  # the stop
    (-36.800, 3.500, "SF8", 22.0),
    (55.000, 23.000, "LAF2", 26.0),
    (-51.500, 1.000, "air", 26.0),
    (123.500, 17.000, "LAF2", 26.0),
    (-204.960, 55.066, "air", 26.0),
]
STOP = 5
SUBSTITUTE = {"LAF2": "N-LAF2", "SK55": "N-SK16", "FN11": "N-F2", "SF8": "N-SF8", "air": "air"}
CATALOGUE = "SCHOTT Zemax catalogue schott_2017-01-20b.agf"
# b1, b2, b3, c1_um2, c2_um2, c3_um2 (the catalogue's Sellmeier coefficients)
GLASS = {
    "N-LAF2": (1.80984227, 0.15729555, 1.0930037, 0.0101711622, 0.0442431765, 100.687748),
    "N-SK16": (1.34317774, 0.241144399, 0.994317969, 0.00704687339, 0.0229005, 92.7508526),
    "N-F2": (1.39757037, 0.159201403, 1.2686543, 0.00995906143, 0.0546931752, 119.248346),
    "N-SF8": (1.55075812, 0.209816918, 1.46205491, 0.0114338344, 0.0582725652, 133.24165),
}
NDVD = {"N-LAF2": "1.74397/44.85", "N-SK16": "1.62041/60.32", "N-F2": "1.62004/36.37",
        "N-SF8": "1.68894/31.31"}


def _glass_tables():
    keys = ("b1", "b2", "b3", "c1_um2", "c2_um2", "c3_um2")
    return {g: {**dict(zip(keys, v, strict=True)),
                "catalogue": f"{CATALOGUE} (nd/vd {NDVD[g]})"} for g, v in GLASS.items()}


def _surfaces(scale: float, stop_sd: float | None, back_mm: float | None):
    out = []
    for i, (r, t, m, sd) in enumerate(SMITH):
        out.append({"radius_mm": round(r * scale, 6), "thickness_mm": round(t * scale, 6),
                    "material": SUBSTITUTE[m], "semi_diameter_mm": round(sd * scale, 4)})
        if i == STOP:
            out[-1]["stop"] = True
            if stop_sd is not None:
                out[-1]["semi_diameter_mm"] = round(stop_sd, 6)
    if back_mm is not None:
        out[-1]["thickness_mm"] = round(back_mm, 6)
    return out


def build() -> dict:
    glass = _glass_tables()
    unscaled = lens_from_dict({"surface": _surfaces(1.0, None, None), "glass": glass})
    scale = EFL_MM / paraxial(unscaled, WAVELENGTH_NM).efl_mm
    d = {"surface": _surfaces(scale, None, None), "glass": glass}
    px = paraxial(lens_from_dict(d), WAVELENGTH_NM)
    stop_sd = d["surface"][STOP]["semi_diameter_mm"] * (EPD_MM / 2) / px.entrance_pupil_radius_mm
    d["surface"] = _surfaces(scale, stop_sd, None)
    px = paraxial(lens_from_dict(d), WAVELENGTH_NM)
    d["surface"] = _surfaces(scale, stop_sd, px.bfd_mm)
    d["scale"] = scale
    return d


def _fmt(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v + '"'
    return repr(v)


def main() -> int:
    d = build()
    lens = lens_from_dict({k: v for k, v in d.items() if k != "scale"})
    px = paraxial(lens, WAVELENGTH_NM)
    w = sys.stdout.write
    w("# Written by tools/lens_double_gauss.py (its docstring says what it changed from the "
      "source).\n")
    w('name = "double_gauss"\n')
    w('source = "W. J. Smith, Modern Lens Design (McGraw-Hill, 1992), p. 305: F/1.35 13 deg, '
      'US patent 2,601,805 (Lowenthal); glasses replaced by the nearest current SCHOTT types, '
      f'scaled by {d["scale"]:.9f}"\n')
    w(f"design_wavelength_nm = {WAVELENGTH_NM}\n")
    w('notes = """\n'
      f"Six-element double Gauss scaled to EFL {px.efl_mm:.6f} mm at {WAVELENGTH_NM:g} nm "
      f"(Table 1: 54.646 mm), entrance pupil {2 * px.entrance_pupil_radius_mm:.6f} mm\n"
      f"(Table 1: 40 mm; f/{px.efl_mm / (2 * px.entrance_pupil_radius_mm):.4f}) set by the "
      "stop's semi-diameter; the last thickness is the paraxial back focus at 550 nm.\n"
      "Smith's glasses LAF2, SK55, FN11, SF8 -> N-LAF2, N-SK16, N-F2, N-SF8.\n"
      '"""\n')
    for s in d["surface"]:
        w("\n[[surface]]\n")
        for k, v in s.items():
            w(f"{k} = {_fmt(v)}\n")
    for g, t in d["glass"].items():
        w(f"\n[glass.{g}]\n")
        for k, v in t.items():
            w(f"{k} = {_fmt(v)}\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

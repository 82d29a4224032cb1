"""Refactors change nothing: the fixed set of scenes (tools/fixed_set_reference.py) renders and
processes to the stored reference tests/data/fixed_set_reference.npz, within named tolerances.

Exact only what is exact by construction: which catalogue stars the field query returns and the
integer DN of the counter-based noise. Everything computed in floating point is compared with
a tolerance in its unit, loose enough for another CPU's rounding (SIMD width, fused
multiply-adds, libm) and tight enough to catch a real change: the tests at the end show that a
0.01 px shift of one detection, one lost star and a 1e-4 change of a restored image each fail.
A change that moves a number on purpose regenerates the reference in the same commit and says why.
"""

from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "tests" / "data" / "fixed_set_reference.npz"

#: catalogue positions (deg) and magnitudes (mag) after the epoch propagation (float64)
CATALOG_ATOL = 1e-9
#: label positions (px): float64 track arithmetic, ~1e-12 px between CPUs
LABEL_POSITION_ATOL_PX = 1e-6
#: label electrons and peak (relative): float64 radiometry, float32 peak pixel
LABEL_RTOL = 1e-5
#: label times (s)
LABEL_TIME_ATOL_S = 1e-9
#: images, per pixel and per row / column sum, as a fraction of the image's peak: float32
#: rendering and FFT rounding is ~1e-7 of the peak per pixel
IMAGE_ATOL_OF_PEAK = 1e-5
#: detection positions (px): a change of 0.01 px must fail
DETECTION_POSITION_ATOL_PX = 1e-3
#: detection flux, peak and SNR (relative)
DETECTION_RTOL = 1e-4
#: a pixel exactly at the detection threshold may tip over on another CPU
DETECTION_AREA_ATOL_PX = 1
#: detections farther apart than this are different stars (px)
DETECTION_MATCH_PX = 0.5


def _tool():
    spec = importlib.util.spec_from_file_location("fixed_set_reference",
                                                  ROOT / "tools" / "fixed_set_reference.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


TOOL = _tool()


def _where(bad: np.ndarray, limit: int = 5) -> str:
    idx = np.flatnonzero(bad)
    more = f" (+{idx.size - limit} more)" if idx.size > limit else ""
    return ", ".join(map(str, idx[:limit])) + more


def _image_differences(key: str, got: dict, want: dict, *, exact: bool) -> list[str]:
    peak = float(want[f"{key}/peak"])
    tol = 0.0 if exact else IMAGE_ATOL_OF_PEAK * max(peak, 1e-30)
    unit = "DN" if "noisy_dn" in key else ("e-" if "clean_e" in key else "image units")
    out = []
    rows = {}
    for part in ("rows", "cols"):
        d = np.abs(got[f"{key}/{part}"] - want[f"{key}/{part}"])
        rows[part] = np.flatnonzero(d > tol)
        if rows[part].size:
            out.append(f"{key}: {part[:-1]} sums moved at {_where(d > tol)} by up to "
                       f"{d.max():.3g} {unit} (tolerance {tol:.3g} {unit})")
    if rows["rows"].size and rows["cols"].size:
        out.append(f"{key}: the moved pixels lie in rows {rows['rows'][:5].tolist()} x "
                   f"columns {rows['cols'][:5].tolist()}")
    d = np.abs(got[f"{key}/stamps"] - want[f"{key}/stamps"])
    if d.size and d.max() > tol:
        stars = np.flatnonzero((d > tol).any(axis=(1, 2)))
        out.append(f"{key}: the stamps of label stars {stars[:5].tolist()} "
                   f"moved by up to {d.max():.3g} {unit} (tolerance {tol:.3g} {unit})")
    return out


def _detection_differences(key: str, got: dict, want: dict) -> list[str]:
    gx, gy = got[f"{key}/x_px"], got[f"{key}/y_px"]
    wx, wy = want[f"{key}/x_px"], want[f"{key}/y_px"]
    out = []
    if gx.size != wx.size:
        out.append(f"{key}: {gx.size} detections, the reference has {wx.size}")
    if wx.size == 0 or gx.size == 0:
        return out
    d2 = (wx[:, None] - gx[None, :]) ** 2 + (wy[:, None] - gy[None, :]) ** 2
    j = np.argmin(d2, axis=1)
    dist = np.sqrt(d2[np.arange(wx.size), j])
    lost = dist > DETECTION_MATCH_PX
    for i in np.flatnonzero(lost)[:5]:
        out.append(f"{key}: reference detection {i} at (x {wx[i]:.3f}, y {wy[i]:.3f}) px not "
                   f"found (nearest {dist[i]:.3f} px away)")
    ok = ~lost
    moved = ok & (dist > DETECTION_POSITION_ATOL_PX)
    for i in np.flatnonzero(moved)[:5]:
        out.append(f"{key}: detection {i} at (x {wx[i]:.3f}, y {wy[i]:.3f}) px moved by "
                   f"{dist[i]:.2e} px (tolerance {DETECTION_POSITION_ATOL_PX:g} px)")
    same_area = want[f"{key}/area_px"][ok] == got[f"{key}/area_px"][j[ok]]
    for col, rtol, atol in (("flux", DETECTION_RTOL, 0.0), ("peak", DETECTION_RTOL, 0.0),
                            ("snr", DETECTION_RTOL, 0.0), ("area_px", 0.0, DETECTION_AREA_ATOL_PX)):
        a, b = want[f"{key}/{col}"][ok], got[f"{key}/{col}"][j[ok]]
        bad = np.abs(a - b) > atol + rtol * np.abs(a)
        if col == "snr":  # the SNR's noise sum grows with the area: compared where it is equal
            bad &= same_area
        for i in np.flatnonzero(ok)[bad][:5]:
            out.append(f"{key}: detection {i} {col} {want[f'{key}/{col}'][i]:.6g} -> "
                       f"{got[f'{key}/{col}'][j[i]]:.6g} (rtol {rtol:g}, atol {atol:g})")
    return out


def differences(got: dict, want: dict) -> list[str]:
    """Every difference between two fixed-set outputs beyond the tolerances, as sentences."""
    out = []
    if got.keys() != want.keys():
        out.append(f"keys differ: missing {sorted(want.keys() - got.keys())[:5]}, "
                   f"extra {sorted(got.keys() - want.keys())[:5]}")
    for name, over in TOOL.CASES:
        case = TOOL.case_key(name, over)
        for what in ("catalog", "labels"):
            if not np.array_equal(got[f"{case}/{what}/tyc_id"], want[f"{case}/{what}/tyc_id"]):
                out.append(f"{case}: the {what} stars (tyc_id) differ")
        for c in TOOL.CATALOG_COLUMNS:
            a, b = want[f"{case}/catalog/{c}"], got[f"{case}/catalog/{c}"]
            if a.shape != b.shape or not np.allclose(a, b, rtol=0, atol=CATALOG_ATOL,
                                                     equal_nan=True):
                out.append(f"{case}: catalogue column {c} differs beyond {CATALOG_ATOL:g}")
        for c in TOOL.LABEL_COLUMNS:
            a, b = want[f"{case}/labels/{c}"], got[f"{case}/labels/{c}"]
            if a.shape != b.shape:
                out.append(f"{case}: labels {c} has {b.size} rows, the reference {a.size}")
                continue
            if c.endswith("_px"):
                tol, unit = np.full(a.shape, LABEL_POSITION_ATOL_PX), "px"
            elif c.endswith("_s"):
                tol, unit = np.full(a.shape, LABEL_TIME_ATOL_S), "s"
            else:
                tol, unit = LABEL_RTOL * np.abs(a), "e-"
            bad = ~(np.abs(a - b) <= tol) & ~(np.isnan(a) & np.isnan(b))
            if bad.any():
                out.append(f"{case}: labels {c} moved for stars {_where(bad)} by up to "
                           f"{np.nanmax(np.abs(a - b)):.3g} {unit}")
        out += _image_differences(f"{case}/clean_e", got, want, exact=False)
        out += _image_differences(f"{case}/noisy_dn", got, want, exact=True)
        for m in TOOL.METHODS:
            out += _detection_differences(f"{case}/{m}/detections", got, want)
            out += _image_differences(f"{case}/{m}/image", got, want, exact=False)
    return out


@pytest.fixture(scope="module")
def want():
    return TOOL.load(REFERENCE)


@pytest.fixture(scope="module")
def got():
    return TOOL.compute()


def test_fixed_set_matches_the_reference(got, want):
    diff = differences(got, want)
    assert not diff, "the fixed set moved:\n" + "\n".join(diff)


# -------------------------------------------------------------- the check catches real changes
CASE = TOOL.case_key("star1000", {"omega_deg_s": 2.0, "axis": "x"})


def test_a_detection_moved_by_a_hundredth_of_a_pixel_fails(got, want):
    bad = dict(got)
    x = got[f"{CASE}/none/detections/x_px"].copy()
    x[0] += 0.01
    bad[f"{CASE}/none/detections/x_px"] = x
    diff = differences(bad, want)
    assert len(diff) == 1 and "moved by 1.00e-02 px" in diff[0], diff


def test_a_lost_star_fails(got, want):
    bad = dict(got)
    for c in TOOL.DETECTION_COLUMNS:
        bad[f"{CASE}/wiener/detections/{c}"] = got[f"{CASE}/wiener/detections/{c}"][1:]
    diff = differences(bad, want)
    assert any("reference has" in d for d in diff) and any("not found" in d for d in diff), diff


@pytest.mark.parametrize("change", ["one pixel", "whole image"])
def test_a_restored_image_changed_by_1e_4_fails(got, want, change):
    from starbench.processing import process
    from starbench.scenes import load_scene
    from starbench.sim import apply_noise, calibration_for, field_stars, render

    scene = load_scene("star1000", omega_deg_s=2.0, axis="x")
    frame = render(scene, field_stars(scene))
    noisy = apply_noise(frame.clean_e, scene, np.random.default_rng(TOOL.SEED))
    res = process(noisy, scene.camera, scene.rate, method="wiener",
                  noise=calibration_for(scene))
    image = np.asarray(res.image, dtype=np.float64)
    centres = TOOL.stamp_centres(frame.labels)
    ok = dict(got)
    for part, arr in TOOL.image_summary(image, centres).items():
        ok[f"{CASE}/wiener/image/{part}"] = arr
    assert not [d for d in differences(ok, want) if "wiener/image" in d]
    if change == "one pixel":
        image[500, 600] += 1e-4 * np.abs(image).max()
    else:
        image *= 1.0 + 1e-4
    bad = dict(got)
    for part, arr in TOOL.image_summary(image, centres).items():
        bad[f"{CASE}/wiener/image/{part}"] = arr
    diff = differences(bad, want)
    assert diff and all("wiener/image" in d for d in diff), diff

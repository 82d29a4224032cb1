"""solve_image's numpy-only detector (processing/detection/_quickdetect.py) against scipy, numpy and
the compiled detector it stands in for; and the solve path's imports."""

from __future__ import annotations

import json
import subprocess
import sys
import warnings

import numpy as np
import pytest
from scipy import ndimage
from scipy.interpolate import make_interp_spline

from starbench.processing.detection import _quickdetect as qd

#: positions of the two detectors agree to this (px): the filters' float32 rounding differs
POSITION_TOL_PX = 1e-3
#: background maps agree to this fraction of the noise rms
BACKGROUND_TOL_RMS = 1e-4


@pytest.mark.parametrize("k", [1, 2, 3, 4, 5, 7, 16])
def test_spline_basis_is_scipys_interpolating_spline(k):
    rng = np.random.default_rng(k)
    c = np.sort(rng.choice(np.arange(2, 200), size=k, replace=False)).astype(float)
    x = np.arange(220.0)
    got = qd.spline_basis(c, x.size)
    ref = (np.ones((x.size, 1)) if k == 1 else
           make_interp_spline(c, np.eye(k), k=min(3, k - 1))(x, extrapolate=True))
    assert np.max(np.abs(got - ref)) < 1e-9


def test_components_are_scipys_8_connected_labels():
    rng = np.random.default_rng(3)
    for density in (0.05, 0.3, 0.6):
        m = rng.random((60, 47)) < density
        idx = np.flatnonzero(m)
        lab = qd._components(idx, m.shape[1])
        ref, n = ndimage.label(m, structure=np.ones((3, 3), bool))
        ref = ref.ravel()[idx]
        # the same partition: each of ours maps to one of scipy's and back
        assert np.unique(lab).size == n
        pairs = np.unique(np.stack([lab, ref]), axis=1)
        assert pairs.shape[1] == n


def test_box_dilate_is_a_maximum_filter():
    rng = np.random.default_rng(4)
    m = rng.random((90, 130)) > 0.998
    for r in (1, 3, 8):
        assert np.array_equal(qd.box_dilate(m, r), ndimage.maximum_filter(m, size=2 * r + 1))


def test_median_and_percentile_are_numpys():
    rng = np.random.default_rng(5)
    for n in (1, 2, 9, 10, 1001, 65536):
        v = rng.normal(size=n).astype(np.float32)
        assert qd.median(v) == np.median(v)
        got = qd.percentile(v, (50.0, 84.134))
        assert got == list(np.percentile(v, [50.0, 84.134]))
    a = rng.normal(size=(7, 9))
    assert np.array_equal(qd.median(a, axis=-1), np.median(a, axis=-1))
    assert np.array_equal(qd.median(a, axis=0), np.median(a, axis=0))


def test_saturation_from_histogram_matches_a_full_histogram():
    rng = np.random.default_rng(6)
    for top in (255, 1023, 65535):
        a = rng.integers(0, top // 2, (200, 300)).astype(np.uint16 if top > 255 else np.uint8)
        assert qd.saturation_from_histogram(a) is None
        for n_sat in (2, 10, 400):
            b = a.copy()
            b.ravel()[:n_sat] = top
            counts = np.bincount(b.ravel())  # the rule on the full histogram
            occ = np.flatnonzero(counts)
            pile = counts[occ[-1]] >= 3 and counts[occ[-1]] >= 2 * counts[occ[-2]]
            assert qd.saturation_from_histogram(b) == (float(top) if pile else None)
            assert qd.saturation_from_histogram(b.astype(np.float32)) == (
                float(top) if pile else None)
    b = a.copy()
    b[:20, :20] = 65535
    assert qd.saturation_from_histogram(b) == 65535.0


@pytest.fixture(scope="module")
def frame():
    """A star1000 frame with hot pixels (16-bit, as written by bench solve) plus a gradient."""
    from starbench.eval._frame import make_frame
    from starbench.eval._identify import random_pointing
    from starbench.scenes import load_scene

    ra, dec, roll = random_pointing(0, 0)
    scene = load_scene("star1000").replace(ra_deg=ra, dec_deg=dec, roll_deg=roll)
    img = np.clip(np.round(make_frame(scene, (0, 0, 0)).noisy_dn), 0, 65535).astype(np.float32)
    yy, xx = np.mgrid[:img.shape[0], :img.shape[1]]
    return img + (0.01 * xx + 0.005 * yy).astype(np.float32)


def test_background_mesh_agrees_with_the_compiled_one(frame):
    from starbench.processing import background_mesh

    ref = background_mesh(frame)
    got = qd.background_mesh_numpy(frame)
    tol = BACKGROUND_TOL_RMS * ref.global_rms
    assert got.global_rms == pytest.approx(ref.global_rms, rel=1e-12)
    assert np.max(np.abs(got.level - ref.level)) < tol
    assert np.max(np.abs(got.rms - ref.rms)) < tol
    # a frame that is not a whole number of boxes, and a mask that leaves every box valid
    sub = frame[:1000, :777]
    mask = np.zeros(sub.shape, bool)
    mask[100:120, 200:260] = True
    ref = background_mesh(sub, mask=mask)
    got = qd.background_mesh_numpy(sub, mask=mask)
    assert np.max(np.abs(got.level - ref.level)) < tol
    assert np.max(np.abs(got.rms - ref.rms)) < tol


def test_detect_static_agrees_with_detect_and_centroid(frame):
    from starbench.processing import background_mesh, centroid_detections, detect

    sat = 1023.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = centroid_detections(frame, detect(frame, saturation_level=sat,
                                                background=background_mesh(frame)),
                                  replace_flux=False)
    got = qd.detect_static(frame, qd.background_mesh_numpy(frame), saturation_level=sat)
    assert len(ref) > 30
    assert got["x_px"].size == len(ref)
    # the same detections (matched by position), the same areas, centroids and fluxes
    d = np.hypot(got["x_px"][:, None] - ref["x_px"].to_numpy()[None, :],
                 got["y_px"][:, None] - ref["y_px"].to_numpy()[None, :])
    j = np.argmin(d, axis=1)
    assert np.unique(j).size == j.size
    assert np.max(d[np.arange(j.size), j]) < POSITION_TOL_PX
    assert np.array_equal(got["area_px"], ref["area_px"].to_numpy()[j])
    assert np.allclose(got["flux"], ref["flux"].to_numpy()[j], rtol=1e-4)
    assert np.all(np.diff(got["flux"]) <= 0)  # brightest first


def test_solve_command_imports_no_scipy_pandas_or_numba(tmp_path, frame):
    import imageio.v3 as iio

    p = tmp_path / "f.png"
    iio.imwrite(p, np.clip(frame, 0, 65535).astype(np.uint16))
    probe = ("import sys, json\nfrom starbench.eval.cli import main\n"
             f"rc = main(['solve', {str(p)!r}, '--fov-deg', '16', '--json'])\n"
             "print(json.dumps([rc, sorted(sys.modules)]), file=sys.stderr)\n")
    for _ in range(2):  # the first builds the pattern database (scipy, pandas) into the cache
        res = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                             check=True, timeout=600)
    rc, mods = json.loads(res.stderr.strip().splitlines()[-1])
    assert rc == 0
    assert json.loads(res.stdout)["status"] == "solved"
    heavy = {m.split(".")[0] for m in mods} & {"scipy", "pandas", "numba", "imageio",
                                                 "astropy"}
    assert not heavy
    # the command line registered only the solve command's module (besides its own core:
    # the parser, JSON output, argument types and malloc thresholds)
    assert not [m for m in mods if m.startswith("starbench.eval.cli._")
                and m not in ("starbench.eval.cli._main", "starbench.eval.cli._json",
                              "starbench.eval.cli._argtypes", "starbench.eval.cli._malloc",
                              "starbench.eval.cli._solve")]


def test_stand_in_commands_carry_the_registered_help():
    import argparse

    from starbench.eval.cli import _main

    full = _main.build_parser()
    sub = next(a for a in full._actions if isinstance(a, argparse._SubParsersAction))
    helps = {a.dest: a.help for a in sub._choices_actions}
    assert helps == {k: v[1] for k, v in _main.COMMANDS.items()}
    lazy = _main.build_parser(["solve", "x.png"])
    assert set(lazy._actions[-1].choices) == set(_main.COMMANDS)

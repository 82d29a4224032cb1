"""The renderer comparison on a lens scene (``starbench eval compare-renderers --scene
star1000_lens``), raw: Mitsuba through the glass vs the analytic renderer through the PSF
atlas, per isolated star, nothing divided out (issue 24: centroid <= 0.01 px, flux <= 0.5 %).

A 256 x 256 px crop of star1000_lens at 550 nm, its brighter stars, few rays: the Mitsuba
MC error must stay well under the tolerance for the comparison to mean anything."""

from __future__ import annotations

import math

import numpy as np
import pytest

mitsuba_variant = pytest.importorskip("starbench.sim.mitsuba._variant")
if mitsuba_variant.find_libllvm() is None:
    pytest.skip("llvm_ad_mono needs LLVM >= 16 (libllvm19)", allow_module_level=True)
pytest.importorskip("mitsuba")

from starbench.eval.cli._compare import (  # noqa: E402
    compare_lens_case,
    compare_renderers,
    lens_star_windows,
)
from starbench.scenes import load_scene  # noqa: E402
from starbench.sim import field_stars  # noqa: E402

CENTROID_ATOL_PX = 0.01
FLUX_RTOL = 0.005
RAYS = 1 << 14
REPLICAS = 4


@pytest.fixture(scope="module")
def crop():
    scene = load_scene("star1000_lens", width_px=256, height_px=256, mag_limit=8.5,
                       omega_deg_s=0.0, mode="none")
    assert scene.sensor.optics.startswith("lens:") and scene.sensor.wavelength_nm == 550
    return scene, field_stars(scene)


@pytest.fixture(scope="module")
def static(crop):
    scene, stars = crop
    return compare_lens_case(scene, stars, rays_per_star=RAYS, replicas=REPLICAS)


def test_lens_comparison_raw_static(static):
    res = static
    assert res["stars"] >= 4
    # the MC error well below the tolerance, else the test could not see a 0.01 px bias
    assert res["mc_error_px"] < 0.5 * CENTROID_ATOL_PX
    assert res["max_centroid_diff_px"] <= CENTROID_ATOL_PX, res["per_star"]
    assert res["max_flux_diff_frac"] <= FLUX_RTOL, res["per_star"]
    # no common shift: the mean over the stars within 3 standard errors of 0 (or 0.003 px)
    n = res["stars"]
    bound = max(0.003, 3 * res["mc_error_px_rms"] / math.sqrt(n))
    assert abs(res["mean_dx_px"]) <= bound and abs(res["mean_dy_px"]) <= bound, res


def test_lens_windows_hold_the_light(crop):
    """Each compared star's window holds its analytic light (the label's electrons)."""
    scene, stars = crop
    frame, wins = lens_star_windows(scene, stars)
    assert wins
    for k, (i0, i1, j0, j1), lab in wins:
        tot = float(frame.clean_e[i0:i1 + 1, j0:j1 + 1].sum(dtype=np.float64))
        assert tot == pytest.approx(lab.electrons, rel=1e-4), k


def test_compare_renderers_lens_is_raw(crop, monkeypatch):
    """compare_renderers on a lens scene goes through the raw lens comparison (no cos theta
    division) and says so."""
    import starbench.eval.cli._compare as cmp

    seen = {}

    def fake(scene, stars, **kw):
        seen.update(kw)
        return {"stars": 1, "mc_error_px": 0.001}

    monkeypatch.setattr(cmp, "compare_lens_case", fake)
    monkeypatch.setattr(cmp, "compare_case", lambda *a, **k: pytest.fail("cos theta path"))
    res = compare_renderers(scene="star1000_lens", cases=("static",), width_px=256,
                            height_px=256, mag_limit=8.5, rays_per_star=256, replicas=2)
    assert res["raw"] is True and res["falloff"] == "traced"
    assert res["optics"] == "lens:double_gauss"
    assert seen["rays_per_star"] == 256 and seen["replicas"] == 2

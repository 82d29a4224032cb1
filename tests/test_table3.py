"""`starbench eval table3 / fig10 / crlb`: the issue's must-show conditions and the CLI."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from starbench.eval import score
from starbench.eval.cli import main
from starbench.eval.paper._crlb import crlb_monte_carlo
from starbench.eval.paper._fig10 import parse_omega_grid
from starbench.processing import ProcessResult

#: the issue: restored mean |dx|+|dy| against the exposure start below one pixel
RESTORED_MAX_ERR_PX = 1.0
#: blurred trails at 10 deg/s roll against the exposure start: several px (half a trail)
BLURRED_MIN_ERR_PX = 1.0
#: the issue: best centroid RMS within 10 % of the Cramer-Rao bound at peak SNR 5.5
CRLB_MAX_RATIO = 1.1
#: exact truth positions give the truth attitude up to the float32 labels (~1e-4 px ->
#: ~0.01 arcsec at 56.6 arcsec/px)
EXACT_ATTITUDE_ARCSEC = 0.05


@pytest.fixture(scope="module")
def table3_json():
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(["eval", "table3", "--json"])
    assert code == 0
    lines = [ln for ln in buf.getvalue().splitlines() if ln.strip()]
    assert len(lines) == 1  # exactly one JSON object on stdout
    return json.loads(lines[0])


def test_table3_json_has_the_issues_keys(table3_json):
    res = table3_json
    assert {"stars", "summary"} <= set(res)
    star_keys = {"tyc_id", "v_mag", "ideal_x_px", "ideal_y_px", "blurred_x_px", "blurred_y_px",
                 "restored_x_px", "restored_y_px"}
    assert all(star_keys <= set(s) for s in res["stars"])
    sm = res["summary"]
    assert {"blurred_mean_err_px", "restored_mean_err_px", "blurred_lost", "restored_lost",
            "blurred_false", "restored_false", "attitude_err_arcsec_blurred",
            "attitude_err_arcsec_restored", "blurred_mean_err_mid_px"} <= set(sm)
    # "Fail" rows are nulls, in pairs
    for s in res["stars"]:
        assert (s["blurred_x_px"] is None) == (s["blurred_y_px"] is None)
    assert sm["n_stars"] == len(res["stars"])
    n_lost = sum(s["restored_x_px"] is None for s in res["stars"])
    assert n_lost == sm["restored_lost"]
    assert res["conditions"]["noise"] == "physical"


def test_table3_must_show_at_defaults(table3_json):
    sm = table3_json["summary"]
    assert sm["restored_mean_err_px"] < RESTORED_MAX_ERR_PX
    assert sm["blurred_mean_err_px"] > BLURRED_MIN_ERR_PX
    assert sm["restored_lost"] <= sm["blurred_lost"]
    assert sm["restored_lost_v_le_6"] <= sm["blurred_lost_v_le_6"]
    assert sm["restored_false"] <= max(5, 0.1 * sm["n_stars"])
    # against mid-exposure the blurred light centres are much closer than against the start
    assert sm["blurred_mean_err_mid_px"] < sm["blurred_mean_err_px"]


def test_score_exact_positions_give_zero_error_and_truth_attitude():
    """Independent of processing: truth positions in, zero centroid and attitude error out."""
    from starbench.scenes import load_scene
    from starbench.sim import render

    sc = load_scene("star1000", omega_deg_s=10.0)
    frame = render(sc, seed=0)
    lab = frame.labels
    for anchor in ("start", "mid"):
        det = pd.DataFrame({"x_px": lab[f"x_{anchor}_px"], "y_px": lab[f"y_{anchor}_px"],
                            "flux": 1.0})
        res = ProcessResult(image=np.zeros(frame.clean_e.shape, np.float32), detections=det,
                            method="none", truth_anchor=anchor, timings_ms={})
        s = score(res, frame, sc).metrics
        assert s["lost"] == 0 and s["false"] == 0
        assert s["attitude_err_arcsec"] < EXACT_ATTITUDE_ARCSEC
        assert s[f"err_{anchor}_mean_px"] < 1e-3 and s["centroid_err_px"] < 1e-3
        assert s[f"err_{anchor}_over_1px"] == 0.0
    # mid positions scored against the start attitude: off by half the roll over T (1 deg)
    assert s["attitude_err_start_arcsec"] == pytest.approx(3600.0, rel=1e-3)


# ----------------------------------------------------------------------------- fig10
def test_parse_omega_grid():
    assert parse_omega_grid("0..10") == [float(k) for k in range(11)]
    assert parse_omega_grid("0..10:2.5") == [0.0, 2.5, 5.0, 7.5, 10.0]
    assert parse_omega_grid("1, 2.5,10") == [1.0, 2.5, 10.0]
    assert parse_omega_grid("3") == [3.0]
    for bad, msg in (("a..b", "--omega must be"), ("5..1", "low..high"),
                     ("0..4:0", "step must be > 0"), ("", "at least one")):
        with pytest.raises(ValueError, match=msg):
            parse_omega_grid(bad)


def test_fig10_cli_writes_png_and_csv(tmp_path, capsys):
    code = main(["eval", "fig10", "--omega", "0,10", "--runs", "1", "--out", str(tmp_path),
                 "--json"])
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    rows = pd.read_csv(tmp_path / "fig10.csv")
    assert (tmp_path / "fig10.png").stat().st_size > 1000
    assert len(rows) == 4 and set(rows.method) == {"blurred", "restored"}
    at10 = rows[rows.omega_deg_s == 10].set_index("method")
    assert at10.loc["restored", "mean_err_px"] < RESTORED_MAX_ERR_PX
    assert at10.loc["blurred", "mean_err_px"] > BLURRED_MIN_ERR_PX
    at0 = rows[rows.omega_deg_s == 0].set_index("method")
    # static: no trail, both estimate the same position
    assert at0.loc["blurred", "mean_err_px"] < RESTORED_MAX_ERR_PX
    assert out["png"].endswith("fig10.png") and len(out["points"]) == 4


def test_fig10_usage_error_exits_2(tmp_path, capsys):
    assert main(["eval", "fig10", "--omega", "10..0", "--out", str(tmp_path)]) == 2
    assert "low..high" in capsys.readouterr().err


# ----------------------------------------------------------------------------- crlb
def test_crlb_cli_ratio_within_ten_percent(capsys):
    assert main(["eval", "crlb", "--json", "--draws", "2000"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert {"rms_px", "crlb_px", "ratio"} <= set(res)
    assert res["ratio"] == pytest.approx(res["rms_px"] / res["crlb_px"])
    assert res["ratio"] <= CRLB_MAX_RATIO
    # the bound cannot be beaten by much by any estimator (sample scatter ~1/sqrt(2 N) = 1.6 %)
    assert res["ratio"] > 0.95
    # the thresholded CoG, the paper's [2], is well above the bound at this SNR
    assert res["methods"]["cog_threshold"] > 1.2 * res["crlb_px"]


def test_crlb_monte_carlo_scales_with_snr():
    lo = crlb_monte_carlo(peak_snr=5.5, n_draws=500)
    hi = crlb_monte_carlo(peak_snr=22.0, n_draws=500)
    assert hi["crlb_px"] < 0.5 * lo["crlb_px"]
    with pytest.raises(ValueError, match="peak_snr must be within 1 <= peak_snr <= 10000"):
        crlb_monte_carlo(peak_snr=0.0)

"""Tests for ``starbench eval table2`` (eval/paper/_table2.py, eval/cli/_table2.py).

Fast by construction: the pure table functions on synthetic tables, one reduced grid through
the real renderer and noise model checked against closed-form PSNRs of clipped Gaussian
noise, and the CLI's JSON shape with one run and three methods.
"""

from __future__ import annotations

import json
import math
import re
import statistics
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from scipy import stats

from starbench.eval.cli import main
from starbench.eval.paper._table2 import (
    OMEGAS_DEG_S,
    PAPER_METHODS,
    PAPER_TABLE2_DB,
    SIGMAS_DN,
    Table2Config,
    advantage_shrinks,
    mask_background,
    noise_rng,
    reference_dn,
    run_table2,
    summarize_runs,
    table2_markdown,
    verdict,
)
from starbench.processing import denoise

#: Float64 sums of a few numbers: exact up to rounding, dB.
ARITH_ATOL_DB = 1e-9
#: The closed-form PSNRs below model the background only; the ~0.3 % of pixels that hold star
#: signal (and the finite sample of 1024^2 pixels, ~0.003 dB) are not in the model, dB.
BACKGROUND_MODEL_ATOL_DB = 0.2
#: The paper's Table 2 as its text has it, shipped with the tests (cited in the file)
PAPER_TABLE_TEXT = Path(__file__).resolve().parent / "data" / "paper_table2.txt"
#: The whole paper in the shared workspace, when there is one (not part of the repo)
PAPER_TEXT = Path(__file__).resolve().parents[2] / "shared" / "paper" / \
    "blurred-star-image-processing.txt"


# --------------------------------------------------------------------------- the paper's numbers
def _paper_rows_from_text(text: str) -> dict[tuple[float, float], list[float]]:
    """Parse Table 2's nine data lines from the paper's text independently of the module."""
    start = text.index("Table 2. Comparison of PSNR")
    rows, omega = {}, None
    for line in text[start:].splitlines()[1:40]:
        m = re.match(r"\s*(?:\$w = ([\d.]+)\$)?\s*\$\\sigma = (\d+)\$\s+(.*)", line)
        if not m:
            continue
        if m.group(1):
            omega = float(m.group(1))
        rows[(omega, float(m.group(2)))] = [float(v) for v in m.group(3).split()]
    return rows


def test_paper_table_transcribed_from_the_paper_text():
    shipped = PAPER_TABLE_TEXT.read_text(encoding="utf-8")
    if PAPER_TEXT.exists():  # the shipped lines are the paper's own, byte for byte
        table = shipped[shipped.index("Table 2. Comparison of PSNR"):].rstrip("\n")
        assert table in PAPER_TEXT.read_text(encoding="utf-8")
    parsed = _paper_rows_from_text(shipped)
    assert set(parsed) == {(o, s) for o in OMEGAS_DEG_S for s in SIGMAS_DN}
    for key, values in parsed.items():
        assert [PAPER_TABLE2_DB[key][m] for m in PAPER_METHODS] == values


# --------------------------------------------------------------------------- pure pieces
def test_reference_dn_divides_by_gain_and_clips_to_the_adc_range():
    clean_e = np.array([[0.0, 7.0], [700.0, 1e6]], dtype=np.float32)
    ref = reference_dn(clean_e, gain_e_per_dn=0.7, adc_max_dn=1023.0)
    np.testing.assert_allclose(ref, [[0.0, 10.0], [1000.0, 1023.0]], rtol=1e-12)
    assert ref.dtype == np.float64


def test_noise_rng_is_keyed_by_values_and_run():
    a = noise_rng(3, 1.0, 80.0, 2).standard_normal(4)
    b = noise_rng(3, 1, 80, 2).standard_normal(4)
    np.testing.assert_array_equal(a, b)
    for other in (noise_rng(4, 1.0, 80.0, 2), noise_rng(3, 5.0, 80.0, 2),
                  noise_rng(3, 1.0, 90.0, 2), noise_rng(3, 1.0, 80.0, 3)):
        assert not np.array_equal(a, other.standard_normal(4))


def test_mask_background_matches_denoise_presegment_option():
    rng = np.random.default_rng(5)
    noisy = np.clip(np.round(rng.normal(0.0, 80.0, (64, 64))), 0, 1023).astype(np.float32)
    noisy[30:33, 30:33] += 600.0
    ours = mask_background(denoise(noisy, "lowpass"), noisy, threshold_dn=128.0)
    theirs = denoise(noisy, "lowpass", presegment_dn=128.0)
    np.testing.assert_array_equal(ours, theirs)
    assert ours.dtype == theirs.dtype


def _per_run(values: dict[str, list[float]], *, presegment=False, omega=1.0, sigma=70.0):
    return pd.DataFrame([
        {"omega_deg_s": omega, "sigma_dn": sigma, "method": m, "presegment": presegment,
         "run": r, "psnr_db": v}
        for m, vs in values.items() for r, v in enumerate(vs)])


def test_summarize_runs_mean_and_standard_error():
    vals = {"adaptthr": [30.0, 31.5, 29.25, 30.75], "fixed": [25.0]}
    out = summarize_runs(_per_run(vals)).set_index("method")
    for m, vs in vals.items():
        assert out.loc[m, "psnr_db"] == pytest.approx(statistics.fmean(vs), abs=ARITH_ATOL_DB)
        assert out.loc[m, "runs"] == len(vs)
    se = statistics.stdev(vals["adaptthr"]) / math.sqrt(4)
    assert out.loc["adaptthr", "psnr_se_db"] == pytest.approx(se, abs=ARITH_ATOL_DB)
    assert math.isnan(out.loc["fixed", "psnr_se_db"])


def test_verdict_picks_the_best_baseline_and_pairs_the_runs():
    vals = {"adaptthr": [31.0, 32.0, 30.0], "fixed": [29.0, 29.0, 29.0],
            "bayes": [31.5, 32.0, 29.0], "sure": [30.0, 30.0, 30.0], "lowpass": [28.0] * 3}
    row = verdict(_per_run(vals), presegment=False).iloc[0]
    assert row["best_baseline"] == "bayes"
    diffs = [a - b for a, b in zip(vals["adaptthr"], vals["bayes"], strict=True)]
    assert row["margin_db"] == pytest.approx(statistics.fmean(diffs), abs=ARITH_ATOL_DB)
    assert row["margin_se_db"] == pytest.approx(statistics.stdev(diffs) / math.sqrt(3),
                                                abs=ARITH_ATOL_DB)
    assert row["holds"] == (statistics.fmean(diffs) >= 0)
    worse = dict(vals, adaptthr=[29.0, 29.5, 28.0])
    assert not verdict(_per_run(worse), presegment=False).iloc[0]["holds"]
    with pytest.raises(ValueError, match="missing"):
        verdict(_per_run({"adaptthr": [1.0]}), presegment=False)


def test_advantage_shrinks_compares_high_rate_with_the_lower_rates():
    v = pd.DataFrame({"omega_deg_s": [0.1, 1.0, 5.0] * 2, "sigma_dn": [70.0] * 3 + [80.0] * 3,
                      "margin_db": [2.0, 1.5, 0.5, -0.1, 1.0, 0.5]})
    assert advantage_shrinks(v) == {70.0: True, 80.0: None}
    v.loc[2, "margin_db"] = 1.6
    assert advantage_shrinks(v)[70.0] is False


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="runs must be an integer >= 1"):
        Table2Config(runs=0)
    with pytest.raises(ValueError, match="methods must be distinct names"):
        Table2Config(methods=("adaptthr", "wiener"))
    with pytest.raises(ValueError, match="segment_reading must be one of"):
        Table2Config(segment_reading="before")
    with pytest.raises(ValueError, match="threshold_dn must be a finite number > 0 DN"):
        Table2Config(threshold_dn=-1.0)


# --------------------------------------------------------------------------- through the renderer
def _clipped_noise_psnr_db(sigma_dn: float, *, threshold_dn: float | None) -> float:
    """PSNR of rounded, clipped N(0, sigma) noise on a 0 DN background, peak 1023 DN.

    The background pixel is ``max(round(n), 0)``; with a fixed threshold the pixels whose
    value is below it are set to 0. Summed over whole DN values k with their probabilities.
    """
    k = np.arange(0, 2000, dtype=np.float64)
    p = stats.norm.cdf((k + 0.5) / sigma_dn) - stats.norm.cdf((k - 0.5) / sigma_dn)
    p[0] = stats.norm.cdf(0.5 / sigma_dn)
    if threshold_dn is not None:
        p[k < threshold_dn] = 0.0
    mse = float(np.sum(p * k * k))
    return 10.0 * math.log10(1023.0**2 / mse)


@pytest.fixture(scope="module")
def small_result():
    cfg = Table2Config(runs=2, methods=("noisy", "fixed"), omegas_deg_s=(1.0,),
                       sigmas_dn=(70.0, 90.0), presegment="both", seed=11)
    return run_table2(cfg, progress=False, fig5_omega_deg_s=None)


def test_noisy_and_fixed_psnr_match_the_clipped_noise_model(small_result):
    rows = small_result.rows
    for sigma in (70.0, 90.0):
        cell = rows[(rows["sigma_dn"] == sigma) & ~rows["presegment"]].set_index("method")
        assert cell.loc["noisy", "psnr_db"] == pytest.approx(
            _clipped_noise_psnr_db(sigma, threshold_dn=None), abs=BACKGROUND_MODEL_ATOL_DB)
        assert cell.loc["fixed", "psnr_db"] == pytest.approx(
            _clipped_noise_psnr_db(sigma, threshold_dn=128.0), abs=BACKGROUND_MODEL_ATOL_DB)
    # fixed after the fixed pre-segmentation is the same operation again
    pre = rows[rows["presegment"]].set_index(["sigma_dn", "method"])["psnr_db"]
    plain = rows[~rows["presegment"]].set_index(["sigma_dn", "method"])["psnr_db"]
    for sigma in (70.0, 90.0):
        assert pre.loc[(sigma, "fixed")] == plain.loc[(sigma, "fixed")]
    assert "noisy" not in set(rows[rows["presegment"]]["method"])
    assert set(small_result.rows["runs"]) == {2}


def test_a_cell_does_not_depend_on_the_rest_of_the_grid(small_result):
    cfg = Table2Config(runs=1, methods=("noisy",), omegas_deg_s=(1.0,), sigmas_dn=(90.0,),
                       presegment="no", seed=11)
    alone = run_table2(cfg, progress=False, fig5_omega_deg_s=None).per_run
    big = small_result.per_run
    ref = big[(big["sigma_dn"] == 90.0) & (big["method"] == "noisy") & (big["run"] == 0)]
    assert alone["psnr_db"].iloc[0] == ref["psnr_db"].iloc[0]


# --------------------------------------------------------------------------- CLI
def test_cli_json_shape_and_files(capsys, tmp_path):
    methods = ("noisy", "fixed", "adaptthr")
    code = main(["eval", "table2", "--runs", "1", "--methods", ",".join(methods), "--json",
                 "--no-progress", "--out", str(tmp_path)])
    captured = capsys.readouterr()
    assert code == 0
    obj = json.loads(captured.out)
    assert list(obj) == ["rows"]
    rows = obj["rows"]
    # noisy only without pre-segmentation; fixed and adaptthr with and without
    assert len(rows) == len(OMEGAS_DEG_S) * len(SIGMAS_DN) * (1 + 2 * 2)
    for r in rows:
        assert {"omega_deg_s", "sigma_dn", "method", "psnr_db", "psnr_se_db"} <= set(r)
        assert r["psnr_se_db"] is None  # one run: no standard error
        assert math.isfinite(r["psnr_db"])
        key = (r["omega_deg_s"], r["sigma_dn"])
        assert r["paper_psnr_db"] == PAPER_TABLE2_DB[key][r["method"]]
    assert {(r["method"], r["presegment"]) for r in rows} == {
        ("noisy", False), ("fixed", False), ("fixed", True), ("adaptthr", False),
        ("adaptthr", True)}
    csv = pd.read_csv(tmp_path / "table2.csv")
    assert len(csv) == len(rows)
    assert "without pre-segmentation" in (tmp_path / "table2.md").read_text(encoding="utf-8")
    assert (tmp_path / "table2_fig5.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_markdown_reports_the_verdict_only_with_all_baselines(small_result):
    md = table2_markdown(small_result)
    assert "| 1 | 70 |" in md and "[17.52]" in md  # the paper's noisy PSNR beside ours
    assert "AdaptThr ≥ each" not in md  # adaptthr and three baselines were not run


@pytest.mark.parametrize("argv", [["--runs", "0"], ["--methods", "adaptthr,wiener"],
                                  ["--presegment", "maybe"]])
def test_cli_usage_errors_exit_2(argv, capsys):
    assert main(["eval", "table2", "--no-progress", "--no-figure", *argv]) == 2
    assert "error" in capsys.readouterr().err

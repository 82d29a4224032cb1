"""`starbench eval run`: outputs, determinism, resume, Dask equality, bad sweeps."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from starbench.eval.cli import main
from starbench.eval.sweep._runner import RunConfig, regenerate_frame, run_sweep

TIMING_COLS = ("render_ms", "noise_ms", "process_ms", "score_ms")


def _strip(df: pd.DataFrame) -> pd.DataFrame:
    return df[[c for c in df.columns if not c.endswith("_ms")]]


def test_run_writes_everything_and_resumes(tmp_path, small_scene, capsys):
    out = tmp_path / "run"
    args = ["eval", "run", "--scene", small_scene, "--sweep", "omega=0..4:2", "--runs", "2",
            "--methods", "none,adaptthr,wiener", "--out", str(out), "--json"]
    assert main(args) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["points"] == 3 and res["frames"] == 6 and res["out"] == str(out)
    assert {"omega_deg_s", "method", "centroid_err_px", "lost", "psnr_db"} <= set(
        res["summary"][0])
    assert [r["omega_deg_s"] for r in res["summary"]][::3] == [0, 2, 4]
    for name in ("frames.parquet", "stars.parquet", "summary.csv", "summary.md", "run.json",
                 "centroid_err_vs_omega_deg_s.png", "lost_vs_omega_deg_s.png",
                 "psnr_vs_omega_deg_s.png", "attitude_err_vs_omega_deg_s.png"):
        assert (out / name).exists(), name
    frames = pd.read_parquet(out / "frames.parquet")
    assert len(frames) == 3 * 2 * 3
    assert set(frames.method) == {"none", "adaptthr", "wiener"}
    # Rerun: nothing is recomputed, results identical.
    before = _strip(frames)
    (out / "points" / "p00001.frames.parquet").unlink()  # as if point 1 never finished
    assert main(args) == 0
    capsys.readouterr()
    after = _strip(pd.read_parquet(out / "frames.parquet"))
    pd.testing.assert_frame_equal(before, after)


def test_any_frame_regenerates_alone(tmp_path, small_scene):
    cfg = RunConfig(scene=small_scene, sweeps=("omega=1,3",), methods=("none",), runs=2)
    a = regenerate_frame(cfg, 1, 1)[2]
    b = regenerate_frame(cfg, 1, 1)[2]
    c = regenerate_frame(cfg, 1, 0)[2]
    assert np.array_equal(a, b) and not np.array_equal(a, c)


def test_different_run_in_same_dir_is_refused(tmp_path, small_scene):
    out = tmp_path / "r"
    run_sweep(RunConfig(scene=small_scene, sweeps=("omega=0,1",), methods=("none",), runs=1),
              out, progress=False)
    with pytest.raises(ValueError, match="holds a different run"):
        run_sweep(RunConfig(scene=small_scene, sweeps=("omega=0,2",), methods=("none",),
                            runs=1), out, progress=False)


@pytest.mark.parametrize("bad", ["omega=10..0", "omega=a..b", "speed=1..3"])
def test_bad_sweep_exits_2_with_grammar(bad, capsys):
    assert main(["eval", "run", "--sweep", bad, "--out", "/tmp/never"]) == 2
    err = capsys.readouterr().err
    assert "a..b" in err


@pytest.mark.slow
def test_dask_equals_serial(tmp_path, small_scene):
    cfg = RunConfig(scene=small_scene, sweeps=("omega=0..3",), methods=("none", "adaptthr"),
                    runs=1)
    run_sweep(cfg, tmp_path / "serial", progress=False)
    run_sweep(cfg, tmp_path / "dask", workers=2, progress=False)
    a = _strip(pd.read_parquet(tmp_path / "serial" / "frames.parquet"))
    b = _strip(pd.read_parquet(tmp_path / "dask" / "frames.parquet"))
    pd.testing.assert_frame_equal(a, b)
    sa = pd.read_parquet(tmp_path / "serial" / "stars.parquet")
    sb = pd.read_parquet(tmp_path / "dask" / "stars.parquet")
    pd.testing.assert_frame_equal(sa, sb)


def test_sweep_carries_the_centroid_bound_and_plots_it(tmp_path, small_scene):
    """Each frame row carries the Cramér-Rao bounds of its centroid errors over its found
    scored stars (positive, finite; the RMS one equals the stars' own sqrt(mean(along^2 +
    across^2)), computed by projection on the trail direction instead of from the
    covariance's trace), and the centroid plot draws them as lines labelled as the bound."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from starbench.eval.sweep._report import plot_summary

    cfg = RunConfig(scene=small_scene, sweeps=("omega=0,4",), methods=("none",), runs=1)
    out = tmp_path / "b"
    run_sweep(cfg, out, progress=False)
    frames = pd.read_parquet(out / "frames.parquet")
    stars = pd.read_parquet(out / "stars.parquet")
    for col in ("crlb_rms_px", "crlb_l1_px"):
        v = frames[col].to_numpy(float)
        assert np.isfinite(v).all() and (v > 0).all(), (col, v)
    for _, r in frames.iterrows():
        s = stars[(stars.point == r.point) & stars.found & stars.in_frame]
        rms = np.sqrt(np.mean(s.crlb_along_px ** 2 + s.crlb_across_px ** 2))
        assert r.crlb_stars == len(s) > 0
        assert r.crlb_rms_px == pytest.approx(rms, rel=1e-9)
        # a lower bound on the RMS error the sweep measured (loose: few stars, one frame)
        assert r.crlb_rms_px < 1.5 * r.rms_px
    # at omega = 0 the trail bound is the static star's: processing's pixel-integrated
    # Gaussian Fisher bound (another code path, eval/_identify.bound_px: per-axis sigma)
    from starbench.eval._identify import bound_px

    scene, frame, _ = regenerate_frame(cfg, 0, 0)
    lab = frame.labels
    p0 = stars[stars.point == 0]
    s0 = (p0.found & p0.in_frame).to_numpy()
    assert len(p0) == len(lab)
    sig = bound_px(lab.electrons[s0] / scene.gain_e_per_dn, lab.x_mid_px[s0],
                   lab.y_mid_px[s0], scene)
    static_rms = float(np.sqrt(np.mean(2 * sig ** 2)))
    assert frames.crlb_rms_px[frames.point == 0].item() == pytest.approx(static_rms, rel=1e-5)
    summary = pd.read_csv(out / "summary.csv")
    assert np.isfinite(summary["crlb_l1_px"]).all()
    captured = []
    real_subplots = plt.subplots

    def spy(*a, **k):
        fig, ax = real_subplots(*a, **k)
        captured.append(ax)
        return fig, ax

    plt.subplots = spy
    try:
        plot_summary(summary, ["omega_deg_s"], tmp_path)
    finally:
        plt.subplots = real_subplots
    overview = captured[0].ravel()[0]  # the overview's centroid panel
    bound = [ln for ln in overview.get_lines() if "CRLB" in ln.get_label()]
    assert len(bound) == 1 and bound[0].get_linestyle() == "--"
    np.testing.assert_allclose(bound[0].get_ydata(), summary.sort_values(
        "omega_deg_s")["crlb_l1_px"].to_numpy(), rtol=1e-12)

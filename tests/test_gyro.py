"""The rate-gyro model and the sweep's omega_source = gyro."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from starbench.scenes import load_scene
from starbench.sim.tracks._gyro import gyro_rate

RAD = math.pi / 180.0


def test_no_errors_is_the_truth():
    w = np.array([0.1, -0.2, 0.05])
    np.testing.assert_array_equal(gyro_rate(w, rng=0), w)


def test_bias_has_its_magnitude_and_misalignment_keeps_the_norm():
    rng = np.random.default_rng(1)
    w = np.zeros(3)
    for _ in range(20):
        b = gyro_rate(w, bias_deg_s=0.3, rng=rng)
        assert np.linalg.norm(b) == pytest.approx(0.3 * RAD, rel=1e-12)
    w = np.array([0.0, 0.0, 5.0 * RAD])
    for _ in range(20):
        m = gyro_rate(w, misalignment_deg=0.5, rng=rng)
        assert np.linalg.norm(m) == pytest.approx(np.linalg.norm(w), rel=1e-12)
        ang = math.degrees(math.acos(min(1.0, m @ w / np.linalg.norm(w) ** 2)))
        assert ang <= 0.5 + 1e-9  # the axis turns by at most the misalignment


def test_white_noise_rms_per_axis():
    rng = np.random.default_rng(2)
    n = np.array([gyro_rate(np.zeros(3), noise_deg_s=0.2, rng=rng) for _ in range(4000)])
    rms = np.sqrt(np.mean(n**2, axis=0)) / RAD
    # 4000 draws: the rms is known to ~1.1 %; allow 5 %
    np.testing.assert_allclose(rms, 0.2, rtol=0.05)
    np.testing.assert_allclose(n.mean(axis=0) / RAD, 0.0, atol=0.02)


def test_bad_parameters():
    with pytest.raises(ValueError, match="bias_deg_s must be a finite number >= 0"):
        gyro_rate(np.zeros(3), bias_deg_s=-1.0)


@pytest.mark.slow
def test_sweep_with_gyro_rate(tmp_path):
    from starbench.eval.sweep._runner import RunConfig, run_sweep
    from starbench.scenes import load_scene, scene_to_toml

    p = tmp_path / "small.toml"
    p.write_text(scene_to_toml(load_scene("star1000", width_px=256, height_px=256,
                                          mag_limit=8.0, axis="x")))
    cfg = RunConfig(scene=str(p), sweeps=("omega=5", "gyro_bias_deg_s=0,1"),
                    methods=("wiener",), runs=1)
    run_sweep(cfg, tmp_path / "run", progress=False)
    f = pd.read_parquet(tmp_path / "run" / "frames.parquet")
    assert set(f["omega_source"]) == {"gyro"}
    err = dict(zip(f["gyro_bias_deg_s"], f["gyro_rate_err_deg_s"], strict=True))
    assert err[0] == pytest.approx(0.0, abs=1e-12)
    assert err[1] == pytest.approx(1.0, rel=1e-9)  # a bias only: its magnitude
    plain = RunConfig(scene=str(p), sweeps=("omega=5",), methods=("wiener",), runs=1)
    run_sweep(plain, tmp_path / "plain", progress=False)
    g = pd.read_parquet(tmp_path / "plain" / "frames.parquet")
    assert set(g["omega_source"]) == {"truth"}
    # a zero-error gyro gives the truth's frame exactly
    cols = ["centroid_err_px", "lost", "false"]
    pd.testing.assert_frame_equal(f[f["gyro_bias_deg_s"] == 0][cols].reset_index(drop=True),
                                  g[cols].reset_index(drop=True))


def test_gyro_scene_keys_round_trip_and_rules(tmp_path):
    """[gyro] scene keys: omega_source and the three error terms, saved and loaded, and the
    rate given to processing is the gyro's reading (a bias alone: |w_meas - w| = b)."""
    from starbench.scenes import ConfigError, Rate, scene_to_toml
    from starbench.sim import processing_rate

    sc = load_scene("star1000", omega_deg_s=5.0, axis="x", omega_source="gyro",
                    gyro_bias_deg_s=0.5)
    f = tmp_path / "g.toml"
    f.write_text(scene_to_toml(sc))
    assert load_scene(f).gyro == sc.gyro
    rate, row = processing_rate(sc, np.random.default_rng(1))
    assert isinstance(rate, Rate)
    assert row["omega_source"] == "gyro"
    assert row["gyro_rate_err_deg_s"] == pytest.approx(0.5, rel=1e-9)
    err = np.degrees(np.linalg.norm(rate.vector - sc.motion.omega_rad_s))
    assert err == pytest.approx(0.5, rel=1e-9)
    # a bias of fixed size in a uniform direction: b / sqrt(3) per component
    assert rate.sigma_rad_s == pytest.approx(np.radians(0.5) / np.sqrt(3.0), rel=1e-12)
    truth_scene = load_scene("star1000", omega_deg_s=5.0)
    truth, row = processing_rate(truth_scene, None)
    assert row == {"omega_source": "truth", "gyro_rate_err_deg_s": 0.0}
    assert truth == truth_scene.rate and truth.sigma_rad_s == 0.0
    with pytest.raises(ConfigError, match="used only with omega_source = 'gyro'"):
        load_scene("star1000", gyro_bias_deg_s=0.5)
    with pytest.raises(ConfigError, match="omega_source must be one of"):
        load_scene("star1000", omega_source="imu")
    with pytest.raises(ConfigError, match="gyro_noise_deg_s must be"):
        load_scene("star1000", omega_source="gyro", gyro_noise_deg_s=-1.0)

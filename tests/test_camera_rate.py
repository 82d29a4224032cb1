"""The values processing takes: Camera, Rate and Calibration, made by a Scene or by hand.

A frame processed with a camera and rate built by hand from the sensor's numbers gives the
same result as with the scene's, and no signature under processing/ takes a Scene.
"""

from __future__ import annotations

import ast
import math
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from starbench.processing import ProcessOptions, motion_blur_for, process, solve
from starbench.scenes import BrownConrady, Calibration, Camera, Rate, load_scene
from starbench.sim import apply_noise, calibration_for, field_stars, processing_rate, render

ROOT = Path(__file__).resolve().parents[1]


def test_scene_camera_is_the_sensor():
    sc = load_scene("star1000_rolling", omega_deg_s=10.0, axis="x")
    s, cam = sc.sensor, sc.camera
    assert (cam.width_px, cam.height_px) == (s.width_px, s.height_px)
    assert cam.focal_length_px == s.focal_length_px
    assert cam.focal_length_mm == pytest.approx(s.focal_length_mm, rel=1e-15)
    assert cam.principal_point_px == ((s.width_px - 1) / 2, (s.height_px - 1) / 2)
    assert cam.exposure_s == s.exposure_s and cam.readout == "rolling"
    assert cam.line_time_s == s.line_time_s and cam.readout_direction == s.readout_direction
    assert cam.reference_time_s == s.reference_time_s
    np.testing.assert_array_equal(cam.row_start_s([0.0, 10.5, 1023.0]),
                                  s.row_start_s([0.0, 10.5, 1023.0]))
    assert cam.distortion is None and not cam.is_distorted
    lens = load_scene("star1000", distortion_k1=0.1).camera
    assert isinstance(lens.distortion, BrownConrady) and lens.is_distorted
    assert lens.distortion.valid_radius == load_scene("star1000", distortion_k1=0.1).sensor \
        .distortion_field_radius


def test_scene_rate_is_its_motion_in_rad_s():
    sc = load_scene("star1000", omega_deg_s=-3.0, axis=(0.6, 0.8, 0.0))
    assert sc.rate == Rate(tuple(sc.motion.omega_rad_s))
    assert sc.rate == Rate.from_deg_s(-3.0, (0.6, 0.8, 0.0))
    assert sc.rate.magnitude_deg_s == pytest.approx(3.0, rel=1e-14)
    assert Rate.from_deg_s(2.0, "x").omega_rad_s == (math.radians(2.0), 0.0, 0.0)
    assert Rate.from_deg_s(1.0, "0,0,2").omega_rad_s == (0.0, 0.0, math.radians(1.0))
    assert Rate.from_deg_s(1.0, "z", sigma_deg_s=0.1).sigma_rad_s == math.radians(0.1)
    assert Rate().magnitude_rad_s == 0.0


def test_bad_values_name_the_parameter():
    with pytest.raises(ValueError, match="focal_length_px must be > 0 px"):
        Camera(64, 64, -1.0)
    with pytest.raises(ValueError, match="width_px must be a whole number >= 1 px"):
        Camera(0, 64, 100.0)
    with pytest.raises(ValueError, match=r"readout must be one of \['global', 'rolling'\]"):
        Camera(64, 64, 100.0, readout="rows")
    with pytest.raises(ValueError, match="line_time_s must be 0 s for readout='global'"):
        Camera(64, 64, 100.0, line_time_s=1e-4)
    with pytest.raises(ValueError, match="principal_point_px must be two finite numbers"):
        Camera(64, 64, 100.0, principal_point_px=(1.0,))
    with pytest.raises(ValueError, match="camera.exposure_s must be given"):
        motion_blur_for(Camera(64, 64, 100.0), Rate())
    with pytest.raises(ValueError, match="omega_rad_s must be a finite 3-vector"):
        Rate((1.0, 2.0))
    with pytest.raises(ValueError, match="sigma_rad_s must be >= 0 rad/s"):
        Rate((0.0, 0.0, 0.1), -1.0)
    with pytest.raises(ValueError, match=r"axis must be one of \['x', 'y', 'z'\]"):
        Rate.from_deg_s(1.0, "w")
    with pytest.raises(ValueError, match="calibration must be one of"):
        calibration_for(load_scene("star1000"), "bias")


def test_calibration_kinds():
    sc = load_scene("star1000")
    assert Calibration().kind == "none"
    assert calibration_for(sc).kind == "dark"
    assert calibration_for(sc.replace(mode="paper")).kind == "none"
    cal = calibration_for(sc, "dark+flat")
    assert cal.kind == "dark+flat" and cal.pedestal_dn == sc.sensor.bias_dn
    assert cal.dark_dn.shape == (sc.sensor.height_px, sc.sensor.width_px)


def test_a_hand_built_camera_and_rate_process_like_the_scenes():
    sc = load_scene("star1000", omega_deg_s=10.0, axis="x")
    frame = render(sc, field_stars(sc), seed=0)
    noisy = apply_noise(frame.clean_e, sc, np.random.default_rng(3))
    s = sc.sensor
    # a real camera's numbers: 1024 px, f / pitch, T; a gyro's rate in deg/s about x
    cam = Camera(1024, 1024, 54.646 * 1000.0 / 15.0, exposure_s=0.2)
    rate = Rate.from_deg_s(10.0, "x")
    assert cam.focal_length_px == s.focal_length_px and rate == sc.rate
    noise = calibration_for(sc)
    for method in ("wiener", "trail_matched"):
        a = process(noisy, sc.camera, sc.rate, method=method, noise=noise)
        b = process(noisy, cam, rate, method=method, noise=noise)
        pd.testing.assert_frame_equal(a.detections, b.detections)
        np.testing.assert_array_equal(a.image, b.image)
    res = process(noisy, cam, rate, method="wiener", noise=noise,
                  options=ProcessOptions(threshold_sigma=7.0))
    assert res.info["threshold_sigma"] == 7.0 and res.info["calibration"] == "dark"
    assert res.info["omega_rad_s"] == rate.omega_rad_s


def test_the_gyro_gives_a_rate_not_a_scene():
    sc = load_scene("star1000", omega_deg_s=10.0, axis="x", omega_source="gyro",
                    gyro_noise_deg_s=0.1)
    rate, row = processing_rate(sc, np.random.default_rng(0))
    assert isinstance(rate, Rate) and rate.sigma_rad_s == pytest.approx(math.radians(0.1))
    assert row["gyro_rate_err_deg_s"] > 0


def test_solve_without_a_rate_is_solve_image(monkeypatch):
    """solve(image, camera) hands the camera's focal length and PSF to solve_image."""
    from starbench.processing.identification import _star_id as _identify

    seen = {}

    def fake(image, database, **kw):
        seen.update(kw, database=database)
        return "idn", "det"

    monkeypatch.setattr(_identify, "solve_image", fake)
    cam = Camera(64, 48, 500.0, exposure_s=0.1, psf_sigma_px=1.5)
    assert solve(np.zeros((48, 64)), cam, database="db", parity=1) == ("idn", "det")
    assert seen == {"focal_length_px": 500.0, "psf_sigma_px": 1.5, "parity": 1,
                    "database": "db"}


def test_no_scene_in_a_processing_signature():
    """No parameter of a function under processing/ is called scene or annotated Scene."""
    bad = []
    for path in sorted((ROOT / "processing").rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                a = node.args
                for arg in a.posonlyargs + a.args + a.kwonlyargs:
                    ann = ast.unparse(arg.annotation) if arg.annotation else ""
                    if "scene" in arg.arg.lower() or "Scene" in ann:
                        bad.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.name}"
                                   f"({arg.arg})")
    assert not bad, "Scene in a processing signature:\n" + "\n".join(bad)


def test_process_takes_at_most_eight_parameters():
    import inspect

    assert len(inspect.signature(process).parameters) <= 8

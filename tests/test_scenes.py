"""Scene configs: the paper's Table 1, validation messages, overrides, TOML round trip."""

from __future__ import annotations

import math

import pytest

from starbench.scenes import (
    ConfigError,
    Motion,
    Sensor,
    load_scene,
    scene_from_dict,
    scene_names,
    scene_to_toml,
)


def test_star1000_is_table1():
    sc = load_scene("star1000")
    s = sc.sensor
    assert (s.width_px, s.height_px, s.pixel_pitch_um, s.focal_length_mm) == (1024, 1024, 15.0,
                                                                               54.646)
    assert (s.exposure_s, s.aperture_mm, s.psf_sigma_px, s.dynamic_range_deg_s) == (0.2, 40.0,
                                                                                    1.0, 2.0)
    assert s.adc_bits == 10 and s.adc_max_dn == 1023
    assert (sc.pointing.ra_deg, sc.pointing.dec_deg, sc.mag_limit) == (150.0, 15.0, 6.95)
    # Table 1's "20 x 20 deg" is inconsistent: the optics give 16.0 deg.
    assert s.derived_fov_deg == pytest.approx(16.0, abs=1e-3)
    assert "16.0 deg" in sc.notes and "star1000" in scene_names()


def test_inconsistent_fov_rejected():
    with pytest.raises(ConfigError, match=r"fov_deg must agree .* = 16\.000 deg, got 20\.0 deg"):
        Sensor(fov_deg=20.0)
    assert Sensor(fov_deg=16.0).fov_deg == 16.0


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"exposure_s": -0.1}, r"exposure_s must be > 0 s, got -0\.1"),
        ({"pixel_pitch_um": 0.0}, r"pixel_pitch_um must be > 0 um, got 0\.0"),
        ({"qe": 1.5}, r"qe must be <= 1, got 1\.5"),
        ({"adc_bits": 10.5}, r"adc_bits must be a whole number bits, got 10\.5"),
        ({"psf_kind": "bessel"}, r"psf_kind must be one of \['airy', 'airy_pillbox'"),
        ({"focal_length_mm": float("inf")}, r"focal_length_mm must be finite mm"),
    ],
)
def test_bad_sensor_values(kwargs, match):
    with pytest.raises(ConfigError, match=match):
        Sensor(**kwargs)


def test_bad_motion_values():
    with pytest.raises(ConfigError, match=r"omega_deg_s must be finite deg/s, got nan"):
        Motion(omega_deg_s=float("nan"))
    with pytest.raises(ConfigError, match="axis must be"):
        Motion(omega_deg_s=1.0, axis="w")
    with pytest.raises(ConfigError, match="non-zero 3-vector"):
        Motion(omega_deg_s=1.0, axis=(0, 0, 0))
    m = Motion(omega_deg_s=2.0, axis="1,1,0")
    assert m.axis == pytest.approx((math.sqrt(0.5), math.sqrt(0.5), 0.0))
    assert Motion(omega_deg_s=10, axis="x").omega_rad_s == pytest.approx([math.radians(10), 0, 0])


def test_overrides_and_round_trip():
    sc = load_scene("star1000", omega_deg_s=10, axis="x", sigma_dn=70, mode="paper",
                    mag_limit=6.0)
    assert sc.motion.omega_deg_s == 10 and sc.motion.axis_name == "x"
    assert sc.noise.sigma_dn == 70 and sc.noise.mode == "paper" and sc.mag_limit == 6.0
    import tomllib

    again = scene_from_dict(tomllib.loads(scene_to_toml(sc)))
    assert again == sc and hash(again) == hash(sc)
    with pytest.raises(ConfigError, match="unknown scene parameter 'omega'"):
        load_scene("star1000", omega=3)
    with pytest.raises(ConfigError, match="unknown scene 'nope'"):
        load_scene("nope")


def test_scene_info_cli(capsys):
    import json

    from starbench.eval.cli import main

    assert main(["scene", "info", "--json"]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["fov_deg"] == pytest.approx(16.0, abs=1e-3)
    # SNR grows with brightness: the magnitude at SNR 5.5 is fainter than one at SNR 6.5.
    assert d["mag_at_peak_snr_5_5"] > d["mag_limit"] and d["peak_snr_at_mag_limit"] > 5.5

"""starbench.scenes: frozen sensor/pointing/motion/noise configs, attitude, TOML scenes, and
the values processing takes (Camera, Rate, Calibration)."""

# Names load on first use (SPEC 1, lazy_loader): `import starbench.X` and the CLI's
# --help stay free of numpy, scipy, pandas and numba until a command needs them.
import lazy_loader as _lazy

__getattr__, __dir__, __all__ = _lazy.attach(
    __name__,
    submod_attrs={
        "_colour": ["BV_RANGE", "photon_radiance", "temperature_for_bv"],
        "_attitude": [
            "attitude_at", "pointing_from_rotation", "quaternion_icrs_from_sensor",
            "sensor_from_icrs",
        ],
        "_camera": [
            "BrownConrady", "Calibration", "Camera", "RadialDistortion", "Rate", "UNDISTORT_TOL",
            "parse_axis",
        ],
        "_config": [
            "ConfigError", "DISTORTION_KEYS", "FOV_TOLERANCE_DEG", "Gyro", "Motion",
            "NOISE_MODES", "Noise",
            "OMEGA_SOURCES", "Pointing", "Scene", "Sensor", "field_index",
            "valid_names",
        ],
        "_psf_grid": ["PSFGrid"],
        "_lens": ["Glass", "Lens", "LensSurface", "lens_from_dict", "lens_names", "load_lens",
                  "shipped_lens"],
        "_load": ["load_scene", "scene_from_dict", "scene_names", "scene_to_toml"],
    },
)

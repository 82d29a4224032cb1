"""A frame's metadata: the scene, the attitude quaternions at the start, middle and reference
instants, the row timing of the read-out, the renderer, seed and starbench version.
"""

from __future__ import annotations

from functools import lru_cache
from importlib.metadata import PackageNotFoundError, version

from starbench.scenes import (
    Scene,
    attitude_at,
    quaternion_icrs_from_sensor,
)

__all__ = ["frame_meta", "readout_meta"]


@lru_cache(maxsize=1)
def _starbench_version() -> str:
    try:
        return version("starbench")
    except PackageNotFoundError:
        return "0+unknown"


@lru_cache(maxsize=256)
def _static_meta(scene: Scene) -> tuple:
    s = scene.sensor
    T = s.exposure_s
    q = {name: quaternion_icrs_from_sensor(attitude_at(scene.pointing, scene.motion, t))
         for name, t in (("start", 0.0), ("mid", T / 2), ("end", T),
                         ("ref", s.reference_time_s))}
    return scene.to_dict(), q


def readout_meta(scene: Scene) -> dict:
    """The frame's row timing (EXR header): row i integrates over [t_i, t_i + T] with
    t_i = line_time_s x (i - first_row) x (+1 reading down, -1 up); 0 for a global shutter.

    Parameters
    ----------
    scene : starbench.scenes.Scene
        The scene; its sensor gives the timing.

    Returns
    -------
    dict
        ``readout``, ``line_time_s``, ``readout_direction``, ``first_row``,
        ``row_start_s`` (the rule above, as text), ``exposure_s``, ``readout_span_s`` and
        ``reference_time_s`` (times in s).
    """
    s = scene.sensor
    return {"readout": s.readout, "line_time_s": s.line_time_s,
            "readout_direction": s.readout_direction, "first_row": s.first_row,
            "row_start_s": "line_time_s * (row - first_row) * (1 if down else -1)",
            "exposure_s": s.exposure_s, "readout_span_s": s.readout_span_s,
            "reference_time_s": s.reference_time_s}


def frame_meta(scene: Scene, *, seed, renderer: str) -> dict:
    """A frame's metadata (the EXR header, ``Frame.meta``).

    Parameters
    ----------
    scene : starbench.scenes.Scene
        The scene rendered.
    seed : int or None
        The frame's seed.
    renderer : str
        The renderer's name.

    Returns
    -------
    dict
        The scene as a dict, the ICRS-from-sensor quaternions at start, mid, end and the
        reference instant, row timing, omega (rad/s), exposure (s), the noise settings, seed,
        starbench version, units and the pixel convention.
    """
    import copy

    T = scene.sensor.exposure_s
    d, q = _static_meta(scene)
    d = copy.deepcopy(d)
    return {
        "scene": d,
        "scene_name": scene.name,
        "renderer": renderer,
        "q_icrs_from_sensor_start": q["start"],
        "q_icrs_from_sensor_mid": q["mid"],
        "q_icrs_from_sensor_end": q["end"],
        "q_icrs_from_sensor_ref": q["ref"],
        "row_timing": readout_meta(scene),
        "omega_rad_s": [float(c) for c in scene.motion.omega_rad_s],
        "exposure_s": T,
        "noise": d["noise"],
        "seed": seed,
        "starbench_version": _starbench_version(),
        "units": {"clean_e": "electrons", "noisy_dn": "DN"},
        "pixel_convention": "centre of pixel (row i, col j) at (x=j, y=i); x right, y down",
    }

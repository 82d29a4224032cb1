"""Scenes as TOML files: load by name (``star1000``) or path, with overrides."""

from __future__ import annotations

import os
import tomllib
from importlib import resources
from pathlib import Path

from ._config import ConfigError, Gyro, Motion, Noise, Pointing, Scene, Sensor

__all__ = ["load_scene", "scene_names", "scene_from_dict", "scene_to_toml"]


def scene_names() -> list[str]:
    """Names of the scenes shipped in ``starbench/scenes/*.toml``.

    Returns
    -------
    list of str
    """
    root = resources.files("starbench.scenes")
    return sorted(p.name[:-5] for p in root.iterdir() if p.name.endswith(".toml"))


def scene_from_dict(d: dict) -> Scene:
    """Build a :class:`Scene` from a parsed scene TOML.

    Parameters
    ----------
    d : dict
        Keys ``name``, ``mag_limit``, ``notes`` and the tables ``sensor``, ``pointing``,
        ``motion``, ``noise``, ``gyro``.

    Returns
    -------
    Scene

    Raises
    ------
    ConfigError
        An unknown key or a value out of range.
    """
    known = {"name", "mag_limit", "notes", "sensor", "pointing", "motion", "noise", "gyro"}
    extra = set(d) - known
    if extra:
        msg = f"unknown scene keys {sorted(extra)}; valid: {sorted(known)}"
        raise ConfigError(msg)

    for key in ("name", "notes"):
        if key in d and not isinstance(d[key], str):
            msg = f"scene key {key} must be a string, got {d[key]!r} ({type(d[key]).__name__})"
            raise ConfigError(msg)

    def build(typ, key):
        sub = d.get(key, {})
        if not isinstance(sub, dict):
            msg = (f"scene key {key} must be a table ([{key}] with its keys), got {sub!r} "
                   f"({type(sub).__name__})")
            raise ConfigError(msg)
        names = {f for f in typ.__dataclass_fields__}
        bad = set(sub) - names
        if bad:
            msg = f"unknown [{key}] keys {sorted(bad)}; valid: {sorted(names)}"
            raise ConfigError(msg)
        return typ(**sub)

    return Scene(
        name=d.get("name", "custom"),
        sensor=build(Sensor, "sensor"),
        pointing=build(Pointing, "pointing"),
        motion=build(Motion, "motion"),
        noise=build(Noise, "noise"),
        gyro=build(Gyro, "gyro"),
        mag_limit=d.get("mag_limit", 6.95),
        notes=d.get("notes", ""),
    )


def load_scene(name_or_path: str | os.PathLike[str] = "star1000", **overrides) -> Scene:
    """Load a shipped scene by name or a TOML file by path, then apply ``overrides``.

    ``load_scene("star1000", omega_deg_s=10, axis="x")``; override names are the fields of
    Sensor, Pointing, Motion, Noise and Gyro (:func:`valid_names`, :meth:`Scene.replace`).

    Parameters
    ----------
    name_or_path : str or path-like
        A name of :func:`scene_names` or a path to a TOML file.
    **overrides
        Field values to replace.

    Returns
    -------
    Scene

    Raises
    ------
    ConfigError
        An unknown name or field, or a value out of range (the message names it).
    """
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.exists():
            msg = f"scene file not found: {p}"
            raise ConfigError(msg)
        try:
            text = p.read_text(encoding="utf-8")
        except UnicodeDecodeError as exc:
            msg = (f"scene file {p}: not UTF-8 text (TOML is UTF-8; byte "
                   f"{exc.object[exc.start]:#04x} at offset {exc.start})")
            raise ConfigError(msg) from None
        except IsADirectoryError:
            msg = f"scene file {p} is a folder, not a TOML file"
            raise ConfigError(msg) from None
    else:
        names = scene_names()
        if str(name_or_path) not in names:
            msg = f"unknown scene {str(name_or_path)!r}; valid: {names} or a path to a .toml"
            raise ConfigError(msg)
        text = (resources.files("starbench.scenes") / f"{name_or_path}.toml").read_text(
            encoding="utf-8")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        msg = f"scene {name_or_path}: invalid TOML ({exc})"
        raise ConfigError(msg) from None
    scene = scene_from_dict(data)
    return scene.replace(**overrides) if overrides else scene


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"""' + v + '"""' if "\n" in v else '"' + v.replace('"', '\\"') + '"'
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(v)


def scene_to_toml(scene: Scene) -> str:
    """Serialise a scene to TOML (round-trips through :func:`load_scene`).

    Parameters
    ----------
    scene : Scene

    Returns
    -------
    str
    """
    d = scene.to_dict()
    lines = [f"name = {_toml_value(d['name'])}", f"mag_limit = {d['mag_limit']!r}",
             f"notes = {_toml_value(d['notes'])}"]
    for sec in ("sensor", "pointing", "motion", "noise", "gyro"):
        lines.append(f"\n[{sec}]")
        for k, v in d[sec].items():
            if v is not None:
                lines.append(f"{k} = {_toml_value(v)}")
    return "\n".join(lines) + "\n"

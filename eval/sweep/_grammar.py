"""The sweep grammar: ``name=a..b``, ``name=a..b:step``, ``name=v1,v2,...``; several make a grid.

>>> Sweep.parse("omega=0..10").values[:3]
(0, 1, 2)
"""

from __future__ import annotations

import itertools
import math
import re
from dataclasses import dataclass

from starbench.scenes import valid_names

__all__ = ["Sweep", "SweepError", "SWEEP_ALIASES", "METHOD_PARAMS", "MODE_ONLY_PARAMS",
           "READOUT_ONLY_PARAMS", "grid", "sweep_names", "GRAMMAR", "MAX_SWEEP_POINTS",
           "check_method_value"]

GRAMMAR = ("name=a..b (inclusive, step 1), name=a..b:step, or name=v1,v2,... ; "
           "repeat --sweep for a grid")

# Short names accepted on the command line -> the parameter they set.
SWEEP_ALIASES = {
    "omega": "omega_deg_s",
    "sigma": "sigma_dn",
    "exposure": "exposure_s",
    "mag": "mag_limit",
    "psf_sigma": "psf_sigma_px",
    "roll": "roll_deg",
    "ra": "ra_deg",
    "dec": "dec_deg",
    "noise": "mode",
    "wiener_constant": "wiener_balance",
    "a": "wiener_balance",
    "threshold": "threshold_sigma",
    "line_time": "line_time_us",
}
# Scene parameters that act in some noise modes only: sweeping one in another mode would
# change nothing, so the runner refuses it (sim/noise/_noise.py: paper mode adds N(0, sigma_dn) to a
# black background; physical mode draws read noise, dark current, DSNU and PRNU).
MODE_ONLY_PARAMS = {
    "sigma_dn": ("paper",),
    "read_noise_e": ("physical",),
    "dark_current_e_s": ("physical",),
    "dsnu_e_s": ("physical",),
    "prnu_frac": ("physical",),
}
# Sensor parameters that act only with a rolling read-out (a global shutter reads every row
# at once: sim/renderers/_analytic.py).
READOUT_ONLY_PARAMS = {
    "line_time_us": ("rolling",),
    "readout_direction": ("rolling",),
}
# Processing parameters that can be swept (passed to processing.process as options). The
# gyro's (the rate the restoration is given, sim/tracks/_gyro.py) are scene keys ([gyro]).
METHOD_PARAMS = ("wiener_balance", "threshold_sigma", "calibrate")

#: most points one sweep, or the grid of all of them, may have (each point is rendered
#: ``runs`` times: 10,000 points are hours of work; the bound is checked before any list of
#: points is built)
MAX_SWEEP_POINTS = 10_000
_NUM = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_RANGE = re.compile(rf"^(?P<a>{_NUM})\.\.(?P<b>{_NUM})(?::(?P<step>{_NUM}))?$")


class SweepError(ValueError):
    """An unparsable or invalid --sweep string (the CLI exits 2 with the grammar)."""


def sweep_names() -> list[str]:
    """Every name a sweep may set: scene fields, method parameters and the short aliases."""
    return sorted(set(valid_names()) | set(METHOD_PARAMS) | set(SWEEP_ALIASES))


def _number(text: str):
    v = float(text)
    return int(v) if re.fullmatch(r"[-+]?\d+", text.strip()) else v


@dataclass(frozen=True)
class Sweep:
    """One swept parameter: its canonical name and its values, in order.

    Attributes
    ----------
    name : str
        The parameter set: a scene field (``omega_deg_s``, ``sigma_dn`` ...) or a method
        parameter (``wiener_balance`` ...), aliases resolved.
    values : tuple
        Its values in sweep order: ints for a range of whole numbers, floats (rounded to
        12 decimals) for a fractional one, numbers or strings (``axis``, ``mode`` ...) for a
        list. Units are the parameter's own (deg/s for ``omega_deg_s``, DN for
        ``sigma_dn``).
    """

    name: str
    values: tuple

    @classmethod
    def parse(cls, text: str) -> Sweep:
        """Parse one ``--sweep`` string: ``name=a..b`` (inclusive, step 1), ``name=a..b:step`` or
        ``name=v1,v2,...``.

        Short names (``omega``, ``sigma`` ...) become the parameter they set
        (:data:`SWEEP_ALIASES`). Numbers are whole when written without a point; a list may hold
        words only for the parameters that take them (``axis``, ``mode``, ``psf_kind``, ``name``,
        ``readout``, ``readout_direction``). Processing parameters are checked against their rule
        (:func:`check_method_value`); scene parameters are checked by the scene when loaded.

        Parameters
        ----------
        text : str
            The sweep, as typed after ``--sweep``.

        Returns
        -------
        Sweep
            The canonical name and its values.

        Raises
        ------
        SweepError
            Not of the grammar, an unknown name, an empty or non-finite value, a reversed range or
            a step <= 0, more than :data:`MAX_SWEEP_POINTS` values, or a method value outside its
            rule.
        """
        if not isinstance(text, str) or "=" not in text:
            msg = f"sweep must look like {GRAMMAR}; got {text!r}"
            raise SweepError(msg)
        raw_name, _, spec = text.partition("=")
        raw_name, spec = raw_name.strip(), spec.strip()
        name = SWEEP_ALIASES.get(raw_name, raw_name)
        if name not in set(valid_names()) | set(METHOD_PARAMS):
            msg = (f"unknown sweep parameter {raw_name!r}; valid names: {sweep_names()}. "
                   f"Grammar: {GRAMMAR}")
            raise SweepError(msg)
        if not spec:
            msg = f"sweep {raw_name!r} has no values; grammar: {GRAMMAR}"
            raise SweepError(msg)
        m = _RANGE.match(spec)
        if m:
            values = cls._range(raw_name, m)
        elif ".." in spec:
            msg = (f"sweep {raw_name!r}: range {spec!r} must be a..b or a..b:step with numbers "
                   f"a <= b and step > 0; grammar: {GRAMMAR}")
            raise SweepError(msg)
        else:
            if spec.count(",") >= MAX_SWEEP_POINTS:
                msg = (f"sweep {raw_name!r}: {spec.count(',') + 1} values; a sweep may have at "
                       f"most {MAX_SWEEP_POINTS} points")
                raise SweepError(msg)
            parts = [p.strip() for p in spec.split(",")]
            if any(not p for p in parts):
                msg = f"sweep {raw_name!r}: empty value in {spec!r}; grammar: {GRAMMAR}"
                raise SweepError(msg)
            values = tuple(_number(p) if re.fullmatch(_NUM, p) else p for p in parts)
            if name not in ("axis", "mode", "psf_kind", "name", "readout",
                            "readout_direction") and any(
                    isinstance(v, str) for v in values):
                bad = next(v for v in values if isinstance(v, str))
                msg = (f"sweep {raw_name!r}: value {bad!r} is not a number; "
                       f"grammar: {GRAMMAR}")
                raise SweepError(msg)
            bad = [v for v in values if not isinstance(v, str) and not math.isfinite(v)]
            if bad:
                msg = f"sweep {raw_name!r}: values must be finite, got {bad[0]!r}"
                raise SweepError(msg)
        for v in values:
            check_method_value(name, v, raw_name=raw_name)
        return cls(name, values)

    @staticmethod
    def _range(raw_name: str, m: re.Match) -> tuple:
        a, b = _number(m["a"]), _number(m["b"])
        step = _number(m["step"]) if m["step"] else 1
        if not all(math.isfinite(float(v)) for v in (a, b, step)):
            msg = f"sweep {raw_name!r}: range bounds must be finite; grammar: {GRAMMAR}"
            raise SweepError(msg)
        if a > b:
            msg = (f"sweep {raw_name!r}: range start must be <= end, got {a}..{b}; "
                   f"grammar: {GRAMMAR}")
            raise SweepError(msg)
        if step <= 0:
            msg = f"sweep {raw_name!r}: step must be > 0, got {step}; grammar: {GRAMMAR}"
            raise SweepError(msg)
        n = int(math.floor((b - a) / step + 1e-9)) + 1
        if n > MAX_SWEEP_POINTS:
            msg = (f"sweep {raw_name!r}: {a}..{b}:{step} has {n} points; a sweep may have at "
                   f"most {MAX_SWEEP_POINTS} points")
            raise SweepError(msg)
        ints = all(isinstance(v, int) for v in (a, b, step))
        vals = [a + i * step for i in range(n)]
        return tuple(int(v) for v in vals) if ints else tuple(round(v, 12) for v in vals)


#: the rule of each swept processing parameter: (test, the rule in words with its unit)
METHOD_PARAM_RULES = {
    "wiener_balance": (lambda v: v > 0, "> 0 (the Wiener filter's noise-to-signal constant)"),
    "threshold_sigma": (lambda v: v > 0, "> 0 (detection threshold, noise sigmas)"),
    "calibrate": (lambda v: v in (0, 1), "0 (no master dark) or 1 (with it)"),
}


def check_method_value(name: str, value, *, raw_name: str | None = None) -> None:
    """Refuse a swept processing parameter's value outside its rule (``METHOD_PARAM_RULES``),
    naming the parameter, the rule and the value; other names pass (the scene checks
    them).

    Parameters
    ----------
    name : str
        The canonical parameter name (``wiener_balance``, ``threshold_sigma``, ``calibrate``;
        any other passes).
    value : int, float or str
        One swept value.
    raw_name : str, optional
        The name as the user typed it (an alias), shown beside the canonical one.

    Raises
    ------
    SweepError
        The value breaks the parameter's rule, or is a string or a bool.
    """
    rule = METHOD_PARAM_RULES.get(name)
    if rule is None:
        return
    ok, words = rule
    if isinstance(value, str) or isinstance(value, bool) or not ok(value):
        label = name if raw_name in (None, name) else f"{raw_name} ({name})"
        msg = f"sweep {label} must be {words}, got {value!r}"
        raise SweepError(msg)


def grid(sweeps: list[Sweep]) -> list[dict]:
    """Cartesian product of the sweeps, in order: a list of {name: value} points.

    The last sweep varies fastest (``itertools.product``); no sweeps give one point with
    nothing set.

    Parameters
    ----------
    sweeps : list of Sweep
        The parsed sweeps, each parameter at most once.

    Returns
    -------
    list of dict
        One ``{name: value}`` per grid point.

    Raises
    ------
    SweepError
        A parameter swept twice, or more than ``MAX_SWEEP_POINTS`` points in all (checked
        before the list is built).
    """
    names = [s.name for s in sweeps]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        msg = f"parameter(s) swept twice: {dup}"
        raise SweepError(msg)
    total = math.prod(len(s.values) for s in sweeps)
    if total > MAX_SWEEP_POINTS:
        sizes = " x ".join(str(len(s.values)) for s in sweeps)
        msg = (f"the sweeps' grid has {sizes} = {total} points; a grid may have at most "
               f"{MAX_SWEEP_POINTS} points")
        raise SweepError(msg)
    if not sweeps:
        return [{}]
    return [dict(zip(names, combo, strict=True))
            for combo in itertools.product(*(s.values for s in sweeps))]

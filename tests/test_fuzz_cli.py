"""Random values at every numeric CLI option, every scene key and whole scene files (Hypothesis).

Whatever comes in (NaN, inf, negatives, huge, empty, words, tables), a command either succeeds
(exit 0, and with ``--json`` one JSON object on stdout) or fails with exit 1 or 2 and a one-line
message that names the option or key -- never a traceback, never a hang (a deadline per case).
Commands whose success takes long (sweeps, datasets, benches) get only their cheap options here;
their numeric options share the validators tested in test_hardening.py.
"""

from __future__ import annotations

import json
import math
import signal
from contextlib import contextmanager

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from starbench.eval.cli import main
from starbench.scenes import field_index, load_scene, scene_to_toml

CASE_DEADLINE_S = 60
SETTINGS = settings(max_examples=40, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.function_scoped_fixture,
                                           HealthCheck.too_slow])

NASTY_TEXT = st.sampled_from(["nan", "NaN", "inf", "-inf", "+inf", "-1", "0", "-0", "1e308",
                              "-1e308", "1e-320", "", " ", "abc", "1,5", "0x10", "1e999",
                              "3", "10", "89.999", "-90", "360.5", "1e9"])
NUMBER_TEXT = st.one_of(
    NASTY_TEXT,
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(min_value=-10**15, max_value=10**15).map(str),
)


@contextmanager
def deadline(seconds: int):
    def boom(signum, frame):
        raise TimeoutError(f"a case ran past {seconds} s (a hang?)")

    old = signal.signal(signal.SIGALRM, boom)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def run_case(argv, capsys, *, names, json_out=False):
    """main(argv) under the contract; ``names``: spellings the error message must contain one of."""
    with deadline(CASE_DEADLINE_S):
        try:
            rc = main(argv)
        except SystemExit as exc:  # argparse inside a command
            rc = int(exc.code or 0)
        except Exception as exc:  # escaped main(): a traceback for the user
            pytest.fail(f"{argv}: {type(exc).__name__} escaped main(): {exc}")
    out, err = capsys.readouterr()
    assert "Traceback" not in err, (argv, err)
    assert rc in (0, 1, 2), (argv, rc, err)
    if rc == 0:
        if json_out:
            assert out.count("\n") == 1, (argv, out)
            json.loads(out)
        return rc
    errors = [ln for ln in err.splitlines() if ln.startswith("starbench") and ": error: " in ln]
    assert len(errors) == 1, (argv, err)
    assert any(n in errors[0] for n in names), (argv, errors[0], names)
    return rc


# --------------------------------------------------------------------------- CLI options
QUERY_OPTIONS = ["--ra", "--dec", "--fov-deg", "--radius-deg", "--roll-deg", "--margin-deg",
                 "--mag-limit", "--epoch"]


@SETTINGS
@given(option=st.sampled_from(QUERY_OPTIONS), value=NUMBER_TEXT)
def test_catalog_query_options(option, value, capsys):
    base = {"--ra": "150", "--dec": "15", "--fov-deg": "4"}
    if option == "--radius-deg":
        base.pop("--fov-deg")
    base[option] = value
    argv = ["catalog", "query", "--format", "csv"]
    for k, v in base.items():
        argv.append(f"{k}={v}")
    key = option.lstrip("-").replace("-", "_")
    run_case(argv, capsys, names=[option, key, key.replace("_deg", "")])


RENDER_OPTIONS = {"--ra": "ra_deg", "--dec": "dec_deg", "--roll": "roll_deg",
                  "--omega": "omega_deg_s", "--mag-limit": "mag_limit",
                  "--exposure-s": "exposure_s", "--seed": "seed", "--sigma-dn": "sigma_dn"}


@pytest.fixture(scope="module")
def tiny_scene(tmp_path_factory):
    p = tmp_path_factory.mktemp("fuzz") / "tiny.toml"
    p.write_text(scene_to_toml(load_scene("star1000", width_px=96, height_px=96,
                                          mag_limit=8.0)))
    return str(p)


@SETTINGS
@given(option=st.sampled_from(sorted(RENDER_OPTIONS)), value=NUMBER_TEXT)
def test_render_options(option, value, capsys, tiny_scene, tmp_path_factory):
    out = tmp_path_factory.mktemp("r") / "f.exr"
    argv = ["render", "--scene", tiny_scene, "--out", str(out), "--json", f"{option}={value}"]
    key = RENDER_OPTIONS[option]
    run_case(argv, capsys, names=[option, key, key.split("_")[0]], json_out=True)


COUNT_OPTIONS = [(["eval", "run", "--sweep", "omega=0", "--methods", "none"], "--runs"),
                 (["eval", "run", "--sweep", "omega=0", "--methods", "none"], "--workers"),
                 (["dataset", "generate"], "--frames"),
                 (["dataset", "generate", "--frames", "1"], "--workers"),
                 (["bench", "startup"], "--runs"),
                 (["bench", "denoise"], "--repeats"),
                 (["view", "nowhere"], "--max-frames")]


@SETTINGS
@given(case=st.sampled_from(COUNT_OPTIONS),
       value=st.sampled_from(["nan", "inf", "-1", "0", "-0", "", "abc", "1.5", "1e9", "-1e15"]))
def test_count_options_refuse_non_counts(case, value, capsys, tmp_path_factory):
    """Counts that are not whole numbers >= 1 (the valid ones would start long runs)."""
    cmd, option = case
    out = tmp_path_factory.mktemp("c") / "out"
    argv = [*cmd, f"{option}={value}"]
    if cmd[0] in ("eval", "dataset"):
        argv += ["--out", str(out)]
    rc = run_case(argv, capsys, names=[option, option.lstrip("-").replace("-", "_")])
    if value == "1e9" and option in ("--frames",):
        return  # a billion frames is a valid request; refused only by the disk, later
    assert rc == 2, (argv, rc)
    assert not out.exists()


# --------------------------------------------------------------------------- scene keys
TOML_VALUES = st.sampled_from(["nan", "inf", "-inf", "-1", "0", "1e300", "-1e300", "1e-320",
                               '""', '"abc"', "[]", "[1, 2]", "true", "{ x = 1 }", "3", "0.5",
                               "1024", "100000"])
SCENE_KEYS = sorted((sec, key) for key, sec in field_index().items())


@settings(SETTINGS, max_examples=300)
@given(key=st.sampled_from(SCENE_KEYS), value=TOML_VALUES)
def test_scene_keys(key, value, capsys, tmp_path_factory):
    sec, name = key
    text = scene_to_toml(load_scene("star1000", width_px=128, height_px=128))
    lines, cur, done = [], None, False
    for line in text.splitlines():
        if line.startswith("["):
            cur = line.strip("[] ")
        if cur == sec and line.split("=")[0].strip() == name:
            line, done = f"{name} = {value}", True
        lines.append(line)
    if not done:  # the key is not written by default: add it to its section
        out_lines = []
        for line in lines:
            out_lines.append(line)
            if line.strip() == f"[{sec}]":
                out_lines.append(f"{name} = {value}")
        lines = out_lines
    f = tmp_path_factory.mktemp("s") / "scene.toml"
    f.write_text("\n".join(lines) + "\n")
    run_case(["scene", "info", "--scene", str(f), "--json"], capsys,
             names=[name, f"{sec}.{name}", "TOML"], json_out=True)


# --------------------------------------------------------------------------- scene files
def _toml_inline(v) -> str:
    """A TOML value (inline tables for dicts), as a user might write it."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return {math.inf: "inf", -math.inf: "-inf"}.get(v, "nan" if v != v else repr(v))
    if isinstance(v, int):
        return str(v)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a TOML basic string
    if isinstance(v, list):
        return "[" + ", ".join(_toml_inline(x) for x in v) + "]"
    return "{ " + ", ".join(f"{json.dumps(k)} = {_toml_inline(x)}" for k, x in v.items()) + " }"


_FIELD_NAMES = sorted({key for key, _ in field_index().items()})
_TOP_KEYS = ["name", "mag_limit", "notes", "sensor", "pointing", "motion", "noise", "gyro"]
_SCALARS = st.one_of(st.booleans(), st.integers(-10**12, 10**12), st.floats(),
                     st.text(max_size=8), st.sampled_from([0, 1, -1, 1e300, 8, 1024, 40000]))
_VALUES = st.recursive(_SCALARS, lambda inner: st.one_of(
    st.lists(inner, max_size=3),
    st.dictionaries(st.sampled_from([*_FIELD_NAMES, "x"]), inner, max_size=3)), max_leaves=6)
SCENE_DOCS = st.dictionaries(st.sampled_from([*_TOP_KEYS, "extra"]), _VALUES, max_size=5)


@settings(SETTINGS, max_examples=150)
@given(doc=SCENE_DOCS)
def test_scene_file_structures(doc, capsys, tmp_path_factory):
    """Whole scene documents of any shape (a section that is a number, a list or a table of
    tables, notes that are a table, unknown keys, values of every type): a scene or a
    one-line error naming a key the document holds (or the scene / TOML), never a traceback
    or a hang."""
    f = tmp_path_factory.mktemp("d") / "scene.toml"
    f.write_text("".join(f"{json.dumps(k)} = {_toml_inline(v)}\n" for k, v in doc.items()))

    def keys(v):
        if isinstance(v, dict):
            for k, x in v.items():
                yield k
                yield from keys(x)
        elif isinstance(v, list):
            for x in v:
                yield from keys(x)

    names = ["scene", "TOML", *doc, *keys(doc)]
    run_case(["scene", "info", "--scene", str(f), "--json"], capsys, names=names,
             json_out=True)


@settings(SETTINGS, max_examples=60)
@given(data=st.one_of(st.binary(max_size=64), st.text(max_size=64).map(str.encode),
                      st.sampled_from([b"\xff\xfe[sensor]",
                                       "notes = 'Qu\u00e9bec'".encode("latin-1"),
                                       b"[sensor\n", b"sensor = 5", b"[[sensor]]\nx = 1",
                                       b"[sensor]\n[sensor]\n", b"\x00"])))
def test_scene_file_bytes(data, capsys, tmp_path_factory):
    """Arbitrary bytes as a scene file: not UTF-8, not TOML, TOML of the wrong shape: a
    one-line error naming the file, the scene or TOML (exit 2), or a valid scene."""
    f = tmp_path_factory.mktemp("b") / "scene.toml"
    f.write_bytes(data)
    rc = run_case(["scene", "info", "--scene", str(f), "--json"], capsys,
                  names=["scene", "TOML", "sensor", "notes", "name", "mag_limit", "pointing",
                         "motion", "noise", "gyro"], json_out=True)
    assert rc in (0, 2)


PSF_KEYS = [("sensor", "defocus_um"), ("sensor", "psf_sigma_px"), ("sensor", "psf_kind"),
            ("sensor", "width_px"), ("sensor", "height_px"), ("sensor", "adc_bits"),
            ("motion", "omega_deg_s"), ("sensor", "exposure_s")]


@settings(SETTINGS, max_examples=80)
@given(key=st.sampled_from(PSF_KEYS),
       value=st.one_of(TOML_VALUES, st.sampled_from(['"pillbox"', '"airy"', '"table"', "1e6",
                                                    "2000", "65", "16", "17", "1e4"])))
def test_render_of_fuzzed_scene_files(key, value, capsys, tmp_path_factory):
    """The keys that size what render allocates (PSF tables, frames, ADC tables, trails),
    rendered, not only loaded: bounded before allocating, or a frame."""
    sec, name = key
    base = {"sensor": {"width_px": 64, "height_px": 64}, "pointing": {}, "motion": {}}
    lines = ["mag_limit = 7.0"]
    for s_name, fields in base.items():
        lines.append(f"[{s_name}]")
        fields = {k: str(v) for k, v in fields.items()}
        fields[name] = value if s_name == sec else fields.get(name, None)
        lines += [f"{k} = {v}" for k, v in fields.items() if v is not None]
    d = tmp_path_factory.mktemp("p")
    (d / "scene.toml").write_text("\n".join(lines) + "\n")
    run_case(["render", "--scene", str(d / "scene.toml"), "--out", str(d / "f.exr"), "--json"],
             capsys, names=[name, f"{sec}.{name}", "TOML", "psf_kind", "defocus_um",
                            "psf_sigma_px", "width_px", "omega_deg_s", "exposure_s"],
             json_out=True)


def test_the_deadline_works():
    with pytest.raises(TimeoutError), deadline(1):
        while True:
            math.sqrt(2.0)


# --------------------------------------------------------------------------- every option
def _numeric_options():
    """(command words, option) of every option the parser converts to a number."""
    import argparse

    from starbench.eval.cli import build_parser

    def walk(p, path):
        for a in p._actions:
            if isinstance(a, argparse._SubParsersAction):
                for name, sp in a.choices.items():
                    yield from walk(sp, [*path, name])
            elif a.option_strings and a.type in (float, int):
                yield tuple(path), a.option_strings[-1]
            elif a.option_strings and getattr(a.type, "__module__", "").startswith(
                    "starbench.eval.") and a.option_strings[-1] != "--rerun":
                yield tuple(path), a.option_strings[-1]

    return sorted(set(walk(build_parser(), [])))


def _takes_out(cmd) -> bool:
    import argparse

    from starbench.eval.cli import build_parser

    p = build_parser()
    for word in cmd:
        sub = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
        p = sub.choices[word]
    return any("--out" in a.option_strings for a in p._actions) and cmd != ("catalog", "query")


# what a command needs besides the option under test
_REQUIRED = {("catalog", "query"): ["--ra", "150", "--dec", "15", "--fov-deg", "4"],
             ("dataset", "generate"): ["--frames", "1"], ("view",): ["FRAME"],
             ("solve",): ["FRAME"], ("catalog", "build-subset"): ["--from", ".", "--out", "x"]}


@pytest.fixture(scope="module")
def a_frame(tmp_path_factory, tiny_scene):
    out = tmp_path_factory.mktemp("frame") / "f.exr"
    assert main(["render", "--scene", tiny_scene, "--out", str(out)]) == 0
    return str(out)


@pytest.mark.parametrize("value", ["nan", "inf"])
@pytest.mark.parametrize(("cmd", "option"), _numeric_options())
def test_every_numeric_option_refuses_non_finite_values_at_once(cmd, option, value, capsys,
                                                                tmp_path, a_frame):
    """NaN or infinity at any numeric option: exit 2 naming it, before any work is done (the
    deadline is short: a command that accepted the value would start its run)."""
    extra = [a_frame if w == "FRAME" else w for w in _REQUIRED.get(cmd, [])]
    argv = [*cmd, *extra, f"{option}={value}"]
    if _takes_out(cmd):
        argv += ["--out", str(tmp_path / "out")]
    with deadline(30):
        rc = run_case(argv, capsys, names=[option, option.lstrip("-").replace("-", "_")])
    assert rc == 2, argv

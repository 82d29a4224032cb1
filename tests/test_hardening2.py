"""Hardening, round two (issue 26): never report another run's numbers, never touch a user's
files, bound every input.

One test (or a few) per defect of the issue, numbered as there: silently wrong results (1, 3,
5), data loss (6, 7, 8), hangs (9, 10), then the tracebacks and unclear errors. Scenes are small
(128 x 128 px) so that each test takes seconds.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import pandas as pd
import pytest

from starbench.eval.cli import main
from starbench.scenes import load_scene, scene_to_toml

#: a command refused on its input must answer well within this (no list built, nothing run)
REFUSAL_S = 10.0


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> str:
    """A 128 x 128 px scene file (a handful of stars: runs take seconds)."""
    p = tmp_path_factory.mktemp("scene") / "tiny.toml"
    p.write_text(scene_to_toml(load_scene("star1000", width_px=128, height_px=128,
                                          mag_limit=8.0)))
    return str(p)


def _error(err: str) -> str:
    """The one ``starbench ...: error: ...`` line of stderr (never a traceback)."""
    assert "Traceback" not in err, err
    lines = [ln for ln in err.strip().splitlines()
             if ln.startswith("starbench") and ": error: " in ln]
    assert len(lines) == 1, err
    return lines[0]


def _snapshot(root: Path) -> dict:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file()}


def _run(tiny, out, sweep, *extra):
    return ["eval", "run", "--scene", tiny, "--sweep", sweep, "--runs", "1", "--methods",
            "none", "--out", str(out), *extra]


# --------------------------------------------------------------------------- 1. resume
def test_1_resume_without_run_json_recomputes_other_points(tiny, tmp_path, capsys):
    """Point files record what they were computed for: with run.json deleted (or corrupt), a
    run with other sweep values recomputes instead of reporting the old rows."""
    out = tmp_path / "D"
    assert main([*_run(tiny, out, "omega=0,1"), "--json"]) == 0
    capsys.readouterr()
    for damage in ("delete", "corrupt"):
        if damage == "delete":
            (out / "run.json").unlink()
        else:
            (out / "run.json").write_text("{not json")
        sweep = "omega=6,7" if damage == "delete" else "omega=2,3"
        assert main([*_run(tiny, out, sweep), "--json"]) == 0
        res = json.loads(capsys.readouterr().out)
        want = {6, 7} if damage == "delete" else {2, 3}
        assert {r["omega_deg_s"] for r in res["summary"]} == want
        frames = pd.read_parquet(out / "frames.parquet")
        assert set(frames["omega_deg_s"]) == want
        assert json.loads((out / "run.json").read_text())["points"] == [
            {"omega_deg_s": v} for v in sorted(want)]


def test_1_point_files_without_a_tag_are_not_trusted(tmp_path):
    from starbench.eval.sweep._io import point_paths
    from starbench.eval.sweep._runner import RunConfig, _point_ok

    cfg = RunConfig(sweeps=("omega=0",), methods=("none",), runs=1)
    (tmp_path / "points").mkdir()
    fpath, spath = point_paths(tmp_path, 0)
    # a file with every column the check wants, but no record of its parameters
    pd.DataFrame({"point": [0], "run": [0], "method": ["none"], "psnr_db": [1.0],
                  "centroid_err_px": [0.1], "lost": [0], "false": [0],
                  "omega_deg_s": [0.0]}).to_parquet(fpath)
    pd.DataFrame({"point": [0]}).to_parquet(spath)
    assert not _point_ok(tmp_path, 0, cfg, {"omega_deg_s": 0.0})
    assert not fpath.exists()


def test_1_dataset_frames_carry_their_tag(tiny, tmp_path, capsys):
    """A dataset whose dataset.json is gone remakes the frames made for another config."""
    out = tmp_path / "ds"
    assert main(["dataset", "generate", "--scene", tiny, "--frames", "1", "--out", str(out),
                 "--seed", "1"]) == 0
    (out / "dataset.json").unlink()
    capsys.readouterr()
    assert main(["dataset", "generate", "--scene", tiny, "--frames", "1", "--out", str(out),
                 "--seed", "2", "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["new_frames"] == 1
    manifest = pd.read_parquet(out / "manifest.parquet")
    assert list(manifest["seed"]) == [2]


# --------------------------------------------------------------------------- 6, 7. folders
def test_6_7_a_foreign_folder_is_refused_and_left_alone(tiny, tmp_path, capsys):
    """An out folder that is not empty and not starbench's is refused, before anything is
    written, by every command that writes one; the user's files are unchanged."""
    notes = tmp_path / "notes"
    (notes / "sub").mkdir(parents=True)
    (notes / "summary.md").write_text("my notes\n")
    (notes / "summary.csv").write_text("a,b\n1,2\n")
    (notes / ".draft.tmp").write_text("draft")
    (notes / "sub" / ".config.tmp_backup").write_text("backup")
    before = _snapshot(notes)
    for argv in (_run(tiny, notes, "omega=0"),
                 ["dataset", "generate", "--scene", tiny, "--frames", "1", "--out", str(notes)],
                 ["eval", "fig10", "--scene", tiny, "--omega", "0", "--runs", "1", "--out",
                  str(notes)],
                 ["eval", "identify", "--scene", tiny, "--frames", "1", "--out", str(notes)]):
        t0 = time.perf_counter()
        assert main(argv) == 2, argv
        assert time.perf_counter() - t0 < REFUSAL_S
        line = _error(capsys.readouterr().err)
        assert "--out" in line and "not empty" in line, line
    assert _snapshot(notes) == before


def test_7_run_and_dataset_folders_do_not_mix(tiny, tmp_path, capsys):
    ds = tmp_path / "ds"
    assert main(["dataset", "generate", "--scene", tiny, "--frames", "1", "--out", str(ds)]) == 0
    capsys.readouterr()
    before = _snapshot(ds)
    assert main(_run(tiny, ds, "omega=0")) == 2
    line = _error(capsys.readouterr().err)
    assert "dataset folder" in line and "eval-run" in line, line
    assert _snapshot(ds) == before


def test_6_only_starbench_temporary_files_are_cleaned(tiny, tmp_path, capsys):
    """Resuming a dataset removes the temporary files a dead run left (starbench's own
    names) and nothing else, not in sub-folders."""
    out = tmp_path / "ds"
    argv = ["dataset", "generate", "--scene", tiny, "--frames", "1", "--out", str(out)]
    assert main(argv) == 0
    (out / "sub").mkdir()
    user = {out / ".draft.tmp": "draft", out / "sub" / ".config.tmp_backup": "backup",
            out / "frames" / ".notes.tmp1": "mine"}
    for p, text in user.items():
        p.write_text(text)
    debris = out / "frames" / ".f000000.exr.starbench-tmp.999999"
    debris.write_bytes(b"partial")
    assert main(argv) == 0
    assert {p: p.read_text() for p in user} == user
    assert not debris.exists()


# --------------------------------------------------------------------------- 8. render
def test_8_render_onto_a_folder_writes_nothing(tiny, tmp_path, capsys):
    (tmp_path / "X.exr").mkdir()
    (tmp_path / "X.parquet").write_text("the user's")
    before = _snapshot(tmp_path)
    assert main(["render", "--scene", tiny, "--out", str(tmp_path / "X.exr")]) == 1
    line = _error(capsys.readouterr().err)
    assert "--out" in line and "folder" in line, line
    assert _snapshot(tmp_path) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["X.exr", "X.parquet"]


@pytest.mark.parametrize("target", [
    pytest.param("/proc/v.exr", marks=pytest.mark.skipif(not Path("/proc").is_dir(),
                                                         reason="no /proc")),
    "{tmp}/X.defects.parquet/"])
def test_8_render_checks_every_target_first(tiny, tmp_path, capsys, target):
    if "{tmp}" in target:
        (tmp_path / "X.defects.parquet").mkdir()
        out = str(tmp_path / "X.exr")
    else:
        out = target
    assert main(["render", "--scene", tiny, "--out", out]) == 1
    _error(capsys.readouterr().err)
    assert not (tmp_path / "X.exr").exists() and not (tmp_path / "X.parquet").exists()
    assert not list(tmp_path.glob(".*"))


def test_8_write_frame_failure_leaves_nothing(tmp_path, monkeypatch):
    """A write that fails half-way renames nothing into place and leaves no temporary file."""
    import numpy as np

    from starbench.sim import Frame, write_frame

    frame = Frame(np.zeros((4, 4), np.float32), pd.DataFrame({"x": [1.0]}), {})

    def boom(*a, **k):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr("pyarrow.parquet.write_table", boom)
    with pytest.raises(OSError, match="No space"):
        write_frame(tmp_path / "f.exr", frame, extra_tables={".defects.parquet":
                                                             pd.DataFrame({"a": [1]})})
    assert list(tmp_path.iterdir()) == []


# --------------------------------------------------------------------------- 3. Mitsuba
def _mitsuba_or_skip():
    try:
        from starbench.sim.mitsuba import load_mitsuba

        _, _, name = load_mitsuba()
    except ImportError as exc:
        pytest.skip(f"Mitsuba unavailable: {exc}")
    if name.startswith("scalar"):
        pytest.skip("no vectorised Mitsuba variant (LLVM) here")


def test_3_mitsuba_render_is_the_same_bytes_for_a_seed(tiny, tmp_path, capsys):
    """Two renders of one seed: identical EXR and labels files (no wall-clock in them)."""
    _mitsuba_or_skip()
    files = []
    for k in (1, 2):
        out = tmp_path / f"m{k}.exr"
        assert main(["render", "--scene", tiny, "--renderer", "mitsuba", "--omega", "2",
                     "--seed", "3", "--out", str(out)]) == 0
        files.append((out.read_bytes(), out.with_suffix(".parquet").read_bytes()))
    assert files[0] == files[1]
    from starbench.sim import read_frame

    frame, _ = read_frame(tmp_path / "m1.exr")
    assert "render_s" not in frame.meta["mitsuba"]


@pytest.mark.parametrize("argv", [
    ["--variant", "scalar_rgb"], ["--max-stars", "0"], ["--width-px", "0"]])
def test_5_compare_renderers_refuses_to_compare_nothing(argv, capsys, monkeypatch):
    monkeypatch.delenv("STARBENCH_MITSUBA_VARIANT", raising=False)
    t0 = time.perf_counter()
    assert main(["eval", "compare-renderers", "--cases", "static", *argv]) == 2
    assert time.perf_counter() - t0 < REFUSAL_S
    _error(capsys.readouterr().err)


def test_compare_renderers_refuses_a_scalar_variant_from_the_environment(capsys, monkeypatch):
    monkeypatch.setenv("STARBENCH_MITSUBA_VARIANT", "scalar_rgb")
    assert main(["eval", "compare-renderers", "--cases", "static"]) == 2
    assert "STARBENCH_MITSUBA_VARIANT" in _error(capsys.readouterr().err)


# --------------------------------------------------------------------------- scene files
@pytest.mark.parametrize(("text", "names"), [
    ("sensor = 5\n", "sensor must be a table"),
    ('notes = { a = 1 }\n', "notes must be a string"),
    ("name = 3\n", "name must be a string"),
    ("[sensor]\nadc_bits = 32\n", "adc_bits must be <= 16 bits, got 32"),
    ("[sensor]\nwidth_px = 40000\nheight_px = 40000\n", "width_px x height_px must be <="),
    ("[sensor]\npsf_sigma_px = 1e6\n", "psf_sigma_px must be <= 40.0 px"),
    ("[motion]\nomega_deg_s = 3600\n", "must turn the camera by <= 60 deg"),
])
def test_bad_scene_files_are_named_errors(tmp_path, capsys, text, names):
    f = tmp_path / "s.toml"
    f.write_text(text)
    t0 = time.perf_counter()
    assert main(["scene", "info", "--scene", str(f)]) == 2
    assert time.perf_counter() - t0 < REFUSAL_S
    assert names in _error(capsys.readouterr().err)


def test_a_non_utf8_scene_file_is_named(tmp_path, capsys):
    f = tmp_path / "latin1.toml"
    f.write_bytes('notes = "Québec"\n'.encode("latin-1"))
    assert main(["scene", "info", "--scene", str(f)]) == 2
    line = _error(capsys.readouterr().err)
    assert str(f) in line and "UTF-8" in line


def test_a_huge_global_shutter_sensor_is_not_refused_by_line_time(tmp_path, capsys):
    """line_time_us binds only the rolling read-out."""
    from starbench.scenes import ConfigError

    s = load_scene("star1000", width_px=8000, height_px=8000, pixel_pitch_um=1.0,
                   line_time_us=2000.0)
    assert s.sensor.readout == "global"
    with pytest.raises(ConfigError, match="line_time_us"):
        s.replace(readout="rolling")


@pytest.mark.parametrize(("opt", "names"), [
    (["--defocus-um", "1e6"], "defocus_um must give a blur radius <= 40 px"),
    (["--omega", "3600"], "omega_deg_s"),
])
def test_render_bounds_memory_before_allocating(tiny, tmp_path, capsys, opt, names):
    t0 = time.perf_counter()
    assert main(["render", "--scene", tiny, "--out", str(tmp_path / "f.exr"), *opt]) == 2
    assert time.perf_counter() - t0 < REFUSAL_S
    assert names in _error(capsys.readouterr().err)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize("mode", [
    pytest.param("save:/proc/x.rrd", marks=pytest.mark.skipif(not Path("/proc").is_dir(),
                                                              reason="no /proc")),
    "connect:notahost:99999"])
def test_rerun_targets_that_cannot_work_are_messages(tiny, tmp_path, capsys, mode):
    pytest.importorskip("rerun")
    rc = main(["render", "--scene", tiny, "--out", str(tmp_path / "f.exr"), "--rerun", mode])
    assert rc in (1, 2)
    assert "--rerun" in _error(capsys.readouterr().err)
    assert not (tmp_path / "f.exr").exists()


# --------------------------------------------------------------------------- 5. bounds
@pytest.mark.parametrize(("sweep", "names"), [
    ("calibrate=5", "calibrate must be 0 (no master dark) or 1"),
    ("calibrate=0.5", "calibrate must be 0"),
    ("wiener_constant=0", "wiener_balance) must be > 0"),
    ("threshold=-1", "threshold_sigma) must be > 0"),
    ("adc_bits=32", "adc_bits must be <= 16 bits, got 32"),
])
def test_5_every_sweep_point_is_checked_before_anything_is_written(tiny, tmp_path, capsys,
                                                                    sweep, names):
    out = tmp_path / "o"
    t0 = time.perf_counter()
    assert main(_run(tiny, out, sweep)) == 2
    assert time.perf_counter() - t0 < REFUSAL_S
    assert names in _error(capsys.readouterr().err)
    assert not out.exists()


@pytest.mark.parametrize("value", ["0.01", "1e9", "0.5", "2e4"])
def test_5_crlb_peak_snr_outside_its_range_is_refused(value, capsys):
    assert main(["eval", "crlb", "--peak-snr", value]) == 2
    assert "--peak-snr must be within 1 <= peak_snr <= 10000" in _error(capsys.readouterr().err)


def test_5_crlb_draws_are_bounded(capsys):
    t0 = time.perf_counter()
    assert main(["eval", "crlb", "--draws", "1000000000"]) == 2
    assert time.perf_counter() - t0 < REFUSAL_S
    assert "--draws" in _error(capsys.readouterr().err)


@pytest.mark.parametrize("value", ["0", "-5", "1e9", "3"])
def test_5_build_db_stars_per_fov_is_checked(value, capsys):
    """0 was silently the default 30, -5 a math domain error, 1e9 a MemoryError."""
    t0 = time.perf_counter()
    assert main(["catalog", "build-db", f"--stars-per-fov={value}"]) == 2
    assert time.perf_counter() - t0 < REFUSAL_S
    assert "--stars-per-fov must be within 4 <=" in _error(capsys.readouterr().err)


def test_5_a_pattern_database_built_for_other_inputs_is_not_used(tmp_path, monkeypatch):
    import shutil

    from starbench.catalog._patterndb import load_pattern_db

    monkeypatch.setenv("STARBENCH_CACHE_DIR", str(tmp_path))
    t_other: dict = {}
    other = load_pattern_db(fov_min_deg=25.0, fov_max_deg=40.0, mag_limit=4.0, timing=t_other)
    t_want: dict = {}
    want = load_pattern_db(fov_min_deg=25.0, fov_max_deg=40.0, mag_limit=4.5, timing=t_want)
    assert other.meta["stars"] != want.meta["stars"]
    shutil.rmtree(t_want["path"])  # the mag 4.0 database under 4.5's name
    shutil.copytree(t_other["path"], t_want["path"])
    t: dict = {}
    got = load_pattern_db(fov_min_deg=25.0, fov_max_deg=40.0, mag_limit=4.5, timing=t)
    assert not t["cached"]
    assert got.meta["mag_limit"] == 4.5 and got.meta["stars"] == want.meta["stars"]
    t2: dict = {}
    load_pattern_db(fov_min_deg=25.0, fov_max_deg=40.0, mag_limit=4.5, timing=t2)
    assert t2["cached"]  # the rebuilt file is trusted again


# --------------------------------------------------------------------------- 9, 10. hangs
@pytest.mark.parametrize("cmd", ["fig10", "rolling"])
@pytest.mark.parametrize("omega", ["0..1e9", "0..inf", "nan", "1,inf", "0..1e6:0.001"])
def test_9_omega_grids_are_bounded_before_they_are_built(cmd, omega, tmp_path, capsys):
    t0 = time.perf_counter()
    assert main(["eval", cmd, "--omega", omega, "--out", str(tmp_path / "o")]) == 2
    assert time.perf_counter() - t0 < REFUSAL_S
    assert "--omega" in _error(capsys.readouterr().err)
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("sweeps", [["omega=0..1e9"], ["omega=0..99", "roll=0..99", "ra=0..9"],
                                    ["omega=" + ",".join(["1"] * 20_000)]])
def test_9_sweep_grids_are_bounded_before_they_are_built(sweeps, tmp_path, capsys):
    argv = ["eval", "run", "--runs", "1", "--methods", "none", "--out", str(tmp_path / "o")]
    for s in sweeps:
        argv += ["--sweep", s]
    t0 = time.perf_counter()
    assert main(argv) == 2
    assert time.perf_counter() - t0 < REFUSAL_S
    assert "at most 10000 points" in _error(capsys.readouterr().err)
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("cmd", [["eval", "run", "--sweep", "omega=0", "--runs", "1"],
                                 ["dataset", "generate", "--frames", "1"]])
def test_10_worker_counts_are_bounded(cmd, tmp_path, capsys):
    from starbench.eval.sweep._cluster import max_local_workers

    t0 = time.perf_counter()
    assert main([*cmd, "--workers", "100000", "--out", str(tmp_path / "o")]) == 2
    assert time.perf_counter() - t0 < REFUSAL_S
    line = _error(capsys.readouterr().err)
    assert f"--workers must be <= {max_local_workers()}" in line
    assert not (tmp_path / "o").exists()


# --------------------------------------------------------------------------- tracebacks
@pytest.mark.skipif(not Path("/dev/full").exists(), reason="no /dev/full on this system")
def test_json_to_a_full_device_is_a_message():
    import subprocess
    import sys

    with open("/dev/full", "w") as full:
        proc = subprocess.run([sys.executable, "-m", "starbench.eval.cli", "catalog", "info",
                               "--json"], stdout=full, stderr=subprocess.PIPE, text=True,
                              timeout=120)
    assert proc.returncode == 1
    assert "cannot write the --json object to stdout" in _error(proc.stderr)


def test_a_truncated_exr_is_named(tiny, tmp_path, capsys):
    from starbench.sim import read_frame

    exr = tmp_path / "f.exr"
    assert main(["render", "--scene", tiny, "--out", str(exr)]) == 0
    cut = tmp_path / "cut.exr"
    cut.write_bytes(exr.read_bytes()[:2000])
    with pytest.raises(OSError, match="cut.exr: not a readable OpenEXR file .truncated"):
        read_frame(cut)
    capsys.readouterr()
    assert main(["view", str(cut), "--save", str(tmp_path / "v.rrd")]) == 1
    assert "truncated or damaged" in _error(capsys.readouterr().err)


def test_view_checks_a_dataset_and_leaves_no_partial_recording(tiny, tmp_path, capsys):
    pytest.importorskip("rerun")
    ds = tmp_path / "ds"
    assert main(["dataset", "generate", "--scene", tiny, "--frames", "2", "--out", str(ds)]) == 0
    rrd = tmp_path / "v.rrd"
    assert main(["view", str(ds), "--save", str(rrd)]) == 0
    assert rrd.exists()
    rrd.unlink()
    lab = ds / "frames" / "f000001.parquet"
    lab.write_bytes(lab.read_bytes()[:-1] + b"\0")  # the second frame's labels changed
    capsys.readouterr()
    assert main(["view", str(ds), "--save", str(rrd)]) == 1
    assert "sha256 does not match the manifest" in _error(capsys.readouterr().err)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]


def test_an_ownerless_lock_is_explained_then_taken_over(tiny, tmp_path, capsys):
    import os

    out = tmp_path / "o"
    out.mkdir()
    lock = out / ".starbench.lock"
    lock.write_text("")
    assert main(_run(tiny, out, "omega=0")) == 1
    line = _error(capsys.readouterr().err)
    assert "names no owner" in line and "delete it" in line
    old = time.time() - 60
    os.utime(lock, (old, old))
    assert main(_run(tiny, out, "omega=0")) == 0
    assert not lock.exists() and (out / "summary.csv").exists()


def test_a_corrupt_dataset_json_is_rewritten_not_a_traceback(tiny, tmp_path, capsys):
    out = tmp_path / "ds"
    argv = ["dataset", "generate", "--scene", tiny, "--frames", "1", "--out", str(out), "--json"]
    assert main(argv) == 0
    (out / "dataset.json").write_text("{\n")
    capsys.readouterr()
    assert main(argv) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["new_frames"] == 0  # the frame's own tag says it is this dataset's
    assert json.loads((out / "dataset.json").read_text())["key"]


def test_identify_out_naming_a_file_is_refused_at_once(tiny, tmp_path, capsys):
    f = tmp_path / "notes.txt"
    f.write_text("mine")
    t0 = time.perf_counter()
    assert main(["eval", "identify", "--scene", tiny, "--frames", "1", "--out", str(f)]) == 1
    assert time.perf_counter() - t0 < REFUSAL_S
    line = _error(capsys.readouterr().err)
    assert "is not a folder" in line and "Errno" not in line
    assert f.read_text() == "mine"


def test_8_render_never_replaces_a_users_file_beside_the_frame(tiny, tmp_path, capsys):
    """--out notes.exr writes notes.parquet and notes.defects.parquet: a user's file of that
    name is refused, not replaced; starbench's own are replaced (a re-render)."""
    mine = tmp_path / "notes.parquet"
    pd.DataFrame({"my": [1, 2]}).to_parquet(mine)
    before = mine.read_bytes()
    assert main(["render", "--scene", tiny, "--out", str(tmp_path / "notes.exr")]) == 1
    assert "is not a starbench frame's file" in _error(capsys.readouterr().err)
    assert mine.read_bytes() == before and not (tmp_path / "notes.exr").exists()
    out = tmp_path / "f.exr"
    for omega in ("0", "1"):
        assert main(["render", "--scene", tiny, "--out", str(out), "--omega", omega]) == 0


def test_a_huge_axis_vector_is_normalised_not_zeroed():
    from starbench.scenes import parse_axis

    assert parse_axis("1e308,1e308,0") == pytest.approx((2 ** -0.5, 2 ** -0.5, 0.0))
    assert parse_axis("1e-320,0,0") == (1.0, 0.0, 0.0)


def test_catalog_outputs_check_their_target_and_leave_a_users_tmp_alone(tmp_path, capsys):
    folder = tmp_path / "qd"
    folder.mkdir()
    assert main(["catalog", "query", "--ra", "150", "--dec", "15", "--fov-deg", "4",
                 "--format", "csv", "--out", str(folder)]) == 1
    assert "is a folder" in _error(capsys.readouterr().err)
    assert main(["catalog", "build-subset", "--from", str(tmp_path), "--out", str(folder)]) == 1
    assert "is a folder" in _error(capsys.readouterr().err)
    mine = tmp_path / "sub.dat.gz.tmp"
    mine.write_text("mine")
    assert main(["catalog", "build-subset", "--from", str(tmp_path), "--out",
                 str(tmp_path / "sub.dat.gz")]) == 1  # no full catalogue there
    capsys.readouterr()
    assert mine.read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["qd", "sub.dat.gz.tmp"]


def test_every_dataset_sweep_point_is_checked_before_anything_is_written(tiny, tmp_path,
                                                                         capsys):
    """A dataset stopped half-way (frame 0 written, frame 1's scene refused) before."""
    out = tmp_path / "ds"
    assert main(["dataset", "generate", "--scene", tiny, "--frames", "2", "--sweep",
                 "adc_bits=8,32", "--out", str(out)]) == 2
    assert "adc_bits must be <= 16 bits, got 32" in _error(capsys.readouterr().err)
    assert not out.exists()


@pytest.mark.parametrize("argv", [
    ["eval", "run", "--sweep", "omega=0", "--runs", "1000000000"],
    ["eval", "fig10", "--runs", "20000"], ["eval", "rolling", "--runs", "100000"],
    ["eval", "table2", "--runs", "100000"], ["eval", "identify", "--frames", "100000000"],
    ["eval", "identify", "--seed", "-1"], ["eval", "rolling", "--seed", "-1"]])
def test_repetition_counts_are_bounded(argv, tmp_path, capsys):
    """Each run or frame is rendered and processed, its rows held in memory: counts have a
    stated bound (MAX_COUNT = 10,000), checked at parse time."""
    t0 = time.perf_counter()
    assert main([*argv, "--out", str(tmp_path / "o")]) == 2
    assert time.perf_counter() - t0 < REFUSAL_S
    line = _error(capsys.readouterr().err)
    assert argv[-2] in line or argv[-2].lstrip("-") in line
    assert not (tmp_path / "o").exists()

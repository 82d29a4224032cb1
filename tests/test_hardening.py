"""Bad input, dead clusters, files that cannot be trusted, two runs in one folder, thread counts.

One regression test (or a few) per defect group of the hardening issue: hangs, silently wrong
results, results that depend on the machine, tracebacks instead of messages, two checkers that
disagree, debris left by failed runs, and concurrent runs.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from starbench.eval.cli import main


def _one_line_error(err: str) -> str:
    # ours: "starbench: error: ..."; argparse's: "starbench CMD: error: argument --x: ..."
    lines = [ln for ln in err.strip().splitlines()
             if ln.startswith("starbench") and ": error: " in ln]
    assert lines, err
    assert "Traceback" not in err
    return lines[0]


# --------------------------------------------------------------------------- 1. hangs
@pytest.mark.parametrize("workers", ["-1", "0", "1.5", "x"])
def test_bad_worker_counts_are_refused_at_once(tmp_path, workers, capsys):
    for cmd in (["eval", "run", "--sweep", "omega=0", "--runs", "1", "--methods", "none"],
                ["dataset", "generate", "--frames", "1"]):
        t0 = time.perf_counter()
        assert main([*cmd, "--workers", workers, "--out", str(tmp_path / "o")]) == 2
        assert time.perf_counter() - t0 < 10
        assert "--workers" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()


def test_a_cluster_without_live_workers_fails_with_a_message():
    from dask.distributed import Client, LocalCluster

    from starbench.eval.sweep._cluster import SchedulerError, results_as_completed

    with LocalCluster(n_workers=0, processes=False, dashboard_address="127.0.0.1:0") as cluster, \
            Client(cluster) as client:
        fut = client.submit(sum, [1, 2], pure=False)
        t0 = time.perf_counter()
        with pytest.raises(SchedulerError, match="no live Dask worker for 0.5 s"):
            list(results_as_completed(client, [fut], where="test", no_worker_timeout_s=0.5,
                                      poll_s=0.05))
        assert time.perf_counter() - t0 < 10


# --------------------------------------------------------------------------- 2. silently wrong
@pytest.mark.parametrize("opt", [["--epoch", "nan"], ["--epoch", "inf"], ["--epoch=-inf"],
                                 ["--mag-limit", "nan"], ["--epoch", "soon"]])
def test_catalog_query_refuses_non_finite_values(opt, capsys):
    assert main(["catalog", "query", "--ra", "150", "--dec", "15", "--fov-deg", "4", *opt]) == 2
    line = _one_line_error(capsys.readouterr().err)
    name = opt[0].split("=")[0]
    assert name in line or name.lstrip("-").replace("-", "_") in line


def test_an_empty_catalogue_is_an_error(monkeypatch, small_catalog):
    from starbench.catalog import CatalogError, _load, load_tycho2

    parse = _load._parse_all
    monkeypatch.setattr(_load, "_parse_all", lambda files, errors: parse(files, errors).iloc[:0])
    with pytest.raises(CatalogError, match="holds no star records"):
        load_tycho2(small_catalog, use_cache=False)
    assert len(load_tycho2(small_catalog, use_cache=False, allow_empty=True)) == 0


def test_a_damaged_parquet_cache_is_rebuilt(tmp_path, monkeypatch, small_catalog):
    from starbench.catalog import load_tycho2

    monkeypatch.setenv("STARBENCH_CACHE_DIR", str(tmp_path))
    good = load_tycho2(small_catalog)
    assert len(good) == 2200
    (cache,) = tmp_path.glob("tycho2-*.parquet")
    good[["ra_deg", "dec_deg"]].to_parquet(cache)  # readable, wrong schema
    again = load_tycho2(small_catalog)
    pd.testing.assert_frame_equal(good, again)
    cache.write_bytes(b"PAR1 garbage")
    pd.testing.assert_frame_equal(good, load_tycho2(small_catalog))


def test_a_resumed_sweep_recomputes_a_point_file_missing_a_column(tmp_path, small_scene):
    from starbench.eval.sweep._runner import RunConfig, run_sweep

    cfg = RunConfig(scene=small_scene, sweeps=("omega=0,1",), methods=("none",), runs=1)
    out = tmp_path / "r"
    run_sweep(cfg, out, progress=False)
    before = pd.read_parquet(out / "frames.parquet")
    f1 = out / "points" / "p00001.frames.parquet"
    pd.read_parquet(f1).drop(columns=["psnr_db"]).to_parquet(f1)
    run_sweep(cfg, out, progress=False)
    after = pd.read_parquet(out / "frames.parquet")
    assert after["psnr_db"].notna().all()
    cols = [c for c in before.columns if not c.endswith("_ms")]
    pd.testing.assert_frame_equal(before[cols], after[cols])


def test_load_dataset_checks_columns_and_both_checksums(tmp_path):
    from starbench.eval.sweep._dataset import (
        DatasetError,
        config_from_args,
        generate_dataset,
        load_dataset,
    )

    cfg = config_from_args("star1000", {"width_px": 128, "height_px": 128, "mag_limit": 8.0},
                           frames=1, attitudes="fixed", seed=0)
    out = tmp_path / "ds"
    generate_dataset(cfg, out, progress=False)
    manifest, frames = load_dataset(out)
    assert len(list(frames)) == 1
    lab = out / manifest["labels_path"][0]
    table = pd.read_parquet(lab)
    table.drop(columns=[table.columns[-1]]).to_parquet(lab)  # changed after the manifest
    with pytest.raises(DatasetError, match="sha256 does not match"):
        list(load_dataset(out)[1])
    m = pd.read_parquet(out / "manifest.parquet")
    m.drop(columns=["labels_sha256"]).to_parquet(out / "manifest.parquet")
    with pytest.raises(DatasetError, match="lacks columns"):
        load_dataset(out)


def test_sweeping_a_parameter_the_noise_mode_ignores_is_refused(tmp_path, small_scene, capsys):
    out = tmp_path / "grid"
    assert main(["eval", "run", "--scene", small_scene, "--sweep", "sigma=70,80", "--runs", "1",
                 "--methods", "none", "--out", str(out)]) == 2
    line = _one_line_error(capsys.readouterr().err)
    assert "sigma_dn" in line and "paper" in line and "physical" in line
    assert not out.exists()


# --------------------------------------------------------------------------- 3. bit-exact
@pytest.mark.slow
@pytest.mark.parametrize("threads", ["2", "4"])
def test_sweep_rows_do_not_depend_on_the_thread_count(tmp_path, threads, one_thread_sweep):
    """The same sweep at 1, 2 and 4 BLAS / OpenMP / numba threads writes the same numbers, bit
    for bit (the background mesh and the kernels' sums avoid threaded BLAS)."""
    fa, sa = one_thread_sweep
    fb, sb = _sweep_at(tmp_path / f"t{threads}", threads)
    cols = [c for c in fa.columns if not c.endswith("_ms")]
    pd.testing.assert_frame_equal(fa[cols], fb[cols], check_exact=True)
    pd.testing.assert_frame_equal(sa, sb, check_exact=True)


def _sweep_at(out, threads: str):
    env = dict(os.environ, OPENBLAS_NUM_THREADS=threads, OMP_NUM_THREADS=threads,
               MKL_NUM_THREADS=threads, NUMBA_NUM_THREADS=threads)
    subprocess.run([sys.executable, "-m", "starbench.eval.cli", "eval", "run", "--sweep",
                    "omega=0,3", "--runs", "1", "--methods", "none,adaptthr,wiener",
                    "--out", str(out), "--json"], env=env, check=True, timeout=600,
                   capture_output=True)
    return pd.read_parquet(out / "frames.parquet"), pd.read_parquet(out / "stars.parquet")


@pytest.fixture(scope="module")
def one_thread_sweep(tmp_path_factory):
    return _sweep_at(tmp_path_factory.mktemp("t1") / "t1", "1")


def test_psnr_is_a_fixed_order_sum():
    from starbench.eval import psnr

    rng = np.random.default_rng(3)
    clean = rng.uniform(0, 1023, (512, 512))
    test = clean + rng.normal(0, 80, clean.shape)
    d = (test - clean).ravel()
    want = 10 * np.log10(1023.0 ** 2 / (np.add.reduce(d * d) / d.size))
    assert psnr(clean, test) == want


# --------------------------------------------------------------------------- 4. messages
def test_garbage_and_empty_exr_files_get_a_message(tmp_path, capsys):
    for name, data in (("garbage.exr", b"not an exr at all"), ("empty.exr", b"")):
        f = tmp_path / name
        f.write_bytes(data)
        assert main(["view", str(f), "--save", str(tmp_path / "x.rrd")]) == 1
        line = _one_line_error(capsys.readouterr().err)
        assert str(f) in line and "OpenEXR" in line
        assert not (tmp_path / "x.rrd").exists()


def test_output_under_a_file_and_a_sensor_too_large_for_memory(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["render", "--out", str(blocker / "f.exr")]) == 1
    assert "--out" in _one_line_error(capsys.readouterr().err)
    big = tmp_path / "big.toml"
    big.write_text('name = "big"\n[sensor]\nwidth_px = 100000\nheight_px = 100000\n'
                   'focal_length_mm = 5464.6\n')  # the 16 deg field, 298 GiB of frames
    # a scene rule since issue 26 (scenes.MAX_FRAME_PX), so a usage error: exit 2
    assert main(["render", "--scene", str(big), "--out", str(tmp_path / "b.exr")]) == 2
    line = _one_line_error(capsys.readouterr().err)
    assert "width_px" in line and "GiB" in line


def test_a_table_where_a_value_belongs(tmp_path, capsys):
    bad = tmp_path / "t.toml"
    bad.write_text('name = "t"\n[sensor]\n[sensor.exposure_s]\nx = 1\n')
    for cmd in (["scene", "info", "--scene", str(bad)],
                ["render", "--scene", str(bad), "--out", str(tmp_path / "f.exr")]):
        assert main(cmd) == 2
        assert "exposure_s" in _one_line_error(capsys.readouterr().err)


def test_json_stdout_is_one_object_even_when_a_c_library_prints(tmp_path):
    """--json: what a C library writes to file descriptor 1 goes to stderr instead."""
    code = (
        "import os, sys\n"
        "from starbench.eval.cli import _main as cli\n"
        "from starbench.eval.cli._json import emit_json\n"
        "def noisy(args):\n"
        "    os.write(1, b'OpenEXR-like warning on fd 1\\n')\n"
        "    print('a stray print')\n"
        "    emit_json({'ok': 1})\n"
        "    return 0\n"
        "p = cli.build_parser()\n"
        "a = p.parse_args(['scene', 'info', '--json'])\n"
        "a.func = noisy\n"
        "cli.build_parser = lambda *_: type('P', (), {'parse_args': lambda self, argv: a})()\n"
        "sys.exit(cli.main([]))\n")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True)
    assert json.loads(res.stdout) == {"ok": 1}
    assert res.stdout.count("\n") == 1
    assert "warning on fd 1" in res.stderr and "stray print" in res.stderr


def test_debug_shows_the_traceback(capsys):
    with pytest.raises(ValueError, match="epoch"):
        main(["--debug", "catalog", "query", "--ra", "1", "--dec", "1", "--fov-deg", "2",
              "--epoch", "nan"])


# --------------------------------------------------------------------------- 5. one checker
def test_scene_info_and_render_refuse_the_same_wide_field(tmp_path, capsys):
    wide = tmp_path / "wide.toml"
    wide.write_text('name = "wide"\n[sensor]\nfocal_length_mm = 0.5\n')  # 172.6 deg
    for cmd in (["scene", "info", "--scene", str(wide), "--json"],
                ["render", "--scene", str(wide), "--out", str(tmp_path / "w.exr")]):
        assert main(cmd) == 2
        assert "<= 170.0 deg" in _one_line_error(capsys.readouterr().err)


# --------------------------------------------------------------------------- 6. debris
def test_a_rejected_sweep_point_creates_nothing(tmp_path, small_scene, capsys):
    out = tmp_path / "never"
    assert main(["eval", "run", "--scene", small_scene, "--sweep", "exposure=0.2,-1",
                 "--runs", "1", "--methods", "none", "--out", str(out)]) == 2
    assert "exposure_s" in _one_line_error(capsys.readouterr().err)
    assert not out.exists()


def test_a_dead_scheduler_creates_nothing(tmp_path, small_scene, monkeypatch, capsys):
    from starbench.eval.sweep import _cluster

    monkeypatch.setattr(_cluster, "SCHEDULER_CONNECT_TIMEOUT_S", 1.0)
    for cmd in (["eval", "run", "--scene", small_scene, "--sweep", "omega=0", "--runs", "1",
                 "--methods", "none"], ["dataset", "generate", "--frames", "1"]):
        out = tmp_path / "o"
        t0 = time.perf_counter()
        assert main([*cmd, "--scheduler", "tcp://127.0.0.1:9", "--out", str(out)]) == 1
        assert time.perf_counter() - t0 < 30
        assert "tcp://127.0.0.1:9" in _one_line_error(capsys.readouterr().err)
        assert not out.exists()


# --------------------------------------------------------------------------- 7. two runs
def test_a_second_run_into_the_same_folder_fails_at_once(tmp_path, small_scene, capsys):
    from starbench.eval.sweep._outdir import LOCK_NAME, OutputLock

    out = tmp_path / "shared"
    with OutputLock(out):  # another live run (this process) holds the folder
        (out / ".x.parquet.tmp123").write_text("the other run's temporary file")
        t0 = time.perf_counter()
        assert main(["eval", "run", "--scene", small_scene, "--sweep", "omega=0", "--runs",
                     "1", "--methods", "none", "--out", str(out)]) == 1
        assert time.perf_counter() - t0 < 10
        line = _one_line_error(capsys.readouterr().err)
        assert f"pid {os.getpid()}" in line and "in use" in line
        assert (out / ".x.parquet.tmp123").exists()  # its files were left alone
    assert not (out / LOCK_NAME).exists()


def test_a_stale_lock_is_taken_over(tmp_path, small_scene):
    import socket

    from starbench.eval.sweep._outdir import LOCK_NAME
    from starbench.eval.sweep._runner import RunConfig, run_sweep

    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    out = tmp_path / "stale"
    out.mkdir()
    (out / LOCK_NAME).write_text(json.dumps({"pid": dead.pid, "host": socket.gethostname(),
                                             "started": "earlier"}))
    run_sweep(RunConfig(scene=small_scene, sweeps=("omega=0",), methods=("none",), runs=1),
              out, progress=False)
    assert (out / "frames.parquet").exists() and not (out / LOCK_NAME).exists()


@pytest.mark.slow
def test_two_processes_racing_for_one_folder(tmp_path, small_scene):
    """Two real processes started together: one runs, the other is refused; nothing mixes."""
    out = tmp_path / "race"
    cmd = [sys.executable, "-m", "starbench.eval.cli", "eval", "run", "--scene", small_scene,
           "--sweep", "omega=0..3", "--runs", "1", "--methods", "none", "--out", str(out)]
    procs = [subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
             for _ in range(2)]
    results = []
    for p in procs:
        _, err = p.communicate(timeout=600)
        results.append((p.returncode, err))
    codes = sorted(rc for rc, _ in results)
    if codes == [0, 0]:  # the second started after the first had finished: both resumed
        pass
    else:
        assert codes == [0, 1], results
        assert any("in use by another starbench run" in err for _, err in results)
    frames = pd.read_parquet(out / "frames.parquet")
    assert sorted(frames["point"]) == [0, 1, 2, 3]


@pytest.mark.parametrize("path", [Path("/proc/definitely/not/writable")])
def test_an_unwritable_out_is_refused_before_work(path, capsys):
    assert main(["eval", "run", "--sweep", "omega=0", "--runs", "1", "--methods", "none",
                 "--out", str(path)]) == 1
    _one_line_error(capsys.readouterr().err)


def test_sweeping_line_time_on_a_global_shutter_is_refused(tmp_path, small_scene, capsys):
    out = tmp_path / "lt"
    assert main(["eval", "run", "--scene", small_scene, "--sweep", "line_time_us=0,50",
                 "--runs", "1", "--methods", "none", "--out", str(out)]) == 2
    line = _one_line_error(capsys.readouterr().err)
    assert "line_time_us" in line and "rolling" in line
    assert not out.exists()

"""Datasets: determinism, SIGKILL + resume, Dask (incl. a killed worker), load_dataset."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pandas as pd
import pytest

from starbench.eval.sweep._dataset import (
    FAULT_KILL_ENV,
    DatasetConfig,
    generate_dataset,
    load_dataset,
)
from starbench.scenes import load_scene, pointing_from_rotation, scene_to_toml, sensor_from_icrs

SMALL = dict(width_px=192, height_px=192, mag_limit=9.0, omega_deg_s=2.0, axis="x")


def _cfg(frames, **kw) -> DatasetConfig:
    return DatasetConfig(scene_toml=scene_to_toml(load_scene("star1000", **SMALL)),
                         frames=frames, **kw)


def _files(root) -> dict:
    m = pd.read_parquet(root / "manifest.parquet")
    return {r.exr_path: (r.exr_sha256, r.labels_sha256) for r in m.itertuples()}


def test_pointing_round_trip():
    from starbench.scenes import Pointing

    for ra, dec, roll in [(150.0, 15.0, 0.0), (10.0, -70.0, 123.0), (300.0, 45.0, -60.0)]:
        m = sensor_from_icrs(Pointing(ra_deg=ra, dec_deg=dec, roll_deg=roll))
        got = pointing_from_rotation(m)
        np.testing.assert_allclose(got, (ra, dec, roll), atol=1e-9)


def test_random_attitudes_are_uniform_on_the_sphere(tmp_path):
    from starbench.eval.sweep._dataset import frame_params

    cfg = _cfg(400, attitudes="random")
    dec = np.array([frame_params(cfg, i)["dec_deg"] for i in range(400)])
    # Uniform on SO(3) -> boresight uniform on the sphere -> sin(dec) uniform on [-1, 1].
    from scipy import stats

    assert stats.kstest(np.sin(np.radians(dec)), "uniform", args=(-1, 2)).pvalue > 1e-3


def test_deterministic_and_loadable(tmp_path):
    cfg = _cfg(3, sweeps=("omega=0,4",), attitudes="random")
    a = generate_dataset(cfg, tmp_path / "a", progress=False)
    b = generate_dataset(cfg, tmp_path / "b", progress=False)
    assert a["frames"] == b["frames"] == 3
    assert _files(tmp_path / "a") == _files(tmp_path / "b")
    manifest, it = load_dataset(tmp_path / "a")
    assert list(manifest.omega_deg_s) == [0.0, 4.0, 0.0]
    frames = list(it)
    assert len(frames) == 3 and frames[0][1].dtype == np.float32
    assert len(frames[1][2]) == manifest.stars[1]
    again = generate_dataset(cfg, tmp_path / "a", progress=False)
    assert again["new_frames"] == 0
    with pytest.raises(ValueError, match="holds a different dataset"):
        generate_dataset(_cfg(2), tmp_path / "a", progress=False)


@pytest.mark.slow
def test_sigkill_then_resume_equals_uninterrupted(tmp_path):
    n = 24
    cfg = _cfg(n, attitudes="random", seed=5)
    ref = tmp_path / "ref"
    generate_dataset(cfg, ref, progress=False)
    scene_file = tmp_path / "small.toml"
    scene_file.write_text(cfg.scene_toml)
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "starbench.eval.cli", "dataset", "generate", "--scene",
           str(scene_file), "--frames", str(n), "--attitudes", "random", "--seed", "5",
           "--out", str(out)]
    # a deterministic interruption point: the process SIGKILLs itself right after its 4th
    # frame's files are written, before the manifest lists it (no sleeps, no polling)
    env = {**os.environ, FAULT_KILL_ENV: "4"}
    proc = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
                          timeout=300)
    assert proc.returncode == -signal.SIGKILL
    assert len(list((out / "frames").glob("*.exr"))) == 4
    # Whatever the manifest lists is complete and matches its checksums.
    if (out / "manifest.parquet").exists():
        manifest, it = load_dataset(out)
        assert sum(1 for _ in it) == len(manifest)
    # The resumed dataset equals the uninterrupted one, with no partial files left.
    cfg2 = DatasetConfig.from_json(cfg.to_json())
    generate_dataset(cfg2, out, progress=False)
    assert _files(out) == _files(ref)
    assert not list(out.rglob(".*tmp*"))
    assert sorted(p.name for p in (out / "frames").iterdir()) == sorted(
        p.name for p in (ref / "frames").iterdir())


@pytest.mark.slow
def test_dask_cluster_survives_a_killed_worker(tmp_path):
    from dask.distributed import Client, LocalCluster

    cfg = _cfg(16, attitudes="random", seed=2)
    serial = tmp_path / "serial"
    generate_dataset(cfg, serial, progress=False)
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address="127.0.0.1:0") as cluster, Client(cluster) as client:
        out = tmp_path / "dask"
        result = {}

        def work():
            try:
                result.update(generate_dataset(cfg, out, scheduler=cluster.scheduler_address,
                                               progress=False))
            except Exception as exc:  # reported by the assertion below
                result["error"] = exc

        t = threading.Thread(target=work)
        t.start()
        deadline = time.monotonic() + 240  # a poll with a deadline, never a hang
        while not (list((out / "frames").glob("*.exr")) if (out / "frames").exists() else []):
            assert time.monotonic() < deadline, "no frame written within 240 s"
            if not t.is_alive():
                break  # finished (or failed) before a frame appeared: the asserts below say
            time.sleep(0.05)
        victim = next(iter(client.scheduler_info()["workers"]))
        from distributed.comm.core import CommClosedError

        with contextlib.suppress(CommClosedError, OSError):  # the worker dies mid-call
            client.run(os._exit, 1, workers=[victim])
        t.join(timeout=240)
    assert "error" not in result, result.get("error")
    assert result["frames"] == 16
    manifest = pd.read_parquet(out / "manifest.parquet")
    assert manifest.frame.is_unique and sorted(manifest.frame) == list(range(16))  # no dups
    assert _files(out) == _files(serial)

"""The rerun layer (eval/viz/_rerun.py) and ``starbench view``.

Recordings are written to .rrd and read back with rerun's own tools: the ``rerun rrd verify``
and ``rerun rrd print`` command line, and rerun-sdk's chunk reader (``rerun.chunk.RrdReader``),
then compared with what the test itself rendered, detected and matched.
"""

from __future__ import annotations

import ast
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from starbench.eval import match_stars, psnr
from starbench.eval.cli import main
from starbench.eval.viz._rerun import (
    ERROR_VECTOR_SCALE,
    RerunMode,
    RerunUnavailableError,
    _compact,
    open_sink,
    parse_rerun_mode,
)

# The sweep: roll rates (deg/s) about the boresight, on a reduced 256 x 256 px sensor.
OMEGAS_DEG_S = (0.0, 0.5, 1.5)
SIDE_PX = 256
MAG_LIMIT = 8.5  # enough stars (~16) in the 4 deg field of the reduced sensor
# Float sweep values travel on duration timelines (int64 ns, one "second" per unit).
TIMELINE_ATOL = 1e-9
# Points and vectors travel as float32.
POSITION_ATOL_PX = 1e-3
# The recording must not be larger than the float32 images it holds (rerun compresses chunks
# and noisy DN go as uint16), so no copies are made per method.
RRD_SIZE_FACTOR = 1.0
EXPECTED_SWEEP_ENTITIES = {
    "/camera/clean", "/camera/noisy", "/camera/denoised/adaptthr",
    "/camera/truth/points", "/camera/truth/trails",
    "/camera/detections/cog", "/camera/errors/cog",
    "/metrics/psnr_db", "/metrics/cog/found", "/metrics/cog/centroid_rms_px",
}


def _rerun_cli() -> str:
    beside = Path(sys.executable).parent / "rerun"
    exe = str(beside) if beside.exists() else shutil.which("rerun")
    if exe is None:
        pytest.skip("the rerun command line (rerun-sdk) is not installed")
    return exe


@pytest.fixture(scope="module")
def rrd_reader():
    pytest.importorskip("rerun")
    from rerun.chunk import RrdReader

    return RrdReader


def _by_entity(reader_cls, path) -> dict[str, list]:
    """Entity path -> record batches of the recording store (not the blueprint)."""
    out: dict[str, list] = {}
    for chunk in reader_cls(path).stream().to_chunks():
        out.setdefault(chunk.entity_path, []).append(chunk.to_record_batch())
    return out


def _per_frame(batches, component: str, *, index: str = "frame") -> dict[int, list]:
    """Timeline value -> the component's instances logged at it."""
    out = {}
    for rb in batches:
        frames = rb.column(index).to_pylist()
        values = rb.column(component).to_pylist()
        for f, v in zip(frames, values, strict=True):
            out[f] = v
    return out


def _index_values(batches, index: str) -> list:
    import pyarrow as pa

    vals = []
    for rb in batches:
        col = rb.column(index)
        if pa.types.is_duration(col.type):
            col = col.cast(pa.int64())
            vals += [v * 1e-9 for v in col.to_pylist()]  # ns -> units
        else:
            vals += col.to_pylist()
    return vals


def _printed_entities(rrd: Path) -> set[str]:
    res = subprocess.run([_rerun_cli(), "rrd", "print", str(rrd)], capture_output=True,
                         text=True, timeout=60, check=True)
    return set(re.findall(r" - (/\S+) - data columns", res.stdout))


# --------------------------------------------------------------------------- the sweep
@pytest.fixture(scope="module")
def sweep(tmp_path_factory, rrd_reader):
    """Render, detect and log a 3-point omega sweep to .rrd; return what was logged."""
    from starbench.processing import centroid, denoise, detect
    from starbench.scenes import load_scene
    from starbench.sim import apply_noise, render

    rrd = tmp_path_factory.mktemp("rerun") / "sweep.rrd"
    sink = open_sink(f"save:{rrd}", "starbench-test", recording_id="sweep-test")
    logged = []
    raw_bytes = 0
    with sink:
        for k, omega in enumerate(OMEGAS_DEG_S):
            scene = load_scene("star1000", width_px=SIDE_PX, height_px=SIDE_PX,
                               omega_deg_s=omega, mag_limit=MAG_LIMIT)
            frame = render(scene, seed=k)
            noisy = apply_noise(frame.clean_e, scene, np.random.default_rng(k))
            den = denoise(noisy, "adaptthr")
            found = detect(den)
            cen = centroid(den, found)
            det = pd.DataFrame({"x_px": cen["x"].to_numpy(float),
                                "y_px": cen["y"].to_numpy(float)})
            truth = frame.labels
            t_xy = truth[["x_centroid_px", "y_centroid_px"]].to_numpy(float)
            res = match_stars(t_xy, det[["x_px", "y_px"]].to_numpy(float))
            truth_index = np.full(len(det), -1)
            ok = res.table["found"].to_numpy(bool)
            truth_index[res.table["detected_index"].to_numpy(int)[ok]] = np.flatnonzero(ok)
            det["matched"] = truth_index >= 0
            det["truth_index"] = truth_index
            metrics = {"psnr_db": psnr(frame.clean_e, noisy), "cog/found": res.n_found,
                       "cog/centroid_rms_px": res.rms_px}
            sink.log_frame(timeline={"omega_deg_s": omega, "frame": k},
                           images={"clean": frame.clean_e, "noisy": noisy,
                                   "denoised/adaptthr": den},
                           truth=truth, detections={"cog": det}, metrics=metrics)
            raw_bytes += 4 * (frame.clean_e.size + noisy.size + den.size)
            logged.append({"truth": truth, "det": det, "metrics": metrics})
    return {"rrd": rrd, "logged": logged, "raw_bytes": raw_bytes,
            "entities": _by_entity(rrd_reader, rrd), "paths": sink.entity_paths}


def test_sweep_rrd_verifies_and_lists_the_entities(sweep):
    subprocess.run([_rerun_cli(), "rrd", "verify", str(sweep["rrd"])], capture_output=True,
                   timeout=60, check=True)
    printed = {p for p in _printed_entities(sweep["rrd"]) if p.startswith(("/camera", "/metrics"))}
    assert printed == EXPECTED_SWEEP_ENTITIES
    assert {p for p in sweep["entities"] if p.startswith(("/camera", "/metrics"))} == printed
    assert {f"/{p}" for p in sweep["paths"]} == printed


def test_sweep_points_per_frame_equal_stars_and_detections(sweep):
    ents = sweep["entities"]
    truth_pts = _per_frame(ents["/camera/truth/points"], "Points2D:positions")
    labels = _per_frame(ents["/camera/truth/points"], "Points2D:labels")
    trails = _per_frame(ents["/camera/truth/trails"], "LineStrips2D:strips")
    dets = _per_frame(ents["/camera/detections/cog"], "Points2D:positions")
    colors = _per_frame(ents["/camera/detections/cog"], "Points2D:colors")
    origins = _per_frame(ents["/camera/errors/cog"], "Arrows2D:origins")
    vectors = _per_frame(ents["/camera/errors/cog"], "Arrows2D:vectors")
    assert sorted(truth_pts) == list(range(len(OMEGAS_DEG_S)))
    for k, item in enumerate(sweep["logged"]):
        truth, det = item["truth"], item["det"]
        assert len(truth) > 5 and len(det) >= 3  # enough points to make the counts meaningful
        assert len(truth_pts[k]) == len(truth)
        assert len(trails[k]) == len(truth)
        assert all(len(strip) == 3 for strip in trails[k])  # start, mid, end
        assert labels[k][0] == f"TYC {truth.tyc_id.iloc[0]} V={truth.v_mag.iloc[0]:.2f}"
        np.testing.assert_allclose(
            np.array(truth_pts[k]), truth[["x_centroid_px", "y_centroid_px"]].to_numpy(),
            rtol=0, atol=POSITION_ATOL_PX)
        assert len(dets[k]) == len(det)
        np.testing.assert_allclose(np.array(dets[k]), det[["x_px", "y_px"]].to_numpy(),
                                   rtol=0, atol=POSITION_ATOL_PX)
        # Matched detections green, false ones red (colours are packed 0xRRGGBBAA).
        n_matched = int(det["matched"].sum())
        assert 0 < n_matched < len(det)
        rgb = [((c >> 24) & 255, (c >> 16) & 255) for c in colors[k]]
        for (r, g), is_matched in zip(rgb, det["matched"], strict=True):
            assert (g > r) if is_matched else (r > g)
        # One error vector per matched detection, truth -> detection, scaled.
        assert len(origins[k]) == n_matched
        m = det[det["matched"]]
        t = truth[["x_centroid_px", "y_centroid_px"]].to_numpy()[m["truth_index"].to_numpy()]
        np.testing.assert_allclose(np.array(origins[k]), t, rtol=0, atol=POSITION_ATOL_PX)
        np.testing.assert_allclose(
            np.array(vectors[k]), ERROR_VECTOR_SCALE * (m[["x_px", "y_px"]].to_numpy() - t),
            rtol=0, atol=ERROR_VECTOR_SCALE * POSITION_ATOL_PX)


def test_sweep_timelines_equal_the_sweep_points_and_metrics_ride_on_them(sweep):
    ents = sweep["entities"]
    for path in ("/camera/noisy", "/camera/truth/points", "/metrics/psnr_db"):
        np.testing.assert_allclose(sorted(_index_values(ents[path], "omega_deg_s")),
                                   OMEGAS_DEG_S, rtol=0, atol=TIMELINE_ATOL)
        assert sorted(_index_values(ents[path], "frame")) == list(range(len(OMEGAS_DEG_S)))
    for name in ("psnr_db", "cog/found", "cog/centroid_rms_px"):
        got = _per_frame(ents[f"/metrics/{name}"], "Scalars:scalars")
        want = [item["metrics"][name] for item in sweep["logged"]]
        np.testing.assert_allclose([got[k][0] for k in range(len(want))], want, rtol=1e-12)


def test_sweep_has_a_blueprint_and_stays_small(sweep, rrd_reader):
    reader = rrd_reader(sweep["rrd"])
    assert len(reader.recordings()) == 1
    assert len(reader.blueprints()) == 1
    assert sweep["rrd"].stat().st_size < RRD_SIZE_FACTOR * sweep["raw_bytes"]
    # One image chunk row per frame and image key: nothing duplicated per method.
    for key in ("clean", "noisy", "denoised/adaptthr"):
        rows = sum(rb.num_rows for rb in sweep["entities"][f"/camera/{key}"])
        assert rows == len(OMEGAS_DEG_S)


# --------------------------------------------------------------------------- images
def test_compact_is_lossless_and_keeps_floats():
    rng = np.random.default_rng(1)
    dn = rng.integers(0, 1024, (8, 9)).astype(np.float32)
    out = _compact(dn)
    assert out.dtype == np.uint16
    np.testing.assert_array_equal(out.astype(np.float32), dn)
    e = dn + np.float32(0.25)
    assert _compact(e).dtype == np.float32
    assert _compact(-dn - 1).dtype == np.float32
    with pytest.raises(ValueError, match="2-D"):
        _compact(np.zeros((2, 2, 3)))


# --------------------------------------------------------------------------- modes, absence
@pytest.mark.parametrize(("text", "mode"), [
    ("spawn", RerunMode("spawn")),
    ("save:out/run.rrd", RerunMode("save", "out/run.rrd")),
    ("connect", RerunMode("connect")),
    ("connect:10.0.0.2:9000", RerunMode("connect", "rerun+http://10.0.0.2:9000/proxy")),
    ("connect:rerun+http://h:1/proxy", RerunMode("connect", "rerun+http://h:1/proxy")),
])
def test_parse_rerun_mode(text, mode):
    assert parse_rerun_mode(text) == mode


@pytest.mark.parametrize("text", ["", "spawn:x", "save:", "save:run.txt", "connect:h:port",
                                  "web"])
def test_parse_rerun_mode_rejects(text):
    with pytest.raises(ValueError, match="--rerun"):
        parse_rerun_mode(text)


def test_render_rejects_a_bad_mode_at_parse_time(tmp_path, capsys):
    assert main(["render", "--out", str(tmp_path / "f.exr"), "--rerun", "web"]) == 2
    assert "connect[:ADDRESS], save:PATH.rrd, spawn" in capsys.readouterr().err
    assert not (tmp_path / "f.exr").exists()


def test_without_rerun_the_cli_says_how_to_install(tmp_path, monkeypatch, capsys):
    for name in [m for m in sys.modules if m == "rerun" or m.startswith("rerun.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "rerun", None)  # makes `import rerun` raise ImportError
    assert open_sink(None, "starbench-test") is None
    with pytest.raises(RerunUnavailableError, match=r"starbench\[rerun\]"):
        open_sink("spawn", "starbench-test")
    exr = tmp_path / "f.exr"
    assert main(["render", "--out", str(exr), "--rerun", f"save:{tmp_path / 'r.rrd'}"]) == 2
    err = capsys.readouterr().err
    assert "rerun-sdk, which is not installed" in err
    assert not exr.exists()  # failed before rendering
    assert main(["view", str(tmp_path), "--save", str(tmp_path / "v.rrd")]) == 2
    assert "rerun-sdk" in capsys.readouterr().err


def test_only_eval_rerun_module_imports_rerun():
    import starbench.eval

    root = Path(starbench.eval.__file__).resolve().parents[1]
    importers = []
    for folder in ("catalog", "scenes", "sim", "processing", "eval"):
        for py in sorted((root / folder).rglob("*.py")):
            for node in ast.walk(ast.parse(py.read_text())):
                names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                         else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
                if any(n == "rerun" or n.startswith("rerun.") for n in names):
                    importers.append(py.relative_to(root).as_posix())
    assert sorted(set(importers)) == ["eval/viz/_rerun.py"]
    code = ("import sys; import starbench.sim, starbench.processing, starbench.eval; "
            "from starbench.eval.cli import build_parser; build_parser(); "
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'rerun'))")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=120, check=True)
    assert res.stdout.strip() == "[]"


# --------------------------------------------------------------------------- CLI
def test_render_rerun_save(tmp_path, capsys, rrd_reader):
    rrd = tmp_path / "render.rrd"
    assert main(["render", "--out", str(tmp_path / "f.exr"), "--omega", "0.5",
                 "--rerun", f"save:{rrd}", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    ents = _by_entity(rrd_reader, rrd)
    assert {"/camera/clean", "/camera/noisy", "/camera/truth/points"} <= set(ents)
    pts = _per_frame(ents["/camera/truth/points"], "Points2D:positions")
    assert len(pts[0]) == out["stars"]
    np.testing.assert_allclose(_index_values(ents["/camera/noisy"], "omega_deg_s"), [0.5],
                               rtol=0, atol=TIMELINE_ATOL)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """A dataset folder (manifest.parquet + frames) and a results folder (frames.parquet)."""
    from starbench.scenes import load_scene
    from starbench.sim import apply_noise, render, write_frame

    root = tmp_path_factory.mktemp("view")
    ds = root / "ds"
    rows, stars = [], []
    for k, omega in enumerate((0.25, 1.0)):
        scene = load_scene("star1000", width_px=SIDE_PX, height_px=SIDE_PX, omega_deg_s=omega,
                           mag_limit=MAG_LIMIT)
        frame = render(scene, seed=k)
        noisy = apply_noise(frame.clean_e, scene, np.random.default_rng(k))
        write_frame(ds / "frames" / f"f{k:04d}.exr", frame, noisy)
        rows.append({"exr_path": f"frames/f{k:04d}.exr", "omega_deg_s": omega, "seed": 10 + k,
                     "scene": "star1000"})
        stars.append(len(frame.labels))
    pd.DataFrame(rows).to_parquet(ds / "manifest.parquet")
    res = root / "results"
    res.mkdir()
    metrics = pd.DataFrame([
        {"omega_deg_s": om, "run": run, "method": meth, "psnr_db": 30 + om + run + 0.5 * j,
         "centroid_err_px": 0.1 * (run + 1) + j, "lost": bool(run)}
        for om in (0.0, 2.0, 4.0) for run in (0, 1) for j, meth in enumerate(("auto", "wiener"))
    ])
    metrics.to_parquet(res / "frames.parquet")
    return {"ds": ds, "stars": stars, "results": res, "metrics": metrics}


def test_view_dataset_folder(dataset, tmp_path, capsys, rrd_reader):
    rrd = tmp_path / "ds.rrd"
    assert main(["view", str(dataset["ds"]), "--save", str(rrd), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["kinds"] == ["dataset"] and out["frames"] == 2
    ents = _by_entity(rrd_reader, rrd)
    pts = _per_frame(ents["/camera/truth/points"], "Points2D:positions")
    assert [len(pts[k]) for k in (0, 1)] == dataset["stars"]
    # Every numeric manifest column is a timeline (floats as durations, ints as sequences).
    np.testing.assert_allclose(sorted(_index_values(ents["/camera/noisy"], "omega_deg_s")),
                               [0.25, 1.0], rtol=0, atol=TIMELINE_ATOL)
    assert sorted(_index_values(ents["/camera/noisy"], "seed")) == [10, 11]
    assert out["rrd_bytes"] == rrd.stat().st_size


@pytest.mark.parametrize(("extra", "name"), [([], "detect"), (["--denoise", "adaptthr"],
                                                              "adaptthr")])
def test_view_frame_with_detect(dataset, tmp_path, capsys, rrd_reader, extra, name):
    rrd = tmp_path / "one.rrd"
    exr = dataset["ds"] / "frames" / "f0000.exr"
    assert main(["view", str(exr), "--save", str(rrd), "--detect", *extra, "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert f"camera/detections/{name}" in out["entities"]
    assert ("camera/denoised/adaptthr" in out["entities"]) == bool(extra)
    ents = _by_entity(rrd_reader, rrd)
    found = _per_frame(ents[f"/metrics/{name}/found"], "Scalars:scalars")[0][0]
    false = _per_frame(ents[f"/metrics/{name}/false"], "Scalars:scalars")[0][0]
    dets = _per_frame(ents[f"/camera/detections/{name}"], "Points2D:positions")[0]
    arrows = _per_frame(ents[f"/camera/errors/{name}"], "Arrows2D:vectors")[0]
    assert found > 0
    assert len(dets) == found + false and len(arrows) == found


def test_view_results_folder_metrics(dataset, tmp_path, capsys, rrd_reader):
    rrd = tmp_path / "res.rrd"
    assert main(["view", str(dataset["results"]), "--save", str(rrd), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    table = dataset["metrics"]
    assert out["kinds"] == ["results"] and out["metric_rows"] == len(table)
    ents = _by_entity(rrd_reader, rrd)
    want = {f"/metrics/{m}/{c}" for m in ("auto", "wiener")
            for c in ("psnr_db", "centroid_err_px", "lost")}
    assert {p for p in ents if p.startswith("/metrics")} == want
    for meth in ("auto", "wiener"):
        batches = ents[f"/metrics/{meth}/psnr_db"]
        rows = table[table.method == meth]
        np.testing.assert_allclose(sorted(_index_values(batches, "omega_deg_s")),
                                   sorted(rows.omega_deg_s), rtol=0, atol=TIMELINE_ATOL)
        got = sorted(v[0] for rb in batches for v in rb.column("Scalars:scalars").to_pylist())
        np.testing.assert_allclose(got, sorted(rows.psnr_db), rtol=1e-12)
        assert sorted(_index_values(batches, "run")) == sorted(rows.run)


def test_view_rejects_unknown_folders(tmp_path, capsys):
    pytest.importorskip("rerun")
    # a path that is not a frame, dataset or results folder: a file problem, exit 1, and no
    # recording is left behind
    assert main(["view", str(tmp_path), "--save", str(tmp_path / "x.rrd")]) == 1
    assert not (tmp_path / "x.rrd").exists()
    assert "manifest.parquet" in capsys.readouterr().err
    assert main(["view", str(tmp_path / "missing")]) == 1


def test_live_viewer_is_told_to_follow_the_newest_frame(monkeypatch):
    """rerun 0.46 moved "following" from the TimePanel blueprint to viewer control."""
    rr = pytest.importorskip("rerun")
    calls = []

    class FakeViewer:
        def __init__(self, url):
            self.url = url

        def set_time(self, timeline=None, **kw):
            calls.append((self.url, timeline, kw.get("play_state")))

    monkeypatch.setattr(rr, "Viewer", FakeViewer)
    # A connect-mode sink over an in-memory recording: no server is needed for the test.
    from starbench.eval.viz._rerun import RerunSink

    rec = rr.RecordingStream("starbench-test", recording_id="follow-test")
    rec.memory_recording()
    sink = RerunSink(rec, mode=parse_rerun_mode("connect:127.0.0.1:9"))
    img = np.zeros((8, 8), np.float32)
    truth = pd.DataFrame({c: [1.0] for c in ("x_start_px", "y_start_px", "x_mid_px", "y_mid_px",
                                             "x_end_px", "y_end_px", "x_centroid_px",
                                             "y_centroid_px")})
    for k, omega in enumerate((0.0, 1.0)):
        sink.log_frame(timeline={"omega_deg_s": omega, "frame": k}, images={"noisy": img},
                       truth=truth, metrics={"psnr_db": 1.0})
    sink.close()
    assert calls, "the live viewer was never set to follow"
    assert calls[0] == ("rerun+http://127.0.0.1:9/proxy", "omega_deg_s", "following")
    # the blueprint itself no longer carries a play state (rerun-sdk >= 0.46)
    assert "play_state" not in repr(sink.blueprint())


def test_saved_recording_asks_no_viewer(tmp_path, monkeypatch):
    rr = pytest.importorskip("rerun")

    def boom(url):
        raise AssertionError("a save: sink must not contact a viewer")

    monkeypatch.setattr(rr, "Viewer", boom)
    with open_sink(f"save:{tmp_path / 'x.rrd'}", "starbench-test") as sink:
        sink.log_frame(timeline={"frame": 0}, images={"noisy": np.zeros((8, 8), np.float32)})
    assert (tmp_path / "x.rrd").stat().st_size > 0

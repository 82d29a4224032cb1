"""Start-up: what the command line imports before a command needs it, and the table cache.

Each import check runs in a fresh interpreter (the test session has numpy loaded already).
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

HEAVY = ("numpy", "pandas", "scipy", "numba", "astropy", "matplotlib", "dask", "distributed",
         "rerun", "mitsuba", "drjit", "pyarrow", "OpenEXR", "pywt", "skimage", "tqdm")


def _modules_after(code: str) -> set[str]:
    probe = code + "\nimport sys, json\nprint(json.dumps(sorted(sys.modules)))\n"
    res = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                         check=True, timeout=120)
    return set(json.loads(res.stdout.strip().splitlines()[-1]))


def test_building_the_parser_imports_nothing_heavy():
    mods = _modules_after("from starbench.eval.cli import build_parser; build_parser()")
    assert not {m.split(".")[0] for m in mods} & set(HEAVY)


@pytest.mark.parametrize("pkg", ["catalog", "scenes", "sim", "processing", "eval"])
def test_importing_a_stage_package_loads_no_submodule(pkg):
    mods = _modules_after(f"import starbench.{pkg}")
    assert not {m for m in mods if m.startswith(f"starbench.{pkg}.")}
    assert "numpy" not in mods


def test_lazy_names_resolve_to_the_submodule_objects():
    import starbench.sim as sim
    from starbench.sim.renderers import _dispatch

    assert sim.render is _dispatch.render
    assert set(sim.__all__) <= set(dir(sim))
    with pytest.raises(AttributeError):
        sim.no_such_name  # noqa: B018


def test_render_command_does_not_import_scipy_stats_or_astropy(tmp_path):
    code = ("from starbench.eval.cli import main\n"
            f"assert main(['render', '--omega', '0', '--out', r'{tmp_path / 'f.exr'}']) == 0")
    mods = _modules_after(code)
    assert "scipy.stats" not in mods
    assert "astropy" not in mods
    assert (tmp_path / "f.exr").exists()


def test_dark_tables_from_disk_are_the_computed_tables(tmp_path, monkeypatch):
    from starbench.sim import _diskcache
    from starbench.sim.noise import _noise as nz

    monkeypatch.setenv("STARBENCH_CACHE_DIR", str(tmp_path))
    args = ((0, 40), 3.0, 0.0, 47.0, 2.0, 100.0, 1023, 135000.0)
    direct = nz._compute_dark_tables(*args)
    calls = []

    def compute():
        calls.append(1)
        return nz._compute_dark_tables(*args)

    code = (nz._compute_dark_tables,)
    first = _diskcache.cached_arrays("dark", args, compute, code=code)
    second = _diskcache.cached_arrays("dark", args, compute, code=code)
    assert len(calls) == 1  # the second came from disk
    for a, b, c in zip(direct, first, second, strict=True):
        assert np.array_equal(a, b) and np.array_equal(a, c)
    # other inputs, or other code, are another key
    _diskcache.cached_arrays("dark", (*args[:-1], 1e5), compute, code=code)
    _diskcache.cached_arrays("dark", args, compute, code=(nz._compute_dark_tables, len))
    assert len(calls) == 3
    # a corrupt table is recomputed and replaced, never trusted
    folders = sorted((tmp_path / "tables").glob("dark-*"))
    assert len(folders) == 3
    for f in folders:
        (f / "a0.npy").write_bytes(b"not an npy file")
    again = _diskcache.cached_arrays("dark", args, compute, code=code)
    assert len(calls) == 4
    assert all(np.array_equal(a, b) for a, b in zip(direct, again, strict=True))


def test_bench_startup_json(capsys):
    from starbench.eval.cli import main

    assert main(["bench", "startup", "--runs", "1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert {"help_s", "render_s", "python_s"} <= set(out)
    assert all(out[k] > 0 for k in ("help_s", "render_s", "python_s"))


def test_first_cone_query_scans_and_gives_the_trees_answer():
    """StarIndex answers its first cone query by a scan (no tree to build): same stars."""
    from starbench.catalog import StarIndex, load_tycho2

    table = load_tycho2()
    rng = np.random.default_rng(7)
    for _ in range(40):
        ra, dec = rng.uniform(0, 360), np.degrees(np.arcsin(rng.uniform(-1, 1)))
        radius = rng.choice([0.05, 2.0, 11.3, 60.0, 179.0])
        index = StarIndex(table)
        scanned = index.cone_indices(ra, dec, radius)
        assert index._tree is None
        from_tree = index.cone_indices(ra, dec, radius)
        assert index._tree is not None
        np.testing.assert_array_equal(scanned, from_tree)
        # and both are the stars within the radius (computed here by angle, not chord)
        u = index._xyz @ np.array([np.cos(np.radians(dec)) * np.cos(np.radians(ra)),
                                   np.cos(np.radians(dec)) * np.sin(np.radians(ra)),
                                   np.sin(np.radians(dec))])
        ang = np.degrees(np.arccos(np.clip(u, -1, 1)))
        clear = np.abs(ang - radius) > 1e-6
        np.testing.assert_array_equal(np.isin(np.flatnonzero(clear), scanned),
                                      ang[clear] <= radius)
